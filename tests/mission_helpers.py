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


def paparazzi_short(path: Path, survey_s: float = 100.0, learn_window_s: float = 30.0) -> Path:
    """``missions/agriculture-paparazzi.yaml`` with its survey ``survey_s`` long and the
    energy model learnt over ``learn_window_s``, so that the planner writes the ellipse's
    settings within the survey and a flight through to the landing is short; written to
    ``path``."""
    text = (REPO / "missions" / "agriculture-paparazzi.yaml").read_text()
    for old, new in (("end: {duration_s: 600}", f"end: {{duration_s: {survey_s:g}}}"),
                     ("learn_window_s: 120", f"learn_window_s: {learn_window_s:g}")):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path.write_text(text)
    return path
