"""The pack logbook keeps each pack's OCV curve (#30, "OCV-curve correction with their
covariance"): the battery filter's spline coefficients, their covariance and their
covariance with the capacity, walked like the capacity, given as the next flight's prior;
format version 2, version 1 still read (core/energy/pack_logbook.py)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_battery_ocv_error import _declared, fly

from emplan_mav.cli import main
from emplan_mav.core.energy.battery import BatteryEstimator, BatteryParams, BatteryState
from emplan_mav.core.energy.ocv_error import N_KNOTS
from emplan_mav.core.energy.pack_logbook import (
    LOGBOOK_VERSION,
    AgeingModel,
    FlightSummary,
    LogbookError,
    PackPrior,
    PackRecord,
    from_json,
    prior_for_flight,
    record_flight,
    to_json,
    widened,
)
from emplan_mav.core.records import BatteryRecord
from emplan_mav.shell import logbook_file

T0 = 1_800_000_000.0
DAY = 86400.0


def _summary(fid: str, s: BatteryState, *, joint: bool = True) -> FlightSummary:
    """What the daemon logs at landing, from the filter's last state."""
    return FlightSummary(
        flight_id=fid, mission="m", ended_unix_s=T0, capacity_factor=s.capacity_factor,
        capacity_factor_std=s.capacity_factor_std, resistance_ohm=s.resistance_ohm,
        resistance_std_ohm=s.resistance_std_ohm, consumed_wh=s.consumed_j / 3600.0,
        end_soc=s.soc, end_soc_std=s.soc_std, ocv_error_v=s.ocv_error_v,
        ocv_error_cov_v2=s.ocv_error_cov_v2,
        ocv_error_cov_g_v=s.ocv_error_cov_g_v if joint else None)


def _params(prior: PackPrior) -> BatteryParams:
    """The battery filter's settings from a pack prior (what core/assembly.battery_params
    does with the capacity; the curve through PackPrior.ocv_error_model)."""
    base = _declared()
    return dataclasses.replace(base, capacity_prior_factor=prior.capacity_factor,
                               capacity_std_frac=prior.capacity_factor_std,
                               ocv_error=prior.ocv_error_model(base.ocv_error))


def _flown(health: float = 0.9, shape: str = "dip") -> tuple[PackRecord, BatteryState]:
    _, est = fly(health, shape, "survey")
    s = est.state()
    assert s is not None
    return record_flight(None, "P1", _summary("F1", s), T0), s


def test_the_next_flight_starts_from_the_curve_learnt_walked_one_cycle() -> None:
    """The record keeps the flight's coefficients, their covariance and their covariance
    with g; the next flight's prior is them, the covariance walked by q·I (one cycle and
    the idle days), wider with idle time; the filter starts from it (its coefficients'
    mean and covariance, and its P_gc, are the prior's)."""
    m = AgeingModel()
    rec, s = _flown()
    assert rec.ocv_error_v == s.ocv_error_v
    assert rec.ocv_error_cov_g_v == s.ocv_error_cov_g_v
    assert len(s.ocv_error_v) == N_KNOTS
    prior = prior_for_flight(rec, "P1", T0 + 2 * DAY, 0.08, m)
    assert prior.ocv_error_v == s.ocv_error_v
    q = m.ocv_v_per_sqrt_cycle**2 + m.ocv_v_per_sqrt_day**2 * 2
    walked = np.array(s.ocv_error_cov_v2).reshape(N_KNOTS, N_KNOTS) + q * np.eye(N_KNOTS)
    np.testing.assert_allclose(
        np.array(prior.ocv_error_cov_v2).reshape(N_KNOTS, N_KNOTS), walked, rtol=1e-12)
    later = prior_for_flight(rec, "P1", T0 + 30 * DAY, 0.08, m)
    assert all(b > a for a, b in zip(np.diag(walked), np.diag(np.array(
        later.ocv_error_cov_v2).reshape(N_KNOTS, N_KNOTS)), strict=True))
    est = BatteryEstimator(_params(prior))
    first = est.update(BatteryRecord(0.0, 16.8, 0.0, 0.0, None))
    np.testing.assert_allclose(first.ocv_error_v, prior.ocv_error_v)
    np.testing.assert_allclose(first.ocv_error_cov_v2, prior.ocv_error_cov_v2, atol=1e-15)
    np.testing.assert_allclose(est._p[1, 5:], prior.ocv_error_cov_g_v)
    # a pack that may be another under the same name: back to the generic curve
    assert widened(prior, 0.08).ocv_error_model(_declared().ocv_error) == _declared().ocv_error


@pytest.mark.parametrize(("health", "shape"), [(1.1, "dip"), (0.9, "tilt+")])
def test_carrying_the_curves_covariance_with_the_capacity_counts_no_evidence_twice(
        health: float, shape: str) -> None:
    """One flight reads the capacity and the curve together (their errors correlated); a
    logbook that kept only the two marginals would let the next flight count the same
    voltage evidence again: its capacity is then more over-confident than with the joint
    prior the logbook keeps (on these packs flight 2 ends at −2.0σ / +2.05σ with the joint
    prior, −2.3σ / +2.3σ with the marginals, at 18ef0a4's filter). Neither is within
    ±2σ: flight after flight the same pack shows the same model error the filter takes as
    new (docs/algorithm.md §1, "Battery", the OCV table's error across flights)."""
    _, est = fly(health, shape, "survey")
    s = est.state()
    assert s is not None
    # over four second flights (seeds 8-11): one alone is within the spread of the two
    # (at f208b06's counting, seed 8 on the 90 % tilt+ pack ends at 2.24σ joint, 2.15σ
    # marginal; over seeds 8-13, 5 of 6 flights and 6 of 6 on the other pack favour joint)
    z_end = {}
    for joint in (True, False):
        rec = record_flight(None, "P1", _summary("F1", s, joint=joint), T0)
        prior = prior_for_flight(rec, "P1", T0 + 3600.0, 0.08)
        z_end[joint] = float(np.mean([
            abs(fly(health, shape, "survey", BatteryEstimator(_params(prior)), seed=k)[0][-1])
            for k in range(8, 12)]))
    assert z_end[True] < z_end[False], z_end


def test_the_curve_survives_the_file_and_a_version_1_logbook_is_read() -> None:
    """JSON and back keeps the curve exactly; a version 1 logbook (no curve) is read, its
    packs on the generic curve; a damaged curve is refused naming its field."""
    rec, _ = _flown()
    body = json.loads(json.dumps(to_json({"P1": rec})))
    assert body["version"] == LOGBOOK_VERSION == 2
    again = from_json(body)["P1"]
    assert again == rec
    v1 = json.loads(json.dumps(body))
    v1["version"] = 1
    for d in (v1["packs"]["P1"], *v1["packs"]["P1"]["flights"]):
        for k in ("ocv_error_v", "ocv_error_cov_v2", "ocv_error_cov_g_v"):
            d.pop(k)
    old = from_json(v1)["P1"]
    assert old.ocv_error_v is None
    assert old.capacity_factor == rec.capacity_factor
    prior = prior_for_flight(old, "P1", T0, 0.08)
    assert prior.ocv_error_model(_declared().ocv_error) == _declared().ocv_error
    bad = json.loads(json.dumps(body))
    bad["packs"]["P1"]["ocv_error_v"] = [0.0] * 4
    with pytest.raises(LogbookError, match=r"packs\.P1\.ocv_error_v: expected 5 finite"):
        from_json(bad)
    bad = json.loads(json.dumps(body))
    bad["packs"]["P1"]["ocv_error_cov_v2"] = list((-np.eye(5)).reshape(-1))
    with pytest.raises(LogbookError, match=r"packs\.P1\.ocv_error_cov_v2: .*PSD"):
        from_json(bad)
    bad = json.loads(json.dumps(body))
    bad["packs"]["P1"]["flights"][0]["ocv_error_v"] = None  # its covariance alone
    with pytest.raises(LogbookError, match=r"flights\[0\]\.ocv_error_v"):
        from_json(bad)


def test_a_flight_without_a_curve_keeps_the_records() -> None:
    """A flight whose summary has no curve (a daemon that did not report it) updates the
    capacity and keeps the curve already logged."""
    rec, _ = _flown()
    plain = FlightSummary(flight_id="F2", mission="m", ended_unix_s=T0 + 1,
                          capacity_factor=0.93, capacity_factor_std=0.03, resistance_ohm=0.05,
                          resistance_std_ohm=0.005, consumed_wh=15.0, end_soc=0.3,
                          end_soc_std=0.02)
    after = record_flight(rec, "P1", plain, T0 + 1)
    assert after.capacity_factor == 0.93
    assert after.ocv_error_v == rec.ocv_error_v
    assert after.ocv_error_cov_g_v == rec.ocv_error_cov_g_v
    with pytest.raises(ValueError, match="together"):
        dataclasses.replace(plain, ocv_error_v=(0.0,) * 5)
    assert math.isfinite(prior_for_flight(after, "P1", T0, 0.08).capacity_factor_std)


def test_packs_show_gives_the_curve(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``emplan-mav packs show`` gives the curve's deviation at each knot with its σ, and
    says so when the pack has none yet; ``--json`` has the coefficients."""
    rec, s = _flown()
    plain = record_flight(None, "P2", dataclasses.replace(
        _summary("F1", s), ocv_error_v=None, ocv_error_cov_v2=None, ocv_error_cov_g_v=None),
        T0)
    logbook_file.save(logbook_file.logbook_path(tmp_path), {"P1": rec, "P2": plain})
    assert main(["packs", "--state-dir", str(tmp_path), "show", "P1"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("OCV"))
    assert line.count(" V at ") == N_KNOTS
    assert f"{s.ocv_error_v[2]:+.2f} ± " in line
    assert main(["packs", "--state-dir", str(tmp_path), "show", "P2"]) == 0
    assert "the generic table (no curve learnt yet)" in capsys.readouterr().out
    assert main(["packs", "--state-dir", str(tmp_path), "--json", "show", "P1"]) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["pack"]["ocv_error_v"] == list(s.ocv_error_v)
    assert body["pack"]["prior_now"]["ocv_error_v"] == list(s.ocv_error_v)


def test_the_daemon_carries_the_curve_from_a_flight_to_the_next(tmp_path: Path) -> None:
    """The daemon's own path, not the test's: ``PackInUse.log_flight`` writes the curve the
    filter ended the flight with, and ``core/assembly.battery_params`` gives the next
    flight's filter that curve as its prior (before, both dropped it: each flight started
    on the generic curve)."""
    from mission_helpers import REPO

    from emplan_mav.core.assembly import battery_params
    from emplan_mav.core.mission import parse_mission
    from emplan_mav.shell.pack_use import PackInUse

    mission = parse_mission((REPO / "missions" / "agriculture-short.yaml").read_text(),
                            source="agriculture-short.yaml")
    spec = mission.battery
    _, state = _flown()
    use = PackInUse("B07", tmp_path, spec.capacity_std_fraction, spec.cell_count)
    first = use.next_prior(T0)
    assert first.ocv_error_v is None  # a new pack: the generic curve
    assert battery_params(spec, first).ocv_error == battery_params(spec).ocv_error
    assert use.log_flight("f1", mission.name, state, T0 + 600.0)
    prior = use.next_prior(T0 + DAY)
    assert prior.ocv_error_v == pytest.approx(state.ocv_error_v)
    model = battery_params(spec, prior).ocv_error
    assert model.prior_mean_v == pytest.approx(state.ocv_error_v)
    assert model.prior_cov_g_v == pytest.approx(state.ocv_error_cov_g_v)
    # walked one cycle and a day: the diagonal a little wider than the flight ended it
    cov = np.array(model.prior_cov_v2).reshape(N_KNOTS, N_KNOTS)
    ended = np.array(state.ocv_error_cov_v2).reshape(N_KNOTS, N_KNOTS)
    assert np.all(np.diag(cov) > np.diag(ended))
