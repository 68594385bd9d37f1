"""The MPC's closed loop: ``B`` runs advanced in lock-step, one QP per run and step.

At step ``k`` every run's QP has horizon ``N_k`` (one fixed QP from the MPC's `QPStore`); the
step forms each run's vectors from its state and reference window, warm-starts from its shifted
previous solution (`icjax.mpc.warm_start`), solves (split over threads where the backend
releases the GIL), applies the first input (saturated onto ``U`` if the solver left it by more
than ``u_tol``; on failure the shifted plan's first input, or 0, projected: `Status.QP_FAILED`)
and advances the model ``x_{k+1} = A x_k + B u_k + w_k`` or the user's plant. A step whose state
(with a plant, the plant's state too) or input holds NaN or inf is flagged `Status.NON_FINITE`.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .._trajectory import Status, Trajectory
from .backends import WarmStart
from .qp import QPVectors
from .warm_start import Plans, shifted

__all__ = ["run", "step_vectors", "row", "applied_input"]


class MPCSolveError(RuntimeError):
    """The MPC QP failed at some step and ``on_failure="raise"`` was requested."""


def row(V: QPVectors, b: int) -> QPVectors:
    """Run ``b``'s vectors (the variable bounds are shared)."""
    return QPVectors(V.g[b], V.b[b], V.lo[b], V.hi[b], V.lb, V.ub)


def step_vectors(qp, X, refs, k: int) -> QPVectors:
    """The step vectors of every run: states ``X (B, n)``, references ``refs (B, M+1, n)``;
    the window ``(r_{k+1} .. r_{k+N})``, samples past ``r_M`` held at ``r_M``."""
    idx = np.minimum(np.arange(k + 1, k + qp.N + 1), refs.shape[1] - 1)
    return qp.vectors(X, refs[:, idx].reshape(len(X), -1))


def applied_input(mpc, k: int, u, ok: bool, fallback):
    """The input to apply and its status bits. Failure: the documented fallback."""
    if not ok:
        if mpc.on_failure == "raise":
            raise MPCSolveError(f"MPC QP failed at step k = {k} (solver {mpc.solver!r}, {mpc.formulation} form)")
        return mpc.project_u(np.zeros(mpc.problem.m) if fallback is None else fallback), int(Status.QP_FAILED)
    uc = mpc._uc
    if max(np.max(uc.D @ u - uc.hi), np.max(uc.lo - uc.D @ u)) > mpc.u_tol:
        return mpc.project_u(u), int(Status.SATURATED)
    return u, 0


def run(mpc, x0s, refs, n_threads, w=None, plant=None, output=None) -> Trajectory:
    """The batched loop over validated ``x0s (B, ...)``, ``refs (B, M+1, n)``, ``w (B, M, ...)``."""
    p, backend = mpc.problem, mpc.backend
    B, M, m = len(x0s), refs.shape[1] - 1, p.m
    n_threads = max(1, min(int(n_threads or os.cpu_count() or 1), B)) if backend.parallel else 1
    chunks = [c for c in np.array_split(np.arange(B), n_threads) if c.size]
    order = np.concatenate(chunks)
    xs = np.zeros((B, M + 1, p.n))
    us = np.zeros((B, M, m))
    status = np.zeros((B, M), np.int8)
    times = np.zeros((B, M))
    if plant is None:
        xs[:, 0] = x0s
    else:
        advance, observe = mpc._compiled(plant, output)
        plant_x = np.zeros((B, M + 1) + x0s.shape[1:])
        plant_x[:, 0] = x0s
        xs[:, 0] = observe(x0s)
        w_plant = np.zeros((B, M, p.n)) if w is None else w
    plans = Plans(B)

    def solve(i, idx, qp, V, guesses):
        ws = mpc._store.workspace(qp, backend, i)
        return [backend.solve(ws, qp, row(V, b), guesses[b]) for b in idx]

    pool = ThreadPoolExecutor(len(chunks)) if len(chunks) > 1 else None
    try:
        for k in range(M):
            qp = mpc._qp(mpc.horizon_at(k, M))
            X = xs[:, k]
            V = step_vectors(qp, X, refs, k)
            kept, guesses = shifted(mpc.warm_start, qp, plans)
            t0 = time.perf_counter()
            if pool is None:
                results = solve(0, order, qp, V, guesses)
            else:
                jobs = pool.map(solve, range(len(chunks)), chunks, *([a] * len(chunks) for a in (qp, V, guesses)))
                results = [sol for part in jobs for sol in part]
            times[:, k] = (time.perf_counter() - t0) / B
            for b, sol in zip(order, results):
                plan = kept[b]
                us[b, k], status[b, k] = applied_input(
                    mpc, k, None if sol.primal is None else sol.primal[:m], sol.ok, None if plan is None else plan[:m]
                )
            plans.record(qp, order, results, kept)
            # a NaN or inf in the state (the plant's too) or the input: the run has failed from here
            bad = ~np.isfinite(X).all(axis=1) | ~np.isfinite(us[:, k]).all(axis=1)
            if plant is not None:
                bad |= ~np.isfinite(plant_x[:, k].reshape(B, -1)).all(axis=1)
            status[bad, k] |= int(Status.NON_FINITE)
            if plant is None:
                xs[:, k + 1] = X @ p.A.T + us[:, k] @ p.B.T + (0.0 if w is None else w[:, k])
            else:
                plant_x[:, k + 1] = advance(plant_x[:, k], us[:, k], w_plant[:, k])
                xs[:, k + 1] = observe(plant_x[:, k + 1])
    finally:
        if pool is not None:
            pool.shutdown()
    return Trajectory(x=xs, u=us, c=np.zeros((B, M)), status=status, solve_time=times, plant_x=None if plant is None else plant_x)


def cold_solve(mpc, qp, V):
    """One cold solve of run 0's vectors (`MPC.solve_qp`)."""
    return mpc.backend.solve(mpc._store.workspace(qp, mpc.backend), qp, row(V, 0), WarmStart())
