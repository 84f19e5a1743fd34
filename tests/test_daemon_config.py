"""Daemon config: strict YAML with file/line/field errors; flags override the file."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from emplan_mav.core.mission import MissionError
from emplan_mav.core.mission.model import PublishKind
from emplan_mav.shell.config import (
    add_override_arguments,
    apply_overrides,
    load_config,
    parse_config,
)

REPO = Path(__file__).resolve().parents[1]

GOOD = """\
connection: udpin:0.0.0.0:14550
mission: missions/agriculture.yaml
state_dir: state
guidance: course
vehicle_system_id: 1
sinks:
  detector: {udp_json: {host: 127.0.0.1, port: 9100}}
signing: {passphrase: correct horse battery}
tlog: state/flight.tlog
"""


def test_good_config_parses_with_defaults(tmp_path: Path) -> None:
    cfg = parse_config(GOOD, source="c.yaml", base_dir=tmp_path)
    assert cfg.connection == "udpin:0.0.0.0:14550"
    assert cfg.mission == tmp_path / "missions/agriculture.yaml"
    assert cfg.control_socket == tmp_path / "state" / "control.sock"
    assert cfg.component_id == 191
    assert cfg.system_id is None
    assert cfg.vehicle_system_id == 1
    assert cfg.guidance == "course"
    assert cfg.sinks["detector"].kind is PublishKind.UDP_JSON
    assert cfg.sinks["detector"].port == 9100
    assert cfg.signing is not None
    assert cfg.signing.passphrase == "correct horse battery"
    assert cfg.signing.require_signed


@pytest.mark.parametrize(("text", "line", "field", "words"), [
    (GOOD.replace("guidance: course", "guidance: pitch"), 4, "guidance", "roll, course"),
    (GOOD.replace("connection: udpin:0.0.0.0:14550", "connection: udp:x"), 1, "connection",
     "expected one of"),
    (GOOD + "component_id: 300\n", 10, "component_id", "<= 255"),
    (GOOD + "stat_dir: x\n", 10, "stat_dir", "unknown key"),
    (GOOD.replace("port: 9100", "port: 0"), 7, "sinks.detector.udp_json.port", ">= 1"),
    (GOOD.replace("{passphrase: correct horse battery}", "{passphrase: short}"), 8,
     "signing.passphrase", "at least 8"),
    (GOOD.replace("{passphrase: correct horse battery}", "{}"), 8, "signing", "exactly one"),
    (GOOD + "checkpoint_period_s: !!python/object:os.system x\n", 10, "checkpoint_period_s",
     "not allowed"),
    (GOOD.replace("mission: missions/agriculture.yaml\n", ""), 1, "", "missing required key"),
])
def test_bad_config_names_line_and_field(tmp_path: Path, text: str, line: int, field: str,
                                         words: str) -> None:
    with pytest.raises(MissionError) as info:
        parse_config(text, source="c.yaml", base_dir=tmp_path)
    err = info.value
    assert err.source == "c.yaml"
    assert err.line == line, str(err)
    assert err.field == field, str(err)
    assert words in str(err)


def test_not_yaml_and_duplicate_key(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="not valid YAML"):
        parse_config("connection: [", source="c.yaml")
    with pytest.raises(MissionError, match="duplicate key") as info:
        parse_config(GOOD + "guidance: roll\n", source="c.yaml")
    assert info.value.line == 10


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--config", type=Path)
    add_override_arguments(p)
    return p


def test_flags_override_the_file(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(GOOD)
    args = _parser().parse_args(["--connection", "udpout:127.0.0.1:14551", "--guidance",
                                 "roll", "--component-id", "190", "--socket", "/tmp/x.sock"])
    cfg = apply_overrides(load_config(path), args)
    assert cfg.connection == "udpout:127.0.0.1:14551"
    assert cfg.guidance == "roll"
    assert cfg.component_id == 190
    assert cfg.control_socket == Path("/tmp/x.sock")
    assert cfg.vehicle_system_id == 1  # untouched
    bad = _parser().parse_args(["--component-id", "0"])
    with pytest.raises(MissionError, match="component-id"):
        apply_overrides(load_config(path), bad)


def test_flags_only_needs_the_essentials() -> None:
    with pytest.raises(MissionError, match="--connection"):
        apply_overrides(None, _parser().parse_args(["--mission", "m.yaml"]))
    cfg = apply_overrides(None, _parser().parse_args(
        ["--connection", "udpin:127.0.0.1:1", "--mission", "m.yaml", "--state-dir", "/s"]))
    assert cfg.control_socket == Path("/s/control.sock")


def test_example_config_in_systemd_dir_is_valid() -> None:
    cfg = load_config(REPO / "systemd" / "emplan-mav.yaml")
    assert cfg.component_id == 191
    assert cfg.state_dir.is_absolute()


def test_a_missing_signing_key_file_names_its_field(tmp_path: Path) -> None:
    text = ("connection: udpin:0.0.0.0:14550\nmission: m.yaml\nstate_dir: state\n"
            "signing: {key_file: nokey.key}\n")
    with pytest.raises(MissionError) as info:
        parse_config(text, source="c.yaml", base_dir=tmp_path)
    assert str(info.value) == (f"c.yaml:4:21: signing.key_file: cannot read the signing key "
                               f"{tmp_path / 'nokey.key'}: No such file or directory")
    args = _parser().parse_args(["--connection", "udpin:127.0.0.1:1", "--mission", "m.yaml",
                                 "--state-dir", "/s", "--signing-key-file",
                                 str(tmp_path / "nokey.key")])
    with pytest.raises(MissionError) as info:
        apply_overrides(None, args)
    assert str(info.value) == (f"<command line>: signing-key-file: cannot read the signing "
                               f"key {tmp_path / 'nokey.key'}: No such file or directory")


def test_run_prints_a_config_error_once(tmp_path: Path) -> None:
    """The error went to the log (stdout) and to stderr: a terminal showed it twice."""
    import subprocess
    import sys

    (tmp_path / "c.yaml").write_text(GOOD.replace("connection:", "conection:"))
    r = subprocess.run([sys.executable, "-m", "emplan_mav", "run", "--config", "c.yaml"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2
    assert r.stdout == ""
    assert r.stderr == ("emplan-mav run: c.yaml:1:1: conection: unknown key 'conection' "
                        "(did you mean 'connection'?)\n")


def test_run_help_names_the_policies_the_urls_and_what_is_required() -> None:
    import io
    from contextlib import redirect_stdout

    from emplan_mav.cli import build_parser

    out = io.StringIO()
    with redirect_stdout(out), pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--help"])
    text = " ".join(out.getvalue().split())
    assert "static, greedy, floor" in text
    assert "tcpin:HOST:PORT" in text
    assert "Without --config, --connection, --mission and --state-dir are required" in text


@pytest.mark.parametrize(("command", "flags"), [
    ("campaign", ("--speedup", "--baselines", "--out", "--json")),
    ("replay", ("--start-s", "--every-s"))])
def test_every_flag_has_help(command: str, flags: tuple[str, ...]) -> None:
    from emplan_mav.cli import build_parser

    sub = next(a for a in build_parser()._subparsers._group_actions  # type: ignore[union-attr]
               if a.dest == "command").choices[command]
    for action in sub._actions:
        if any(f in action.option_strings for f in flags):
            assert action.help, action.option_strings
    assert {f for a in sub._actions for f in a.option_strings} >= set(flags)
