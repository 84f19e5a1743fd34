"""The one module that imports Clarabel.

Clarabel solves ``min 1/2 x'Px + q'x  s.t.  A x + s = b,  s in K`` with ``P`` upper-triangular
CSC and ``K`` a product of cones in row order. Here ``K`` is a zero cone (equalities) over the
first ``n_eq`` rows followed by a non-negative cone (``A x <= b``) over the rest.

:class:`QpStructure` is built once per sparsity pattern (from COO triplets in a fixed
order); each solve passes only the triplet *values* in that same order, which are scattered
into the CSC data arrays with cached index arrays. The first solve constructs a
``clarabel.DefaultSolver``; later solves use ``DefaultSolver.update`` (data updates need
presolve off and structural zeros kept; the setting ``input_sparse_dropzeros`` needs
Clarabel >= 0.11, see docs/dependencies.md), which reuses the symbolic factorisation of the
KKT system. If the installed Clarabel refuses the update, the solver is
rebuilt from the cached structure.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import clarabel
import numpy as np
from scipy.sparse import csc_matrix

FloatArray = np.ndarray
IntArray = np.ndarray


class SolveStatus(enum.Enum):
    SOLVED = "solved"
    ALMOST_SOLVED = "almost_solved"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    MAX_TIME = "max_time"
    MAX_ITERATIONS = "max_iterations"
    NUMERICAL_ERROR = "numerical_error"
    INSUFFICIENT_PROGRESS = "insufficient_progress"
    OTHER = "other"

    @property
    def ok(self) -> bool:
        return self in (SolveStatus.SOLVED, SolveStatus.ALMOST_SOLVED)

    @property
    def infeasible(self) -> bool:
        return self is SolveStatus.PRIMAL_INFEASIBLE


_STATUS = {
    "Solved": SolveStatus.SOLVED,
    "AlmostSolved": SolveStatus.ALMOST_SOLVED,
    "PrimalInfeasible": SolveStatus.PRIMAL_INFEASIBLE,
    "AlmostPrimalInfeasible": SolveStatus.PRIMAL_INFEASIBLE,
    "DualInfeasible": SolveStatus.DUAL_INFEASIBLE,
    "AlmostDualInfeasible": SolveStatus.DUAL_INFEASIBLE,
    "MaxTime": SolveStatus.MAX_TIME,
    "MaxIterations": SolveStatus.MAX_ITERATIONS,
    "NumericalError": SolveStatus.NUMERICAL_ERROR,
    "InsufficientProgress": SolveStatus.INSUFFICIENT_PROGRESS,
}


@dataclass(frozen=True, slots=True)
class SolveResult:
    status: SolveStatus
    x: FloatArray  # primal solution (NaN-free only when status.ok)
    objective: float  # 1/2 x'Px + q'x
    solve_time_s: float  # Clarabel's own timer
    iterations: int


def _csc_map(rows: IntArray, cols: IntArray, shape: tuple[int, int]) -> tuple[
        IntArray, IntArray, IntArray]:
    """(indptr, indices, perm) so that csc.data = values[perm] for triplets in given order."""
    if rows.size:
        key = cols.astype(np.int64) * shape[0] + rows.astype(np.int64)
        if np.unique(key).size != key.size:
            raise ValueError("duplicate (row, col) triplets in the pattern")
    perm = np.lexsort((rows, cols))
    indices = rows[perm].astype(np.int64)
    counts = np.bincount(cols, minlength=shape[1])
    indptr = np.concatenate(([0], np.cumsum(counts))).astype(np.int64)
    return indptr, indices, perm


class QpStructure:
    """Sparsity pattern, cones and settings of one QP shape; solves with new numbers."""

    def __init__(self, n: int, p_rows: IntArray, p_cols: IntArray,  # noqa: PLR0917
                 a_rows: IntArray, a_cols: IntArray, n_rows: int, n_eq: int, *, time_limit_s: float,
                 max_iter: int = 100, robust: bool = False) -> None:
        if np.any(p_rows > p_cols):
            raise ValueError("P pattern must be upper triangular (row <= col)")
        if not 0 <= n_eq <= n_rows:
            raise ValueError("n_eq must be within the row count")
        self.n = n
        self.n_rows = n_rows
        self.n_eq = n_eq
        self.time_limit_s = time_limit_s
        self._p_shape = (n, n)
        self._a_shape = (n_rows, n)
        self._p_indptr, self._p_indices, self._p_perm = _csc_map(
            np.asarray(p_rows), np.asarray(p_cols), self._p_shape)
        self._a_indptr, self._a_indices, self._a_perm = _csc_map(
            np.asarray(a_rows), np.asarray(a_cols), self._a_shape)
        cones: list[object] = []
        if n_eq:
            cones.append(clarabel.ZeroConeT(n_eq))
        if n_rows - n_eq:
            cones.append(clarabel.NonnegativeConeT(n_rows - n_eq))
        self._cones = cones
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # required for data updates
        settings.input_sparse_dropzeros = False  # keep the pattern fixed
        settings.chordal_decomposition_enable = False
        settings.max_iter = max_iter
        # Fast path: no iterative refinement of the KKT solves (halves the solve time on the
        # planner's QPs; termination is still judged on the true residuals). ``robust=True``
        # keeps Clarabel's default refinement, for a retry after a numerical failure.
        settings.iterative_refinement_enable = robust
        settings.time_limit = float(time_limit_s) if math.isfinite(time_limit_s) else math.inf
        self._settings = settings
        self._solver: clarabel.DefaultSolver | None = None
        self._last_p: FloatArray | None = None
        self._last_a: FloatArray | None = None
        self.rebuilds = 0
        self.updates = 0

    def solve(self, p_values: FloatArray, q: FloatArray, a_values: FloatArray,
              b: FloatArray) -> SolveResult:
        """Solve with triplet values in pattern order, linear cost ``q``, right side ``b``."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        b = np.ascontiguousarray(b, dtype=np.float64)
        if q.shape != (self.n,) or b.shape != (self.n_rows,):
            raise ValueError("q/b do not match the structure")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(b))
                and np.all(np.isfinite(p_values)) and np.all(np.isfinite(a_values))):
            raise ValueError("non-finite problem data")
        solver = self._solver
        pv = np.ascontiguousarray(np.asarray(p_values, np.float64)[self._p_perm])
        av = np.ascontiguousarray(np.asarray(a_values, np.float64)[self._a_perm])
        if solver is not None and solver.is_data_update_allowed():
            kw: dict[str, FloatArray] = {"q": q, "b": b}
            # Matrix updates re-run the equilibration: send them only when they changed.
            if self._last_p is None or not np.array_equal(pv, self._last_p):
                kw["P"] = pv
            if self._last_a is None or not np.array_equal(av, self._last_a):
                kw["A"] = av
            try:
                solver.update(**kw)
                self.updates += 1
            except Exception:  # an older Clarabel without this update form: rebuild
                solver = None
        if solver is None:
            p = csc_matrix((pv, self._p_indices, self._p_indptr), shape=self._p_shape)
            a = csc_matrix((av, self._a_indices, self._a_indptr), shape=self._a_shape)
            solver = clarabel.DefaultSolver(p, q, a, b, self._cones, self._settings)
            self._solver = solver
            self.rebuilds += 1
        self._last_p, self._last_a = pv, av
        sol = solver.solve()
        status = _STATUS.get(str(sol.status), SolveStatus.OTHER)
        x = np.array(sol.x, dtype=np.float64)
        obj = float(sol.obj_val) if status.ok else math.nan
        return SolveResult(status=status, x=x, objective=obj,
                           solve_time_s=float(sol.solve_time), iterations=int(sol.iterations))
