"""The pack logbook's fade of the mean (core/energy/pack_logbook.py, fade_estimate and
prior_for_flight; docs/algorithm.md, "Pack logbook"): a pack's capacity falls with its
cycles, and the next flight's prior follows it.

A pure unit: each flight is a Gaussian measurement of the true capacity factor (1 σ
``MEAS_STD``, seeded) fused with the prior the logbook gave it, as the battery filter
would; the posterior is logged with that prior, and the next prior is the logbook's."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from emplan_mav.core.energy.pack_logbook import (
    AgeingModel,
    Fade,
    FlightSummary,
    PackPrior,
    PackRecord,
    fade_estimate,
    prior_for_flight,
    record_flight,
)

T0 = 1_800_000_000.0
DAY = 86400.0
LABEL_STD = 0.08
MEAS_STD = 0.02  # what one flight measures of the capacity factor (1 σ)
CYCLES = 20


def _fly(truths: list[float], seed: int, model: AgeingModel | None = None
         ) -> list[tuple[PackPrior, float]]:
    """Each flight's prior and the truth it flew, a day apart, from the label's prior."""
    rng = np.random.default_rng(seed)
    rec: PackRecord | None = None
    out = []
    for k, truth in enumerate(truths):
        t = T0 + k * DAY
        prior = prior_for_flight(rec, "B07", t, LABEL_STD, model)
        z = truth + MEAS_STD * float(rng.standard_normal())
        w = prior.capacity_factor_std ** -2
        wm = MEAS_STD ** -2
        g = (prior.capacity_factor * w + z * wm) / (w + wm)
        s = (w + wm) ** -0.5
        rec = record_flight(rec, "B07", FlightSummary(
            flight_id=f"F{k}", mission="m", ended_unix_s=t + 3600, capacity_factor=g,
            capacity_factor_std=s, resistance_ohm=0.05, resistance_std_ohm=0.005,
            consumed_wh=40.0, end_soc=0.3, end_soc_std=0.02,
            prior_capacity_factor=prior.capacity_factor,
            prior_capacity_factor_std=prior.capacity_factor_std), t + 3600)
        out.append((prior, truth))
    return out


def _z(flights: list[tuple[PackPrior, float]]) -> list[float]:
    return [(p.capacity_factor - truth) / p.capacity_factor_std for p, truth in flights]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_prior_follows_a_pack_fading_half_a_percent_a_cycle(seed: int) -> None:
    truths = [0.97 * (1 - 0.005) ** k for k in range(CYCLES)]
    flights = _fly(truths, seed)
    z = _z(flights)
    # from the 3rd flight on, the prior's mean is within its σ of the truth on average,
    # and never beyond 2 σ
    assert max(abs(v) for v in z[2:]) <= 2.0, z
    assert abs(float(np.mean(z[2:]))) <= 1.0, z
    # the fit has found the fade (0.5 % of 0.97 a cycle) within its σ
    last = flights[-1][0]
    assert last.fade_per_cycle == pytest.approx(0.005 * 0.97, abs=2 * last.fade_per_cycle_std)


def test_without_the_fade_the_prior_lags_the_pack() -> None:
    """The same pack with the fade left out of the model (its prior 0 ± ~0): the prior
    trails behind the truth, beyond 2 σ, so the test above can fail."""
    truths = [0.97 * (1 - 0.005) ** k for k in range(CYCLES)]
    no_fade = dataclasses.replace(AgeingModel(), fade_per_cycle=0.0, fade_per_cycle_std=0.0)
    z = [_z(_fly(truths, seed, no_fade))[2:] for seed in (1, 2, 3)]
    assert max(max(v) for v in z) > 2.0, z
    assert float(np.mean(z)) > 1.0, z


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_pack_that_does_not_fade_is_not_pushed_down_beyond_its_sigma(seed: int) -> None:
    flights = _fly([1.02] * CYCLES, seed)
    z = _z(flights)
    assert min(z[2:]) >= -2.0, z
    assert float(np.mean(z[2:])) >= -1.0, z
    for p, _ in flights[2:]:
        # the mean moved down by less than its σ for the cycle
        assert p.fade_per_cycle < p.capacity_factor_std


def test_the_fade_never_raises_the_mean_and_only_widens_sigma() -> None:
    """A pack whose capacity rose (the fit's slope negative): the mean is the record's,
    not raised; the fit's σ is added to the variance."""
    flights = _fly([0.90 + 0.004 * k for k in range(10)], 1)
    for p, _ in flights[3:]:
        assert p.fade_per_cycle >= 0.0
        assert p.fade_per_cycle_std > 0.0
    rec = None
    for k in range(6):
        g = 0.9 + 0.01 * k
        rec = record_flight(rec, "B07", FlightSummary(
            f"F{k}", "m", T0, g, 0.01, 0.05, 0.005, 40.0, 0.3, 0.02,
            prior_capacity_factor=g - 0.01, prior_capacity_factor_std=0.03), T0)
    assert rec is not None
    fit = fade_estimate(rec)
    assert fit.per_cycle < 0
    assert fit.flights == 6
    p = prior_for_flight(rec, "B07", T0, LABEL_STD)
    assert p.capacity_factor == rec.capacity_factor
    walked = math.hypot(rec.capacity_factor_std, AgeingModel().capacity_per_sqrt_cycle)
    assert p.capacity_factor_std == pytest.approx(math.hypot(walked, fit.std))


def test_flights_without_their_prior_fit_nothing() -> None:
    """Flights logged before the prior was (a version-1 record): the fade is the prior's."""
    rec = None
    for k in range(5):
        rec = record_flight(rec, "B07", FlightSummary(
            f"F{k}", "m", T0, 0.95 - 0.02 * k, 0.01, 0.05, 0.005, 40.0, 0.3, 0.02), T0)
    assert rec is not None
    m = AgeingModel()
    assert fade_estimate(rec, m) == Fade(m.fade_per_cycle, m.fade_per_cycle_std, 0)
