"""The daemon (``autopilot: paparazzi``) against the SITL's Paparazzi profile, end to end.

The SITL runs in-process (so that its endpoint's counters can be read) and speaks as
Paparazzi's ``mavlink`` module over real MAVLink bytes on loopback UDP to the daemon, a
real process, in lockstep; it flies ``sim/flight_plans/agriculture-paparazzi.yaml`` (the
operator's deroute to the survey block at 20 s) and the daemon a shortened
agriculture-paparazzi (``mission_helpers.paparazzi_short``) to the end of its landing.
docs/paparazzi.md, "Flying the two together".
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

from mission_helpers import paparazzi_short
from sitl_helpers import ENV, REPO, stop

from emplan_mav.shell.link.codec import Codec, Message
from emplan_mav.shell.link.tlog import iter_frames
from emplan_mav.shell.paparazzi import STEP_MAX_S
from emplan_sim.mavlink_endpoint import UdpOut
from emplan_sim.mission import load_mission_file, payload_from_mission, scenario_with_mission
from emplan_sim.paparazzi_bridge import PaparazziBridge
from emplan_sim.paparazzi_nav import load_flight_plan
from emplan_sim.scenario import load_scenario

AC_ID = 1
SURVEY, LAND = 3, 4  # the mission's block indices (agriculture-paparazzi's paparazzi:)
MAX_SIM_S = 260.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _fly(tmp: Path) -> tuple[PaparazziBridge, list[tuple[float, int, float, float]],
                             list[Message], subprocess.Popen[bytes]]:
    """The flight; returns the SITL, its 1 Hz samples (t, block, flown a, flown b), the
    daemon's tlog and its process (ended)."""
    mission_path = paparazzi_short(tmp / "mission.yaml")
    mission = load_mission_file(mission_path)
    scenario = replace(scenario_with_mission(
        load_scenario(REPO / "sim" / "scenarios" / "campaign-w5-cap100.yaml"), mission),
        seed=3)
    qos, table = payload_from_mission(mission)
    port = _free_port()
    daemon = subprocess.Popen(
        [sys.executable, "-m", "emplan_mav", "run", "--connection",
         f"udpin:127.0.0.1:{port}", "--mission", str(mission_path),
         "--state-dir", str(tmp / "state"), "--socket", str(tmp / "control.sock"),
         "--tlog", str(tmp / "flight.tlog"), "--autopilot", "paparazzi",
         "--vehicle-system-id", str(AC_ID), "--exit-on-complete"],
        stdout=(tmp / "daemon.log").open("wb"), stderr=subprocess.STDOUT, env=ENV)
    transport = UdpOut("127.0.0.1", port)
    bridge = PaparazziBridge(
        scenario, transport, ac_id=AC_ID, power_table=table, qos_params=qos,
        cutoff_v=mission.battery.cutoff_v,
        flight_plan=load_flight_plan(REPO / "sim" / "flight_plans"
                                     / "agriculture-paparazzi.yaml"))
    bridge.use_lockstep(timeout_s=2.0, free_speedup=10.0)
    samples: list[tuple[float, int, float, float]] = []

    def sample(b: Any) -> None:
        call = b.navigator.last_call
        samples.append((b.t_s, b.blocks.nav_block, math.nan if call is None else call.a_m,
                        math.nan if call is None else call.b_m))

    err: list[BaseException] = []

    def run() -> None:
        try:
            bridge.run(MAX_SIM_S, 10.0, lambda: daemon.poll() is not None, (1.0, sample))
        except BaseException as exc:  # reported by the test
            err.append(exc)

    th = threading.Thread(target=run, daemon=True)
    try:
        th.start()
        th.join(90.0)
        assert not th.is_alive(), "the flight did not end within 90 s of wall time"
        assert not err, err
        daemon.wait(15.0)
    finally:
        stop(daemon)
        transport.close()
    codec = Codec(dialect="paparazzi", datagram=True)
    msgs = [m for _, frame in iter_frames(tmp / "flight.tlog") for m in codec.feed(frame)]
    return bridge, samples, msgs, daemon


def _log(tmp: Path) -> str:
    return (tmp / "daemon.log").read_text(errors="replace")


def test_the_daemon_flies_the_flight_plan_through_settings_and_blocks(tmp_path: Path) -> None:
    """docs/paparazzi.md rows: The operator's deroute, SCRIPT_CURRENT (control taken only
    in the mission's blocks), PARAM_SET (a write confirmed by the PARAM_VALUE and flown by
    the next navigation cycle), SCRIPT_ITEM (the stage change, confirmed by SCRIPT_CURRENT),
    the line block (the landing's reach point), Not on a fixed-wing (no roll, no command)."""
    bridge, samples, msgs, daemon = _fly(tmp_path)
    log = _log(tmp_path)
    assert daemon.returncode == 0, log
    assert "mission complete" in log, log
    vehicle = [m for m in msgs if m.system_id == AC_ID and m.component_id == 1]
    ours = [m for m in msgs if m.component_id not in (1, 100)]
    # the operator's deroute into the survey is announced, and control taken only after it
    order = {id(m): i for i, m in enumerate(msgs)}
    currents = [(order[id(m)], m.get("seq")) for m in vehicle if m.name == "SCRIPT_CURRENT"]
    assert [s for _, s in currents] == [SURVEY, LAND], currents
    writes = [(order[id(m)], m) for m in ours if m.name in ("PARAM_SET", "SCRIPT_ITEM")
              and m.get("target_system") == AC_ID and m.get("target_component") in (0, 1)]
    assert writes
    assert min(i for i, _ in writes) > currents[0][0], "written before the deroute"
    # a settings write confirmed by the module's PARAM_VALUE, and then flown
    sets = [(m.get("param_id"), m.get("param_value")) for _, m in writes
            if m.name == "PARAM_SET"]
    values = {(m.get("param_id"), m.get("param_value")) for m in vehicle
              if m.name == "PARAM_VALUE"}
    assert "gvf_ell_par_alp" not in {p for p, _ in sets}  # alpha is never written
    confirmed_a = [v for p, v in sets if p == "gvf_ell_par_a" and (p, v) in values]
    assert confirmed_a, (sets, values)
    # each write moves the ellipse by at most STEP_MAX_S of its rate limit (1 m/s): the
    # on-board GVF flies it at once (a one-write step of 20 m after the learn window before)
    steps = [abs(b - a) for a, b in zip([220.0, *confirmed_a], confirmed_a, strict=False)]
    assert max(steps) <= 1.0 * STEP_MAX_S + 1e-3, steps
    assert confirmed_a[0] != 220.0, (sets, values)
    in_survey = [s for s in samples if s[1] == SURVEY]
    assert in_survey[0][2] == 220.0, in_survey[0]  # the flight plan's own a at first
    assert any(abs(a - confirmed_a[0]) < 1e-3 for _, _, a, _ in in_survey), in_survey
    # the stage change: SCRIPT_ITEM(4), confirmed by SCRIPT_CURRENT(4) after it
    items = [(i, m.get("seq")) for i, m in writes if m.name == "SCRIPT_ITEM"]
    assert [s for _, s in items] == [LAND], items
    assert currents[1][0] > items[0][0]
    assert bridge.blocks.nav_block == LAND
    assert bridge.block_name == "land"
    # the land block's line took it to the landing stage's reach point
    s = bridge.state
    assert math.hypot(s.north_m - 250.0, s.east_m - 350.0) < 60.0, (s.north_m, s.east_m)
    # no roll, no course, no command, no mode: what the module ignored is only the
    # daemon's broadcasts for a ground station (MARGIN_WH and the like, its STATUSTEXTs)
    assert set(bridge.endpoint.ignored) <= {"NAMED_VALUE_FLOAT", "STATUSTEXT"}, \
        bridge.endpoint.ignored
    assert not [m.name for m in ours if m.name == "SET_ATTITUDE_TARGET"
                or m.name.startswith("COMMAND_")]


def test_the_flight_plan_flies_the_missions_paths() -> None:
    """docs/paparazzi.md rows: The ellipse's rotation, The line, The flight plan's initial
    settings, SCRIPT_ITEM (the block indices): ``sim/flight_plans/agriculture-paparazzi.yaml``
    against ``missions/agriculture-paparazzi.yaml``. The survey block's field (Paparazzi's
    Φ with the plan's centre waypoint, a, b, alpha and s = 1) vanishes on the mission's
    ellipse and turns the same way (cw); the land block's line is the approach line."""
    import numpy as np

    from emplan_mav.core.assembly import build_tee
    from emplan_sim.paparazzi_nav import (
        GVF_CONTROL_DEFAULTS,
        VAR_A,
        VAR_ALPHA,
        VAR_B,
        VAR_S,
        PprzEllipseField,
        PprzLineField,
    )

    mission = load_mission_file(REPO / "missions" / "agriculture-paparazzi.yaml")
    plan = load_flight_plan(REPO / "sim" / "flight_plans" / "agriculture-paparazzi.yaml")
    spec = mission.paparazzi
    assert spec is not None
    for stage in mission.stages:
        b = spec.blocks[stage.name]
        assert b.index is not None
        assert plan.block_names[b.index] == b.name, (stage.name, plan.block_names)
    assert [d.block for d in plan.deroutes] == [spec.blocks["survey"].name]
    # the survey: the centre waypoint, a and b nominal, alpha and s as the mission's
    survey_path = mission.paths["survey"]
    block = plan.blocks[spec.blocks["survey"].index or 0]
    assert block.kind == "gvf_ellipse"
    assert block.wp == spec.centres["survey"]
    wp = plan.waypoint(block.wp)
    assert (wp.y_m, wp.x_m) == (survey_path.centre.north_m, survey_path.centre.east_m)
    s = plan.settings.get(VAR_S, GVF_CONTROL_DEFAULTS[VAR_S])
    ppz = PprzEllipseField(wp.x_m, wp.y_m, int(s))
    params = np.array([plan.settings[VAR_A], plan.settings[VAR_B], plan.settings[VAR_ALPHA]])
    assert (params[0], params[1]) == (survey_path.a_m, survey_path.b_m)
    ours = build_tee(survey_path)
    assert ppz.tangent_sign == ours.tangent_sign  # s = 1 flies clockwise: direction cw
    nominal = ours.nominal_params()
    for k in range(36):  # points on the mission's ellipse
        th = math.radians(10.0 * k)
        u, v = survey_path.a_m * math.cos(th), survey_path.b_m * math.sin(th)
        r = math.radians(survey_path.rotation_deg)
        n = survey_path.centre.north_m + u * math.cos(r) - v * math.sin(r)
        e = survey_path.centre.east_m + u * math.sin(r) + v * math.cos(r)
        assert abs(ours.field_eval(n, e, nominal)[0]) < 1e-9
        phi, gn, ge = ppz.field_eval(n, e, params)[:3]
        assert abs(phi) < 1e-4, (k, phi)  # alpha as written in the plan: 1e-4 rad off
        on, oe = ours.field_eval(n, e, nominal)[1:3]  # both gradients point outwards
        assert gn * on + ge * oe > 0.99 * math.hypot(gn, ge) * math.hypot(on, oe)
    # the land block: the approach line, from its start along its course
    approach = mission.paths["approach"]
    land = plan.blocks[spec.blocks["landing"].index or 0]
    assert land.kind == "gvf_line"
    assert land.wp2 is not None
    w1, w2 = plan.waypoint(land.wp), plan.waypoint(land.wp2)
    c = math.radians(approach.rotation_deg)
    assert (w1.y_m, w1.x_m) == (approach.centre.north_m, approach.centre.east_m)
    assert math.isclose(w2.y_m, approach.centre.north_m + approach.length_m * math.cos(c),
                        abs_tol=1e-6)
    assert math.isclose(w2.x_m, approach.centre.east_m + approach.length_m * math.sin(c),
                        abs_tol=1e-6)
    line = PprzLineField(w1.x_m, w1.y_m, math.atan2(w2.x_m - w1.x_m, w2.y_m - w1.y_m), 1)
    core_line = build_tee(approach)
    # the same line, the same way: Φ opposite in sign (left vs right), as the gradient,
    # and the tangent sign opposite: the same flow
    for n, e in ((300.0, 0.0), (200.0, 100.0)):
        p_phi, p_gn, p_ge = line.field_eval(n, e, np.zeros(0))[:3]
        c_phi, c_gn, c_ge = core_line.field_eval(n, e, core_line.nominal_params())[:3]
        assert math.isclose(p_phi, -c_phi, abs_tol=1e-9)
        assert math.isclose(p_gn, -c_gn, abs_tol=1e-12)
        assert math.isclose(p_ge, -c_ge, abs_tol=1e-12)
    assert line.tangent_sign == -core_line.tangent_sign
