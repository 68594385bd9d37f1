"""QP solver adapters for the MPC: ProxSuite's own dense API, and any `qpsolvers` backend.

Each adapter makes a *workspace* for one `CondensedQP` (a ProxSuite ``QP`` object, or the
one-sided matrices qpsolvers takes) and solves ``min 1/2 U'HU + g'U, lo <= C U <= hi`` from
it, returning one `QPSolution` type. A workspace is used by one thread at a time.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple, Optional

import numpy as np

__all__ = ["QPSolution", "ProxSuiteBackend", "QpsolversBackend", "QPSOLVERS_BACKENDS", "QPSOLVERS_DEFAULT_OPTIONS"]

#: `qpsolvers` backends the MPC accepts as ``solver=`` (besides ``"proxsuite"``).
QPSOLVERS_BACKENDS = ("osqp", "clarabel", "highs", "daqp", "piqp", "quadprog", "proxqp")

#: Per-backend options passed to ``qpsolvers.solve_problem``, tightened so that the closed-loop
#: cost is within 1e-9 (relative) of the optimum on the paper's sine run (required: 0.1%).
#: The QP's Hessian has entries up to ~1e5 (position error summed over 150 steps of a double
#: integrator), so absolute tolerances are not as tight as they read.
QPSOLVERS_DEFAULT_OPTIONS = {
    # ADMM: 1e-7 absolute is already ~1e-11 relative on J here; polishing is not needed (and
    # prints "Polishing not needed" from C whenever no constraint is active).
    "osqp": dict(eps_abs=1e-7, eps_rel=0.0, polishing=False, max_iter=200_000, raise_error=False),
    "clarabel": dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10),
    "highs": {},  # active-set QP: exact up to its (1e-7) feasibility tolerances
    "daqp": {},  # active-set: exact
    "piqp": dict(eps_abs=1e-9, eps_rel=0.0, backend="dense"),
    "quadprog": {},  # Goldfarb-Idnani active set: exact
    "proxqp": dict(eps_abs=1e-9, eps_rel=0.0, backend="dense"),
}

# Backends that take (and otherwise convert, with a warning) scipy sparse matrices.
_SPARSE_BACKENDS = ("osqp", "clarabel", "highs")


class QPSolution(NamedTuple):
    """``primal`` ``U`` (None on failure), ``dual`` multipliers of ``lo <= C U <= hi`` (ProxSuite:
    positive on an active upper bound, negative on a lower one; None for qpsolvers), ``ok``."""

    primal: Optional[np.ndarray]
    dual: Optional[np.ndarray]
    ok: bool


class ProxSuiteBackend:
    """ProxSuite dense ProxQP: one ``QP`` per horizon and thread, ``init`` once, then
    ``update(g, l, u)`` + ``solve`` with an optional primal(-dual) warm start.

    ``eps_primal_inf = eps_dual_inf = 1e-6``: ProxSuite's default 1e-4 declared 17 of 90
    feasible full-length QPs (random x0 in X) primal infeasible; 1e-6 declared none, and still
    flags the infeasible ones (or they stop at ``max_iter``).
    """

    name = "proxsuite"
    parallel = True  # ProxSuite's solve releases the GIL

    def __init__(self, eps_abs: float, max_iter: int, dense_backend: str):
        self.eps_abs, self.max_iter, self.dense_backend = eps_abs, max_iter, dense_backend

    def workspace(self, qp):
        import proxsuite

        dense = proxsuite.proxqp.dense
        ws = dense.QP(qp.nv, 0, qp.C.shape[0], False, dense.HessianType.Dense, getattr(dense.DenseBackend, self.dense_backend))
        s = ws.settings
        s.eps_abs, s.eps_rel, s.max_iter = self.eps_abs, 0.0, self.max_iter  # absolute: ||HU|| ~ 1e5 here
        s.eps_primal_inf = s.eps_dual_inf = 1e-6
        s.verbose = False
        # ProxSuite's Ruiz equilibration depends on H and C only (not on g or the bounds), so
        # init with g = 0 and the bounds at x = 0 serves every later update(g, l, u).
        ws.init(qp.H, np.zeros(qp.nv), None, None, qp.C, qp.lo0, qp.hi0)
        return ws

    def solve(self, ws, qp, g, lo, hi, guess=None, zguess=None) -> QPSolution:
        import proxsuite

        IG = proxsuite.proxqp.InitialGuess
        ws.update(g=g, l=lo, u=hi)
        if guess is None:
            ws.settings.initial_guess = IG.EQUALITY_CONSTRAINED_INITIAL_GUESS
            ws.solve()
        else:
            ws.settings.initial_guess = IG.WARM_START
            ws.solve(guess, None, zguess)
        res = ws.results
        ok = res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED and bool(np.all(np.isfinite(res.x)))
        return QPSolution(res.x.copy(), res.z.copy(), ok)


class QpsolversBackend:
    """A `qpsolvers` backend, called cold each step on the one-sided form ``G U <= h``.

    When ``U`` is a coordinate box (``u_box = (lb, ub)`` per input) the input rows become
    variable bounds: every backend handles bounds natively, and HiGHS's active-set QP failed
    on a degenerate step of the sine run with the input bounds written as rows.
    """

    parallel = False

    def __init__(self, name: str, options: dict, u_box):
        self.name, self.options, self.u_box = name, options, u_box

    def workspace(self, qp):
        rows = np.ones(len(qp.lo0), dtype=bool)
        bounds = (None, None)
        if self.u_box is not None:
            rows[qp.n_state_rows :] = False
            bounds = (np.tile(self.u_box[0], qp.N), np.tile(self.u_box[1], qp.N))
        fin_hi, fin_lo = rows & np.isfinite(qp.hi0), rows & np.isfinite(qp.lo0)
        G, H = np.vstack([qp.C[fin_hi], -qp.C[fin_lo]]), qp.H
        if self.name in _SPARSE_BACKENDS:
            import scipy.sparse as sp

            G, H = sp.csc_matrix(G), sp.csc_matrix(H)
        return dict(H=H, G=G, bounds=bounds, fin_hi=fin_hi, fin_lo=fin_lo)

    def solve(self, ws, qp, g, lo, hi, guess=None, zguess=None) -> QPSolution:
        import qpsolvers

        h = np.concatenate([hi[ws["fin_hi"]], -lo[ws["fin_lo"]]])
        prob = qpsolvers.Problem(ws["H"], g, ws["G"], h, lb=ws["bounds"][0], ub=ws["bounds"][1])
        with warnings.catch_warnings():
            # a failed solve is reported through `found` and flagged as a QP failure
            warnings.simplefilter("ignore")
            try:
                sol = qpsolvers.solve_problem(prob, solver=self.name, **self.options)
            except qpsolvers.SolverError:  # some backends raise instead of reporting
                return QPSolution(None, None, False)
        ok = bool(sol.found) and sol.x is not None and bool(np.all(np.isfinite(sol.x)))
        return QPSolution(np.asarray(sol.x, dtype=float) if ok else None, None, ok)
