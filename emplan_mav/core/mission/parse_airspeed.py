"""The mission's airspeed fields (issue 26): a vehicle's or a stage's airspeed tunable and a
stage's identification manoeuvre, read with the same strict errors (file, line, field) as
the rest of :mod:`emplan_mav.core.mission.parse`."""

from __future__ import annotations

from emplan_mav.core.mission.model import (
    AirspeedIdentSpec,
    AirspeedTunableSpec,
    EndKind,
    StageEnd,
    VehicleSpec,
)
from emplan_mav.core.strict_yaml import Node

#: the accepted range of an airspeed tunable's rate limit (m/s per s)
AIRSPEED_RATE_RANGE = (0.05, 10.0)


def airspeed_tunable(n: Node, v: VehicleSpec) -> AirspeedTunableSpec:
    """``airspeed: {min, max, max_rate_mps_per_s, value_weight?}`` within the vehicle's
    declared ``airspeed_min_mps``..``airspeed_max_mps`` (both needed)."""
    if v.airspeed_min_mps is None or v.airspeed_max_mps is None:
        n.fail("an airspeed tunable needs vehicle.airspeed_min_mps and "
               "vehicle.airspeed_max_mps to bound it")
    lo_node, hi_node = n.req("min"), n.req("max")
    lo, hi = lo_node.float_(min=1.0, max=100.0), hi_node.float_(min=1.0, max=100.0)
    if lo >= hi:
        hi_node.fail(f"expected max > min ({lo:g})")
    if lo < v.airspeed_min_mps:
        lo_node.fail(f"expected at least vehicle.airspeed_min_mps ({v.airspeed_min_mps:g})")
    if hi > v.airspeed_max_mps:
        hi_node.fail(f"expected at most vehicle.airspeed_max_mps ({v.airspeed_max_mps:g})")
    rlo, rhi = AIRSPEED_RATE_RANGE
    rate = n.req("max_rate_mps_per_s").float_(min=rlo, max=rhi)
    w = n.get("value_weight")
    weight = None if w is None or w.is_null() else w.float_(min=-100.0, max=100.0)
    n.done()
    return AirspeedTunableSpec(min_mps=lo, max_mps=hi, max_rate_mps_per_s=rate,
                               value_weight=weight)


def identify_airspeed(n: Node, v: VehicleSpec, tun: AirspeedTunableSpec | None,
                       end: StageEnd) -> AirspeedIdentSpec:
    """``identify_airspeed: {speeds_mps: [...], dwell_s, settle_s?}``: 2 to 6 distinct
    speeds inside the stage's airspeed tunable (else the vehicle's airspeed bounds), a
    dwell long enough to settle, and a duration-ended stage long enough to fly it."""
    speeds_node = n.req("speeds_mps")
    speeds = speeds_node.floats()
    if not 2 <= len(speeds) <= 6:
        speeds_node.fail(f"expected 2 to 6 airspeeds, got {len(speeds)}")
    if len(set(speeds)) != len(speeds):
        speeds_node.fail("expected distinct airspeeds")
    if min(speeds) == max(speeds) or max(speeds) - min(speeds) < 1.0:
        speeds_node.fail("expected airspeeds at least 1 m/s apart in all (the curve needs "
                         "a spread to tell its terms apart)")
    if tun is not None:
        lo, hi, what = tun.min_mps, tun.max_mps, "the stage's airspeed tunable"
    elif v.airspeed_min_mps is not None and v.airspeed_max_mps is not None:
        lo, hi, what = v.airspeed_min_mps, v.airspeed_max_mps, "the vehicle's airspeed bounds"
    else:
        speeds_node.fail("an identification manoeuvre needs airspeed bounds: "
                         "vehicle.airspeed_min_mps and airspeed_max_mps, or an airspeed "
                         "tunable")
    for i, sp in enumerate(speeds):
        if not lo <= sp <= hi:
            speeds_node.seq()[i].fail(f"expected an airspeed within {what} "
                                      f"[{lo:g}, {hi:g}], got {sp:g}")
    dwell = n.req("dwell_s").float_(min=20.0, max=1800.0)
    settle_node = n.get("settle_s")
    settle = 15.0 if settle_node is None else settle_node.float_(min=0.0)
    if settle >= 0.5 * dwell:
        (settle_node or n).fail(f"expected settle_s below half the dwell ({0.5 * dwell:g} s)")
    spec = AirspeedIdentSpec(speeds_mps=tuple(speeds), dwell_s=dwell, settle_s=settle)
    if end.kind is EndKind.DURATION and spec.duration_s > end.duration_s:
        n.fail(f"the manoeuvre ({spec.duration_s:g} s) is longer than the stage "
               f"({end.duration_s:g} s)")
    n.done()
    return spec
