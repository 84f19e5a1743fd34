"""Strict mission parsing: YAML text → frozen :class:`Mission`, or a :class:`MissionError`.

The YAML is composed into a node tree with PyYAML's *safe* loader and never constructed
into Python objects by PyYAML: only the plain scalar, sequence and mapping tags are
accepted, so ``!!python/object`` and friends are rejected with their position. Every value
is read through :class:`Node`, which remembers its line, column and field path, so every
error names the file, line, column and field, and says what was expected.

Unknown keys are errors (typos must not pass). Bounds are checked for order and physical
sense. Parsing is pure: a power-table CSV named by the mission is fetched through the
``read_text`` callback that the caller supplies.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from itertools import pairwise

import yaml

from emplan_mav.core.mission.model import (
    CAPACITY_STD_FRACTION_RANGE,
    SMART_CAPACITY_STD_FRACTION_RANGE,
    BatterySpec,
    Bound,
    EndKind,
    EnergyModelSpec,
    EquivalentCircuit,
    GeoPoint,
    GuidanceGainsSpec,
    LocalPoint,
    Mission,
    ObjectiveSpec,
    PathKind,
    PathSpec,
    PayloadNodeSpec,
    PayloadSpec,
    PlannerMode,
    PlannerSpec,
    PowerTableSpec,
    PublishKind,
    PublishSpec,
    QosParamSpec,
    RcPair,
    StageEnd,
    StageSpec,
    TunableSpec,
    VehicleSpec,
)
from emplan_mav.core.mission.parse_airspeed import airspeed_tunable, identify_airspeed
from emplan_mav.core.mission.parse_paparazzi import paparazzi_section
from emplan_mav.core.mission.plausibility import (
    check_endurance,
    check_reachable,
    check_specific_energy,
)
from emplan_mav.core.strict_yaml import MAX_BYTES, Node, compose

SCHEMA_VERSION = 1
MAX_MISSION_BYTES = MAX_BYTES

ReadText = Callable[[str], str]

#: what a mission file holds (said when it holds something else)
MISSION_ROOT = "a mission mapping with 'schema: 1'"


def compose_mission(text: str, source: str) -> Node:
    """The root :class:`Node` of mission YAML ``text`` (:func:`strict_yaml.compose`)."""
    return compose(text, source, expected=MISSION_ROOT)


# ----------------------------------------------------------------------------------------
# sections
# ----------------------------------------------------------------------------------------

def _geo(n: Node) -> GeoPoint:
    p = GeoPoint(lat_deg=n.req("lat_deg").float_(min=-90, max=90),
                 lon_deg=n.req("lon_deg").float_(min=-180, max=180),
                 alt_amsl_m=_opt_float(n, "alt_amsl_m", 0.0, min=-500.0, max=9000.0))
    n.done()
    return p


def _opt_float(n: Node, key: str, default: float, **kw: float) -> float:
    child = n.get(key)
    return default if child is None else child.float_(**kw)  # type: ignore[arg-type]


def _local(n: Node, origin: GeoPoint) -> LocalPoint:
    """A point given as ``{north_m, east_m}`` or ``{lat_deg, lon_deg}``."""
    keys = set(n.keys())
    if {"north_m", "east_m"} & keys:
        p = LocalPoint(n.req("north_m").float_(min=-1e5, max=1e5),
                       n.req("east_m").float_(min=-1e5, max=1e5))
        n.done()
        return p
    if {"lat_deg", "lon_deg"} & keys:
        lat = n.req("lat_deg").float_(min=-90, max=90)
        lon = n.req("lon_deg").float_(min=-180, max=180)
        n.done()
        north, east = _geo_to_local(lat, lon, origin)
        if math.hypot(north, east) > 1e5:
            n.fail("point is more than 100 km from the mission origin")
        return LocalPoint(north, east)
    n.fail_on_typo("north_m", "east_m", "lat_deg", "lon_deg")
    n.fail("expected a point as {north_m, east_m} or {lat_deg, lon_deg}")


def _geo_to_local(lat_deg: float, lon_deg: float, origin: GeoPoint) -> tuple[float, float]:
    # Deferred import keeps the one tested lat/lon conversion in guidance.frames.
    from emplan_mav.core.guidance.frames import LocalFrame

    ned = LocalFrame(origin.lat_deg, origin.lon_deg, origin.alt_amsl_m).to_ned(
        lat_deg, lon_deg, origin.alt_amsl_m)
    return float(ned[0]), float(ned[1])


def _vehicle(n: Node) -> VehicleSpec:
    g = n.req("guidance")
    gains = GuidanceGainsSpec(k_e=g.req("k_e").pos(), k_d=g.req("k_d").float_(min=0.0))
    g.done()
    v = VehicleSpec(
        airspeed_mps=n.req("airspeed_mps").float_(min=3.0, max=80.0),
        bank_limit_deg=n.req("bank_limit_deg").float_(min=5.0, max=70.0),
        altitude_min_m=n.req("altitude_min_m").float_(min=0.0, max=5000.0),
        altitude_max_m=n.req("altitude_max_m").float_(min=0.0, max=5000.0),
        guidance=gains,
        mass_kg=None if n.get("mass_kg") is None else n.req("mass_kg").float_(min=0.05, max=150),
        airspeed_min_mps=(None if n.get("airspeed_min_mps") is None
                          else n.req("airspeed_min_mps").float_(min=1.0, max=80.0)),
        airspeed_max_mps=(None if n.get("airspeed_max_mps") is None
                          else n.req("airspeed_max_mps").float_(min=1.0, max=100.0)),
        home=None if n.get("home") is None else _geo(n.req("home")),
    )
    if v.altitude_min_m >= v.altitude_max_m:
        n.req("altitude_max_m").fail(
            f"expected altitude_max_m > altitude_min_m ({v.altitude_min_m:g} m)")
    lo = v.airspeed_min_mps if v.airspeed_min_mps is not None else v.airspeed_mps
    hi = v.airspeed_max_mps if v.airspeed_max_mps is not None else v.airspeed_mps
    if not lo <= v.airspeed_mps <= hi:
        n.req("airspeed_mps").fail(
            f"expected airspeed_min_mps <= airspeed_mps <= airspeed_max_mps ({lo:g}..{hi:g})")
    a = n.get("airspeed")
    if a is not None:
        tun = airspeed_tunable(a, v)
        if not tun.min_mps <= v.airspeed_mps <= tun.max_mps:
            a.fail(f"expected the cruise airspeed_mps ({v.airspeed_mps:g}) within the "
                   f"vehicle's airspeed tunable [{tun.min_mps:g}, {tun.max_mps:g}]")
        v = replace(v, airspeed=tun)
    n.done()
    return v


def _battery(n: Node, mass_kg: float | None = None) -> BatterySpec:
    cells = n.req("cell_count").int_(min=1, max=24)
    nominal_node = n.get("nominal_voltage_v")
    nominal = 3.7 * cells if nominal_node is None else nominal_node.float_(
        min=1.0 * cells, max=4.5 * cells)
    has_wh, has_mah = n.has("capacity_wh"), n.has("capacity_mah")
    if has_wh == has_mah:
        if not has_wh:
            n.fail_on_typo("capacity_wh", "capacity_mah")
        n.fail("expected exactly one of capacity_wh or capacity_mah (with nominal_voltage_v)")
    if has_wh:
        wh = n.req("capacity_wh").float_(min=0.0, min_open=True, max=100_000.0)
        mah = wh / nominal * 1000.0
        check_specific_energy(n.req("capacity_wh"), "capacity_wh", wh, wh, nominal_v=nominal,
                               mass_kg=mass_kg)
    else:
        mah = n.req("capacity_mah").float_(min=0.0, min_open=True, max=10_000_000.0)
        wh = mah / 1000.0 * nominal
        check_specific_energy(n.req("capacity_mah"), "capacity_mah", mah, wh,
                               nominal_v=nominal, mass_kg=mass_kg)
    cutoff_node = n.req("cutoff_v")
    cutoff = cutoff_node.float_(min=0.0, min_open=True)
    if not 2.5 * cells <= cutoff <= 4.2 * cells:
        cutoff_node.fail(f"expected a cut-off between {2.5 * cells:g} and {4.2 * cells:g} V "
                         f"for {cells} cells, got {cutoff:g}")
    if cutoff >= nominal:
        cutoff_node.fail(f"expected cutoff_v below the nominal voltage ({nominal:g} V)")
    has_frac, has_rwh = n.has("reserve_fraction"), n.has("reserve_wh")
    if has_frac == has_rwh:
        if not has_frac:
            n.fail_on_typo("reserve_fraction", "reserve_wh")
        n.fail("expected exactly one of reserve_fraction or reserve_wh")
    if has_frac:
        reserve_wh = wh * n.req("reserve_fraction").float_(min=0.0, max=0.9)
    else:
        rnode = n.req("reserve_wh")
        reserve_wh = rnode.float_(min=0.0)
        if reserve_wh >= wh:
            rnode.fail(f"expected a reserve below the capacity ({wh:g} Wh)")
    circuit = None
    c = n.get("equivalent_circuit")
    if c is not None:
        pairs = []
        rc = c.get("rc_pairs")
        for item in [] if rc is None else rc.seq():
            pairs.append(RcPair(r_ohm=item.req("r_ohm").pos(), c_f=item.req("c_f").pos()))
            item.done()
        soc: tuple[float, ...] = ()
        ocv: tuple[float, ...] = ()
        table = c.get("ocv_cell_v")
        if table is not None:
            soc_node = c.req("ocv_soc")
            soc = soc_node.floats()
            ocv = table.floats()
            if len(soc) != len(ocv) or len(soc) < 2:
                table.fail("expected ocv_cell_v and ocv_soc of the same length (>= 2)")
            if any(b <= a for a, b in pairwise(soc)) or soc[0] < 0 or soc[-1] > 1:
                soc_node.fail("expected strictly increasing state of charge values in [0, 1]")
            if any(b < a for a, b in pairwise(ocv)) or not 2.0 <= min(ocv) <= max(ocv) <= 4.5:
                table.fail("expected non-decreasing cell voltages between 2.0 and 4.5 V")
        circuit = EquivalentCircuit(r_internal_ohm=c.req("r_internal_ohm").float_(min=0.0, max=5.0),
                                    rc_pairs=tuple(pairs), ocv_soc=soc, ocv_cell_v=ocv)
        c.done()
    lo, hi = CAPACITY_STD_FRACTION_RANGE
    std_frac = _opt_float(n, "capacity_std_fraction", 0.05, min=lo, max=hi)
    floor_node = n.get("capacity_min_fraction")
    floor = None if floor_node is None else floor_node.float_(min=0.5, max=1.0)
    smart = n.get("smart_battery")
    smart_std: float | None = None
    if smart is not None:
        lo, hi = SMART_CAPACITY_STD_FRACTION_RANGE
        smart_std = smart.req("capacity_std_fraction").float_(min=lo, max=hi)
        smart.done()
    n.done()
    return BatterySpec(capacity_wh=wh, cell_count=cells, cutoff_v=cutoff, reserve_wh=reserve_wh,
                       nominal_voltage_v=nominal, capacity_mah=mah, circuit=circuit,
                       capacity_std_fraction=std_frac, capacity_min_fraction=floor,
                       smart_capacity_std_fraction=smart_std)


def _energy_model(n: Node) -> EnergyModelSpec:
    order = n.req("fourier_order").int_(min=0, max=12)
    init = n.req("initial")
    bias: float | None = None
    harmonics: tuple[tuple[float, float], ...] = ()
    if isinstance(init.node, yaml.ScalarNode):
        init.choice(("learn",))
    else:
        bias = init.req("bias_w").float_(min=0.0, max=20_000.0)
        h = init.get("harmonics_w")
        if h is not None:
            pairs = []
            for item in h.seq():
                ab = item.floats()
                if len(ab) != 2:
                    item.fail("expected [a_n, b_n] (cosine and sine amplitude in W)")
                pairs.append((ab[0], ab[1]))
            if len(pairs) > order:
                h.fail(f"expected at most fourier_order = {order} harmonics, got {len(pairs)}")
            harmonics = tuple(pairs)
        init.done()
    noise = n.req("noise")
    spec = EnergyModelSpec(
        fourier_order=order,
        initial_bias_w=bias,
        initial_harmonics_w=harmonics,
        measurement_std_w=noise.req("measurement_std_w").pos(),
        bias_walk_w_per_sqrt_s=noise.req("bias_walk_w_per_sqrt_s").float_(min=0.0),
        harmonic_walk_w_per_sqrt_s=noise.req("harmonic_walk_w_per_sqrt_s").float_(min=0.0),
        learn_window_s=_opt_float(n, "learn_window_s", 120.0, min=10.0, max=7200.0),
        gate_sigma=_opt_float(noise, "gate_sigma", 5.0, min=1.0, max=100.0),
    )
    noise.done()
    n.done()
    return spec


def publish_spec(n: Node) -> PublishSpec:
    keys = n.keys()
    if len(keys) != 1 or keys[0] not in ("mavlink", "udp_json"):
        n.fail_on_typo("mavlink", "udp_json")
        n.fail("expected exactly one of 'mavlink: {component_id}' or 'udp_json: {host, port}'")
    if keys[0] == "mavlink":
        m = n.req("mavlink")
        spec = PublishSpec(PublishKind.MAVLINK_PARAM, component_id=m.req("component_id").int_(
            min=1, max=255))
        m.done()
    else:
        u = n.req("udp_json")
        host = u.req("host").str_()
        if not host:
            u.req("host").fail("expected a host name or address")
        spec = PublishSpec(PublishKind.UDP_JSON, host=host,
                           port=u.req("port").int_(min=1, max=65535))
        u.done()
    n.done()
    return spec


def _qos(n: Node) -> QosParamSpec:
    name = _ident(n.req("name"))
    integer = n.req("integer").bool_()
    lo_node, hi_node = n.req("min"), n.req("max")
    lo, hi = lo_node.float_(), hi_node.float_()
    if lo >= hi:
        hi_node.fail(f"expected max > min ({lo:g})")
    step_node = n.get("step")
    step = None if step_node is None else step_node.pos()
    if integer and (lo != int(lo) or hi != int(hi)):
        n.fail("an integer QoS needs whole-number min and max")
    if step is not None and step > hi - lo:
        step_node.fail(f"expected a step no larger than the range ({hi - lo:g})")  # type: ignore[union-attr]
    param_id_node = n.get("param_id")
    param_id = name.upper()[:16] if param_id_node is None else param_id_node.str_()
    if not 0 < len(param_id) <= 16:
        (param_id_node or n).fail("expected a MAVLink param_id of 1 to 16 characters")
    default_node = n.get("default")
    default = hi if default_node is None else default_node.float_(min=lo, max=hi)
    spec = QosParamSpec(name=name, param_id=param_id, unit=n.req("unit").str_(),
                        integer=integer, min=lo, max=hi, step=step, default=default)
    n.done()
    return spec


def _ident(n: Node) -> str:
    s = n.str_()
    if not s or not (s[0].isalpha() or s[0] == "_") or not all(
            c.isalnum() or c in "_-" for c in s):
        n.fail(f"expected a name of letters, digits, '_' or '-', got {s!r}")
    return s


def _power_table(n: Node, qos_names: tuple[str, ...], read_text: ReadText | None
                 ) -> PowerTableSpec:
    params_node = n.req("parameters")
    params = tuple(p.str_() for p in params_node.seq(nonempty=True))
    for i, p in enumerate(params):
        if p not in qos_names:
            params_node.seq()[i].fail(
                f"unknown QoS {p!r} (expected one of: {', '.join(qos_names)})")
    if sorted(params) != sorted(qos_names):
        missing = sorted(set(qos_names) - set(params))
        params_node.fail(f"the table must cover every QoS parameter; missing {missing}")
    csv_node = n.get("powprofiler_csv")
    if csv_node is not None:
        if n.has("axes") or n.has("power_w"):
            n.fail("give the table either inline (axes, power_w) or as powprofiler_csv, not both")
        rel = csv_node.str_()
        if read_text is None:
            csv_node.fail("a CSV table cannot be read here (no file access)")
        try:
            text = read_text(rel)
        except OSError as exc:
            where = f" (looked for {exc.filename})" if exc.filename else ""
            csv_node.fail(f"cannot read {rel!r}{where}: {exc.strerror or exc}")
        from emplan_mav.core.energy.compute_power import from_powprofiler_csv

        try:
            table = from_powprofiler_csv(text)
        except ValueError as exc:
            csv_node.fail(f"{rel}: {exc}")
        if len(table.axes) != len(params):
            csv_node.fail(f"{rel}: the CSV has {len(table.axes)} configuration axes, "
                          f"expected {len(params)} for {list(params)}")
        axes = tuple(tuple(float(x) for x in a) for a in table.axes)
        values = tuple(float(x) for x in table.values_w.ravel())
    else:
        axes_node = n.req("axes")
        axis_nodes = axes_node.seq(nonempty=True)
        if len(axis_nodes) != len(params):
            axes_node.fail(
                f"expected {len(params)} axes (one per parameter), got {len(axis_nodes)}")
        axes_l = []
        for a in axis_nodes:
            ax = a.floats()
            if len(ax) < 2 or any(y <= x for x, y in pairwise(ax)):
                a.fail("expected at least two strictly increasing grid values")
            axes_l.append(ax)
        axes = tuple(axes_l)
        values_l: list[float] = []
        _nested(n.req("power_w"), [len(a) for a in axes], values_l)
        values = tuple(values_l)
    n.done()
    for v in values:
        if v < 0 or v > 10_000:
            n.fail(f"expected power values between 0 and 10000 W, got {v:g}")
    return PowerTableSpec(parameters=params, axes=axes, values_w=values)


def _nested(n: Node, shape: list[int], out: list[float]) -> None:
    if not shape:
        out.append(n.float_(min=0.0))
        return
    items = n.seq()
    if len(items) != shape[0]:
        n.fail(f"expected {shape[0]} entries here (the grid's axis length), got {len(items)}")
    for item in items:
        _nested(item, shape[1:], out)


def _payload(n: Node, read_text: ReadText | None) -> PayloadSpec:
    nodes = []
    names: set[str] = set()
    comp_ids: set[int] = set()
    qos_nodes: dict[str, Node] = {}
    for item in n.req("nodes").seq(nonempty=True):
        name = _ident(item.req("name"))
        if name in names:
            item.req("name").fail(f"duplicate node name {name!r}")
        names.add(name)
        publish = publish_spec(item.req("publish"))
        if publish.component_id is not None:
            if publish.component_id in comp_ids or publish.component_id == 191:
                item.req("publish").fail(f"component id {publish.component_id} is already used")
            comp_ids.add(publish.component_id)
        qos_items = item.req("qos").seq(nonempty=True)
        qos = tuple(_qos(q) for q in qos_items)
        for q_spec, q_node in zip(qos, qos_items, strict=True):
            qos_nodes[f"{name}.{q_spec.name}"] = q_node
        if len({q.name for q in qos}) != len(qos):
            item.req("qos").fail("duplicate QoS name")
        nodes.append(PayloadNodeSpec(name=name, publish=publish, qos=qos))
        item.done()
    qos_names = tuple(f"{nd.name}.{q.name}" for nd in nodes for q in nd.qos)
    table = _power_table(n.req("power_table"), qos_names, read_text)
    # every QoS range must lie inside the table's grid (no extrapolation)
    specs = {f"{nd.name}.{q.name}": q for nd in nodes for q in nd.qos}
    for param, axis in zip(table.parameters, table.axes, strict=True):
        q = specs[param]
        if q.min < axis[0] or q.max > axis[-1]:
            qos_nodes[param].req("min" if q.min < axis[0] else "max").fail(
                f"the power table's {param} axis [{axis[0]:g}, {axis[-1]:g}] does not cover "
                f"the QoS range [{q.min:g}, {q.max:g}]")
    n.done()
    return PayloadSpec(nodes=tuple(nodes), power_table=table)


def _tunables(n: Node | None, path: PathSpec) -> tuple[TunableSpec, ...]:
    if n is None:
        return ()
    allowed = {PathKind.ELLIPSE: ("a_m", "b_m", "altitude_m"),
               PathKind.CIRCLE: ("radius_m", "altitude_m"),
               PathKind.LINE: ("altitude_m",)}[path.kind]
    out = []
    for key, t in n.items():
        if key not in allowed:
            t.fail(f"{path.kind.value} has no tunable {key!r} (expected one of: "
                   f"{', '.join(allowed)})")
        nominal = getattr(path, key)
        lo_node, hi_node = t.req("min"), t.req("max")
        lo, hi = lo_node.float_(min=0.0), hi_node.float_(min=0.0)
        if lo >= hi:
            hi_node.fail(f"expected max > min ({lo:g})")
        if key != "altitude_m" and lo <= 0:
            lo_node.fail("expected a positive size")
        if not lo <= nominal <= hi:
            t.fail(f"expected the nominal {key} ({nominal:g}) within [min, max] = "
                   f"[{lo:g}, {hi:g}]")
        sens = t.get("energy_w_per_unit")
        out.append(TunableSpec(
            name=key, nominal=nominal, min=lo, max=hi,
            max_rate_per_s=t.req("max_rate_per_s").pos(),
            energy_w_per_unit=None if sens is None or sens.is_null() else sens.float_()))
        t.done()
    return tuple(out)


def _path(name: str, n: Node, origin: GeoPoint) -> PathSpec:
    kind = PathKind(n.req("type").choice(("ellipse", "circle", "line")))
    altitude = n.req("altitude_m").float_(min=0.0, max=5000.0)
    if kind is PathKind.ELLIPSE:
        a = n.req("a_m").float_(min=5.0, max=50_000.0)
        b = n.req("b_m").float_(min=5.0, max=50_000.0)
        p = PathSpec(name, kind, _local(n.req("centre"), origin), altitude, a_m=a, b_m=b,
                     rotation_deg=_opt_float(n, "rotation_deg", 0.0, min=-360, max=360),
                     direction=n.req("direction").choice(("cw", "ccw")))
    elif kind is PathKind.CIRCLE:
        p = PathSpec(name, kind, _local(n.req("centre"), origin), altitude,
                     radius_m=n.req("radius_m").float_(min=5.0, max=50_000.0),
                     direction=n.req("direction").choice(("cw", "ccw")))
    else:
        p = PathSpec(name, kind, _local(n.req("start"), origin), altitude,
                     rotation_deg=n.req("course_deg").float_(min=-360, max=360),
                     length_m=n.req("length_m").float_(min=1.0, max=1e5))
    tun = _tunables(n.get("tunable"), p)
    n.done()
    return PathSpec(p.name, p.kind, p.centre, p.altitude_m, p.a_m, p.b_m, p.radius_m,
                    p.rotation_deg, p.direction, p.length_m, tun)


def _stage(n: Node, paths: dict[str, PathSpec], variables: dict[str, Bound],
           origin: GeoPoint, vehicle: VehicleSpec) -> StageSpec:
    name = _ident(n.req("name"))
    path_node = n.req("path")
    path = path_node.str_()
    if path not in paths:
        path_node.fail(f"unknown path {path!r} (expected one of: {', '.join(paths)})")
    e = n.req("end")
    ekeys = e.keys()
    if len(ekeys) != 1 or ekeys[0] not in ("duration_s", "laps", "reach"):
        e.fail_on_typo("duration_s", "laps", "reach")
        e.fail("expected exactly one of duration_s, laps or reach")
    if ekeys[0] == "duration_s":
        end = StageEnd(EndKind.DURATION, duration_s=e.req("duration_s").float_(
            min=1.0, max=86_400.0))
    elif ekeys[0] == "laps":
        if paths[path].kind is PathKind.LINE:
            e.req("laps").fail("a line has no laps: end it with duration_s or reach")
        end = StageEnd(EndKind.LAPS, laps=e.req("laps").float_(min=0.0, min_open=True,
                                                                 max=10_000.0))
    else:
        r = e.req("reach")
        radius = _opt_float(r, "radius_m", 30.0, min=1.0, max=10_000.0)
        pt_node = r.req("point")
        end = StageEnd(EndKind.REACH, point=_local(pt_node, origin), radius_m=radius)
        r.done()
        check_reachable(pt_node, end, paths[path])
    e.done()
    bounds: dict[str, Bound] = {}
    b = n.get("bounds")
    if b is not None:
        for key, bn in b.items():
            g = _variable(bn, key, variables)
            owner = key.partition(".")[0]
            if owner in paths and owner != path:
                bn.fail(f"stage {name!r} flies path {path!r}, not {owner!r}")
            vals = bn.floats()
            if len(vals) != 2:
                bn.fail("expected [min, max]")
            lo, hi = vals
            if lo > hi:
                bn.fail(f"expected min <= max, got [{lo:g}, {hi:g}]")
            if lo < g.min or hi > g.max:
                bn.fail(f"expected a range inside the global bounds [{g.min:g}, {g.max:g}], "
                        f"got [{lo:g}, {hi:g}]")
            bounds[key] = Bound(lo, hi)
    a = n.get("airspeed")
    airspeed = None if a is None else airspeed_tunable(a, vehicle)
    ident_node = n.get("identify_airspeed")
    ident = None if ident_node is None else identify_airspeed(
        ident_node, vehicle, airspeed if airspeed is not None else vehicle.airspeed, end)
    n.done()
    return StageSpec(name=name, path=path, end=end, bounds=bounds, airspeed=airspeed,
                     identify_airspeed=ident)


def _variable(n: Node, key: str, variables: dict[str, Bound]) -> Bound:
    """The global bounds of the QoS or TEE parameter ``key``; an error at ``n`` if unknown."""
    if key not in variables:
        n.fail(f"unknown QoS or TEE parameter {key!r} (expected one of: "
               f"{', '.join(sorted(variables))})")
    return variables[key]


def _objective(n: Node, variables: dict[str, Bound]) -> ObjectiveSpec:
    mode = PlannerMode(n.req("mode").choice(("finish_mission", "max_endurance")))
    weights: dict[str, float] = {}
    w = n.get("weights")
    if w is not None:
        for key, wn in w.items():
            _variable(wn, key, variables)
            weights[key] = wn.float_(min=-100.0, max=100.0)
    n.done()
    return ObjectiveSpec(mode=mode, weights=weights)


def _planner(n: Node) -> PlannerSpec:
    spec = PlannerSpec(
        period_s=n.req("period_s").float_(min=0.5, max=600.0),
        horizon_step_s=n.req("horizon_step_s").float_(min=1.0, max=3600.0),
        confidence=n.req("confidence").float_(min=0.5, max=0.9999),
        time_limit_s=n.req("time_limit_s").float_(min=0.001, max=60.0),
        change_penalty=_opt_float(n, "change_penalty", 0.01, min=0.0, max=100.0),
    )
    if spec.period_s > spec.horizon_step_s:
        n.req("period_s").fail(
            f"expected period_s <= horizon_step_s ({spec.horizon_step_s:g} s)")
    n.done()
    return spec


#: ``end_action``: what the aircraft is left doing when the last stage ends
END_ACTIONS = ("loiter", "rtl", "land_sequence")


def parse_mission(text: str, *, source: str = "<mission>",
                  read_text: ReadText | None = None) -> Mission:
    """Parse and validate mission YAML ``text``; raise :class:`MissionError` on any fault."""
    root = compose_mission(text, source)
    schema_node = root.req("schema")
    schema = schema_node.int_()
    if schema != SCHEMA_VERSION:
        schema_node.fail(f"unsupported schema {schema} (this build reads schema {SCHEMA_VERSION})")
    name = root.req("name").str_()
    origin = _geo(root.req("origin"))
    vehicle = _vehicle(root.req("vehicle"))
    battery = _battery(root.req("battery"), vehicle.mass_kg)
    energy = _energy_model(root.req("energy_model"))
    payload = _payload(root.req("payload"), read_text)
    paths: dict[str, PathSpec] = {}
    paths_node = root.req("paths")
    for key, pn in paths_node.items():
        ident = Node(pn.node, pn.path, source)
        if not key or not key[0].isalpha():
            ident.fail(f"expected a path name starting with a letter, got {key!r}")
        paths[key] = _path(key, pn, origin)
    if not paths:
        paths_node.fail("expected at least one path")
    for p in paths.values():
        if not vehicle.altitude_min_m <= p.altitude_m <= vehicle.altitude_max_m:
            paths_node.req(p.name).req("altitude_m").fail(
                f"expected an altitude within the vehicle's bounds "
                f"[{vehicle.altitude_min_m:g}, {vehicle.altitude_max_m:g}] m")
        for t in p.tunables:
            if t.name == "altitude_m" and (t.min < vehicle.altitude_min_m
                                           or t.max > vehicle.altitude_max_m):
                paths_node.req(p.name).req("tunable").req("altitude_m").fail(
                    "expected altitude bounds within the vehicle's altitude bounds "
                    f"[{vehicle.altitude_min_m:g}, {vehicle.altitude_max_m:g}] m")
    variables: dict[str, Bound] = {}
    for nd in payload.nodes:
        for q in nd.qos:
            variables[f"{nd.name}.{q.name}"] = Bound(q.min, q.max)
    for p in paths.values():
        for t in p.tunables:
            variables[f"{p.name}.{t.name}"] = Bound(t.min, t.max)
    stages_node = root.req("stages")
    stages = tuple(_stage(s, paths, variables, origin, vehicle)
                   for s in stages_node.seq(nonempty=True))
    if len({s.name for s in stages}) != len(stages):
        stages_node.fail("duplicate stage name")
    objective = _objective(root.req("objective"), variables)
    planner = _planner(root.req("planner"))
    end_node = root.get("end_action")
    end_action = "loiter" if end_node is None else end_node.choice(END_ACTIONS)
    ppz_node = root.get("paparazzi")
    paparazzi = None if ppz_node is None else paparazzi_section(ppz_node, paths, stages)
    root.done()
    mission = Mission(schema=schema, name=name, source=source, origin=origin, vehicle=vehicle,
                      battery=battery, energy_model=energy, payload=payload, paths=paths,
                      stages=stages, objective=objective, planner=planner,
                      end_action=end_action, paparazzi=paparazzi)
    check_endurance(root.req("battery"), mission)
    return mission
