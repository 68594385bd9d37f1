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
#: cost is within 1e-6 (relative) of the optimum on the paper's example (the requirement is 0.1%).
#: The QP's Hessian has entries ~1e6 (position error summed over 150 steps of a double
#: integrator), so absolute tolerances are not as tight as they read.
QPSOLVERS_DEFAULT_OPTIONS = {
    # ADMM converges slowly to high accuracy; polishing recovers the exact active set.
    "osqp": dict(eps_abs=1e-7, eps_rel=0.0, polishing=True, max_iter=200_000, raise_error=False),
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

    def __init__(self, N, Phi, Gamma, Q, R, Dx, lox, hix, Du, lou, hiu):
        n, m = Q.shape[0], R.shape[0]
        self.N = N
        self.Phi = Phi
        self.Gamma = Gamma
        QG = np.einsum("ij,ljk->lik", Q, Gamma.reshape(N, n, N * m)).reshape(N * n, N * m)
        self.Wr = QG.T  # Gamma' Qbar (Qbar symmetric)
        self.Wx = self.Wr @ Phi
        H = Gamma.T @ QG + np.kron(np.eye(N), R)
        self.H = 0.5 * (H + H.T)  # exactly symmetric for the solvers' checks
        DxG = np.einsum("ij,ljk->lik", Dx, Gamma.reshape(N, n, N * m)).reshape(-1, N * m)
        self.DxPhi = np.einsum("ij,ljk->lik", Dx, Phi.reshape(N, n, n)).reshape(-1, n)
        self.C = np.vstack([DxG, np.kron(np.eye(N), Du)])
        self.lo0 = np.concatenate([np.tile(lox, N), np.tile(lou, N)])
        self.hi0 = np.concatenate([np.tile(hix, N), np.tile(hiu, N)])
        self.n_state_rows = DxG.shape[0]
        self.px, self.pu = Dx.shape[0], Du.shape[0]
        self.nv = N * m
        self.solver = None  # the ProxSuite QP object, built lazily
        self._G = None  # one-sided form for qpsolvers, built lazily

    def linear_term(self, x, rbar):
        return self.Wx @ x - self.Wr @ rbar

    def bounds(self, x):
        shift = np.zeros_like(self.lo0)
        shift[: self.n_state_rows] = self.DxPhi @ x
        return self.lo0 - shift, self.hi0 - shift

    def one_sided(self, sparse: bool):
        """``G U <= h`` rows for qpsolvers: ``C U <= hi`` and ``-C U <= -lo`` where finite."""
        if self._G is None:
            fin_hi = np.isfinite(self.hi0)
            fin_lo = np.isfinite(self.lo0)
            self._rows = (fin_hi, fin_lo)
            self._G = np.vstack([self.C[fin_hi], -self.C[fin_lo]])
            self._G_csc = None
        if sparse:
            if self._G_csc is None:
                import scipy.sparse as sp

                self._G_csc = sp.csc_matrix(self._G)
                self._H_csc = sp.csc_matrix(self.H)
            return self._H_csc, self._G_csc
        return self.H, self._G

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
        eps_abs: ProxSuite absolute tolerance (``eps_rel = 0``). The default ``1e-9`` keeps the
            closed-loop cost equal to the optimum to ~1e-12 relative at no measurable cost over
            ``1e-8`` with ``PrimalDualLDLT`` (see results/bench_mpc.md).
        warm_start: ProxSuite initial guess. ``"shift"`` (default): the previous solution shifted by
            one step, ``(u_1..u_{N-1}, u_{N-1})``, and its inequality multipliers shifted the same
            way (``InitialGuess.WARM_START``). ``"shift_primal"``: the shifted inputs only.
            ``"none"``: ProxSuite's cold ``EQUALITY_CONSTRAINED_INITIAL_GUESS``.
            ``WARM_START_WITH_PREVIOUS_RESULT`` is deliberately not offered: it reuses the previous
            step's solver state unshifted and was measured ~20x slower and less accurate here.
        max_iter: ProxSuite iteration limit (a step that hits it is a failure).
        on_failure: ``"fallback"`` (default): a failed QP sets ``infeasible[k]`` and applies the
            first input of the shifted previous solution (zero at the first step; ``0 in U``),
            projected onto ``U``. ``"raise"``: raise `MPCSolveError`.
        solver_options: extra keyword arguments for ``qpsolvers.solve_problem`` (merged over
            `QPSOLVERS_DEFAULT_OPTIONS`); ignored for ``"proxsuite"``.
        u_tol: an input returned outside ``U`` by more than this is projected onto ``U`` and the
            step is flagged ``saturated``.
    """

    def __init__(
        self,
        problem: TrackingProblem,
        solver: str = "proxsuite",
        horizon: Optional[int] = None,
        shrinking: bool = True,
        eps_abs: float = 1e-9,
        warm_start: str = "shift",
        max_iter: int = 10_000,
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
        N = problem.horizon if horizon is None else horizon
        if int(N) != N or N < 1:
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
        # U is a coordinate box (after merging): projecting onto U is a clip.
        self._u_is_box = (
            self._Du.shape[0] == problem.m
            and np.allclose(np.abs(self._Du), np.eye(problem.m)[np.argmax(np.abs(self._Du), axis=1)])
            and sorted(np.argmax(np.abs(self._Du), axis=1)) == list(range(problem.m))
            and np.all(np.isfinite(self._lou))
        )
        self._horizons: dict[int, _Horizon] = {}
        self._Phi = None  # prediction matrices for the longest horizon; shorter ones are prefixes
        self._Gamma = None

    # ------------------------------------------------------------------ offline data
    def _prediction(self, N: int):
        """``Phi`` (nN, n) and the block lower-triangular Toeplitz ``Gamma`` (nN, mN).

        Built once for the longest horizon; a shorter horizon's matrices are its leading blocks.
        """
        if self._Gamma is None or self._Gamma.shape[1] < N * self.problem.m:
            A, B = self.problem.A, self.problem.B
            n, m = B.shape
            Nmax = max(N, self.horizon)
            powers = [np.eye(n)]
            for _ in range(Nmax):
                powers.append(A @ powers[-1])
            Phi = np.vstack(powers[1:])
            Gamma = np.zeros((Nmax * n, Nmax * m))
            for d in range(Nmax):  # block (l, j) = A^(l-j) B for l >= j (rows l = 1..N)
                blk = powers[d] @ B
                for j in range(Nmax - d):
                    Gamma[(j + d) * n : (j + d + 1) * n, j * m : (j + 1) * m] = blk
            self._Phi, self._Gamma = Phi, Gamma
        n, m = self.problem.n, self.problem.m
        return self._Phi[: N * n], self._Gamma[: N * n, : N * m]

    def _get_horizon(self, N: int) -> _Horizon:
        h = self._horizons.get(N)
        if h is None:
            Phi, Gamma = self._prediction(N)
            p = self.problem
            h = _Horizon(N, Phi, Gamma, p.Q, p.R, self._Dx, self._lox, self._hix, self._Du, self._lou, self._hiu)
            self._horizons[N] = h
        return h

    def _new_proxsuite_qp(self, h: _Horizon):
        import proxsuite

        dense = proxsuite.proxqp.dense
        # PrimalDualLDLT explicitly: ``Automatic`` picks PrimalLDLT here (more constraints than
        # variables), which needed 66-5388 iterations (run-to-run varying) where PrimalDualLDLT
        # needs ~10 on the full-length QP.
        qp = dense.QP(h.nv, 0, h.C.shape[0], False, dense.HessianType.Dense, getattr(dense.DenseBackend, self.dense_backend))
        self._configure(qp.settings)
        # The Ruiz equilibration depends on H and C only (not g, not the bounds), so the
        # bounds at x = 0 are as good as any for init.
        qp.init(h.H, np.zeros(h.nv), None, None, h.C, h.lo0, h.hi0)
        return qp

    def horizon_at(self, k: int, M: int) -> int:
        """``Nk``: ``min(N, M - k)`` when shrinking, else ``N``."""
        return min(self.horizon, M - k) if self.shrinking else self.horizon

    def prepare(self, M: int) -> float:
        """Build (offline) every QP a run of ``M`` steps needs; returns the seconds it took.

        Optional: `simulate` builds them lazily on first use (and that first step's
        ``solve_time`` then includes the solver set-up).
        """
        t0 = time.perf_counter()
        for N in sorted({self.horizon_at(k, M) for k in range(M)}):
            h = self._get_horizon(N)
            if self.solver == "proxsuite" and h.solver is None:
                h.solver = self._new_proxsuite_qp(h)
            elif self.solver != "proxsuite":
                h.one_sided(self.solver in _SPARSE_BACKENDS)
        return time.perf_counter() - t0

    def clear_cache(self) -> None:
        """Drop the per-horizon QP data and solver objects (memory grows ~N^2 per horizon)."""
        self._horizons.clear()

    # ------------------------------------------------------------------ per-step pieces
    def _check_x0(self, x0) -> np.ndarray:
        n = self.problem.n
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (n,):
            raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError("x0 contains NaN or inf")
        viol = float(np.max(self.problem.X.F @ x0 - self.problem.X.g))
        if viol > 1e-9:
            raise ValueError(f"x0 = {x0} is outside the state constraint set X (violation {viol:.3g})")
        return x0

    def _window(self, r: np.ndarray, k: int, N: int) -> np.ndarray:
        """``(r_{k+1}, ..., r_{k+N})`` flattened, samples past ``r_M`` held at ``r_M``."""
        M = r.shape[0] - 1
        idx = np.minimum(np.arange(k + 1, k + N + 1), M)
        return r[idx].ravel()

    def _shift(self, prev: Optional[np.ndarray], N: int, block: int) -> np.ndarray:
        """Drop the first stage of ``prev`` (stages of size ``block``), repeat the last, to N stages."""
        if prev is None or prev.size == 0:
            return np.zeros(N * block)
        stages = prev.reshape(-1, block)[1:]
        if stages.shape[0] == 0:
            stages = prev.reshape(-1, block)[-1:]
        if stages.shape[0] < N:
            stages = np.vstack([stages, np.repeat(stages[-1:], N - stages.shape[0], axis=0)])
        return stages[:N].ravel()

    def _shift_duals(self, prev_z: Optional[np.ndarray], prev_N: int, h: _Horizon) -> Optional[np.ndarray]:
        if prev_z is None:
            return None
        ns = prev_N * h.px
        zx = self._shift(prev_z[:ns], h.N, h.px)
        zu = self._shift(prev_z[ns:], h.N, h.pu)
        return np.concatenate([zx, zu])

    def project_u(self, v: np.ndarray) -> np.ndarray:
        """Euclidean projection onto ``U`` (a clip when ``U`` is a box, else a small QP)."""
        if self._u_is_box:
            coord = np.argmax(np.abs(self._Du), axis=1)
            sign = self._Du[np.arange(len(coord)), coord]
            lo = np.where(sign > 0, self._lou, -self._hiu) / np.abs(sign)
            hi = np.where(sign > 0, self._hiu, -self._lou) / np.abs(sign)
            out = v.copy()
            out[coord] = np.clip(v[coord], lo, hi)
            return out
        import proxsuite

        m = v.size
        res = proxsuite.proxqp.dense.solve(
            np.eye(m), -v, None, None, self._Du, self._lou, self._hiu, eps_abs=1e-12, eps_rel=0.0
        )
        return np.asarray(res.x)

    def _u_violation(self, u: np.ndarray) -> float:
        Du = self._Du @ u
        return float(max(np.max(Du - self._hiu), np.max(self._lou - Du)))

    # ------------------------------------------------------------------ the QP solve
    def _solve_proxsuite(self, h: _Horizon, g, lo, hi, guess, zguess):
        """Returns ``(U, z, ok)``; timed by the caller."""
        import proxsuite

        qp = h.solver
        qp.update(g=g, l=lo, u=hi)
        if self.warm_start == "none":
            qp.solve()
        else:
            qp.solve(guess, None, zguess if self.warm_start == "shift" else None)
        ok = qp.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        return qp.results.x.copy(), qp.results.z.copy(), ok

    def _solve_qpsolvers(self, h: _Horizon, g, lo, hi):
        import qpsolvers

        P, G = h.one_sided(self.solver in _SPARSE_BACKENDS)
        prob = qpsolvers.Problem(P, g, G, h.one_sided_rhs(lo, hi))
        with warnings.catch_warnings():
            # a failed solve is reported through `found` and flagged in `infeasible`
            warnings.simplefilter("ignore")
            sol = qpsolvers.solve_problem(prob, solver=self.solver, **self.solver_options)
        ok = bool(sol.found) and sol.x is not None
        return (np.asarray(sol.x, dtype=float) if ok else None), None, ok

    def solve_qp(self, x, reference, k: int = 0):
        """The QP of step ``k`` from state ``x``, solved once (no warm start): ``(U, ok)``.

        ``reference`` is ``(M+1, n)``; ``U`` is ``(Nk, m)``. For tests and inspection.
        """
        r = _check_reference(reference, self.problem.n)
        M = r.shape[0] - 1
        h = self._get_horizon(self.horizon_at(k, M))
        x = np.asarray(x, dtype=float)
        g = h.linear_term(x, self._window(r, k, h.N))
        lo, hi = h.bounds(x)
        if self.solver == "proxsuite":
            if h.solver is None:
                h.solver = self._new_proxsuite_qp(h)
            U, _, ok = self._solve_proxsuite(h, g, lo, hi, np.zeros(h.nv), None)
        else:
            U, _, ok = self._solve_qpsolvers(h, g, lo, hi)
        return (None if U is None else U.reshape(h.N, self.problem.m)), ok

    # ------------------------------------------------------------------ closed loop
    def simulate(self, x0, reference) -> Trajectory:
        """Closed loop ``x_{k+1} = A x_k + B u_k`` for ``M = len(reference) - 1`` steps.

        Returns a `Trajectory` of NumPy arrays: ``x (M+1, n)``, ``u (M, m)``, ``c`` zeros,
        ``saturated[k]`` (the solver's input was outside ``U`` by more than ``u_tol`` and was
        projected), ``infeasible[k]`` (the QP failed; the fallback input was applied),
        ``filtered`` all False, ``solve_time[k]`` seconds spent in the solver call of step ``k``
        (``update`` + ``solve`` for ProxSuite, ``solve_problem`` for qpsolvers; the first use of
        a horizon length also includes its ``init`` unless `prepare` was called).
        """
        p = self.problem
        r = _check_reference(reference, p.n)
        x0 = self._check_x0(x0)
        M = r.shape[0] - 1
        n, m = p.n, p.m
        xs = np.zeros((M + 1, n))
        us = np.zeros((M, m))
        sat = np.zeros(M, dtype=bool)
        infeas = np.zeros(M, dtype=bool)
        times = np.zeros(M)
        xs[0] = x0
        plan, plan_z, plan_N = None, None, 0
        for k in range(M):
            h = self._get_horizon(self.horizon_at(k, M))
            x = xs[k]
            g = h.linear_term(x, self._window(r, k, h.N))
            lo, hi = h.bounds(x)
            guess = self._shift(plan, h.N, m)
            if self.solver == "proxsuite":
                zguess = self._shift_duals(plan_z, plan_N, h) if self.warm_start == "shift" else None
                if h.solver is None:
                    t0 = time.perf_counter()
                    h.solver = self._new_proxsuite_qp(h)
                    t_init = time.perf_counter() - t0
                else:
                    t_init = 0.0
                t0 = time.perf_counter()
                U, z, ok = self._solve_proxsuite(h, g, lo, hi, guess, zguess)
                times[k] = time.perf_counter() - t0 + t_init
            else:
                t0 = time.perf_counter()
                U, z, ok = self._solve_qpsolvers(h, g, lo, hi)
                times[k] = time.perf_counter() - t0
            ok = ok and U is not None and bool(np.all(np.isfinite(U)))
            u, sat[k], infeas[k] = self._apply(k, U, ok, guess)
            if ok:
                plan, plan_z, plan_N = U, z, h.N
            else:  # keep shifting the last good plan; its duals no longer match
                plan, plan_z, plan_N = guess, None, h.N
            us[k] = u
            xs[k + 1] = p.A @ x + p.B @ u
        return Trajectory(
            x=xs, u=us, c=np.zeros(M), saturated=sat, infeasible=infeas, filtered=np.zeros(M, dtype=bool),
            solve_time=times,
        )

    def _apply(self, k, U, ok, guess):
        """First input of the solution, or the documented fallback; returns ``(u, saturated, failed)``."""
        m = self.problem.m
        if not ok:
            if self.on_failure == "raise":
                raise MPCSolveError(f"MPC QP failed at step k = {k} (solver {self.solver!r})")
            return self.project_u(guess[:m]), False, True
        u = U[:m]
        if self._u_violation(u) > self.u_tol:
            return self.project_u(u), True, False
        return u, False, False

    # ------------------------------------------------------------------ many closed loops
    def simulate_batch(self, x0s, references, n_threads: Optional[int] = None, method: str = "threads") -> Trajectory:
        """``B`` closed loops advanced in lock-step, the ``B`` QPs of each step solved in parallel.

        ``x0s (B, n)``; ``references (B, M+1, n)`` or one ``(M+1, n)`` shared by all loops.
        Returns a `Trajectory` whose fields have a leading batch axis ``B``; loop ``b`` equals
        ``simulate(x0s[b], references[b])`` (same QPs, same shifted warm starts).

        ProxSuite methods (``n_threads`` defaults to ``os.cpu_count()``):

        * ``"threads"`` (default): the loops are split over ``n_threads`` Python threads, each
          owning one ProxSuite ``QP`` object of the step's horizon (thread 0 the cached one, the
          others built for the step) and running ``update`` + warm-started ``solve`` for its loops;
          ProxSuite's ``solve`` runs without the GIL, so the threads solve concurrently.
        * ``"batchqp"``: per step one ``proxsuite.proxqp.dense.BatchQP`` of ``B`` QPs built with
          ``init_qp_in_place`` + ``init`` (the shifted guesses written into ``results.x``/``z``,
          which ``WARM_START`` starts from) and ``solve_in_parallel(batch, n_threads)`` (OpenMP).
          Not the default: ``init_qp_in_place`` takes no dense-backend argument, so ProxSuite's
          ``Automatic`` choice applies (PrimalLDLT for these sizes, see `MPC`), the batch is
          rebuilt every step (``BatchQP.insert`` copies but does not count the QP in 0.8.0, and a
          cache of ``B`` QPs per horizon length would cost ``B`` times the single-loop memory),
          and the ``B`` serial ``init`` calls dominate (results/bench_mpc.md).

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
            self._check_x0(x0s[b])
        if self.solver != "proxsuite":
            return _stack([self.simulate(x0s[b], refs[b]) for b in range(Bn)])
        if method not in ("threads", "batchqp"):
            raise ValueError(f"method must be 'threads' or 'batchqp', got {method!r}")
        import proxsuite

        solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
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
        plans = [None] * Bn
        plan_zs = [None] * Bn
        plan_N = 0
        pool = ThreadPoolExecutor(len(chunks)) if method == "threads" and len(chunks) > 1 else None
        try:
            for k in range(M):
                h = self._get_horizon(self.horizon_at(k, M))
                data = []
                for b in range(Bn):
                    x = xs[b, k]
                    g = h.linear_term(x, self._window(refs[b], k, h.N))
                    lo, hi = h.bounds(x)
                    guess = self._shift(plans[b], h.N, m)
                    zguess = self._shift_duals(plan_zs[b], plan_N, h) if self.warm_start == "shift" else None
                    data.append((g, lo, hi, guess, zguess))
                t0 = time.perf_counter()
                if method == "batchqp":
                    results = self._solve_batchqp(h, data, n_threads)
                else:
                    if h.solver is None:
                        h.solver = self._new_proxsuite_qp(h)
                    jobs = [(h.solver if i == 0 else None, [data[b] for b in c]) for i, c in enumerate(chunks)]
                    if pool is None:
                        parts = [self._solve_chunk(h, *job) for job in jobs]
                    else:
                        parts = list(pool.map(lambda job: self._solve_chunk(h, *job), jobs))
                    results = [res for part in parts for res in part]
                dt = (time.perf_counter() - t0) / Bn
                for b in range(Bn):
                    Ub, zb, ok = results[b]
                    ok = ok and bool(np.all(np.isfinite(Ub)))
                    guess = data[b][3]
                    u, sat[b, k], infeas[b, k] = self._apply(k, Ub, ok, guess)
                    plans[b], plan_zs[b] = (Ub, zb) if ok else (guess, None)
                    us[b, k] = u
                    xs[b, k + 1] = p.A @ xs[b, k] + p.B @ u
                    times[b, k] = dt
                plan_N = h.N
        finally:
            if pool is not None:
                pool.shutdown()
        return Trajectory(
            x=xs, u=us, c=np.zeros((Bn, M)), saturated=sat, infeasible=infeas,
            filtered=np.zeros((Bn, M), dtype=bool), solve_time=times,
        )

    def _solve_chunk(self, h: _Horizon, qp, chunk):
        """One worker: its own QP object (passed or built here), the loops solved in turn."""
        if qp is None:
            qp = self._new_proxsuite_qp(h)
        holder = _Horizon.__new__(_Horizon)  # a view of h with this worker's solver
        holder.__dict__.update(h.__dict__)
        holder.solver = qp
        return [self._solve_proxsuite(holder, g, lo, hi, guess, zguess) for g, lo, hi, guess, zguess in chunk]

    def _solve_batchqp(self, h: _Horizon, data, n_threads):
        import proxsuite

        dense = proxsuite.proxqp.dense
        solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        batch = dense.BatchQP(len(data))
        for g, lo, hi, guess, zguess in data:
            qp = batch.init_qp_in_place(h.nv, 0, h.C.shape[0])
            self._configure(qp.settings)
            qp.init(h.H, g, None, None, h.C, lo, hi)
            if self.warm_start != "none":
                # solve_in_parallel calls solve() without arguments; with WARM_START it starts
                # from results.x / results.z, so the shifted guesses are written there.
                qp.results.x[:] = guess
                qp.results.z[:] = zguess if (self.warm_start == "shift" and zguess is not None) else 0.0
        dense.solve_in_parallel(batch, n_threads)
        out = []
        for b in range(len(data)):
            res = batch.get(b).results
            out.append((res.x.copy(), res.z.copy(), res.info.status == solved))
        return out

    def _configure(self, s):
        """ProxSuite settings (on a ``QP.settings``): tolerances, iteration limit, initial guess."""
        import proxsuite

        s.eps_abs = self.eps_abs
        s.eps_rel = 0.0  # absolute criterion only: the relative one scales with ||H x|| ~ 1e6 here
        s.max_iter = self.max_iter
        s.verbose = False
        s.initial_guess = (
            proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
            if self.warm_start == "none"
            else proxsuite.proxqp.InitialGuess.WARM_START
        )

    def __repr__(self) -> str:
        return (
            f"MPC(solver={self.solver!r}, horizon={self.horizon}, shrinking={self.shrinking}, "
            f"eps_abs={self.eps_abs:g}, warm_start={self.warm_start!r})"
        )


def _stack(trajs) -> Trajectory:
    return Trajectory(
        x=np.stack([t.x for t in trajs]),
        u=np.stack([t.u for t in trajs]),
        c=np.stack([t.c for t in trajs]),
        saturated=np.stack([t.saturated for t in trajs]),
        infeasible=np.stack([t.infeasible for t in trajs]),
        filtered=np.stack([t.filtered for t in trajs]),
        solve_time=np.stack([t.solve_time for t in trajs]),
    )
