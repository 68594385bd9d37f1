"""QP solver adapters for the MPC: ProxSuite (dense and sparse), DAQP and PIQP through their own
APIs, and any `qpsolvers` backend.

Each adapter makes a *workspace* for one QP of the standard form of `icjax.mpc.qp` (a ProxSuite
``QP``, a DAQP ``Model``, a PIQP solver, or the one-sided matrices qpsolvers takes), then solves
it for the step vectors of one loop, returning one `QPSolution` type with the multipliers in
one sign convention. A workspace is used by one thread at a time.

Tolerances are set from the data: the MPC passes an absolute tolerance ``eps_abs = tol * s``
with ``s = lambda_min(R) * (range of U)``, the stationarity residual that an error of ``tol``
times the input range in one input makes (so the solution's inputs are accurate to about
``tol`` of their range), and ``eps_rel = tol`` where a backend needs a relative criterion too
(OSQP, Clarabel). A relative criterion alone is not enough on the condensed form: there the
residual's terms reach ``||C'z|| ~ 1e5`` (paper example), and ProxSuite at ``eps_rel = 1e-9``
ended 2e-6 (relative) off the optimal closed-loop J under disturbances, against 3e-11 with
``eps_abs = 1e-9`` (measured, ``experiments/bench_mpc.py``).
"""

from __future__ import annotations

import warnings
from ctypes import c_int
from typing import NamedTuple, Optional

import numpy as np
import scipy.sparse as sp

from .qp import QPVectors

__all__ = ["QPSolution", "WarmStart", "make_backend", "BACKENDS", "QPSOLVERS_BACKENDS", "QPSOLVERS_DEFAULT_OPTIONS"]

#: backends with an adapter of their own (workspace kept between steps)
NATIVE_BACKENDS = ("proxsuite", "daqp", "piqp")
#: PIQP: a max_iter result whose residuals are within this factor of eps_abs is accepted (`PiqpBackend.solve`)
STALL_FACTOR = 10.0
#: `qpsolvers` backends the MPC accepts as ``solver=`` (called cold each step)
QPSOLVERS_BACKENDS = ("osqp", "clarabel", "highs", "quadprog", "proxqp")
BACKENDS = NATIVE_BACKENDS + QPSOLVERS_BACKENDS
#: backends that take sparse matrices (the others get the sparse form densified)
SPARSE_CAPABLE = ("proxsuite", "piqp", "osqp", "clarabel", "highs", "proxqp")


def _qpsolvers_options(name: str, eps_abs: float, eps_rel: float) -> dict:
    """Per-backend options for ``qpsolvers.solve_problem`` at the given tolerances."""
    return {
        # ADMM: polishing is off (it prints "Polishing not needed" from C whenever no
        # constraint is active); it needs the relative criterion to stop.
        "osqp": dict(eps_abs=eps_abs, eps_rel=eps_rel, polishing=False, max_iter=200_000, raise_error=False),
        "clarabel": dict(tol_gap_abs=eps_abs, tol_gap_rel=eps_rel, tol_feas=eps_rel),
        "highs": {},  # active-set QP: exact up to its (1e-7) feasibility tolerances
        "quadprog": {},  # Goldfarb-Idnani active set: exact
        "proxqp": dict(eps_abs=eps_abs, eps_rel=0.0),
    }[name]


#: the options of each qpsolvers backend at ``eps_abs = 1e-9``, ``eps_rel = 1e-9`` (for inspection)
QPSOLVERS_DEFAULT_OPTIONS = {name: _qpsolvers_options(name, 1e-9, 1e-9) for name in QPSOLVERS_BACKENDS}


class QPSolution(NamedTuple):
    """``primal`` ``z`` (None on failure) and the multipliers of ``A z = b`` (``y``), of
    ``lo <= C z <= hi`` (``z``) and of ``lb <= z <= ub`` (``zb``): positive on an active upper
    bound, negative on a lower one; None where a backend gives none. ``iterations`` as the
    backend counts them (0 when unknown)."""

    primal: Optional[np.ndarray]
    y: Optional[np.ndarray]
    z: Optional[np.ndarray]
    zb: Optional[np.ndarray]
    ok: bool
    iterations: int = 0


class WarmStart(NamedTuple):
    """A guess for one loop's QP in the layout of its `QPSolution` (any part may be None)."""

    primal: Optional[np.ndarray] = None
    y: Optional[np.ndarray] = None
    z: Optional[np.ndarray] = None
    zb: Optional[np.ndarray] = None


def _dense(M):
    return M.toarray() if sp.issparse(M) else np.asarray(M)


def _finite(v) -> np.ndarray:
    return np.isfinite(v)


def _failed() -> QPSolution:
    return QPSolution(None, None, None, None, False)


def _checked(x, y, z, zb, ok, iterations=0) -> QPSolution:
    ok = bool(ok) and x is not None and bool(np.all(np.isfinite(x)))
    return QPSolution(np.array(x, dtype=float), y, z, zb, True, int(iterations)) if ok else _failed()


# ---------------------------------------------------------------------------- ProxSuite
class ProxSuiteBackend:
    """ProxSuite's ProxQP: the dense API for the condensed form, the sparse API for the sparse
    form; ``init`` once per horizon, then ``update`` of the step vectors and ``solve`` from the
    shifted primal-dual guess. Variable bounds become rows of ``C`` in both: the sparse API has
    no box constraints, and the dense API's (ProxSuite 0.8) returned multipliers of the wrong
    size after a warm start and then failed 65 of 150 steps of the paper's sine run.

    ``eps_primal_inf = eps_dual_inf = 1e-6``: ProxSuite's default 1e-4 declared 17 of 90 feasible
    full-length QPs (random x0 in X) primal infeasible; 1e-6 declared none, and still flags the
    infeasible ones (or they stop at ``max_iter``). Measured here: the sparse API's time per
    iteration grows like ``N^2`` on these banded problems (0.1, 0.7, 2.5 ms at N = 100, 400,
    800 on a double integrator, equalities only), so `MPC`'s default does not use it.
    """

    name = "proxsuite"
    parallel = True  # ProxSuite's solve releases the GIL
    warm = True

    def __init__(self, eps_abs: float, max_iter: int, dense_backend: str, options: Optional[dict] = None):
        self.eps_abs, self.max_iter, self.dense_backend, self.options = eps_abs, max_iter, dense_backend, dict(options or {})

    def workspace(self, qp):
        import proxsuite

        neq = qp.A.shape[0]
        bounded = np.flatnonzero(_finite(qp.lb) | _finite(qp.ub))
        E = sp.csc_matrix((np.ones(len(bounded)), (np.arange(len(bounded)), bounded)), shape=(len(bounded), qp.nv))
        C = sp.vstack([sp.csc_matrix(qp.C), E], format="csc")
        lo, hi = np.concatenate([qp.lo0, qp.lb[bounded]]), np.concatenate([qp.hi0, qp.ub[bounded]])
        if qp.formulation == "condensed":
            dense = proxsuite.proxqp.dense
            ws = dense.QP(qp.nv, neq, C.shape[0], False, dense.HessianType.Dense, getattr(dense.DenseBackend, self.dense_backend))
            H, A, C = _dense(qp.H), (_dense(qp.A) if neq else None), C.toarray()
        else:
            ws = proxsuite.proxqp.sparse.QP(qp.nv, neq, C.shape[0])
            H, A = sp.csc_matrix(qp.H), sp.csc_matrix(qp.A)
        s = ws.settings
        s.eps_abs, s.eps_rel, s.max_iter = self.eps_abs, 0.0, self.max_iter
        s.eps_primal_inf = s.eps_dual_inf = 1e-6
        s.verbose = False
        _override(s, self.options)
        # ProxSuite's Ruiz equilibration depends on H, A and C only (not on g or the bounds), so
        # init with g = 0 and the bounds at x = 0 serves every later update(g, b, l, u).
        ws.init(H, np.zeros(qp.nv), A, np.zeros(neq) if neq else None, C, lo, hi)
        return dict(ws=ws, bounded=bounded)

    def solve(self, work, qp, v: QPVectors, guess: WarmStart) -> QPSolution:
        import proxsuite

        ws, bd, IG = work["ws"], work["bounded"], proxsuite.proxqp.InitialGuess
        nin = qp.C.shape[0]
        ws.update(g=v.g, b=v.b if v.b.size else None, l=np.concatenate([v.lo, v.lb[bd]]), u=np.concatenate([v.hi, v.ub[bd]]))
        if guess.primal is None:
            ws.settings.initial_guess = IG.EQUALITY_CONSTRAINED_INITIAL_GUESS
            ws.solve()
        else:
            ws.settings.initial_guess = IG.WARM_START
            zg = None if guess.z is None else np.concatenate([guess.z, guess.zb[bd]])
            ws.solve(guess.primal, guess.y if guess.y is not None and guess.y.size else None, zg)
        res = ws.results
        zb = np.zeros(qp.nv)
        zb[bd] = res.z[nin:]
        ok = res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        return _checked(res.x, res.y.copy(), res.z[:nin].copy(), zb, ok, res.info.iter)


# ---------------------------------------------------------------------------- DAQP
class DaqpBackend:
    """DAQP (dual active set, exact) through its own ``Model``: ``H`` factorised once per horizon,
    the step's vectors updated, and the active set of the shifted previous multipliers given as
    the warm start (``sense``). Dense: the sparse form is densified."""

    name = "daqp"
    parallel = False  # its Python binding holds the GIL
    warm = True
    _ACTIVE, _LOWER, _EQ = 1, 2, 5

    def __init__(self, max_iter: int, options: Optional[dict] = None):
        self.max_iter, self.options = max_iter, dict(options or {})

    def workspace(self, qp):
        import daqp

        # every variable gets a simple bound (DAQP's first nv entries; +-1e30 is its infinity),
        # then the rows of C, then the equalities (sense 5)
        rows = [M for M in (_dense(qp.C), _dense(qp.A)) if M.shape[0]]
        Atot = np.ascontiguousarray(np.vstack(rows) if rows else np.zeros((0, qp.nv)))
        neq = qp.A.shape[0]
        sense = np.zeros(qp.nv + Atot.shape[0], dtype=c_int)
        if neq:
            sense[-neq:] = self._EQ
        model = daqp.Model()
        # DAQP's own tolerances (primal 1e-6 absolute on the rows, dual 1e-12): an active-set
        # method ends on the exact optimum of its final active set, so tol does not apply
        model.settings = dict(iter_limit=self.max_iter * 100, **self.options)
        work = dict(model=model, sense0=sense, neq=neq)
        # factorise H now (what `MPC.prepare` times), with the vectors of x = 0 and r = 0
        bu, bl = self._bounds(qp.ub, qp.hi0, np.zeros(neq), qp.lb, qp.lo0)
        model.setup(np.ascontiguousarray(_dense(qp.H)), np.zeros(qp.nv), Atot, bu, bl, sense)
        return work

    @staticmethod
    def _bounds(ub, hi, b, lb, lo):
        cap = lambda a, s: np.where(np.isfinite(a), a, s * 1e30)  # DAQP's infinity is 1e30
        return cap(np.concatenate([ub, hi, b]), 1), cap(np.concatenate([lb, lo, b]), -1)

    def solve(self, work, qp, v: QPVectors, guess: WarmStart) -> QPSolution:
        bu, bl = self._bounds(v.ub, v.hi, v.b, v.lb, v.lo)
        sense = work["sense0"].copy()
        nv, nin = qp.nv, qp.C.shape[0]
        if guess.z is not None and guess.zb is not None:  # the shifted active set
            lam = np.concatenate([guess.zb, guess.z])
            sense[: nv + nin] = np.where(np.abs(lam) > 1e-9, self._ACTIVE | np.where(lam < 0, self._LOWER, 0), 0)
        model = work["model"]
        model.update(f=v.g, bupper=bu, blower=bl, sense=sense)
        x, _, flag, info = model.solve()
        if flag < 1:
            return _failed()
        lam = np.asarray(info["lam"])
        return _checked(x, lam[nv + nin :].copy(), lam[nv : nv + nin].copy(), lam[:nv].copy(), True, info.get("iterations", 0))


# ---------------------------------------------------------------------------- PIQP
class PiqpBackend:
    """PIQP (proximal interior point) through its own sparse or dense solver: ``setup`` once per
    horizon, ``update`` of the step's vectors, then ``solve``. The sparse form uses PIQP's
    ``sparse_multistage`` KKT solver, which factorises the banded KKT system stage by stage
    (linear in ``N``: 1.0, 2.7, 4.3 ms cold at N = 100, 400, 800 on a double integrator, measured).
    An interior point method does not warm start; it needs no guess."""

    name = "piqp"
    parallel = True  # releases the GIL during solve
    warm = False

    def __init__(self, eps_abs: float, max_iter: int, options: Optional[dict] = None):
        self.eps_abs, self.max_iter, self.options = eps_abs, max_iter, dict(options or {})

    def workspace(self, qp):
        import piqp

        sparse = qp.formulation == "sparse"
        solver = piqp.SparseSolver() if sparse else piqp.DenseSolver()
        s = solver.settings
        s.eps_abs, s.eps_rel, s.max_iter, s.verbose = self.eps_abs, 0.0, self.max_iter, False
        if sparse:
            s.kkt_solver = piqp.KKTSolver.sparse_multistage
        _override(s, self.options)
        conv = (lambda M: sp.csc_matrix(M)) if sparse else (lambda M: np.asfortranarray(_dense(M)))
        neq, nin = qp.A.shape[0], qp.C.shape[0]
        solver.setup(
            conv(qp.H),
            np.zeros(qp.nv),
            conv(qp.A) if neq else None,
            np.zeros(neq) if neq else None,
            conv(qp.C) if nin else None,
            qp.lo0 if nin else None,
            qp.hi0 if nin else None,
            qp.lb,
            qp.ub,
        )
        return dict(solver=solver, neq=neq, nin=nin)

    def solve(self, work, qp, v: QPVectors, guess: WarmStart) -> QPSolution:
        import piqp

        solver = work["solver"]
        kw = dict(c=v.g)
        if work["neq"]:
            kw["b"] = v.b
        if work["nin"]:
            kw["h_l"], kw["h_u"] = np.ascontiguousarray(v.lo), np.ascontiguousarray(v.hi)
        solver.update(**kw)
        status = solver.solve()
        res = solver.result
        z = (res.z_u - res.z_l) if work["nin"] else np.zeros(0)
        # Near its rounding floor an interior point method can stall just above eps_abs: on the
        # 8-integrator chain (cond(H) 1.1e10) PIQP ended at max_iter with a primal residual of
        # 2.6e-9 against eps_abs = 2e-9 (the solution exact to 1e-8 in J). Such a result within
        # STALL_FACTOR * eps_abs is accepted, like OSQP's "solved inaccurate"; anything else fails.
        stalled = (
            status == piqp.PIQP_MAX_ITER_REACHED and max(res.info.primal_res, res.info.dual_res) <= STALL_FACTOR * self.eps_abs
        )
        return _checked(
            res.x,
            np.array(res.y) if work["neq"] else np.zeros(0),
            np.array(z),
            np.array(res.z_bu - res.z_bl),
            status == piqp.PIQP_SOLVED or stalled,
            res.info.iter,
        )


# ---------------------------------------------------------------------------- qpsolvers
class QpsolversBackend:
    """A `qpsolvers` backend, called cold each step on the one-sided form ``G z <= h``,
    ``A z = b``, ``lb <= z <= ub`` (scipy sparse matrices for the backends that take them).

    Variable bounds stay bounds (every backend handles them natively; HiGHS's active-set QP
    failed on a degenerate step of the sine run with the input bounds written as rows)."""

    parallel = False
    warm = False

    def __init__(self, name: str, options: dict):
        self.name, self.options = name, options

    def workspace(self, qp):
        fin_hi, fin_lo = _finite(qp.hi0), _finite(qp.lo0)
        C = qp.C
        sparse = self.name in SPARSE_CAPABLE and qp.formulation == "sparse"
        conv = (lambda M: sp.csc_matrix(M)) if sparse or self.name in ("osqp", "clarabel", "highs") else _dense
        G = (
            sp.vstack([sp.csr_matrix(C)[fin_hi], -sp.csr_matrix(C)[fin_lo]])
            if sp.issparse(C)
            else np.vstack([C[fin_hi], -C[fin_lo]])
        )
        has_lb, has_ub = bool(np.any(_finite(qp.lb))), bool(np.any(_finite(qp.ub)))
        return dict(
            H=conv(qp.H),
            G=conv(G) if G.shape[0] else None,
            A=conv(qp.A) if qp.A.shape[0] else None,
            fin_hi=fin_hi,
            fin_lo=fin_lo,
            has_lb=has_lb,
            has_ub=has_ub,
        )

    def solve(self, work, qp, v: QPVectors, guess: WarmStart) -> QPSolution:
        import qpsolvers

        h = np.concatenate([v.hi[work["fin_hi"]], -v.lo[work["fin_lo"]]])
        prob = qpsolvers.Problem(
            work["H"],
            v.g,
            work["G"],
            h if work["G"] is not None else None,
            work["A"],
            v.b if work["A"] is not None else None,
            lb=v.lb if work["has_lb"] else None,
            ub=v.ub if work["has_ub"] else None,
        )
        with warnings.catch_warnings():
            # a failed solve is reported through `found` and flagged as a QP failure
            warnings.simplefilter("ignore")
            try:
                sol = qpsolvers.solve_problem(prob, solver=self.name, **self.options)
            except (qpsolvers.SolverError, qpsolvers.ProblemError):  # some backends raise instead of
                return _failed()  # reporting (quadprog: "P is not positive definite" in floating point)
        if not sol.found or sol.x is None:
            return _failed()
        return _checked(sol.x, None, None, None, True)


def _override(settings, options: dict):
    """Set a native solver's settings by name (``solver_options``), refusing unknown names."""
    for key, value in options.items():
        if not hasattr(settings, key):
            raise ValueError(f"solver_options: the solver has no setting {key!r}")
        setattr(settings, key, value)


def _check_options(name: str, options: Optional[dict]):
    """Refuse settings a native backend does not have, at construction (not at the first solve)."""
    if not options or name not in NATIVE_BACKENDS:
        return
    if name == "proxsuite":
        import proxsuite

        known = set(dir(proxsuite.proxqp.dense.QP(1, 0, 0).settings))
    elif name == "piqp":
        import piqp

        known = set(dir(piqp.SparseSolver().settings))
    else:
        import daqp

        known = set(daqp.Model().settings)
    bad = sorted(set(options) - known)
    if bad:
        raise ValueError(f"solver_options: the solver {name!r} has no setting {bad[0]!r}")


def make_backend(name: str, eps_abs: float, eps_rel: float, max_iter: int, dense_backend: str, options: Optional[dict]):
    """The adapter for ``solver=name``; ``options`` set the solver's own settings (ProxSuite,
    PIQP: attributes of its ``settings``; DAQP: its settings dict) or are passed to qpsolvers."""
    _check_options(name, options)
    if name == "proxsuite":
        return ProxSuiteBackend(eps_abs, max_iter, dense_backend, options)
    if name == "daqp":
        return DaqpBackend(max_iter, options)
    if name == "piqp":
        return PiqpBackend(eps_abs, max(max_iter, 200), options)
    return QpsolversBackend(name, {**_qpsolvers_options(name, eps_abs, eps_rel), **(options or {})})
