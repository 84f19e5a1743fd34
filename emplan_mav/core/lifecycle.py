"""The flight lifecycle: may a checkpoint resume, or has its flight ended? (issue 31)

Pure: every input is an argument (vehicle time, the checkpoint's wall time and the wall
time now as the shell read them). The shell takes the decision once it has heard the
vehicle: its first HEARTBEAT (armed, ``system_status``) and a time-stamped message
(``time_boot_ms``); before that it does not command the vehicle.

A checkpoint resumes its flight only when the flight is still in progress:

* the same boot of the autopilot: the vehicle clock has not gone back behind the
  checkpoint's time, and it has run on at least as far as the wall clock since the
  checkpoint was written (a new boot that had time to count past the checkpoint's time
  has counted less than the wall time that went by; the SITL's clock runs faster than the
  wall, never slower);
* the aircraft armed (HEARTBEAT base_mode MAV_MODE_FLAG_SAFETY_ARMED);
* and not reported on the ground: ArduPlane's HEARTBEAT system_status is
  MAV_STATE_STANDBY when it is neither flying nor in a failsafe, crashed or initialising
  (docs/ardupilot.md, lifecycle rows).

Anything else retires the checkpoint: its flight is over, the next arming starts a new one
from a fresh estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

#: MAVLink MAV_STATE values the decision reads
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4

#: how much less than the wall time the vehicle clock may have run on since the checkpoint
#: and still be the same boot (the two clocks' drift, a wall clock stepped by NTP)
WALL_TOLERANCE_S = 5.0


@dataclass(frozen=True, slots=True)
class Resume:
    """The checkpoint's flight is still in progress: resume it."""

    reason: str


@dataclass(frozen=True, slots=True)
class Retire:
    """The checkpoint's flight has ended: move it to the history, start afresh."""

    reason: str


Decision = Resume | Retire


@dataclass(frozen=True, slots=True)
class CheckpointFlight:
    """What a checkpoint says of its flight."""

    t_s: float | None  # vehicle time when written
    wall_unix_s: float | None  # the companion's wall clock when written (None: not kept)
    active: bool  # the mission had started
    complete: bool  # ... and finished


def on_ground(armed: bool, system_status: int) -> bool:
    """The vehicle says it is not flying: disarmed, or armed and MAV_STATE_STANDBY."""
    return not armed or system_status == MAV_STATE_STANDBY


def same_boot(checkpoint_t_s: float | None, vehicle_t_s: float,
              checkpoint_wall_s: float | None, wall_s: float) -> str | None:
    """None when the vehicle clock continues the checkpoint's boot, else why not."""
    if checkpoint_t_s is None:
        return "the checkpoint has no vehicle time"
    if vehicle_t_s < checkpoint_t_s:
        return (f"autopilot rebooted (vehicle time {vehicle_t_s:.1f} s is behind the "
                f"checkpoint's {checkpoint_t_s:.1f} s)")
    if checkpoint_wall_s is not None:
        wall_gap_s = wall_s - checkpoint_wall_s
        vehicle_gap_s = vehicle_t_s - checkpoint_t_s
        if vehicle_gap_s < wall_gap_s - WALL_TOLERANCE_S:
            return (f"autopilot rebooted (its clock ran {vehicle_gap_s:.1f} s since the "
                    f"checkpoint, the wall clock {wall_gap_s:.1f} s)")
    return None


def resume_decision(cp: CheckpointFlight, *, vehicle_t_s: float, armed: bool,
                    system_status: int, wall_s: float) -> Decision:
    """Resume the checkpoint's flight, or retire it (with the reason)."""
    if not cp.active and not cp.complete:
        return Retire("no flight in progress (the mission had not started)")
    other_boot = same_boot(cp.t_s, vehicle_t_s, cp.wall_unix_s, wall_s)
    if other_boot is not None:
        return Retire(other_boot)
    if not armed:
        return Retire("vehicle disarmed")
    if system_status == MAV_STATE_STANDBY:
        return Retire("vehicle on the ground (armed, system_status STANDBY)")
    if cp.complete:
        return Resume("same boot, armed and flying: the mission is complete, nothing to fly")
    return Resume("same boot, armed and flying")


__all__ = ["MAV_STATE_ACTIVE", "MAV_STATE_STANDBY", "WALL_TOLERANCE_S", "CheckpointFlight",
           "Decision", "Resume", "Retire", "on_ground", "resume_decision", "same_boot"]
