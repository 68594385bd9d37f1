"""Trajectory-tracking MPC, eq. (14) of the paper, as a condensed dense QP.

At step ``k`` with horizon ``Nk`` the controller solves

    min_{u_k..u_{k+Nk-1}}  sum_{l=0}^{Nk-1} (x_{k+l}-r_{k+l})'Q(x_{k+l}-r_{k+l}) + u_{k+l}'R u_{k+l}
                           + (x_{k+Nk}-r_{k+Nk})'Q(x_{k+Nk}-r_{k+Nk})
    s.t.  x_{k+l+1} = A x_{k+l} + B u_{k+l},  x_{k+l} in X (l = 1..Nk),  u_{k+l} in U,

and applies the first input. Eliminating the states (condensing),
``X = (x_{k+1}..x_{k+Nk}) = Phi x_k + Gamma U`` with ``U = (u_k..u_{k+Nk-1})``, gives the dense QP

    min_U  1/2 U'HU + g'U   s.t.  l <= C U <= u,
    H = Gamma'Qbar Gamma + Rbar,   g = Gamma'Qbar (Phi x_k - rbar),
    C = [Dx_bar Gamma; Du_bar],    l, u = bounds of X (shifted by -Dx_bar Phi x_k) and of U,

(the cost is halved; ``Qbar = I (x) Q``, ``Rbar = I (x) R``; ``Dx``, ``Du`` are the facet rows of
``X`` and ``U`` with opposite facets merged into two-sided rows). ``H`` and ``C`` depend only on
``Nk``: they are built once per horizon length; a step only forms ``g`` and the bounds.

With ``shrinking=True`` the horizon is ``Nk = min(N, M - k)``, so with ``N >= M`` the closed loop
reproduces the optimum of the finite-horizon problem (1) over the whole run (Bellman). With
``shrinking=False`` the horizon is always ``N`` and reference samples past ``r_M`` are held at ``r_M``.

Solvers: ``"proxsuite"`` drives ProxSuite's dense ProxQP through its own API (one ``QP`` object
per horizon length, ``init`` once, then ``update(g, l, u)`` + ``solve`` with a shifted warm start);
any other name is a `qpsolvers` backend called cold each step through ``qpsolvers.solve_problem``.
"""

from __future__ import annotations

import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Optional

import numpy as np

from ._polytope import Polytope
from ._problem import TrackingProblem
from ._trajectory import Trajectory

__all__ = ["MPC", "MPCSolveError", "QPSOLVERS_BACKENDS", "QPSOLVERS_DEFAULT_OPTIONS"]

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

_WARM_STARTS = ("shift", "shift_primal", "none")


class MPCSolveError(RuntimeError):
    """The MPC QP failed at some step and ``on_failure="raise"`` was requested."""


# ---------------------------------------------------------------------------- helpers
def _two_sided(P: Polytope) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``F x <= g`` as ``lo <= D x <= hi`` with unit rows; opposite facets share one row.

    A box ``[I; -I] x <= [ub; -lb]`` becomes ``lb <= I x <= ub``: half the constraint rows, which
    is what ProxSuite's two-sided form is made for. Rows without an opposite get ``lo = -inf``.
    """
    F = np.asarray(P.F, dtype=float)
    g = np.asarray(P.g, dtype=float)
    norms = np.linalg.norm(F, axis=1)
    F, g = F / norms[:, None], g / norms
    used = np.zeros(len(g), dtype=bool)
    D, lo, hi = [], [], []
    for i in range(len(g)):
        if used[i]:
            continue
        used[i] = True
        j = next((j for j in range(i + 1, len(g)) if not used[j] and np.allclose(F[j], -F[i], rtol=0, atol=1e-12)), None)
        D.append(F[i])
        hi.append(g[i])
        if j is None:
            lo.append(-np.inf)
        else:
            used[j] = True
            lo.append(-g[j])
    return np.array(D), np.array(lo), np.array(hi)


class _Horizon:
    """Condensed QP data for one horizon length ``N`` (everything except ``x_k`` and ``r``).

    ``Phi`` ``(nN, n)``, ``Gamma`` ``(nN, mN)``; ``H = Gamma'Qbar Gamma + Rbar``; the linear term is
    ``g = Wx x_k - Wr rbar`` with ``Wx = Gamma'Qbar Phi`` and ``Wr = Gamma'Qbar``; constraint rows
    ``C = [Dx_bar Gamma; Du_bar]`` (state rows stage-major for ``l = 1..N``, then input rows for
    ``l = 0..N-1``) with bounds ``lo0 - [Dx_bar Phi x_k; 0] <= C U <= hi0 - [Dx_bar Phi x_k; 0]``.
    """

    def __init__(self, N, Phi, Gamma, QG, DxG, DxPhi, R, Du, lox, hix, lou, hiu):
        # Phi, Gamma, QG = Qbar Gamma, DxG = Dx_bar Gamma, DxPhi = Dx_bar Phi are leading blocks
        # (views) of the longest horizon's matrices; only H and C are stored per horizon.
        m = R.shape[0]
        self.N = N
        self.Phi = Phi
        self.Gamma = Gamma
        self.Wr = QG.T  # Gamma' Qbar (Qbar symmetric)
        self.Wx = self.Wr @ Phi
        H = Gamma.T @ QG + np.kron(np.eye(N), R)
        self.H = 0.5 * (H + H.T)  # exactly symmetric for the solvers' checks
        self.DxPhi = DxPhi
        self.C = np.vstack([DxG, np.kron(np.eye(N), Du)])
        self.lo0 = np.concatenate([np.tile(lox, N), np.tile(lou, N)])
        self.hi0 = np.concatenate([np.tile(hix, N), np.tile(hiu, N)])
        self.n_state_rows = DxG.shape[0]
        self.px, self.pu = len(lox), len(lou)
        self.nv = N * m
        self.solver = None  # the ProxSuite QP object, built lazily
        self._G = None  # one-sided form for qpsolvers, built lazily

    def linear_term(self, x, rbar):
        return self.Wx @ x - self.Wr @ rbar

    def bounds(self, x):
        shift = np.zeros_like(self.lo0)
        shift[: self.n_state_rows] = self.DxPhi @ x
        return self.lo0 - shift, self.hi0 - shift

    def one_sided(self, sparse: bool, u_box=None):
        """qpsolvers form ``G U <= h`` (+ ``lb <= U <= ub``), built once per horizon.

        Rows ``C U <= hi`` and ``-C U <= -lo`` where finite. When ``U`` is a coordinate box
        (``u_box = (lb, ub)`` per input), the input rows become variable bounds instead: every
        backend handles bounds natively, and HiGHS's active-set QP failed on a degenerate
        step of the sine run with the input bounds written as rows.
        """
        if self._G is None:
            rows = np.ones(len(self.lo0), dtype=bool)
            self._bounds = None
            if u_box is not None:
                rows[self.n_state_rows :] = False
                self._bounds = (np.tile(u_box[0], self.N), np.tile(u_box[1], self.N))
            fin_hi = rows & np.isfinite(self.hi0)
            fin_lo = rows & np.isfinite(self.lo0)
            self._rows = (fin_hi, fin_lo)
            self._G = np.vstack([self.C[fin_hi], -self.C[fin_lo]])
            self._G_csc = None
        if sparse:
            if self._G_csc is None:
                import scipy.sparse as sp

                self._G_csc = sp.csc_matrix(self._G)
                self._H_csc = sp.csc_matrix(self.H)
            return self._H_csc, self._G_csc, self._bounds
        return self.H, self._G, self._bounds

    def one_sided_rhs(self, lo, hi):
        fin_hi, fin_lo = self._rows
        return np.concatenate([hi[fin_hi], -lo[fin_lo]])


def _check_reference(reference, n) -> np.ndarray:
    r = np.asarray(reference, dtype=float)
    if r.ndim != 2 or r.shape[1] != n or r.shape[0] < 2:
        raise ValueError(f"reference must have shape (M+1, {n}) with M >= 1, got {np.shape(reference)}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reference contains NaN or inf")
    return r


# ---------------------------------------------------------------------------- the controller
class MPC:
    """Trajectory-tracking MPC of eq. (14), condensed dense QP, solved every step.

    Args:
        problem: the `TrackingProblem` (plant, ``X``, ``U``, ``Q``, ``R``, ``horizon``).
        solver: ``"proxsuite"`` (ProxSuite dense API, default) or a `qpsolvers` backend name
            (one of `QPSOLVERS_BACKENDS`), called cold each step.
        horizon: ``N``; defaults to ``problem.horizon``.
        shrinking: ``Nk = min(N, M - k)`` (default); else ``Nk = N`` with the reference held at ``r_M``.
        eps_abs: ProxSuite absolute tolerance, with ``eps_rel = 0``. ``1e-9`` (default) gives the
            closed-loop optimum to ~1e-15 relative on the paper's runs at the same speed as
            ``1e-8``; ``1e-10`` is below what double precision reaches on this ill-conditioned
            QP (``H`` has entries up to ~1e5, condition number ~3e6): it hits ``max_iter``.
        warm_start: ProxSuite initial guess. ``"shift"`` (default, fastest): the previous solution
            shifted by one step, ``(u_1..u_{N-1}, u_{N-1})``, and its inequality multipliers shifted
            the same way, through ``InitialGuess.WARM_START``. With a shrinking horizon the shifted
            pair is the exact optimum of the next QP (Bellman), so ProxSuite stops at its initial
            KKT check (0 iterations); with a fixed horizon it is a close guess.
            ``"shift_primal"``: the shifted inputs only (no faster than no warm start: ProxSuite
            then starts from ``z = 0``, an empty active set). ``"none"``:
            ``EQUALITY_CONSTRAINED_INITIAL_GUESS`` every step. The first step always starts cold
            (there is no previous solution). ``WARM_START_WITH_PREVIOUS_RESULT`` is deliberately
            not offered: it restarts from the previous solve's unshifted iterate, reported ~20x
            slower and less accurate on this problem (issue 4); with a shrinking horizon each
            QP object is moreover used once per run.
        max_iter: ProxSuite iteration limit; a step that reaches it counts as failed. Feasible
            QPs of the paper's example need at most ~17 outer iterations from a cold start; 100
            bounds the time an infeasible QP (not always detected as such) can take to ~0.5 s
            at ``N = 150`` (ProxSuite's default 10000 took over a minute).
        on_failure: ``"fallback"`` (default): a failed QP sets ``infeasible[k]`` and applies the
            first input of the shifted previous solution (zero at the first step; ``0 in U``),
            projected onto ``U``; later steps keep shifting that plan until a QP succeeds.
            ``"raise"``: raise `MPCSolveError`.
        solver_options: keyword arguments for ``qpsolvers.solve_problem`` merged over
            `QPSOLVERS_DEFAULT_OPTIONS`; ignored for ``"proxsuite"``.
        u_tol: a solver input outside ``U`` by more than this is projected onto ``U`` and the step
            is flagged ``saturated``.
        dense_backend: ProxSuite dense factorisation, ``"PrimalDualLDLT"`` (default) or
            ``"PrimalLDLT"``/``"Automatic"``. Chosen explicitly because ``Automatic`` picks
            PrimalLDLT for this shape (3 constraint rows per variable), which needed 55-5388
            iterations, varying run to run, where PrimalDualLDLT needs 4-30.
    """

    def __init__(
        self,
        problem: TrackingProblem,
        solver: str = "proxsuite",
        horizon: Optional[int] = None,
        shrinking: bool = True,
        eps_abs: float = 1e-9,
        warm_start: str = "shift",
        max_iter: int = 100,
        on_failure: str = "fallback",
        solver_options: Optional[dict] = None,
        u_tol: float = 1e-7,
        dense_backend: str = "PrimalDualLDLT",
    ):
        if not isinstance(problem, TrackingProblem):
            raise ValueError(f"problem must be an icjax.TrackingProblem, got {type(problem).__name__}")
        if solver != "proxsuite" and solver not in QPSOLVERS_BACKENDS:
            raise ValueError(f"solver must be 'proxsuite' or one of {QPSOLVERS_BACKENDS}, got {solver!r}")
        if warm_start not in _WARM_STARTS:
            raise ValueError(f"warm_start must be one of {_WARM_STARTS}, got {warm_start!r}")
        if on_failure not in ("fallback", "raise"):
            raise ValueError(f"on_failure must be 'fallback' or 'raise', got {on_failure!r}")
        if dense_backend not in ("PrimalDualLDLT", "PrimalLDLT", "Automatic"):
            raise ValueError(f"dense_backend must be 'PrimalDualLDLT', 'PrimalLDLT' or 'Automatic', got {dense_backend!r}")
        N = problem.horizon if horizon is None else horizon
        if isinstance(N, bool) or int(N) != N or N < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if not (eps_abs > 0):
            raise ValueError(f"eps_abs must be positive, got {eps_abs!r}")
        self.problem = problem
        self.solver = solver
        self.horizon = int(N)
        self.shrinking = bool(shrinking)
        self.eps_abs = float(eps_abs)
        self.warm_start = warm_start
        self.max_iter = int(max_iter)
        self.on_failure = on_failure
        self.u_tol = float(u_tol)
        self.dense_backend = dense_backend
        self.solver_options = dict(QPSOLVERS_DEFAULT_OPTIONS.get(solver, {}))
        self.solver_options.update(solver_options or {})

        self._Dx, self._lox, self._hix = _two_sided(problem.X)
        self._Du, self._lou, self._hiu = _two_sided(problem.U)
        # Per-input bounds when U is a coordinate box: projection is a clip, qpsolvers get lb/ub.
        self._u_box = self._box_bounds()
        self._horizons: dict[int, _Horizon] = {}
        self._Gamma = None  # prediction matrices of the longest horizon; shorter ones are blocks

    # ------------------------------------------------------------------ offline data
    def _box_bounds(self):
        """``(lb, ub)`` per input if ``U`` is a box (merged rows are ``+-e_i``, one per input), else None."""
        m = self.problem.m
        D = self._Du
        if D.shape[0] != m or not np.all(np.isfinite(self._lou)):
            return None
        coord = np.argmax(np.abs(D), axis=1)
        if sorted(coord) != list(range(m)) or not np.allclose(np.abs(D), np.eye(m)[coord], rtol=0, atol=1e-12):
            return None
        sign = np.sign(D[np.arange(m), coord])
        lb, ub = np.empty(m), np.empty(m)
        lb[coord] = np.where(sign > 0, self._lou, -self._hiu)
        ub[coord] = np.where(sign > 0, self._hiu, -self._lou)
        return lb, ub

    def _prediction(self, N: int):
        """``Phi`` (nN, n), block lower-triangular Toeplitz ``Gamma`` (nN, mN), ``Qbar Gamma``,
        ``Dx_bar Gamma``, ``Dx_bar Phi`` for horizon ``N``.

        Built once for the longest horizon; a shorter horizon's matrices are its leading blocks.
        """
        p = self.problem
        n, m = p.n, p.m
        if self._Gamma is None or self._Gamma.shape[1] < N * m:
            A, B = p.A, p.B
            Nmax = max(N, self.horizon)
            powers = [np.eye(n)]
            for _ in range(Nmax):
                powers.append(A @ powers[-1])
            Phi = np.vstack(powers[1:])
            Gamma = np.zeros((Nmax * n, Nmax * m))
            for d in range(Nmax):  # block (l, j) = A^(l-j) B, l >= j (block row l is x_{l+1})
                blk = powers[d] @ B
                for j in range(Nmax - d):
                    Gamma[(j + d) * n : (j + d + 1) * n, j * m : (j + 1) * m] = blk
            G3 = Gamma.reshape(Nmax, n, Nmax * m)
            self._Phi, self._Gamma = Phi, Gamma
            self._QG = np.einsum("ij,ljk->lik", p.Q, G3).reshape(Nmax * n, Nmax * m)
            self._DxG = np.einsum("ij,ljk->lik", self._Dx, G3).reshape(-1, Nmax * m)
            self._DxPhi = np.einsum("ij,ljk->lik", self._Dx, Phi.reshape(Nmax, n, n)).reshape(-1, n)
        px = self._Dx.shape[0]
        return (
            self._Phi[: N * n],
            self._Gamma[: N * n, : N * m],
            self._QG[: N * n, : N * m],
            self._DxG[: N * px, : N * m],
            self._DxPhi[: N * px],
        )

    def _get_horizon(self, N: int) -> _Horizon:
        h = self._horizons.get(N)
        if h is None:
            p = self.problem
            h = _Horizon(N, *self._prediction(N), p.R, self._Du, self._lox, self._hix, self._lou, self._hiu)
            self._horizons[N] = h
        return h

    def _configure(self, s) -> None:
        """ProxSuite ``QP.settings``: tolerances and iteration limit (initial guess: per solve)."""
        s.eps_abs = self.eps_abs
        s.eps_rel = 0.0  # absolute criterion only: the relative one scales with ||H U|| ~ 1e5 here
        s.max_iter = self.max_iter
        # ProxSuite's default 1e-4 infeasibility tolerance declared 17 of 90 feasible full-length
        # QPs (random x0 in X) primal infeasible; 1e-6 declared none, and still flags the
        # infeasible ones (or they stop at max_iter).
        s.eps_primal_inf = 1e-6
        s.eps_dual_inf = 1e-6
        s.verbose = False

    def _new_proxsuite_qp(self, h: _Horizon):
        import proxsuite

        dense = proxsuite.proxqp.dense
        backend = getattr(dense.DenseBackend, self.dense_backend)
        qp = dense.QP(h.nv, 0, h.C.shape[0], False, dense.HessianType.Dense, backend)
        self._configure(qp.settings)
        # ProxSuite's Ruiz equilibration depends on H and C only (not on g or the bounds), so
        # init with g = 0 and the bounds at x = 0 serves every later update(g, l, u).
        qp.init(h.H, np.zeros(h.nv), None, None, h.C, h.lo0, h.hi0)
        return qp

    def horizon_at(self, k: int, M: int) -> int:
        """``Nk``: ``min(N, M - k)`` when shrinking, else ``N``."""
        return min(self.horizon, M - k) if self.shrinking else self.horizon

    def prepare(self, M: int) -> float:
        """Build offline every QP a run of ``M`` steps needs; returns the seconds it took.

        Optional: `simulate` builds them lazily on first use (that step's ``solve_time`` then
        includes the ProxSuite ``init``). Memory grows like ``N^2`` per horizon length: about
        200 MB for ``N = M = 150`` with shrinking (150 ProxSuite workspaces); `clear_cache` frees it.
        """
        t0 = time.perf_counter()
        for N in sorted({self.horizon_at(k, M) for k in range(M)}):
            h = self._get_horizon(N)
            if self.solver == "proxsuite":
                if h.solver is None:
                    h.solver = self._new_proxsuite_qp(h)
            else:
                h.one_sided(self.solver in _SPARSE_BACKENDS, self._u_box)
        return time.perf_counter() - t0

    def clear_cache(self) -> None:
        """Drop the per-horizon QP data and ProxSuite objects."""
        self._horizons.clear()

    # ------------------------------------------------------------------ per-step pieces
    def _check_x0(self, x0, name: str = "x0") -> np.ndarray:
        n = self.problem.n
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"{name} contains NaN or inf")
        viol = float(np.max(self.problem.X.F @ x0 - self.problem.X.g))
        if viol > 1e-9:
            raise ValueError(f"{name} = {x0} is outside the state constraint set X (violation {viol:.3g})")
        return x0

    @staticmethod
    def _window(r: np.ndarray, k: int, N: int) -> np.ndarray:
        """``(r_{k+1}, ..., r_{k+N})`` flattened, samples past ``r_M`` held at ``r_M``."""
        M = r.shape[0] - 1
        return r[np.minimum(np.arange(k + 1, k + N + 1), M)].ravel()

    @staticmethod
    def _shift(prev: np.ndarray, N: int, block: int) -> np.ndarray:
        """Drop the first stage of ``prev`` (stages of ``block`` entries), repeat the last, N stages."""
        stages = prev.reshape(-1, block)
        stages = stages[1:] if stages.shape[0] > 1 else stages
        if stages.shape[0] < N:
            stages = np.vstack([stages, np.repeat(stages[-1:], N - stages.shape[0], axis=0)])
        return stages[:N].ravel()

    def _guesses(self, plan, plan_z, plan_N, h: _Horizon):
        """Shifted previous inputs (None at the first step) and multipliers (None unless "shift")."""
        if plan is None:
            return None, None
        guess = self._shift(plan, h.N, self.problem.m)
        if self.warm_start != "shift" or plan_z is None:
            return guess, None
        ns = plan_N * h.px  # state rows come first, stage-major; then the input rows
        z = np.concatenate([self._shift(plan_z[:ns], h.N, h.px), self._shift(plan_z[ns:], h.N, h.pu)])
        return guess, z

    def project_u(self, v) -> np.ndarray:
        """Euclidean projection onto ``U`` (a clip when ``U`` is a box, else a small QP)."""
        v = np.asarray(v, dtype=float)
        if self._u_box is not None:
            return np.clip(v, *self._u_box)
        import proxsuite

        res = proxsuite.proxqp.dense.solve(
            np.eye(v.size), -v, None, None, self._Du, self._lou, self._hiu, eps_abs=1e-12, eps_rel=0.0
        )
        return np.asarray(res.x)

    def _u_violation(self, u: np.ndarray) -> float:
        Du = self._Du @ u
        return float(max(np.max(Du - self._hiu), np.max(self._lou - Du)))

    def _apply(self, k, U, ok, guess):
        """The input to apply: ``(u, saturated, failed)``. Failure: the documented fallback."""
        m = self.problem.m
        if not ok:
            if self.on_failure == "raise":
                raise MPCSolveError(f"MPC QP failed at step k = {k} (solver {self.solver!r})")
            return self.project_u(np.zeros(m) if guess is None else guess[:m]), False, True
        u = U[:m]
        if self._u_violation(u) > self.u_tol:
            return self.project_u(u), True, False
        return u, False, False

    # ------------------------------------------------------------------ the QP solve
    def _solve_proxsuite(self, qp, g, lo, hi, guess, zguess):
        """``update(g, l, u)`` + ``solve`` on a ProxSuite ``QP``; returns ``(U, z, ok)``."""
        import proxsuite

        IG = proxsuite.proxqp.InitialGuess
        qp.update(g=g, l=lo, u=hi)
        if guess is None or self.warm_start == "none":
            qp.settings.initial_guess = IG.EQUALITY_CONSTRAINED_INITIAL_GUESS
            qp.solve()
        else:
            qp.settings.initial_guess = IG.WARM_START
            qp.solve(guess, None, zguess)
        res = qp.results
        ok = res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED and bool(np.all(np.isfinite(res.x)))
        return res.x.copy(), res.z.copy(), ok

    def _solve_qpsolvers(self, h: _Horizon, g, lo, hi):
        """One cold ``qpsolvers.solve_problem``; returns ``(U, None, ok)``."""
        import qpsolvers

        P, G, box = h.one_sided(self.solver in _SPARSE_BACKENDS, self._u_box)
        lb, ub = box if box is not None else (None, None)
        prob = qpsolvers.Problem(P, g, G, h.one_sided_rhs(lo, hi), lb=lb, ub=ub)
        with warnings.catch_warnings():
            # a failed solve is reported through `found` and flagged in `infeasible`
            warnings.simplefilter("ignore")
            try:
                sol = qpsolvers.solve_problem(prob, solver=self.solver, **self.solver_options)
            except qpsolvers.SolverError:  # some backends raise instead of reporting
                return None, None, False
        ok = bool(sol.found) and sol.x is not None and bool(np.all(np.isfinite(sol.x)))
        return (np.asarray(sol.x, dtype=float) if ok else None), None, ok

    def _solve(self, h: _Horizon, g, lo, hi, guess, zguess):
        if self.solver == "proxsuite":
            if h.solver is None:
                h.solver = self._new_proxsuite_qp(h)
            return self._solve_proxsuite(h.solver, g, lo, hi, guess, zguess)
        return self._solve_qpsolvers(h, g, lo, hi)

    def qp_data(self, x, reference, k: int = 0):
        """The condensed QP of step ``k`` at state ``x``: ``(H, g, C, lo, hi)``.

        Minimise ``1/2 U'HU + g'U`` s.t. ``lo <= C U <= hi`` over ``U = (u_k..u_{k+Nk-1})``;
        the cost of eq. (14) is ``2 (1/2 U'HU + g'U) + const``. For tests and inspection.
        """
        r = _check_reference(reference, self.problem.n)
        h = self._get_horizon(self.horizon_at(k, r.shape[0] - 1))
        x = np.asarray(x, dtype=float)
        lo, hi = h.bounds(x)
        return h.H, h.linear_term(x, self._window(r, k, h.N)), h.C, lo, hi

    def solve_qp(self, x, reference, k: int = 0):
        """Solve the QP of step ``k`` at state ``x`` once, cold: ``(U (Nk, m), z, ok)``.

        ``z`` are ProxSuite's multipliers of ``lo <= C U <= hi`` (positive: upper bound active,
        negative: lower), None for qpsolvers backends. For tests and inspection.
        """
        H, g, C, lo, hi = self.qp_data(x, reference, k)
        h = self._get_horizon(H.shape[0] // self.problem.m)
        U, z, ok = self._solve(h, g, lo, hi, None, None)
        return (None if U is None else U.reshape(h.N, self.problem.m)), z, ok

    # ------------------------------------------------------------------ closed loop
    def _check_inputs(self, x0, reference):
        r = _check_reference(reference, self.problem.n)
        return self._check_x0(x0), r

    def simulate(self, x0, reference) -> Trajectory:
        """Closed loop ``x_{k+1} = A x_k + B u_k``, ``k = 0..M-1``, ``M = len(reference) - 1``.

        Returns a `Trajectory` of NumPy arrays: ``x (M+1, n)``, ``u (M, m)``, ``c`` zeros,
        ``saturated[k]`` (the solver's input was outside ``U`` by more than ``u_tol`` and was
        projected), ``infeasible[k]`` (the QP failed: the fallback input was applied),
        ``filtered`` all False, ``solve_time[k]``: seconds in the solver call of step ``k``
        (ProxSuite ``update`` + ``solve``, plus ``init`` on a horizon's first use unless
        `prepare` ran; ``qpsolvers.solve_problem`` for the other backends).
        """
        p = self.problem
        x0, r = self._check_inputs(x0, reference)
        M = r.shape[0] - 1
        xs = np.zeros((M + 1, p.n))
        us = np.zeros((M, p.m))
        sat = np.zeros(M, dtype=bool)
        infeas = np.zeros(M, dtype=bool)
        times = np.zeros(M)
        xs[0] = x0
        plan = plan_z = None
        plan_N = 0
        for k in range(M):
            h = self._get_horizon(self.horizon_at(k, M))
            x = xs[k]
            g = h.linear_term(x, self._window(r, k, h.N))
            lo, hi = h.bounds(x)
            guess, zguess = self._guesses(plan, plan_z, plan_N, h)
            t0 = time.perf_counter()
            U, z, ok = self._solve(h, g, lo, hi, guess, zguess)
            times[k] = time.perf_counter() - t0
            us[k], sat[k], infeas[k] = self._apply(k, U, ok, guess)
            # keep shifting the last good plan through failures (its multipliers go stale)
            plan, plan_z = (U, z) if ok else (guess, None)
            plan_N = h.N
            xs[k + 1] = p.A @ x + p.B @ us[k]
        return Trajectory(
            x=xs, u=us, c=np.zeros(M), saturated=sat, infeasible=infeas,
            filtered=np.zeros(M, dtype=bool), solve_time=times,
        )

    # ------------------------------------------------------------------ many closed loops
    def simulate_batch(self, x0s, references, n_threads: Optional[int] = None, method: str = "threads") -> Trajectory:
        """``B`` closed loops advanced in lock-step, the ``B`` QPs of each step solved in parallel.

        ``x0s (B, n)``; ``references (B, M+1, n)``, or one ``(M+1, n)`` shared by all loops.
        Returns a `Trajectory` whose fields have a leading batch axis ``B``; loop ``b`` is
        ``simulate(x0s[b], references[b])`` (same QPs, same shifted warm starts).

        ProxSuite methods (``n_threads`` defaults to ``os.cpu_count()``, at most ``B``):

        * ``"threads"`` (default): the loops are split over ``n_threads`` Python threads, each
          owning one ProxSuite ``QP`` of the step's horizon (thread 0 the cached one, the others
          built for the call) that runs ``update`` + warm-started ``solve`` for its loops in turn;
          ProxSuite's ``solve`` runs without the GIL, so the threads solve concurrently. The
          bounds and shifted guesses of all loops are formed at once (NumPy).
        * ``"batchqp"``: per step a ``proxsuite.proxqp.dense.BatchQP`` of ``B`` QPs
          (``init_qp_in_place`` + ``init``; the shifted guesses written into ``results.x``/``z``,
          which ``WARM_START`` starts from), solved by ``solve_in_parallel(batch, n_threads)``
          (OpenMP). Kept for comparison, not recommended: ``init_qp_in_place`` takes no
          dense-backend argument, so ProxSuite's ``Automatic`` applies (PrimalLDLT on the paper's
          example, which stalls there, see `MPC`; PrimalDualLDLT below ~3 constraint rows per
          variable, e.g. two inputs); the ``B`` serial ``init`` calls are redone every step
          (``BatchQP.insert`` copies a QP but does not count it in 0.8.0, and a cache of ``B``
          QPs per horizon would cost ``B`` times the single-loop memory).

        Other solvers: the loops run one after the other (`simulate`).
        ``solve_time[b, k]`` is the wall time of step ``k``'s whole parallel solve divided by ``B``.
        """
        p = self.problem
        x0s = np.asarray(x0s, dtype=float)
        if x0s.ndim != 2 or x0s.shape[1] != p.n:
            raise ValueError(f"x0s must have shape (B, {p.n}), got {x0s.shape}")
        Bn = x0s.shape[0]
        refs = np.asarray(references, dtype=float)
        if refs.ndim == 2:
            refs = np.broadcast_to(refs, (Bn,) + refs.shape)
        if refs.ndim != 3 or refs.shape[0] != Bn:
            raise ValueError(
                f"reference batch must have shape ({Bn}, M+1, {p.n}) or (M+1, {p.n}), got {np.shape(references)}"
            )
        refs = np.stack([_check_reference(r, p.n) for r in refs])
        for b in range(Bn):
            self._check_x0(x0s[b], f"x0s[{b}]")
        if self.solver != "proxsuite":
            return _stack([self.simulate(x0s[b], refs[b]) for b in range(Bn)])
        if method not in ("threads", "batchqp"):
            raise ValueError(f"method must be 'threads' or 'batchqp', got {method!r}")
        n_threads = max(1, min(int(n_threads or os.cpu_count() or 1), Bn))
        chunks = [c for c in np.array_split(np.arange(Bn), n_threads) if c.size]
        M = refs.shape[1] - 1
        n, m = p.n, p.m
        xs = np.zeros((Bn, M + 1, n))
        us = np.zeros((Bn, M, m))
        sat = np.zeros((Bn, M), dtype=bool)
        infeas = np.zeros((Bn, M), dtype=bool)
        times = np.zeros((Bn, M))
        xs[:, 0] = x0s
        # The per-loop state of `simulate`, as arrays: the last good plan (shifted through
        # failures), its multipliers, and whether each exists yet.
        plans = plan_zs = None
        has_plan = np.zeros(Bn, dtype=bool)
        has_z = np.zeros(Bn, dtype=bool)
        plan_N = 0
        worker_qps: dict[int, list] = {}
        pool = ThreadPoolExecutor(len(chunks)) if method == "threads" and len(chunks) > 1 else None
        try:
            for k in range(M):
                h = self._get_horizon(self.horizon_at(k, M))
                X = xs[:, k]
                # Linear terms one matrix-vector product per loop: as one (B, nN) x (nN, mN)
                # product, multithreaded OpenBLAS GEMM took 1-15 ms instead of 0.05 on a busy
                # machine. The bounds of all loops at once (small products, no BLAS threads).
                win = np.minimum(np.arange(k + 1, k + h.N + 1), M)
                G = np.stack([h.linear_term(X[b], refs[b, win].ravel()) for b in range(Bn)])
                offset = X @ h.DxPhi.T
                LO = np.tile(h.lo0, (Bn, 1))
                HI = np.tile(h.hi0, (Bn, 1))
                LO[:, : h.n_state_rows] -= offset
                HI[:, : h.n_state_rows] -= offset
                if plans is not None:
                    GU = _shift_stages(plans, h.N, m)
                    if self.warm_start == "shift":
                        ns = plan_N * h.px
                        ZG = np.hstack([_shift_stages(plan_zs[:, :ns], h.N, h.px), _shift_stages(plan_zs[:, ns:], h.N, h.pu)])
                data = []
                for b in range(Bn):
                    guess = GU[b] if has_plan[b] else None
                    zguess = ZG[b] if (guess is not None and has_z[b] and self.warm_start == "shift") else None
                    data.append((G[b], LO[b], HI[b], guess, zguess))
                t0 = time.perf_counter()
                if method == "batchqp":
                    results = self._solve_batchqp(h, data, n_threads)
                else:
                    if h.solver is None:
                        h.solver = self._new_proxsuite_qp(h)
                    if h.N not in worker_qps:  # one horizon at a time: bounded memory
                        worker_qps.clear()
                        worker_qps[h.N] = [h.solver] + [None] * (len(chunks) - 1)
                    qps = worker_qps[h.N]
                    jobs = [(i, [data[b] for b in c]) for i, c in enumerate(chunks)]
                    run = lambda job: self._solve_chunk(h, qps, *job)  # noqa: E731
                    parts = list(pool.map(run, jobs)) if pool is not None else [run(j) for j in jobs]
                    results = [res for part in parts for res in part]
                times[:, k] = (time.perf_counter() - t0) / Bn
                new_plans = np.empty((Bn, h.nv))
                new_zs = np.zeros((Bn, h.C.shape[0]))
                for b in range(Bn):
                    Ub, zb, ok = results[b]
                    guess = data[b][3]
                    us[b, k], sat[b, k], infeas[b, k] = self._apply(k, Ub, ok, guess)
                    if ok:
                        new_plans[b], new_zs[b] = Ub, zb
                    elif guess is not None:
                        new_plans[b] = guess
                    has_z[b] = ok
                    has_plan[b] = ok or guess is not None
                plans, plan_zs, plan_N = new_plans, new_zs, h.N
                xs[:, k + 1] = X @ p.A.T + us[:, k] @ p.B.T
        finally:
            if pool is not None:
                pool.shutdown()
        return Trajectory(
            x=xs, u=us, c=np.zeros((Bn, M)), saturated=sat, infeasible=infeas,
            filtered=np.zeros((Bn, M), dtype=bool), solve_time=times,
        )

    def _solve_chunk(self, h: _Horizon, qps: list, i: int, chunk):
        """Worker ``i``: its QP ``qps[i]`` (built here if missing) solves its loops in turn."""
        if qps[i] is None:
            qps[i] = self._new_proxsuite_qp(h)
        return [self._solve_proxsuite(qps[i], *d) for d in chunk]

    def _solve_batchqp(self, h: _Horizon, data, n_threads):
        import proxsuite

        dense = proxsuite.proxqp.dense
        IG = proxsuite.proxqp.InitialGuess
        solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        batch = dense.BatchQP(len(data))
        for g, lo, hi, guess, zguess in data:
            qp = batch.init_qp_in_place(h.nv, 0, h.C.shape[0])
            self._configure(qp.settings)
            qp.init(h.H, g, None, None, h.C, lo, hi)
            if guess is None or self.warm_start == "none":
                qp.settings.initial_guess = IG.EQUALITY_CONSTRAINED_INITIAL_GUESS
            else:
                # solve_in_parallel calls solve() without arguments; WARM_START starts from
                # results.x / results.z, so the shifted guesses are written there
                qp.settings.initial_guess = IG.WARM_START
                qp.results.x[:] = guess
                qp.results.z[:] = 0.0 if zguess is None else zguess
        dense.solve_in_parallel(batch, n_threads)
        out = []
        for b in range(len(data)):
            res = batch.get(b).results
            ok = res.info.status == solved and bool(np.all(np.isfinite(res.x)))
            out.append((res.x.copy(), res.z.copy(), ok))
        return out

    def __repr__(self) -> str:
        return (
            f"MPC(solver={self.solver!r}, horizon={self.horizon}, shrinking={self.shrinking}, "
            f"eps_abs={self.eps_abs:g}, warm_start={self.warm_start!r})"
        )


def _shift_stages(prev: np.ndarray, N: int, block: int) -> np.ndarray:
    """Row-wise `MPC._shift`: ``(B, Np * block)`` -> ``(B, N * block)``."""
    Bn = prev.shape[0]
    stages = prev.reshape(Bn, -1, block)
    stages = stages[:, 1:] if stages.shape[1] > 1 else stages
    if stages.shape[1] < N:
        stages = np.concatenate([stages, np.repeat(stages[:, -1:], N - stages.shape[1], axis=1)], axis=1)
    return stages[:, :N].reshape(Bn, -1)


def _stack(trajs) -> Trajectory:
    fields = ("x", "u", "c", "saturated", "infeasible", "filtered", "solve_time")
    return Trajectory(**{f: np.stack([getattr(t, f) for t in trajs]) for f in fields})
