"""The daemon's configuration file (YAML), parsed as strictly as missions.

Every value is read through :class:`emplan_mav.core.strict_yaml.Node`, as a mission's
is, so every error names the file, line, column and field (``MissionError``), unknown keys
are errors, and only plain YAML values, lists and mappings are accepted. Command-line
flags override the file (see :func:`add_override_arguments` / :func:`apply_overrides`).

Example (``systemd/emplan-mav.yaml``)::

    connection: udpin:0.0.0.0:14550
    vehicle_system_id: 1          # the autopilot's SYSID_THISMAV (default 1)
    system_id: null               # our MAVLink system id; default = the vehicle's
    component_id: 191             # MAV_COMP_ID_ONBOARD_COMPUTER
    mission: /etc/emplan-mav/mission.yaml
    guidance: roll                # roll (SET_ATTITUDE_TARGET) | course (GUIDED_CHANGE_HEADING)
    autopilot: ardupilot          # ardupilot | paparazzi (the on-board GVF's settings and
                                  # blocks, the mission's paparazzi: section; docs/paparazzi.md)
    sinks:                        # optional per-node override of the mission's publish:
      detector: {udp_json: {host: 127.0.0.1, port: 9100}}
    state_dir: /var/lib/emplan-mav
    control_socket: /run/emplan-mav/control.sock
    signing: {key_file: /etc/emplan-mav/signing.key, require_signed: true}
    tlog: /var/lib/emplan-mav/flight.tlog
    takeover_max_distance_m: 5000 # refuse the take-over further from the mission's origin
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from emplan_mav.core.energy.pack_logbook import valid_pack_id
from emplan_mav.core.mission import MissionError
from emplan_mav.core.mission.model import PublishSpec
from emplan_mav.core.mission.parse import publish_spec
from emplan_mav.core.policies import POLICIES, Policy
from emplan_mav.core.strict_yaml import Node, compose
from emplan_mav.shell.link.codec import load_key_file
from emplan_mav.shell.link.transport import LinkError, parse_url

MAX_CONFIG_BYTES = 64 * 1024
GUIDANCE_MODES = ("roll", "course")
#: ardupilot: the daemon guides in GUIDED; paparazzi: it writes the on-board GVF's settings
#: and switches flight-plan blocks (shell/paparazzi.py, docs/paparazzi.md)
AUTOPILOTS = ("ardupilot", "paparazzi")


@dataclass(frozen=True, slots=True)
class SigningSpec:
    """Where the MAVLink 2 signing key comes from (exactly one of the two)."""

    key_file: Path | None = None
    passphrase: str | None = field(default=None, repr=False)
    require_signed: bool = True
    link_id: int = 0


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    connection: str
    mission: Path
    state_dir: Path
    control_socket: Path
    system_id: int | None = None  # None: the vehicle's
    # The vehicle's MAVLink system id (ArduPilot's SYSID_THISMAV, default 1). Never
    # guessed from the first heartbeat heard: a second aircraft or a spoofer would win.
    vehicle_system_id: int = 1
    component_id: int = 191
    guidance: str = "roll"
    autopilot: str = "ardupilot"
    sinks: dict[str, PublishSpec] = field(default_factory=dict)
    signing: SigningSpec | None = None
    tlog: Path | None = None
    checkpoint_period_s: float = 5.0  # vehicle time
    planner_deadline_s: float | None = None  # vehicle time; None: the planning period
    link_timeout_s: float = 2.0  # wall clock
    #: the take-over is refused when the vehicle is further than this from the mission's
    #: origin (m); None: no limit
    takeover_max_distance_m: float | None = 5000.0
    #: mpc: the planner; static / greedy: the evaluation baselines (see core.engine)
    policy: Policy = "mpc"
    run_log: Path | None = None  # CSV of estimates, predictions and decisions, 1 Hz
    exit_on_complete: bool = False  # stop when the mission completes (simulation runs)
    #: the pack flown (``battery: {pack_id: B07}``): its flights start from the pack
    #: logbook's prior (issue 30); None: the mission's label, as before
    pack_id: str | None = None
    source: str = "<config>"


def _path(n: Node, base: Path) -> Path:
    text = n.str_()
    if not text:
        n.fail("expected a non-empty path")
    p = Path(text)
    return p if p.is_absolute() else (base / p)


def _connection(n: Node) -> str:
    url = n.str_()
    try:
        parse_url(url)
    except LinkError as exc:
        n.fail(str(exc))
    return url


def _signing(n: Node, base: Path) -> SigningSpec:
    kf, pp = n.get("key_file"), n.get("passphrase")
    if (kf is None) == (pp is None):
        if kf is None:
            n.fail_on_typo("key_file", "passphrase")
        n.fail("expected exactly one of 'key_file' or 'passphrase'")
    key_file = None if kf is None else _path(kf, base)
    if kf is not None and key_file is not None:
        problem = key_file_problem(key_file)
        if problem is not None:
            kf.fail(problem)
    passphrase = None
    if pp is not None:
        passphrase = pp.str_()
        if len(passphrase) < 8:
            pp.fail("expected a passphrase of at least 8 characters")
    req = n.get("require_signed")
    link = n.get("link_id")
    spec = SigningSpec(key_file=key_file, passphrase=passphrase,
                       require_signed=True if req is None else req.bool_(),
                       link_id=0 if link is None else link.int_(min=0, max=255))
    n.done()
    return spec


def key_file_problem(path: Path) -> str | None:
    """Why the signing key at ``path`` cannot be used (read as the daemon will), or None."""
    try:
        load_key_file(path)
    except OSError as exc:
        return f"cannot read the signing key {path}: {exc.strerror or exc}"
    except ValueError as exc:
        return str(exc)
    return None


def _opt_int(root: Node, key: str, lo: int, hi: int) -> int | None:
    n = root.get(key)
    if n is None or n.is_null():
        return None
    return n.int_(min=lo, max=hi)


def parse_config(text: str, *, source: str = "<config>", base_dir: Path | None = None
                 ) -> DaemonConfig:
    """Parse config YAML; relative paths are resolved against ``base_dir``."""
    if len(text.encode("utf-8", errors="replace")) > MAX_CONFIG_BYTES:
        raise MissionError(f"file is larger than {MAX_CONFIG_BYTES} bytes", source=source)
    base = base_dir or Path.cwd()
    root = compose(text, source, expected="a mapping of daemon settings")
    connection = _connection(root.req("connection"))
    mission = _path(root.req("mission"), base)
    state_dir = _path(root.req("state_dir"), base)
    sock_node = root.get("control_socket")
    control_socket = state_dir / "control.sock" if sock_node is None else _path(sock_node, base)
    comp = root.get("component_id")
    guidance = root.get("guidance")
    autopilot = root.get("autopilot")
    sinks: dict[str, PublishSpec] = {}
    sinks_node = root.get("sinks")
    if sinks_node is not None:
        for name, sn in sinks_node.items():
            if not name.isidentifier():
                sn.fail(f"expected a payload node name, got {name!r}")
            sinks[name] = publish_spec(sn)
    sig = root.get("signing")
    tlog = root.get("tlog")
    cp = root.get("checkpoint_period_s")
    dl = root.get("planner_deadline_s")
    lt = root.get("link_timeout_s")
    tmd = root.get("takeover_max_distance_m")
    pol = root.get("policy")
    run_log = root.get("run_log")
    pack_id = _pack_id(root.get("battery"))
    cfg = DaemonConfig(
        connection=connection, mission=mission, state_dir=state_dir,
        control_socket=control_socket,
        system_id=_opt_int(root, "system_id", 1, 255),
        vehicle_system_id=_opt_int(root, "vehicle_system_id", 1, 255) or 1,
        component_id=191 if comp is None else comp.int_(min=1, max=255),
        guidance="roll" if guidance is None else guidance.choice(GUIDANCE_MODES),
        autopilot="ardupilot" if autopilot is None else autopilot.choice(AUTOPILOTS),
        sinks=sinks,
        signing=None if sig is None or sig.is_null() else _signing(sig, base),
        tlog=None if tlog is None or tlog.is_null() else _path(tlog, base),
        checkpoint_period_s=5.0 if cp is None else cp.float_(min=0.5, max=600.0),
        planner_deadline_s=None if dl is None or dl.is_null() else dl.float_(
            min=0.0, min_open=True, max=3600.0),
        link_timeout_s=2.0 if lt is None else lt.float_(min=0.5, max=60.0),
        takeover_max_distance_m=5000.0 if tmd is None else None if tmd.is_null()
        else tmd.float_(min=0.0, min_open=True),
        policy="mpc" if pol is None else cast("Policy", pol.choice(POLICIES)),
        run_log=None if run_log is None or run_log.is_null() else _path(run_log, base),
        pack_id=pack_id, source=source,
    )
    root.done()
    return cfg


def _pack_id(n: Node | None) -> str | None:
    """``battery: {pack_id: ID}`` (the pack logbook's name of the pack flown)."""
    if n is None or n.is_null():
        return None
    node = n.get("pack_id")
    n.done()
    if node is None or node.is_null():
        return None
    text = node.str_()
    if not valid_pack_id(text):
        node.fail(f"expected a pack id (1-32 of A-Z a-z 0-9 - _ .), got {text!r}")
    return text


def load_config(path: str | Path) -> DaemonConfig:
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise MissionError(f"cannot read: {exc.strerror or exc}", source=str(p)) from None
    if len(data) > MAX_CONFIG_BYTES:
        raise MissionError(f"file is larger than {MAX_CONFIG_BYTES} bytes", source=str(p))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise MissionError("not a UTF-8 text file", source=str(p)) from None
    return parse_config(text, source=str(p), base_dir=p.resolve().parent)


# ------------------------------------------------------------------ command-line overrides


def add_override_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group(
        "overrides (take precedence over the config file)",
        "Without --config, --connection, --mission and --state-dir are required; every other "
        "setting has its default.")
    g.add_argument("--connection", metavar="URL",
                   help="udpin:HOST:PORT | udpout:HOST:PORT | tcp:HOST:PORT | tcpin:HOST:PORT "
                        "| serial:DEV:BAUD (required without --config)")
    g.add_argument("--mission", metavar="FILE", type=Path,
                   help="mission YAML (required without --config)")
    g.add_argument("--state-dir", metavar="DIR", type=Path,
                   help="checkpoint, active mission and flight history (required without "
                        "--config)")
    g.add_argument("--socket", dest="control_socket", metavar="PATH", type=Path,
                   help="control socket path")
    g.add_argument("--system-id", type=int, metavar="N")
    g.add_argument("--vehicle-system-id", type=int, metavar="N")
    g.add_argument("--component-id", type=int, metavar="N")
    g.add_argument("--guidance", choices=GUIDANCE_MODES)
    g.add_argument("--autopilot", choices=AUTOPILOTS,
                   help="ardupilot (guidance in GUIDED, the default) or paparazzi (the "
                        "on-board GVF's settings and flight-plan blocks)")
    g.add_argument("--tlog", metavar="FILE", type=Path)
    g.add_argument("--signing-key-file", metavar="FILE", type=Path)
    g.add_argument("--checkpoint-period", dest="checkpoint_period_s", type=float,
                   metavar="S", help="checkpoint period, seconds of vehicle time")
    g.add_argument("--policy", choices=POLICIES,
                   help="mpc (the planner) or an evaluation baseline: static, greedy, "
                        "floor")
    g.add_argument("--run-log", metavar="FILE", type=Path,
                   help="CSV of estimates, predictions and decisions at 1 Hz vehicle time")
    g.add_argument("--pack-id", metavar="ID",
                   help="the pack flown (battery.pack_id): its flights start from the pack "
                        "logbook")
    g.add_argument("--exit-on-complete", action="store_true", default=None,
                   help="stop the daemon when the mission completes (simulation runs)")


def _check_id(name: str, value: int | None, lo: int) -> None:
    if value is not None and not lo <= value <= 255:
        raise MissionError(f"expected a whole number in {lo}..255, got {value}",
                           source="<command line>", field=name)


def apply_overrides(cfg: DaemonConfig | None, args: argparse.Namespace) -> DaemonConfig:
    """``cfg`` with the flags in ``args`` applied (``cfg`` None: flags only)."""
    def get(key: str) -> Any:
        return getattr(args, key, None)

    for k in ("system_id", "vehicle_system_id", "component_id"):
        _check_id(k.replace("_", "-"), get(k), 1)
    if get("connection") is not None:
        try:
            parse_url(get("connection"))
        except LinkError as exc:
            raise MissionError(str(exc), source="<command line>", field="connection") from None
    if cfg is None:
        missing = [f"--{k.replace('_', '-')}" for k in ("connection", "mission", "state_dir")
                   if get(k) is None]
        if missing:
            raise MissionError(f"without --config, {', '.join(missing)} must be given",
                               source="<command line>")
        state_dir: Path = get("state_dir")
        cfg = DaemonConfig(connection=get("connection"), mission=get("mission"),
                           state_dir=state_dir, control_socket=state_dir / "control.sock",
                           source="<command line>")
    changes: dict[str, object] = {}
    for k in ("connection", "mission", "state_dir", "control_socket", "system_id",
              "vehicle_system_id", "component_id", "guidance", "autopilot", "tlog",
              "checkpoint_period_s", "policy", "run_log", "exit_on_complete", "pack_id"):
        v = get(k)
        if v is not None:
            changes[k] = v
    if get("signing_key_file") is not None:
        problem = key_file_problem(get("signing_key_file"))
        if problem is not None:
            raise MissionError(problem, source="<command line>", field="signing-key-file")
        old = cfg.signing or SigningSpec()
        changes["signing"] = dataclasses.replace(old, key_file=get("signing_key_file"),
                                                 passphrase=None)
    pid = changes.get("pack_id")
    if isinstance(pid, str) and not valid_pack_id(pid):
        raise MissionError(f"expected a pack id (1-32 of A-Z a-z 0-9 - _ .), got {pid!r}",
                           source="<command line>", field="pack-id")
    cp = changes.get("checkpoint_period_s")
    if isinstance(cp, float) and not 0.5 <= cp <= 600.0:
        raise MissionError("expected 0.5..600 s", source="<command line>",
                           field="checkpoint-period")
    return dataclasses.replace(cfg, **changes)  # type: ignore[arg-type]


__all__ = ["DaemonConfig", "SigningSpec", "add_override_arguments", "apply_overrides",
           "load_config", "parse_config"]
