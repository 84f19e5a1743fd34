"""Mission files the tests derive from the bundled ones."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def trusting_a_smart_battery(path: Path, std_fraction: float = 0.02) -> Path:
    """``missions/agriculture-short.yaml`` with ``battery.smart_battery`` added (the gauge
    trusted to ±``std_fraction``), written to ``path``."""
    text = (REPO / "missions" / "agriculture-short.yaml").read_text()
    line = "  reserve_fraction: 0.20\n"
    assert line in text
    path.write_text(text.replace(line, line + "  smart_battery: {capacity_std_fraction: "
                                 f"{std_fraction:g}}}\n"))
    return path
