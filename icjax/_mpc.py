"""Trajectory-tracking MPC, eq. (14) of the paper: a host controller over the condensed QP.

The QP data of each horizon length are fixed (`CondensedQP`); a step forms the linear term and
the bounds from ``x_k`` and the reference window, warm-starts from the shifted previous
solution, and asks a backend adapter (`ProxSuiteBackend`, `QpsolversBackend`) for a
`QPSolution`. One batched loop advances ``B`` closed loops in lock-step, their QPs solved in
parallel threads; ``simulate`` is a batch of one.

With ``shrinking=True`` the horizon is ``N_k = min(N, M - k)``, so with ``N >= M`` the closed
loop reproduces the optimum of the finite-horizon problem (1) over the whole run (Bellman).
With ``shrinking=False`` it is always ``N`` and reference samples past ``r_M`` are held at ``r_M``.

Under disturbances ``x_{k+1} = A x_k + B u_k + w_k``, ``w_k in W``, the MPC measures the real
state at every step (so its shifted warm start is no longer the optimum). ``tighten=True``
makes it robust (Chisci, Rossiter and Zappa 2001): with ``K`` the LQR gain of ``(Q, R)`` and
``Ac = A + B K``, the predicted states at step ``l`` must lie in ``X`` tightened by
``sum_{s<l} Ac^s W`` and the predicted inputs in ``U`` tightened by ``sum_{s<l} K Ac^s W``
(support functions, row by row). Recursive feasibility with the shrinking horizon: if the QP
of step ``k`` is feasible with plan ``u_{l|k}``, then ``u_{l|k+1} = u_{l+1|k} + K Ac^l w_k``
is feasible at ``k + 1`` for any ``w_k in W``, because its states are
``x_{l+1|k} + Ac^l w_k`` and ``X - sum_{s<l+1} Ac^s W + Ac^l W subset X - sum_{s<l} Ac^s W``
(likewise for the inputs); the horizon shrinks, so no terminal set is needed. The applied
input is in ``U`` and ``x_{k+1} = x_{1|k} + w_k in (X - W) + W subset X``: the closed loop
satisfies ``X`` and ``U`` for every disturbance sequence in ``W`` once the first QP is feasible.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Optional

import numpy as np

from ._controllers import HostController
from ._problem import TrackingProblem
from ._lqr import design_gain
from ._problem import disturbance_vertices
from ._qp import CondensedQP, Prediction, box_bounds, tightening, two_sided
from ._qp_backends import QPSOLVERS_BACKENDS, QPSOLVERS_DEFAULT_OPTIONS, ProxSuiteBackend, QpsolversBackend
from ._trajectory import Status, Trajectory

__all__ = ["MPC", "MPCSolveError"]

_WARM_STARTS = ("shift", "shift_primal", "none")


class MPCSolveError(RuntimeError):
    """The MPC QP failed at some step and ``on_failure="raise"`` was requested."""


def shift(prev: np.ndarray, N: int, block: int) -> np.ndarray:
    """The warm start: drop the first stage of each row of ``prev (B, Np * block)`` (stages of
    ``block`` entries), repeat the last, keep ``N`` stages: ``(B, N * block)``."""
    stages = prev.reshape(prev.shape[0], -1, block)
    stages = stages[:, 1:] if stages.shape[1] > 1 else stages
    if stages.shape[1] < N:
        stages = np.concatenate([stages, np.repeat(stages[:, -1:], N - stages.shape[1], axis=1)], axis=1)
    return stages[:, :N].reshape(prev.shape[0], -1)


class MPC(HostController):
    """Trajectory-tracking MPC of eq. (14), condensed dense QP, solved every step.

    Parameters
    ----------
    problem
        the `TrackingProblem` (plant, ``X``, ``U``, ``Q``, ``R``, ``horizon``).
    solver
        ``"proxsuite"`` (ProxSuite dense API, default) or a `qpsolvers` backend name
        (``MPC.SOLVERS``), called cold each step.
    horizon
        ``N``; defaults to ``problem.horizon``.
    shrinking
        ``N_k = min(N, M - k)`` (default); else ``N_k = N`` with the reference held at ``r_M``.
    eps_abs
        ProxSuite absolute tolerance, with ``eps_rel = 0``. ``1e-9`` (default) gives the
        closed-loop optimum to ~1e-15 relative on the paper's runs at the same speed as
        ``1e-8``; ``1e-10`` is below what double precision reaches on this ill-conditioned
        QP (``H`` has entries up to ~1e5, condition number ~3e6): it hits ``max_iter``.
    warm_start
        ProxSuite initial guess. ``"shift"`` (default, fastest): the previous solution
        shifted by one step, ``(u_1..u_{N-1}, u_{N-1})``, and its inequality multipliers shifted
        the same way. With a shrinking horizon the shifted pair is the exact optimum of the
        next nominal QP (Bellman), so ProxSuite stops at its initial KKT check; with a fixed
        horizon it is a close guess. ``"shift_primal"``: the shifted inputs only (ProxSuite
        then starts from an empty active set). ``"none"``: a cold start every step. The first
        step always starts cold. ``WARM_START_WITH_PREVIOUS_RESULT`` is deliberately not
        offered: it restarts from the unshifted previous iterate, ~20x slower here.
    max_iter
        ProxSuite iteration limit; a step that reaches it counts as failed. Feasible
        QPs of the paper's example need at most ~17 outer iterations from a cold start; 100
        bounds the time an infeasible QP (not always detected as such) can take to ~0.5 s
        at ``N = 150`` (ProxSuite's default 10000 took over a minute).
    on_failure
        ``"fallback"`` (default): a failed QP sets `Status.QP_FAILED` and applies the
        first input of the shifted previous solution (zero at the first step; ``0 in U``),
        projected onto ``U``; later steps keep shifting that plan until a QP succeeds.
        ``"raise"``: raise `MPCSolveError`.
    solver_options
        keyword arguments for ``qpsolvers.solve_problem`` merged over
        ``QPSOLVERS_DEFAULT_OPTIONS``; ignored for ``"proxsuite"``.
    u_tol
        a solver input outside ``U`` by more than this is projected onto ``U`` and the step
        is flagged `Status.SATURATED`.
    dense_backend
        ProxSuite dense factorisation, ``"PrimalDualLDLT"`` (default) or
        ``"PrimalLDLT"``/``"Automatic"``. Chosen explicitly because ``Automatic`` picks
        PrimalLDLT for this shape (3 constraint rows per variable), which needed 55-5388
        iterations, varying run to run, where PrimalDualLDLT needs 4-30.
    """

    #: the accepted ``solver=`` names: ProxSuite's own API, then the `qpsolvers` backends
    SOLVERS = ("proxsuite",) + QPSOLVERS_BACKENDS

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
        tighten: bool = False,
    ):
        if not isinstance(problem, TrackingProblem):
            raise ValueError(f"problem must be an icjax.TrackingProblem, got {type(problem).__name__}")
        if solver not in self.SOLVERS:
            raise ValueError(f"solver must be one of {self.SOLVERS}, got {solver!r}")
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
        self.problem, self.solver, self.horizon, self.shrinking = problem, solver, int(N), bool(shrinking)
        self.warm_start, self.on_failure, self.u_tol = warm_start, on_failure, float(u_tol)
        self._x_rows, self._u_rows = two_sided(problem.X), two_sided(problem.U)
        # Per-input bounds when U is a coordinate box: projection is a clip, qpsolvers get lb/ub.
        self._u_box = box_bounds(*self._u_rows)
        if solver == "proxsuite":
            self.backend = ProxSuiteBackend(float(eps_abs), int(max_iter), dense_backend)
        else:
            options = {**QPSOLVERS_DEFAULT_OPTIONS.get(solver, {}), **(solver_options or {})}
            self.backend = QpsolversBackend(solver, options, self._u_box)
        self._qps: dict[int, CondensedQP] = {}
        self._pred: Optional[Prediction] = None
        self.tighten, self._tight = bool(tighten), None
        if tighten:
            if problem.W is None:
                raise ValueError("tighten=True needs a disturbance set: problem.W is None")
            if not shrinking:
                raise ValueError("tighten=True needs shrinking=True (recursive feasibility without a terminal set)")
            K = design_gain(problem.A, problem.B, problem.Q, problem.R)
            Ac, WV = problem.A + problem.B @ K, disturbance_vertices(problem.W)
            (Dx, lox, hix), (Du, lou, hiu) = self._x_rows, self._u_rows
            self._tight = (tightening(-Dx, Ac, WV, self.horizon), tightening(Dx, Ac, WV, self.horizon),
                           tightening(-Du @ K, Ac, WV, self.horizon), tightening(Du @ K, Ac, WV, self.horizon))
            gap = min(np.min((hix - lox) - self._tight[0] - self._tight[1]), np.min((hiu - lou) - self._tight[2] - self._tight[3]))
            if gap <= 0:
                raise ValueError(f"tighten=True: W is too large, the tightened constraints are empty (by {-gap:.3g})")

    # ------------------------------------------------------------------ offline data
    def horizon_at(self, k: int, M: int) -> int:
        """``N_k``: ``min(N, M - k)`` when shrinking, else ``N``."""
        return min(self.horizon, M - k) if self.shrinking else self.horizon

    def _qp(self, N: int) -> CondensedQP:
        qp = self._qps.get(N)
        if qp is None:
            p = self.problem
            if self._pred is None or self._pred.N < N:
                self._pred = Prediction(p.A, p.B, p.Q, self._x_rows[0], max(N, self.horizon))
            qp = self._qps[N] = CondensedQP(self._pred, N, p.R, self._x_rows, self._u_rows, self._tight)
        return qp

    def _workspace(self, qp: CondensedQP, thread: int = 0):
        key = (self.backend.name, thread if self.backend.parallel else 0)
        if key not in qp.cache:
            qp.cache[key] = self.backend.workspace(qp)
        return qp.cache[key]

    def prepare(self, M: int) -> float:
        """Build offline every QP (and solver workspace) a run of ``M`` steps needs; returns the
        seconds it took. Optional: a run builds them lazily (that step's ``solve_time`` then
        includes ProxSuite's ``init``). About 200 MB for ``N = M = 150`` with shrinking (150
        ProxSuite workspaces); `clear_cache` frees it."""
        t0 = time.perf_counter()
        for N in sorted({self.horizon_at(k, M) for k in range(M)}):
            self._workspace(self._qp(N))
        return time.perf_counter() - t0

    def clear_cache(self) -> None:
        """Drop the per-horizon QP data and solver workspaces."""
        self._qps.clear()

    # ------------------------------------------------------------------ inspection
    def _window(self, r: np.ndarray, k: int, N: int) -> np.ndarray:
        """``(r_{k+1}, ..., r_{k+N})`` flattened, samples past ``r_M`` held at ``r_M``."""
        return r[np.minimum(np.arange(k + 1, k + N + 1), r.shape[0] - 1)].ravel()

    def qp_data(self, x, reference, k: int = 0):
        """The condensed QP of step ``k`` at state ``x``: ``(H, g, C, lo, hi)``.

        Minimise ``1/2 U'HU + g'U`` s.t. ``lo <= C U <= hi`` over ``U = (u_k..u_{k+N_k-1})``;
        the cost of eq. (14) is ``2 (1/2 U'HU + g'U) + const``. For tests and inspection.
        """
        r = self._check_reference(reference)
        qp = self._qp(self.horizon_at(k, r.shape[0] - 1))
        x = np.asarray(x, dtype=float)[None]
        lo, hi = qp.bounds(x)
        return qp.H, qp.linear_terms(x, self._window(r, k, qp.N)[None])[0], qp.C, lo[0], hi[0]

    def solve_qp(self, x, reference, k: int = 0):
        """Solve the QP of step ``k`` at state ``x`` once, cold: ``(U (N_k, m), z, ok)``."""
        H, g, C, lo, hi = self.qp_data(x, reference, k)
        qp = self._qp(H.shape[0] // self.problem.m)
        sol = self.backend.solve(self._workspace(qp), qp, g, lo, hi)
        U = None if sol.primal is None else sol.primal.reshape(qp.N, self.problem.m)
        return U, sol.dual, sol.ok

    def project_u(self, v) -> np.ndarray:
        """Euclidean projection onto ``U`` (a clip when ``U`` is a box, else a small QP)."""
        v = np.asarray(v, dtype=float)
        if self._u_box is not None:
            return np.clip(v, *self._u_box)
        import proxsuite

        D, lo, hi = self._u_rows
        return np.asarray(proxsuite.proxqp.dense.solve(np.eye(v.size), -v, None, None, D, lo, hi, eps_abs=1e-12, eps_rel=0.0).x)

    # ------------------------------------------------------------------ closed loops
    def _check_reference(self, reference) -> np.ndarray:
        n = self.problem.n
        r = np.asarray(reference, dtype=float)
        if r.ndim != 2 or r.shape[1] != n or r.shape[0] < 2:
            raise ValueError(f"reference must have shape (M+1, {n}) with M >= 1, got {np.shape(reference)}")
        if not np.all(np.isfinite(r)):
            raise ValueError("reference contains NaN or inf")
        return r

    def _check_x0(self, x0, name: str) -> np.ndarray:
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

    def simulate(self, x0, reference, w=None) -> Trajectory:
        """Closed loop ``x_{k+1} = A x_k + B u_k``, ``k = 0..M-1``: a batch of one.

        Returns a `Trajectory` of NumPy arrays with ``c`` zeros and ``solve_time[k]`` the
        seconds of step ``k``'s solver call (ProxSuite ``update`` + ``solve``, plus ``init`` on a
        horizon's first use unless `prepare` ran; ``qpsolvers.solve_problem`` otherwise).
        """
        x0 = self._check_x0(x0, "x0")
        r = self._check_reference(reference)
        w = None if w is None else self._check_w(w, r.shape[0] - 1)[None]
        batch = self._run(x0[None], r[None], n_threads=1, w=w)
        return Trajectory(**{f: getattr(batch, f)[0] for f in ("x", "u", "c", "status", "solve_time")})

    def simulate_batch(self, x0s, references, n_threads: Optional[int] = None, w=None) -> Trajectory:
        """``B`` closed loops in lock-step, the ``B`` QPs of each step solved in parallel.

        ``x0s (B, n)``; ``references (B, M+1, n)``, or one ``(M+1, n)`` shared by all loops. Loop
        ``b`` equals ``simulate(x0s[b], references[b])`` (same QPs, same shifted warm starts).
        With ProxSuite the loops are split over ``n_threads`` (default ``os.cpu_count()``, at
        most ``B``) Python threads, each with its own workspace per horizon; ProxSuite's solve
        runs without the GIL. ``solve_time[b, k]`` is step ``k``'s parallel solve time over ``B``.
        """
        n = self.problem.n
        x0s = np.asarray(x0s, dtype=float)
        if x0s.ndim != 2 or x0s.shape[1] != n:
            raise ValueError(f"x0s must have shape (B, {n}), got {x0s.shape}")
        refs = np.asarray(references, dtype=float)
        if refs.ndim == 2:
            refs = np.broadcast_to(refs, (len(x0s),) + refs.shape)
        if refs.ndim != 3 or refs.shape[0] != len(x0s):
            raise ValueError(f"reference batch must have shape ({len(x0s)}, M+1, {n}) or (M+1, {n}), got {np.shape(references)}")
        refs = np.stack([self._check_reference(r) for r in refs])
        x0s = np.stack([self._check_x0(x, f"x0s[{b}]") for b, x in enumerate(x0s)])
        if w is not None:
            w = np.asarray(w, dtype=float)
            if w.shape[0] != len(x0s):
                raise ValueError(f"w must have shape ({len(x0s)}, M, {n}), got {w.shape}")
            w = np.stack([self._check_w(wb, refs.shape[1] - 1) for wb in w])
        return self._run(x0s, refs, n_threads, w)

    def _check_w(self, w, M: int) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        if w.shape != (M, self.problem.n):
            raise ValueError(f"w must have shape ({M}, {self.problem.n}) (one disturbance per step), got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("w contains NaN or inf")
        return w

    def _apply(self, k, U, ok, guess):
        """The input to apply and its status bits. Failure: the documented fallback."""
        m = self.problem.m
        if not ok:
            if self.on_failure == "raise":
                raise MPCSolveError(f"MPC QP failed at step k = {k} (solver {self.solver!r})")
            return self.project_u(np.zeros(m) if guess is None else guess[:m]), int(Status.QP_FAILED)
        u = U[:m]
        D, lo, hi = self._u_rows
        if max(np.max(D @ u - hi), np.max(lo - D @ u)) > self.u_tol:
            return self.project_u(u), int(Status.SATURATED)
        return u, 0

    def _run(self, x0s, refs, n_threads, w=None) -> Trajectory:
        """The batched loop over validated ``x0s (B, n)``, ``refs (B, M+1, n)``."""
        p, backend = self.problem, self.backend
        Bn, M, m = len(x0s), refs.shape[1] - 1, p.m
        n_threads = max(1, min(int(n_threads or os.cpu_count() or 1), Bn)) if backend.parallel else 1
        chunks = [c for c in np.array_split(np.arange(Bn), n_threads) if c.size]
        xs = np.zeros((Bn, M + 1, p.n))
        us = np.zeros((Bn, M, m))
        status = np.zeros((Bn, M), np.int8)
        times = np.zeros((Bn, M))
        xs[:, 0] = x0s
        # Per loop: the last good plan (shifted through failures) and its multipliers.
        plans = duals = None
        plan_N = 0
        has_plan = np.zeros(Bn, dtype=bool)
        has_dual = np.zeros(Bn, dtype=bool)
        order = np.concatenate(chunks)
        # the reference windows (r_{k+1} .. r_{k+N}), samples past r_M held at r_M
        padded = np.concatenate([refs, np.repeat(refs[:, -1:], self.horizon, axis=1)], axis=1)

        def solve(i, idx, qp, G, LO, HI, guess, zguess):
            ws = self._workspace(qp, i)
            return [backend.solve(ws, qp, G[b], LO[b], HI[b], guess[b], zguess[b]) for b in idx]

        pool = ThreadPoolExecutor(len(chunks)) if len(chunks) > 1 else None
        try:
            for k in range(M):
                qp = self._qp(self.horizon_at(k, M))
                X = xs[:, k]
                G = qp.linear_terms(X, padded[:, k + 1 : k + 1 + qp.N].reshape(Bn, -1))
                LO, HI = qp.bounds(X)
                guess = zguess = [None] * Bn
                if plans is not None:
                    GU = shift(plans, qp.N, m)
                    guess = [GU[b] if has_plan[b] else None for b in range(Bn)]
                    if self.warm_start == "shift":  # state rows come first, stage-major; then input rows
                        ns = plan_N * qp.px
                        ZG = np.hstack([shift(duals[:, :ns], qp.N, qp.px), shift(duals[:, ns:], qp.N, qp.pu)])
                        zguess = [ZG[b] if has_dual[b] else None for b in range(Bn)]
                use = guess if self.warm_start != "none" else [None] * Bn
                t0 = time.perf_counter()
                if pool is None:
                    results = solve(0, order, qp, G, LO, HI, use, zguess)
                else:
                    jobs = pool.map(solve, range(len(chunks)), chunks, *([x] * len(chunks) for x in (qp, G, LO, HI, use, zguess)))
                    results = [sol for part in jobs for sol in part]
                times[:, k] = (time.perf_counter() - t0) / Bn
                new_plans, new_duals = np.zeros((Bn, qp.nv)), np.zeros((Bn, qp.C.shape[0]))
                for b, sol in zip(order, results):
                    us[b, k], status[b, k] = self._apply(k, sol.primal, sol.ok, guess[b])
                    if sol.ok:
                        new_plans[b] = sol.primal
                        if sol.dual is not None:
                            new_duals[b] = sol.dual
                    elif guess[b] is not None:
                        new_plans[b] = guess[b]
                    has_dual[b] = sol.ok and sol.dual is not None
                    has_plan[b] = sol.ok or guess[b] is not None
                plans, duals, plan_N = new_plans, new_duals, qp.N
                xs[:, k + 1] = X @ p.A.T + us[:, k] @ p.B.T + (0.0 if w is None else w[:, k])
        finally:
            if pool is not None:
                pool.shutdown()
        return Trajectory(x=xs, u=us, c=np.zeros((Bn, M)), status=status, solve_time=times)

    def __repr__(self) -> str:
        return (f"MPC(solver={self.solver!r}, horizon={self.horizon}, shrinking={self.shrinking}, "
                f"warm_start={self.warm_start!r}, tighten={self.tighten})")
