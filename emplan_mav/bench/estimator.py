"""``emplan-mav bench estimator``: cost of one EnergyEstimator.update (r = 3).

Baseline measured in the same process: the same filter step done with filterpy's general
procedural ``predict`` + ``update`` and a discretisation by ``scipy.linalg.expm`` of the
continuous model every step (the naive implementation).
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import predict, update
from scipy.linalg import expm

from emplan_mav.bench import Case, case_from_samples, time_calls
from emplan_mav.core.energy import fourier_model as fm
from emplan_mav.core.energy.estimator import EnergyEstimator, EstimatorParams


def run(quick: bool) -> list[Case]:
    n = 2_000 if quick else 20_000
    rng = np.random.default_rng(0)
    params = EstimatorParams(order=3, period_s=120.0, q0=(70.0, 0, 0, 0, 0, 0, 0, 0))
    est = EnergyEstimator(params)
    # Δt as from a MAVLink stream: time_boot_ms steps of 0.3 s ± jitter in whole ms
    dts = np.round(0.3 + rng.normal(0.0, 0.01, n + 100), 3)
    zs = 70.0 + 10.0 * rng.standard_normal(n + 100)
    ts = np.cumsum(dts)
    counter = [0]

    def step() -> None:
        k = counter[0] % ts.size
        if k == 0 and counter[0]:
            ts[:] += ts[-1]  # keep time increasing when wrapping around
        est.update(float(ts[k]), float(zs[k]), 5.0)
        counter[0] += 1

    model = params.fourier()
    a, c, qc = fm.continuous_matrices(model)
    dim = c.size
    x = np.array(params.q0, dtype=np.float64)
    p = params.initial_covariance()
    h = c.reshape(1, -1)
    r = np.array([[params.measurement_var_w2]])
    bstate: dict[str, np.ndarray] = {"x": x, "p": p}
    bk = [0]

    def naive() -> None:
        k = bk[0] % dts.size
        dt = float(dts[k])
        # Van Loan: exact F and Q_d from one expm of the 2n×2n block matrix
        m = np.zeros((2 * dim, 2 * dim))
        m[:dim, :dim] = -a
        m[:dim, dim:] = qc
        m[dim:, dim:] = a.T
        e = expm(m * dt)
        f = e[dim:, dim:].T
        qd = f @ e[:dim, dim:]
        xx, pp = predict(bstate["x"], bstate["p"], f, qd)
        xx, pp = update(xx, pp, float(zs[k]) - 5.0, r, h)
        bstate["x"], bstate["p"] = xx, pp
        bk[0] += 1

    base = case_from_samples("filterpy-expm-update", "us",
                             time_calls(naive, max(n // 4, 500)),
                             note="filterpy predict+update, Van Loan expm each step")
    ours = case_from_samples("kalman-update", "us", time_calls(step, n), baseline=base,
                             note="EnergyEstimator.update, r=3 (+1 disturbance state)")
    # the filterpy procedural pair alone (no discretisation), for reference
    f0, q0 = fm.discretize(0.3, model)
    pair: dict[str, np.ndarray] = {"x": x, "p": p}

    def fp_pair() -> None:
        xx, pp = predict(pair["x"], pair["p"], f0, q0)
        pair["x"], pair["p"] = update(xx, pp, 70.0, r, h)

    fp = case_from_samples("filterpy-predict-update", "us", time_calls(fp_pair, max(n // 4, 500)),
                           note="filterpy predict+update only, cached F/Q")
    return [ours, base, fp]
