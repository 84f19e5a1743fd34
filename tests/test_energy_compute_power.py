"""Compute power table: multilinear interpolation, bounds, powprofiler parsing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emplan_mav.core.energy.compute_power import (
    ComputePowerTable,
    PowerTableFormatError,
    QosOutOfRangeError,
    from_powprofiler_csv,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
COMP_CSV = SHARED / "reference-data/energy-planning-paper/data/simulation1/computational_energy.csv"


def table_2d() -> ComputePowerTable:
    # g(x, y) on x ∈ {2, 4, 10}, y ∈ {0, 1}
    return ComputePowerTable(("rate_fps", "crypto"),
                             (np.array([2.0, 4.0, 10.0]), np.array([0.0, 1.0])),
                             np.array([[4.0, 5.0], [6.0, 8.0], [9.0, 12.0]]))


def test_grid_points_between_and_bounds() -> None:
    t = table_2d()
    assert t.power_w(np.array([2.0, 0.0])) == pytest.approx(4.0)
    assert t.power_w(np.array([10.0, 1.0])) == pytest.approx(12.0)
    assert t.power_w(np.array([4.0, 1.0])) == pytest.approx(8.0)
    # between: x = 3 is half way 2→4, y = 0.25
    # g(3,0) = 5, g(3,1) = 6.5 → 5 + 0.25·1.5 = 5.375
    assert t.power_w(np.array([3.0, 0.25])) == pytest.approx(5.375)
    # x = 7 is half way 4→10: g(7,0) = 7.5, g(7,1) = 10 → y = 0.5: 8.75
    assert t.power_w(np.array([7.0, 0.5])) == pytest.approx(8.75)
    # on an edge
    assert t.power_w(np.array([10.0, 0.5])) == pytest.approx(10.5)
    assert t.bounds() == ((2.0, 10.0), (0.0, 1.0))


def test_outside_the_grid_names_the_parameter() -> None:
    t = table_2d()
    with pytest.raises(QosOutOfRangeError, match=r"'rate_fps' = 11 .*\[2, 10\]") as ei:
        t.power_w(np.array([11.0, 0.5]))
    assert isinstance(ei.value, ValueError)
    assert ei.value.name == "rate_fps"
    with pytest.raises(QosOutOfRangeError, match="crypto"):
        t.power_w(np.array([5.0, -0.1]))
    with pytest.raises(QosOutOfRangeError, match="rate_fps"):
        t.power_w(np.array([np.nan, 0.5]))
    with pytest.raises(ValueError, match="expected 2"):
        t.power_w(np.array([5.0]))


def test_three_dimensional_and_degenerate_axes() -> None:
    axes = (np.array([0.0, 1.0]), np.array([0.0, 2.0]), np.array([5.0]))
    values = np.array([[[1.0], [3.0]], [[5.0], [11.0]]])
    t = ComputePowerTable(("a", "b", "c"), axes, values)
    # bilinear in (a, b) at (0.5, 1): corners 1,3,5,11 → (1+3+5+11)/4 = 5
    assert t.power_w(np.array([0.5, 1.0, 5.0])) == pytest.approx(5.0)
    with pytest.raises(QosOutOfRangeError, match="'c'"):
        t.power_w(np.array([0.5, 1.0, 6.0]))
    one = ComputePowerTable(("x",), (np.array([3.0]),), np.array([7.5]))
    assert one.power_w(np.array([3.0])) == 7.5
    with pytest.raises(ValueError, match="increasing"):
        ComputePowerTable(("x",), (np.array([2.0, 1.0]),), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="shape"):
        ComputePowerTable(("x",), (np.array([1.0, 2.0]),), np.array([1.0, 2.0, 3.0]))


def test_table_is_read_only() -> None:
    t = table_2d()
    with pytest.raises(ValueError, match="read-only"):
        t.values_w[0, 0] = 0.0
    with pytest.raises(AttributeError):
        t.axis_names = ("x", "y")  # type: ignore[misc]


def test_headerless_three_column_text() -> None:
    rows = [(x, y, 4.0 + 0.5 * x + 0.1 * y) for x in (2, 4, 6) for y in (2, 10)]
    text = "\n".join(f"{x},{y},{w}" for x, y, w in reversed(rows)) + "\n"
    t = from_powprofiler_csv(text)
    assert t.axis_names == ("qos1", "qos2")
    assert t.bounds() == ((2.0, 6.0), (2.0, 10.0))
    assert t.power_w(np.array([5.0, 6.0])) == pytest.approx(4.0 + 2.5 + 0.6)


def test_powprofiler_header_codes() -> None:
    # 200/201 configuration args, 100 total power, 130 energy (ignored), tab-separated
    lines = ["200\t201\t100\t130"]
    for a in (256, 512):
        for b in (20, 40):
            lines.append(f"{a}\t{b}\t{a / 100 + b / 10}\t999")
    t = from_powprofiler_csv("\n".join(lines), axis_names=("size", "exp"))
    assert t.power_w(np.array([384.0, 30.0])) == pytest.approx(3.84 + 3.0)
    # only CPU + GPU parts (101, 102): power is their sum; comma separated, "+"-joined codes
    lines = ["201,200,101+30,102"]
    for a in (1, 2):
        for b in (0, 1):
            lines.append(f"{b},{a},{a},{b}")
    t2 = from_powprofiler_csv("\n".join(lines))
    assert t2.power_w(np.array([2.0, 1.0])) == pytest.approx(3.0)
    assert t2.bounds() == ((1.0, 2.0), (0.0, 1.0))


def test_bad_tables() -> None:
    with pytest.raises(PowerTableFormatError, match="empty"):
        from_powprofiler_csv("\n\n")
    with pytest.raises(PowerTableFormatError, match="full grid"):
        from_powprofiler_csv("1,1,3\n1,2,4\n2,1,5\n")
    with pytest.raises(PowerTableFormatError, match="columns"):
        from_powprofiler_csv("1,1,3\n1,2\n")
    with pytest.raises(PowerTableFormatError, match="duplicate"):
        from_powprofiler_csv("1,1,3\n1,1,4\n2,2,5\n2,1,6\n")


@pytest.mark.refdata
@pytest.mark.skipif(not COMP_CSV.exists(), reason="../shared reference data absent")
def test_reference_computational_energy_table() -> None:
    t = from_powprofiler_csv(COMP_CSV.read_text(), axis_names=("detect_fps", "node2"))
    assert t.bounds() == ((2.0, 10.0), (2.0, 10.0))
    assert t.power_w(np.array([2.0, 2.0])) == pytest.approx(4.75376)
    assert t.power_w(np.array([10.0, 2.0])) == pytest.approx(9.75462)
    assert t.power_w(np.array([10.0, 10.0])) == pytest.approx(10.2112)
    mid = t.power_w(np.array([3.0, 2.0]))
    g24 = t.power_w(np.array([4.0, 2.0]))
    assert mid == pytest.approx(0.5 * (4.75376 + g24))
