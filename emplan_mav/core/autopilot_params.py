"""The autopilot's parameters against the mission: pure checks, no I/O.

The daemon reads these ArduPlane parameters after the first heartbeat (the parameter
handshake, ``emplan_mav/shell/params.py``); ``emplan-mav check --autopilot-params FILE``
reads them from a ground station's ``.param`` file. Both hand a name → value mapping to
:func:`review`, which compares them with the mission and returns findings:

* ``info``: nothing to do (a parameter absent, the autopilot looser than the mission);
* ``warning``: a mismatch the operator should know of (the GCS failsafe off, the pack's
  capacity declared differently);
* ``stricter``: the autopilot's limit is below the mission's: its limit wins (the roll
  command is clamped to it, :func:`limit_command`);
* ``unsafe``: the plan cannot be flown as made (a low-battery failsafe that fires before
  the mission's reserve is reached takes the landing out of the plan's hands): the daemon
  refuses to take control.

Each message names both values. ArduPlane's names, units and defaults: docs/ardupilot.md,
"Parameter handshake".
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass

from emplan_mav.core.assembly import battery_params
from emplan_mav.core.events import GuidanceCommand
from emplan_mav.core.maths import G_MPS2
from emplan_mav.core.mission.model import Mission

#: what the handshake asks for, in this order. ARSPD_FBW_MIN/MAX, LIM_ROLL_CD and
#: TRIM_ARSPD_CM are the older firmware's names of AIRSPEED_MIN/MAX, ROLL_LIMIT_DEG and
#: AIRSPEED_CRUISE (used only when the newer name is absent)
HANDSHAKE_PARAMS: tuple[str, ...] = (
    "ROLL_LIMIT_DEG", "STALL_PREVENTION", "AIRSPEED_MIN", "AIRSPEED_MAX", "AIRSPEED_CRUISE",
    "GUIDED_TIMEOUT", "BATT_CAPACITY", "BATT_LOW_VOLT", "BATT_LOW_MAH", "BATT_CRT_VOLT",
    "BATT_FS_LOW_ACT", "BATT_FS_CRT_ACT", "FS_LONG_ACTN", "FS_GCS_ENABL",
    "ARSPD_FBW_MIN", "ARSPD_FBW_MAX", "LIM_ROLL_CD", "TRIM_ARSPD_CM",
)
#: an older firmware's name → the newer one: not waited for once the newer one answered
FALLBACK_FOR: dict[str, str] = {"ARSPD_FBW_MIN": "AIRSPEED_MIN", "ARSPD_FBW_MAX": "AIRSPEED_MAX",
                                "LIM_ROLL_CD": "ROLL_LIMIT_DEG",
                                "TRIM_ARSPD_CM": "AIRSPEED_CRUISE"}
#: ArduPlane's floor of the load-factor bank limit (``Plane::update_load_factor``)
STALL_FLOOR_DEG = 25.0
#: BATT_CAPACITY this far from the mission's pack (fraction) is a warning
CAPACITY_TOLERANCE = 0.05
#: BATT_FS_LOW_ACT / BATT_FS_CRT_ACT values on Plane (AP_BattMonitor_Params.cpp)
PLANE_BATT_ACTIONS = {0: "None", 1: "RTL", 2: "Land", 3: "Terminate", 4: "QLand",
                      5: "Parachute", 6: "Loiter to QLand", 7: "AUTOLAND or RTL"}
FS_LONG_ACTIONS = {0: "Continue", 1: "ReturnToLaunch", 2: "Glide", 3: "Deploy Parachute"}


class Severity(enum.Enum):
    INFO = "info"
    WARNING = "warning"
    STRICTER = "stricter"
    UNSAFE = "unsafe"


@dataclass(frozen=True, slots=True)
class Finding:
    severity: Severity
    #: the autopilot parameter(s) it is about, e.g. "ROLL_LIMIT_DEG"
    param: str
    message: str
    autopilot_value: float | None = None
    mission_value: float | None = None


@dataclass(frozen=True, slots=True)
class Review:
    """The findings, and the limits the daemon flies with."""

    findings: tuple[Finding, ...]
    #: the bank limit the roll command is clamped to: the mission's, or the autopilot's
    #: where it is stricter (degrees)
    bank_limit_deg: float
    #: the mission's own bank limit (degrees)
    mission_bank_limit_deg: float

    @property
    def unsafe(self) -> tuple[Finding, ...]:
        return tuple(f for f in self.findings if f.severity is Severity.UNSAFE)

    @property
    def mismatches(self) -> tuple[Finding, ...]:
        """What is said to the operator (STATUSTEXT): everything but ``info``."""
        return tuple(f for f in self.findings if f.severity is not Severity.INFO)


def autopilot_bank_limit_deg(params: Mapping[str, float], airspeed_mps: float
                             ) -> tuple[float | None, str]:
    """The bank ArduPlane allows a forced roll at ``airspeed_mps`` (steady), and how:
    ROLL_LIMIT_DEG (LIM_ROLL_CD / 100 on older firmware), then with STALL_PREVENTION 1
    (its default) the load factor's limit: 25° at or below AIRSPEED_MIN, else
    acos((AIRSPEED_MIN/V)²) but never under 25° (docs/ardupilot.md row: the forced roll's
    limits). None when the autopilot gave no roll limit."""
    roll = params.get("ROLL_LIMIT_DEG")
    name = "ROLL_LIMIT_DEG"
    if roll is None and "LIM_ROLL_CD" in params:
        roll, name = params["LIM_ROLL_CD"] / 100.0, "LIM_ROLL_CD/100"
    how = f"{name} {roll:g}°" if roll is not None else ""
    stall = params.get("STALL_PREVENTION", 1.0)
    vmin = _airspeed(params, "AIRSPEED_MIN", "ARSPD_FBW_MIN")
    if stall != 0 and vmin is not None:
        lf = airspeed_mps / max(vmin, 1.0)
        if lf <= 1.0:
            load = STALL_FLOOR_DEG
        else:
            load = max(STALL_FLOOR_DEG, math.degrees(math.acos(min(1.0, (1.0 / lf) ** 2))))
        if roll is None or load < roll:
            roll = load
            how = (f"STALL_PREVENTION {stall:g} with AIRSPEED_MIN {vmin:g} m/s at "
                   f"{airspeed_mps:g} m/s: {load:.1f}°" + (f", {how}" if how else ""))
    return roll, how


def _airspeed(params: Mapping[str, float], new: str, old: str) -> float | None:
    v = params.get(new)
    return params.get(old) if v is None else v


def review(mission: Mission, params: Mapping[str, float], *,
           guidance: str = "roll") -> Review:
    """The autopilot's ``params`` (name → value; a name missing is absent on the
    autopilot) against ``mission``, flown in ``guidance`` mode ("roll" or "course")."""
    out: list[Finding] = []
    v = mission.vehicle
    bank = v.bank_limit_deg
    ap_bank, how = autopilot_bank_limit_deg(params, v.airspeed_mps)
    if ap_bank is None:
        out.append(Finding(Severity.INFO, "ROLL_LIMIT_DEG", "ROLL_LIMIT_DEG absent: the "
                           f"mission's bank limit {bank:g}° is used"))
    elif ap_bank < bank - 1e-9:
        out.append(Finding(Severity.STRICTER, "ROLL_LIMIT_DEG",
                           f"autopilot bank limit {ap_bank:.1f}° ({how}) below the "
                           f"mission's bank_limit_deg {bank:g}°: the roll command is "
                           f"limited to {ap_bank:.1f}°", ap_bank, bank))
        bank = ap_bank
    else:
        out.append(Finding(Severity.INFO, "ROLL_LIMIT_DEG",
                           f"autopilot bank limit {ap_bank:.1f}° ({how}) at or above the "
                           f"mission's {bank:g}°", ap_bank, bank))
    out += _airspeed_findings(mission, params)
    out += _battery_findings(mission, params)
    out += _failsafe_findings(params, guidance)
    return Review(tuple(out), bank, v.bank_limit_deg)


def _airspeed_findings(mission: Mission, params: Mapping[str, float]) -> list[Finding]:
    v = mission.vehicle
    out: list[Finding] = []
    lo = v.airspeed_min_mps if v.airspeed_min_mps is not None else v.airspeed_mps
    hi = v.airspeed_max_mps if v.airspeed_max_mps is not None else v.airspeed_mps
    ap_lo = _airspeed(params, "AIRSPEED_MIN", "ARSPD_FBW_MIN")
    ap_hi = _airspeed(params, "AIRSPEED_MAX", "ARSPD_FBW_MAX")
    cruise = v.airspeed_mps
    if ap_lo is None:
        out.append(Finding(Severity.INFO, "AIRSPEED_MIN", "AIRSPEED_MIN (ARSPD_FBW_MIN) "
                           f"absent: the mission's {lo:g} m/s is used"))
    elif cruise < ap_lo:
        out.append(Finding(Severity.UNSAFE, "AIRSPEED_MIN",
                           f"mission airspeed {cruise:g} m/s below the autopilot's "
                           f"AIRSPEED_MIN {ap_lo:g} m/s: the autopilot will not fly the "
                           "planned speed", ap_lo, cruise))
    elif lo < ap_lo:
        out.append(Finding(Severity.STRICTER, "AIRSPEED_MIN",
                           f"autopilot AIRSPEED_MIN {ap_lo:g} m/s above the mission's "
                           f"airspeed_min_mps {lo:g} m/s", ap_lo, lo))
    if ap_hi is None:
        out.append(Finding(Severity.INFO, "AIRSPEED_MAX", "AIRSPEED_MAX (ARSPD_FBW_MAX) "
                           f"absent: the mission's {hi:g} m/s is used"))
    elif cruise > ap_hi:
        out.append(Finding(Severity.UNSAFE, "AIRSPEED_MAX",
                           f"mission airspeed {cruise:g} m/s above the autopilot's "
                           f"AIRSPEED_MAX {ap_hi:g} m/s: the autopilot will not fly the "
                           "planned speed", ap_hi, cruise))
    elif hi > ap_hi:
        out.append(Finding(Severity.STRICTER, "AIRSPEED_MAX",
                           f"autopilot AIRSPEED_MAX {ap_hi:g} m/s below the mission's "
                           f"airspeed_max_mps {hi:g} m/s", ap_hi, hi))
    return out


def _battery_findings(mission: Mission, params: Mapping[str, float]) -> list[Finding]:
    b = mission.battery
    out: list[Finding] = []
    cap = params.get("BATT_CAPACITY")
    if cap is None:
        out.append(Finding(Severity.INFO, "BATT_CAPACITY", "BATT_CAPACITY absent"))
    elif abs(cap - b.capacity_mah) > CAPACITY_TOLERANCE * b.capacity_mah:
        out.append(Finding(Severity.WARNING, "BATT_CAPACITY",
                           f"autopilot BATT_CAPACITY {cap:g} mAh, the mission's pack "
                           f"{b.capacity_mah:g} mAh: the autopilot's remaining capacity "
                           "and BATT_LOW_MAH count from its own", cap, b.capacity_mah))
    else:
        out.append(Finding(Severity.INFO, "BATT_CAPACITY", f"BATT_CAPACITY {cap:g} mAh "
                           f"matches the mission's pack {b.capacity_mah:g} mAh",
                           cap, b.capacity_mah))
    # the mission's reserve: what is left when the plan lands
    used_frac = 1.0 - b.reserve_wh / b.capacity_wh
    consumed_mah = used_frac * b.capacity_mah
    bp = battery_params(b)
    reserve_soc = min(1.0, b.reserve_wh * 3600.0 / bp.capacity_j)
    reserve_ocv_v = bp.ocv_v(reserve_soc)
    for act_name, checks in (("BATT_FS_LOW_ACT", ("BATT_LOW_MAH", "BATT_LOW_VOLT")),
                             ("BATT_FS_CRT_ACT", ("BATT_CRT_VOLT",))):
        act = params.get(act_name, 0.0)
        action = PLANE_BATT_ACTIONS.get(int(act), f"action {act:g}")
        for name in checks:
            value = params.get(name)
            if value is None or value <= 0.0:
                continue  # absent or disabled (0)
            if name.endswith("_MAH"):
                base = cap if cap is not None else b.capacity_mah
                fires = base - value < consumed_mah
                at = (f"its remaining capacity {base - consumed_mah:.0f} mAh "
                      f"(BATT_CAPACITY {base:g} mAh less the {consumed_mah:.0f} mAh the "
                      "plan may draw)")
                mission_value = base - consumed_mah
                unit = "mAh"
            else:
                fires = value >= reserve_ocv_v
                at = (f"the pack's open-circuit voltage at the mission's reserve "
                      f"{b.reserve_wh:.1f} Wh ({reserve_ocv_v:.2f} V)")
                mission_value = reserve_ocv_v
                unit = "V"
            if not fires:
                out.append(Finding(Severity.INFO, name, f"{name} {value:g} {unit} fires "
                                   f"after the reserve: below {at}", value, mission_value))
            elif act == 0:
                out.append(Finding(Severity.WARNING, name,
                                   f"{name} {value:g} {unit} fires before the mission's "
                                   f"reserve ({at}); {act_name} 0: a warning only",
                                   value, mission_value))
            else:
                out.append(Finding(Severity.UNSAFE, name,
                                   f"{name} {value:g} {unit} with {act_name} {act:g} "
                                   f"({action}) fires before the mission's reserve: at or "
                                   f"above {at}", value, mission_value))
    return out


#: a GUIDED_TIMEOUT shorter than this drops the forced roll on one late setpoint (s)
GUIDED_TIMEOUT_WARN_S = 0.5


def _failsafe_findings(params: Mapping[str, float], guidance: str) -> list[Finding]:
    out: list[Finding] = []
    gt = params.get("GUIDED_TIMEOUT")
    if gt is not None and gt < GUIDED_TIMEOUT_WARN_S:
        out.append(Finding(Severity.WARNING, "GUIDED_TIMEOUT",
                           f"GUIDED_TIMEOUT {gt:g} s: a roll setpoint later than that (the "
                           f"daemon sends them at 25 Hz) hands the roll back to the "
                           f"autopilot's loiter; {GUIDED_TIMEOUT_WARN_S:g} s or more is "
                           "advised", gt))
    gcs = params.get("FS_GCS_ENABL")
    if gcs is not None and gcs == 0:
        # in roll mode the forced roll times out (GUIDED_TIMEOUT) and the aircraft loiters
        # at the guided point: the daemon's death is recovered without the GCS failsafe. A
        # course-mode heading target has no timeout (docs/ardupilot.md rows)
        if guidance == "course":
            out.append(Finding(Severity.WARNING, "FS_GCS_ENABL",
                               "FS_GCS_ENABL 0: the GCS failsafe is disabled, and in course "
                               "mode a heading target has no timeout: if the daemon dies the "
                               "aircraft holds its heading (a fence and the GCS failsafe, "
                               "docs/faults.md)", gcs))
        else:
            out.append(Finding(Severity.INFO, "FS_GCS_ENABL",
                               "FS_GCS_ENABL 0: the GCS failsafe is disabled; in roll mode a "
                               "daemon that dies is recovered by the autopilot (the forced "
                               "roll times out after GUIDED_TIMEOUT, then it loiters at the "
                               "guided point); the failsafe would guard the ground link only",
                               gcs))
    long_ = params.get("FS_LONG_ACTN")
    if long_ is not None:
        what = FS_LONG_ACTIONS.get(int(long_), f"action {long_:g}")
        out.append(Finding(Severity.INFO, "FS_LONG_ACTN",
                           f"FS_LONG_ACTN {long_:g} ({what})" + (
                               ": a long failsafe in GUIDED stays in GUIDED"
                               if long_ == 0 else ""), long_))
    return out


def limit_command(cmd: GuidanceCommand, bank_limit_deg: float) -> GuidanceCommand:
    """``cmd`` with its roll clamped to ±``bank_limit_deg`` and its lateral acceleration
    limit (course mode's param3) g·tan of it, when that is below what the mission gave; the
    same saturation the guiding vector field applies with the mission's bank limit."""
    lim = math.radians(bank_limit_deg)
    accel = G_MPS2 * math.tan(lim)
    if abs(cmd.roll_rad) <= lim and cmd.lateral_accel_limit_mps2 <= accel * (1.0 + 1e-9):
        return cmd
    return dataclasses.replace(
        cmd, roll_rad=max(-lim, min(lim, cmd.roll_rad)),
        lateral_accel_limit_mps2=min(cmd.lateral_accel_limit_mps2, accel),
        status="saturated" if abs(cmd.roll_rad) > lim and cmd.status == "ok"
        else cmd.status)


class ParamFileError(ValueError):
    """A malformed ``.param`` file: ``line`` is 1-based."""

    def __init__(self, message: str, line: int) -> None:
        super().__init__(f"line {line}: {message}")
        self.line = line
        self.reason = message


def parse_param_text(text: str) -> dict[str, float]:
    """A ground station's parameter file: MAVProxy's ``NAME VALUE`` (spaces or tabs) or
    Mission Planner's ``NAME,VALUE``; ``#`` starts a comment, blank lines are skipped. A
    name given twice, a bad name or a value that is not a finite number is an error."""
    out: dict[str, float] = {}
    seen: dict[str, int] = {}
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in line.replace(",", " ").replace("\t", " ").split(" ") if p]
        if len(parts) != 2:
            raise ParamFileError(f"expected NAME VALUE or NAME,VALUE, got {raw.strip()!r}",
                                 n)
        name, value = parts
        if not (1 <= len(name) <= 16 and name.isascii()
                and all(c.isalnum() or c == "_" for c in name) and not name[0].isdigit()):
            raise ParamFileError(f"expected a parameter name (1-16 letters, digits, _), "
                                 f"got {name!r}", n)
        try:
            x = float(value)
        except ValueError:
            raise ParamFileError(f"{name}: expected a number, got {value!r}", n) from None
        if not math.isfinite(x):
            raise ParamFileError(f"{name}: expected a finite number, got {value!r}", n)
        if name in seen:
            raise ParamFileError(f"{name} given twice (first on line {seen[name]})", n)
        seen[name] = n
        out[name] = x
    return out


#: the handshake asks each parameter this many times at most ...
READ_ATTEMPTS = 3
#: ... this far apart (vehicle seconds)
READ_RETRY_S = 1.0


class ParamReader:
    """The parameter handshake's bookkeeping, on vehicle time: which names to ask for
    (PARAM_REQUEST_READ by name) now, which have answered, and when it is over.

    ArduPilot answers a PARAM_REQUEST_READ for a name it does not have with nothing at all
    (``GCS_MAVLINK::param_io_timer``), so a parameter is *absent* when the autopilot has
    answered others but never this one after every attempt; when it answered none, the
    handshake ended with *no answer* (an autopilot without parameters over this link, or
    one that drops the requests) and the mission's own limits are flown. An older name
    (``fallback_for``) is not waited for once its newer name has answered."""

    def __init__(self, names: tuple[str, ...] = HANDSHAKE_PARAMS, *,
                 attempts: int = READ_ATTEMPTS, retry_s: float = READ_RETRY_S,
                 fallback_for: dict[str, str] | None = None) -> None:
        self.names = names
        self.fallback_for = FALLBACK_FOR if fallback_for is None else fallback_for
        self.attempts = attempts
        self.retry_s = retry_s
        self.values: dict[str, float] = {}
        self._asked: dict[str, int] = {}
        self._next_t_s: float | None = None
        self.started_t_s: float | None = None
        self.done = False

    def start(self, t_s: float) -> list[str]:
        """Begin (or begin again): every name is asked for now."""
        self.values.clear()
        self._asked = dict.fromkeys(self.names, 1)
        self.started_t_s = t_s
        self._next_t_s = t_s + self.retry_s
        self.done = False
        return list(self.names)

    def on_value(self, name: str, value: float) -> bool:
        """A PARAM_VALUE from the autopilot; True when it was one asked for."""
        if name not in self._asked or self.started_t_s is None:
            return False
        self.values[name] = value
        if not self._missing():
            self.done = True
        return True

    def _missing(self) -> list[str]:
        """The names still waited for."""
        return [n for n in self.names if n not in self.values
                and self.fallback_for.get(n) not in self.values]

    def poll(self, t_s: float) -> list[str]:
        """The names to ask for again at ``t_s`` (none before the retry is due); once every
        attempt is spent, the handshake is done."""
        if self.done or self._next_t_s is None or t_s < self._next_t_s:
            return []
        again = [n for n in self._missing() if self._asked[n] < self.attempts]
        if not again:
            self.done = True
            return []
        for n in again:
            self._asked[n] += 1
        self._next_t_s = t_s + self.retry_s
        return again

    @property
    def answered(self) -> bool:
        """The autopilot answered at least one request."""
        return bool(self.values)

    @property
    def absent(self) -> tuple[str, ...]:
        """Asked for every time and never answered, while others were (see the class)."""
        if not (self.done and self.answered):
            return ()
        return tuple(self._missing())
