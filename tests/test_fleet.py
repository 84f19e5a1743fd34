"""``emplan-mav campaign --fleet N --flights-per-pack K`` (issue 30): the pure pieces (the
packs' capacities, each flight's scenario, the table) and the argument checks. The flights
themselves are ``emplan-mav sim --pack-id --logbook`` processes (tests/test_packs_cli.py,
tests/test_pack_logbook_sitl.py)."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from emplan_mav.cli import main
from emplan_mav.lab.fleet import (
    flight_scenario,
    pack_capacities,
    pack_ocv_terms,
    sim_command,
    table_text,
)

REPO = Path(__file__).resolve().parents[1]


def test_pack_capacities_are_seeded_and_within_ten_percent() -> None:
    a = pack_capacities(50, 1)
    assert a == pack_capacities(50, 1)
    assert a != pack_capacities(50, 2)
    assert all(0.9 <= g <= 1.1 for g in a)
    assert max(a) - min(a) > 0.1  # they do differ


def test_each_flight_flies_its_pack_capacity(tmp_path: Path) -> None:
    from emplan_sim.scenario import load_scenario

    src = REPO / "sim" / "scenarios" / "campaign-w5-cap100.yaml"
    out = flight_scenario(str(src), 0.937, tmp_path / "s" / "P1-flight1.yaml")
    sc = load_scenario(out)
    base = load_scenario(src)
    assert sc.battery.capacity_factor == 0.937
    assert sc.battery.capacity_ah == base.battery.capacity_ah
    assert sc.name == base.name


def test_each_pack_flies_its_own_ocv_curve(tmp_path: Path) -> None:
    """Each pack's OCV curve is the scenario's table plus its own seeded SoC-shaped
    deviation (offset, tilt, curvature, each within ±0.03 V a cell), the same on each of its
    flights: the SITL's pack reads it (#30: "each pack has its own OCV deviation")."""
    from emplan_sim import battery as sim_bat
    from emplan_sim.scenario import load_scenario

    terms = pack_ocv_terms(5, 1)
    assert terms == pack_ocv_terms(5, 1)
    assert terms != pack_ocv_terms(5, 2)
    assert len(set(terms)) == 5
    src = REPO / "sim" / "scenarios" / "campaign-w5-cap100.yaml"
    base = load_scenario(src).battery
    tables = []
    for p, t in enumerate(terms):
        sc = load_scenario(flight_scenario(str(src), 0.95, tmp_path / f"P{p}.yaml", t))
        assert sc.battery.ocv_soc == base.ocv_soc
        dev = [a - b for a, b in zip(sc.battery.ocv_cell_v, base.ocv_cell_v, strict=True)]
        assert max(abs(d) for d in dev) <= 0.09 + 1e-9
        assert all(b > a for a, b in itertools.pairwise(sc.battery.ocv_cell_v))
        # SoC-shaped, not an offset: the deviation differs along the curve
        assert max(dev) - min(dev) > 0.005
        tables.append(sc.battery.ocv_cell_v)
    assert len(set(tables)) == 5
    again = load_scenario(flight_scenario(str(src), 0.95, tmp_path / "again.yaml", terms[0]))
    assert again.battery.ocv_cell_v == tables[0]
    # a table the deviation's curvature would make fall keeps the offset and tilt only
    flat = sim_bat.deviated_table((0.0, 0.5, 1.0), (3.5, 3.51, 3.52), (0.0, 0.0, 0.03))
    assert flat == (3.5, 3.51, 3.52)


def test_table_and_argument_checks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    row = {"pack": "P1", "flight": 1, "true_capacity": 0.93, "prior_capacity": 1.0,
           "prior_std": 0.08, "prior_source": "label", "posterior_capacity": 0.95,
           "posterior_std": 0.04, "normalised_error": 0.5, "completed": True,
           "reserve_violated": False, "value_ratio": 0.8, "crashed": False, "error": None}
    text = table_text([row])
    assert text.splitlines()[1].split() == ["P1", "1", "93.0", "%", "100.0", "%", "8.0", "%",
                                            "95.0", "%", "4.0", "%", "+0.50", "yes", "no",
                                            "0.80"]
    rc = main(["campaign", "--fleet", "0", "--out", str(tmp_path / "f")])
    assert rc == 2
    assert "--fleet and --flights-per-pack >= 1" in capsys.readouterr().err


def test_the_logbook_off_twin_flies_the_same_flight_on_the_label(tmp_path: Path) -> None:
    on = sim_command("m.yaml", tmp_path / "s.yaml", 7, pack_id="P1",
                     logbook=tmp_path / "packs.json", out_dir=tmp_path / "f")
    off = sim_command("m.yaml", tmp_path / "s.yaml", 7, pack_id=None,
                      logbook=tmp_path / "packs.json", out_dir=tmp_path / "f")
    assert on[on.index("--pack-id") + 1] == "P1"
    assert on[on.index("--logbook") + 1] == str(tmp_path / "packs.json")
    assert "--pack-id" not in off
    assert "--logbook" not in off
    assert [a for a in on if a not in ("--pack-id", "P1", "--logbook",
                                       str(tmp_path / "packs.json"))] == off
