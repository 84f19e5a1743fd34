"""The systemd unit passes ``systemd-analyze verify`` (skipped where systemd is absent)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "emplan-mav.service"


def _directives() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith(("#", "[")):
            k, _, v = line.partition("=")
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_has_the_required_settings() -> None:
    d = _directives()
    assert d["Type"] == ["notify"]
    assert d["Restart"] == ["on-failure"]
    assert "HUP" in d["ExecReload"][0]
    assert d["User"] == ["emplan"]
    assert int(d["WatchdogSec"][0]) > 0
    for key, value in (("ProtectSystem", "strict"), ("NoNewPrivileges", "yes"),
                       ("PrivateTmp", "yes"), ("ProtectHome", "yes")):
        assert d[key] == [value], key
    assert set(d["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
    assert any("/var/lib/emplan-mav" in v for v in d["ReadWritePaths"])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze absent")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    # The installed path /opt/emplan-mav/bin/emplan-mav does not exist here: verify the unit
    # with the interpreter that runs these tests in its place (everything else as is).
    text = UNIT.read_text().replace("/opt/emplan-mav/bin/emplan-mav run",
                                    f"{Path(sys.executable).resolve()} -m emplan_mav run")
    unit = tmp_path / "emplan-mav.service"
    unit.write_text(text)
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                          text=True, timeout=60, check=False)
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines()
             if "emplan-mav.service" in ln]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not lines, proc.stdout + proc.stderr
