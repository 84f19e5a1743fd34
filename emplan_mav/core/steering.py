"""Guidance from the engine's state: the tunables slewed towards their targets, the
guidance command for the flown path, and the loiter point of the stage flown.

:class:`Steering` keeps the tunables flown now and their targets, and gives the command;
the rest are pure functions. :class:`~emplan_mav.core.engine.MissionEngine` holds one
:class:`Steering` and calls them with its state.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from emplan_mav.core.events import GuidanceCommand, GuidedPoint
from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.guidance.gvf import GuidanceGains, guidance_step, slew_params
from emplan_mav.core.guidance.paths import Tee
from emplan_mav.core.horizon import tee_params
from emplan_mav.core.maths import G_MPS2
from emplan_mav.core.mission.model import Mission, PathKind, PathSpec, StageSpec
from emplan_mav.core.planning import altitude_m
from emplan_mav.core.vehicle_view import VehicleView


class Steering:
    """The tunables of every path flown now and their targets, by dotted name, and the
    guidance command on the flown path (:meth:`command`)."""

    def __init__(self, tunables: Mapping[str, float]) -> None:
        self.tee_now: dict[str, float] = dict(tunables)
        self.tee_target: dict[str, float] = dict(tunables)
        self._last_t_s: float | None = None

    def reset(self, tunables: Mapping[str, float]) -> None:
        """Another mission: its tunables at ``tunables``, no slew under way."""
        self.tee_now, self.tee_target = dict(tunables), dict(tunables)

    def shift(self, delta_s: float) -> None:
        """The vehicle clock restarted: the last command's time moves by ``delta_s``."""
        if self._last_t_s is not None:
            self._last_t_s += delta_s

    def fly_confirmed(self, flown: Mapping[str, float]) -> dict[str, float]:
        """An autopilot that flies the tunables itself (Paparazzi's on-board GVF) confirmed
        these values (by dotted name): they are the flown tunables from now on. Returns
        the targets the plan wants, for the writes' next steps (shell/paparazzi.py)."""
        self.tee_now.update({k: float(v) for k, v in flown.items() if k in self.tee_now})
        return dict(self.tee_target)

    def params(self, tee: Tee, path: PathSpec) -> np.ndarray:
        """``tee``'s parameters (path ``path``) at the tunables' values now."""
        return tee_params(tee, path.name, self.tee_now)

    def altitude_m(self, path: PathSpec) -> float:
        """The altitude flown on ``path`` now."""
        return altitude_m(path, self.tee_now)

    def command(self, t_s: float, mission: Mission, stage: StageSpec, tee: Tee, *,
                view: VehicleView, airspeed_mps: float | None) -> GuidanceCommand:
        """The command on ``stage``'s path (``tee``) at ``t_s``, its tunables first slewed
        towards their targets since the last command. The airspeed is ``airspeed_mps``
        (None: the cruise), changed at the mission's airspeed tunable's rate limit
        (GUIDED_CHANGE_SPEED's param3; without a tunable, a step)."""
        path = mission.paths[stage.path]
        last = t_s if self._last_t_s is None else self._last_t_s
        self.tee_now.update(slewed_tunables(path, self.tee_now, self.tee_target, t_s, last))
        self._last_t_s = t_s
        cmd = guidance_command(mission, stage, tee, self.params(tee, path), t_s=t_s,
                               view=view, altitude_m=self.altitude_m(path))
        tun = mission.airspeed_tunable(stage)
        if airspeed_mps is None and tun is None:
            return cmd
        return dataclasses.replace(
            cmd, airspeed_mps=cmd.airspeed_mps if airspeed_mps is None else airspeed_mps,
            airspeed_accel_mps2=0.0 if tun is None else tun.max_rate_mps_per_s)

    def guided_point(self, frame: LocalFrame, stage: StageSpec, path: PathSpec, tee: Tee
                     ) -> GuidedPoint:
        """The loiter point of ``stage`` (flying ``path``, ``tee``) at the tunables now
        (:func:`guided_point`)."""
        return guided_point(frame, stage, path, self.params(tee, path), self.altitude_m(path))


def slewed_tunables(path: PathSpec, tee_now: Mapping[str, float],
                    tee_target: Mapping[str, float], t_s: float, last_t_s: float
                    ) -> dict[str, float]:
    """The flown path's tunables moved from their values now towards their targets, at
    their rate limits, over ``last_t_s`` → ``t_s``; by dotted name."""
    out: dict[str, float] = {}
    for t in path.tunables:
        name = f"{path.name}.{t.name}"
        out[name] = float(slew_params(
            t_s, last_t_s, np.array([tee_now[name]]),
            np.array([tee_target[name]]), t.max_rate_per_s)[0])
    return out


def guidance_command(mission: Mission, stage: StageSpec, tee: Tee, params: np.ndarray, *,
                     t_s: float, view: VehicleView, altitude_m: float) -> GuidanceCommand:
    """The guiding vector field's command on ``tee`` (tuned ``params``) for the vehicle's
    state (``view``, with a position), with the stage's altitude and the cruise airspeed."""
    v = mission.vehicle
    assert view.pos_ne_m is not None
    pos_ne_m, wind_ne_mps = view.pos_ne_m, view.wind_ne_mps
    sp = guidance_step(t_s, pos_ne_m, view.vel_ne_mps, view.pitch_rad, tee,
                       params, GuidanceGains(v.guidance.k_e, v.guidance.k_d),
                       view.airspeed_mps or v.airspeed_mps, v.bank_limit_rad,
                       yaw_rad=view.yaw_rad,
                       wind_ne_mps=wind_ne_mps if np.any(wind_ne_mps) else None)
    return GuidanceCommand(
        t_s=t_s, roll_rad=sp.roll_rad, course_rad=sp.course_rad,
        altitude_m=altitude_m, airspeed_mps=v.airspeed_mps,
        stage=stage.name, status=sp.status.value,
        crosstrack_m=float(tee.distance_m(pos_ne_m, params)),
        lateral_accel_limit_mps2=G_MPS2 * math.tan(v.bank_limit_rad))


def guided_point(frame: LocalFrame, stage: StageSpec, path: PathSpec, params: np.ndarray,
                 altitude_m: float) -> GuidedPoint:
    """The centre of the stage's ellipse/circle (tuned ``params``), or the end of its line,
    as a loiter point."""
    if path.kind is PathKind.LINE:
        if stage.end.point is not None:
            n, e = stage.end.point.north_m, stage.end.point.east_m
        else:
            c = math.radians(path.rotation_deg)
            n = path.centre.north_m + path.length_m * math.cos(c)
            e = path.centre.east_m + path.length_m * math.sin(c)
        radius = 60.0
    else:
        n, e = path.centre.north_m, path.centre.east_m
        radius = float(np.min(params)) if params.size else 60.0
    lat, lon, _ = frame.to_geodetic(np.array([n, e, -altitude_m]))
    return GuidedPoint(lat, lon, altitude_m, radius, path.direction == "cw")


def pattern_period_s(path: PathSpec, tee: Tee, params: np.ndarray, airspeed_mps: float,
                     wind_ne_mps: np.ndarray) -> float | None:
    """The period of the flown pattern: one lap of ``tee`` (``path`` at ``params``) at
    ``airspeed_mps`` in the wind; None for a transit (no period) or no lap to fly."""
    if path.kind is PathKind.LINE:
        return None
    try:
        period = tee.lap_period_s(params, airspeed_mps, wind_ne_mps)
    except ValueError:
        return None
    if not math.isfinite(period) or period <= 0:
        return None
    return period


class PatternPeriod:
    """:func:`pattern_period_s`, computed again only when its inputs changed (it is a pure
    function of them, and guidance asks for it 25 times a second)."""

    def __init__(self) -> None:
        self._last: tuple[PathSpec, Tee, tuple[bytes, float, bytes], float | None] | None = None

    def __call__(self, path: PathSpec, tee: Tee, params: np.ndarray, airspeed_mps: float,
                 wind_ne_mps: np.ndarray) -> float | None:
        key = (params.tobytes(), airspeed_mps, wind_ne_mps.tobytes())
        last = self._last
        if last is None or last[0] is not path or last[1] is not tee or last[2] != key:
            last = self._last = (path, tee, key, pattern_period_s(path, tee, params,
                                                                  airspeed_mps, wind_ne_mps))
        return last[3]

