"""Benchmarks: ``emplan-mav bench NAME --json``.

Each benchmark module ``emplan_mav.bench.<name>`` exposes ``run(quick: bool) -> list[Case]``.
A case carries its unit, p50/p99 and, when it is a comparison, the name of the baseline case
measured in the same process and the ratio ``baseline p50 / case p50`` (so > 1 means faster
than the baseline for time-like units), or for non-time figures the ratio the module defines.
"""

from __future__ import annotations

import gc
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

BENCHMARKS = ("estimator", "guidance", "planner", "sitl", "daemon")


@dataclass(frozen=True, slots=True)
class Case:
    name: str
    unit: str
    p50: float
    p99: float
    baseline: str | None = None
    ratio_to_baseline: float | None = None
    samples: int = 0
    note: str = ""


def time_calls(fn: Callable[[], object], repeats: int, *, warmup: int = 5,
               unit_scale: float = 1e6) -> np.ndarray:
    """Time ``repeats`` calls of ``fn`` individually; return durations scaled (default µs)."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for i in range(repeats):
            t0 = time.perf_counter_ns()
            fn()
            out[i] = (time.perf_counter_ns() - t0) * 1e-9 * unit_scale
    finally:
        if gc_was:
            gc.enable()
    return out


def case_from_samples(name: str, unit: str, samples: np.ndarray, *,
                      baseline: Case | None = None, note: str = "") -> Case:
    p50 = float(np.percentile(samples, 50))
    p99 = float(np.percentile(samples, 99))
    ratio = None
    if baseline is not None and p50 > 0:
        ratio = baseline.p50 / p50
    return Case(name=name, unit=unit, p50=p50, p99=p99,
                baseline=None if baseline is None else baseline.name,
                ratio_to_baseline=ratio, samples=int(samples.size), note=note)


def machine_info() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
    }


def report(bench: str, cases: list[Case]) -> dict[str, Any]:
    return {"bench": bench, "machine": machine_info(), "cases": [asdict(c) for c in cases]}
