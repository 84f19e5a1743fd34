"""JSBSim adapter: the only module of the bridge that imports ``jsbsim``.

The aircraft is loaded by explicit paths (``FGFDMExec(root_dir)`` and
``load_model_with_paths``); JSBSim returns ``False`` for a wrong path without raising, so
every return value is checked and turned into :class:`FdmError`.

Units at this boundary are SI; JSBSim's feet, pounds and knots stay inside this module.
Local position is metres north/east/down of the initial-condition point on a flat earth
(equirectangular, adequate for the few kilometres a loiter mission covers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsbsim

FT_M = 0.3048
LBFFT_NM = 1.3558179483314004
KTS_MPS = 0.514444
LBF_N = 4.4482216152605
EARTH_RADIUS_M = 6_378_137.0

#: JSBSim turbulence model numbers (FGWinds::tType)
TURBULENCE_MODELS = {"none": 0, "standard": 1, "culp": 2, "milspec": 3, "tustin": 4}

AIRCRAFT_ROOT = Path(__file__).resolve().parent


class FdmError(RuntimeError):
    """JSBSim refused a model, an initial condition or diverged."""


@dataclass(frozen=True, slots=True)
class FdmState:
    """Aircraft state sampled after an FDM step (SI units, NED, radians)."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    alt_agl_m: float
    north_m: float
    east_m: float
    down_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    p_radps: float
    q_radps: float
    r_radps: float
    airspeed_mps: float
    alpha_rad: float
    beta_rad: float
    nz_g: float
    wind_n_mps: float
    wind_e_mps: float
    wind_d_mps: float
    prop_rpm: float
    prop_torque_nm: float
    thrust_n: float


@dataclass(frozen=True, slots=True)
class InitialCondition:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    ground_amsl_m: float
    airspeed_mps: float
    heading_rad: float
    alpha_rad: float = 0.05
    #: the aircraft is flying at the start, its propeller turning at this throttle: spun up
    #: before the start (0: the propeller starts at rest)
    throttle_norm: float = 0.0


#: how long the propeller is run up before the start (it reaches its speed in about 1 s)
SPIN_UP_S = 2.0


class JsbsimFdm:
    """One JSBSim aircraft stepped at a fixed ``dt_s``."""

    def __init__(self, model: str = "emx8", *, dt_s: float = 1.0 / 200.0,
                 root_dir: Path = AIRCRAFT_ROOT, seed: int = 0) -> None:
        jsbsim.FGJSBBase().debug_lvl = 0  # type: ignore[no-untyped-call]
        aircraft_dir = root_dir / "aircraft" / model
        if not (aircraft_dir / f"{model}.xml").is_file():
            raise FdmError(f"aircraft file {aircraft_dir / (model + '.xml')} not found")
        self._fdm = jsbsim.FGFDMExec(str(root_dir), None)
        self._fdm.set_debug_level(0)
        ok = self._fdm.load_model_with_paths(
            model, "aircraft", f"aircraft/{model}/engine", "systems", True)
        if not ok:
            raise FdmError(f"JSBSim could not load model {model!r} from {root_dir}")
        self._fdm.set_dt(dt_s)
        self._fdm["simulation/randomseed"] = int(seed) & 0x7FFFFFFF
        self.dt_s = dt_s
        self._origin: tuple[float, float] = (0.0, 0.0)
        self._cos_lat0 = 1.0
        self._ground_m = 0.0
        self._bind()

    def initialise(self, ic: InitialCondition) -> None:
        f = self._fdm
        f["ic/lat-geod-deg"] = ic.lat_deg
        f["ic/long-gc-deg"] = ic.lon_deg
        f["ic/terrain-elevation-ft"] = ic.ground_amsl_m / FT_M
        f["ic/h-sl-ft"] = ic.alt_amsl_m / FT_M
        f["ic/vt-kts"] = ic.airspeed_mps / KTS_MPS
        f["ic/alpha-rad"] = ic.alpha_rad
        f["ic/gamma-rad"] = 0.0
        f["ic/psi-true-rad"] = ic.heading_rad
        if not f.run_ic():
            raise FdmError("JSBSim rejected the initial conditions")
        f["propulsion/set-running"] = -1
        if ic.throttle_norm > 0.0:
            # JSBSim starts the propeller at rest, and at rest the motor model draws
            # 140-190 A in the first ticks. Run it up, then put the airframe back where the
            # initial conditions say: run_ic() keeps the propeller's speed.
            f["fcs/throttle-cmd-norm"] = ic.throttle_norm
            for _ in range(round(SPIN_UP_S / self.dt_s)):
                f.run()
            if not f.run_ic():
                raise FdmError("JSBSim rejected the initial conditions")
            f.set_sim_time(0.0)
        self._origin = (ic.lat_deg, ic.lon_deg)
        self._cos_lat0 = math.cos(math.radians(ic.lat_deg))
        self._ground_m = ic.ground_amsl_m
        self._bind()

    # -- inputs -----------------------------------------------------------------------------
    def set_wind_ned(self, north_mps: float, east_mps: float, down_mps: float) -> None:
        """Steady wind: velocity of the air mass (where it blows to). Call after ``initialise``."""
        n, e, d = self._n_wind
        n.set_double_value(north_mps / FT_M)
        e.set_double_value(east_mps / FT_M)
        d.set_double_value(down_mps / FT_M)

    def set_turbulence(self, model: str, windspeed_20ft_mps: float, severity: int) -> None:
        """JSBSim turbulence (``milspec``/``tustin``: MIL-F-8785C Dryden/Tustin forms)."""
        f = self._fdm
        f["atmosphere/turb-type"] = TURBULENCE_MODELS[model]
        if model in ("milspec", "tustin"):
            f["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = (
                windspeed_20ft_mps / FT_M)
            f["atmosphere/turbulence/milspec/severity"] = severity

    def set_controls(self, elevator_rad: float, aileron_rad: float,
                     throttle_norm: float) -> None:
        """Virtual elevator/aileron (elevon mix) and the motor's normalised voltage."""
        self._n_elev.set_double_value(elevator_rad)
        self._n_ail.set_double_value(aileron_rad)
        self._n_thr.set_double_value(throttle_norm)

    # -- stepping ---------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        run = self._fdm.run
        for _ in range(n):
            if not run():
                raise FdmError("JSBSim stopped")

    def _node(self, name: str) -> Any:
        node = self._fdm.get_property_manager().get_node(name, False)
        if node is None:
            raise FdmError(f"JSBSim has no property {name!r}")
        return node

    def _bind(self) -> None:
        """Cache property nodes: a node read is ~4x faster than a lookup by name."""
        self._n_elev = self._node("fcs/elevator-pos-rad")
        self._n_ail = self._node("fcs/left-aileron-pos-rad")
        self._n_thr = self._node("fcs/throttle-cmd-norm")
        self._n_wind = [self._node(f"atmosphere/wind-{a}-fps") for a in ("north", "east", "down")]
        self._n_state = [self._node(n).get_double_value for n in _STATE_PROPS]

    def state(self) -> FdmState:
        (t, lat, lon, h_ft, vn, ve, vd, phi, theta, psi, p, q, r, vt, alpha, beta, nz,
         wn, we, wd, rpm, torque, thrust) = (get() for get in self._n_state)
        alt = h_ft * FT_M
        lat0, lon0 = self._origin
        north = math.radians(lat - lat0) * EARTH_RADIUS_M
        east = math.radians(lon - lon0) * EARTH_RADIUS_M * self._cos_lat0
        if not math.isfinite(alt) or not math.isfinite(vt):
            raise FdmError("JSBSim state is not finite")
        return FdmState(
            t_s=t, lat_deg=lat, lon_deg=lon, alt_amsl_m=alt, alt_agl_m=alt - self._ground_m,
            north_m=north, east_m=east, down_m=-(alt - self._ground_m),
            vn_mps=vn * FT_M, ve_mps=ve * FT_M, vd_mps=vd * FT_M,
            roll_rad=phi, pitch_rad=theta, yaw_rad=psi, p_radps=p, q_radps=q, r_radps=r,
            airspeed_mps=vt * FT_M, alpha_rad=alpha, beta_rad=beta, nz_g=nz,
            wind_n_mps=wn * FT_M, wind_e_mps=we * FT_M, wind_d_mps=wd * FT_M,
            prop_rpm=rpm, prop_torque_nm=abs(torque) * LBFFT_NM, thrust_n=thrust * LBF_N)


_STATE_PROPS = (
    "simulation/sim-time-sec", "position/lat-geod-deg", "position/long-gc-deg",
    "position/h-sl-ft", "velocities/v-north-fps", "velocities/v-east-fps",
    "velocities/v-down-fps", "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
    "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
    "velocities/vt-fps", "aero/alpha-rad", "aero/beta-rad", "accelerations/Nz",
    "atmosphere/total-wind-north-fps", "atmosphere/total-wind-east-fps",
    "atmosphere/total-wind-down-fps", "propulsion/engine/propeller-rpm",
    "propulsion/engine/propeller-torque-ftlb", "propulsion/engine/thrust-lbs",
)
