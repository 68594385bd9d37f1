"""Many LPs over one polytope: ``min c'x`` s.t. ``F x <= g`` for a sequence of costs ``c``.

The offline set algorithms ask the same polytope for its support in many directions (Algorithm
1 tests every candidate row against the set built so far; redundancy removal relaxes one row at
a time; the boundedness test probes the 2n coordinate directions). `SupportLP` keeps one HiGHS model across those
solves: rows are added or their bounds changed in place, the cost is replaced, and each solve
starts from the previous optimal basis (HiGHS's hot start). Per LP this removes SciPy's
``linprog`` set-up (its option checks and sparse conversions were over half the time) and most
simplex iterations. Measured on the rate model's robust safe IC (its four invariant sets and their
redundancy removal, ``quadrotor.designs(800, kinds=("ic",), safe=True, robust=True,
model="rate")``, 2 cores, 2026-12-22): 10.3-10.6 s with one ``linprog`` per LP, 1.5-1.7 s here;
the designs are bit-identical (the sets' rows are computed, not read from the LPs, and each
decision compares an optimal value with a tolerance of 1e-9).

Anything but an optimal solve is answered by SciPy's ``linprog`` (HiGHS, same tolerances) on the
same rows, so an infeasible or unbounded LP reports exactly what it did before (status codes and
messages of `scipy.optimize.linprog`).
"""

from __future__ import annotations

import highspy
import numpy as np
from scipy.optimize import OptimizeResult, linprog

#: the tolerances of every offline LP: the sets feed exactness tests at 1e-9
LP_TOLERANCES = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def linprog_highs(c, A_ub, b_ub, bounds=(None, None)):
    """One HiGHS LP through SciPy (``min c'x`` s.t. ``A_ub x <= b_ub``, free variables by
    default), with `LP_TOLERANCES`."""
    return linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs", options=LP_TOLERANCES)


class SupportLP:
    """``min c'x`` s.t. ``F x <= g`` (``x`` free) for many ``c`` over one, growing, row set.

    Parameters
    ----------
    F, g
        ``(p, n)`` and ``(p,)``: the initial rows (``p`` may be 0).

    Rows are never removed: `set_bound` with ``inf`` drops one from the LP and keeps the
    numbering. `solve` returns a `scipy.optimize.OptimizeResult` with ``status``, ``fun``, ``x``,
    ``message`` as `linprog_highs` on the current rows would.
    """

    def __init__(self, F, g):
        F = np.asarray(F, dtype=float)
        self.n = F.shape[1]
        self._F = np.zeros((0, self.n))
        self._g = np.zeros(0)
        h = self._highs = highspy.Highs()
        h.setOptionValue("output_flag", False)
        for name, value in LP_TOLERANCES.items():
            h.setOptionValue(name, value)
        self._inf = h.getInfinity()
        h.addVars(self.n, np.full(self.n, -self._inf), np.full(self.n, self._inf))
        self._columns = np.arange(self.n, dtype=np.int32)
        self.add_rows(F, g)

    @property
    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The current ``(F, g)``, with dropped rows (bound ``inf``) left out."""
        live = self._g < np.inf
        return self._F[live], self._g[live]

    def add_rows(self, F, g) -> None:
        """Append the rows ``F x <= g``: ``F (p, n)`` (or one row ``(n,)``), ``g (p,)``, finite."""
        F = np.asarray(F, dtype=float)
        F = F[None] if F.ndim == 1 else F
        g = np.atleast_1d(np.asarray(g, dtype=float))
        if F.ndim != 2 or F.shape[1] != self.n or g.shape != (F.shape[0],):
            raise ValueError(f"SupportLP.add_rows: F must be (p, {self.n}) and g (p,), got {F.shape} and {g.shape}")
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(g))):
            raise ValueError("SupportLP.add_rows: F and g must be finite")
        p = len(g)
        if p == 0:
            return
        starts = np.arange(0, p * self.n, self.n, dtype=np.int32)
        index = np.tile(self._columns, p)
        self._check(self._highs.addRows(p, np.full(p, -self._inf), g, p * self.n, starts, index, F.reshape(-1)), "addRows")
        self._F = np.vstack([self._F, F])
        self._g = np.concatenate([self._g, g])

    def set_bound(self, i: int, b: float) -> None:
        """Row ``i`` (``0 <= i <`` the rows added) becomes ``F_i x <= b`` (``b = inf`` drops it)."""
        i, b = int(i), float(b)
        if not 0 <= i < len(self._g):
            raise IndexError(f"SupportLP.set_bound: row {i} of {len(self._g)}")
        if np.isnan(b) or b == -np.inf:
            raise ValueError(f"SupportLP.set_bound: the bound must be finite or +inf, got {b}")
        self._check(self._highs.changeRowBounds(i, -self._inf, b if b < np.inf else self._inf), "changeRowBounds")
        self._g[i] = b

    @staticmethod
    def _check(status, what: str) -> None:
        """HiGHS answers a rejected change (a coefficient over its ``large_matrix_value``, 1e15)
        with a status, not an exception: the model would silently differ from ``rows``."""
        if status == highspy.HighsStatus.kError:
            raise ValueError(f"SupportLP: HiGHS rejected {what} (coefficients too large?)")

    def solve(self, c) -> OptimizeResult:
        """``min c'x`` over the current rows, warm-started from the previous solve's basis."""
        c = np.asarray(c, dtype=float)
        h = self._highs
        self._check(h.changeColsCost(self.n, self._columns, c), "changeColsCost")
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return linprog_highs(c, *self.rows)  # SciPy's own status and message
        x = np.asarray(h.getSolution().col_value, dtype=float)
        return OptimizeResult(status=0, success=True, fun=float(h.getInfo().objective_function_value), x=x, message="Optimal")
