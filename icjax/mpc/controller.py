"""Trajectory-tracking MPC, eq. (14) of the paper: a host controller over a condensed or a sparse QP.

The QP data of each horizon length are fixed (`CondensedQP`: the inputs only; `SparseQP`: the
states kept as variables, the dynamics as equalities); a step forms the vectors from ``x_k`` and
the reference window, warm-starts from the shifted previous solution, and asks a backend adapter
(`icjax.mpc.backends`) for a `QPSolution`. One batched loop advances ``B`` closed loops in
lock-step, their QPs solved in parallel threads; ``simulate`` is a batch of one.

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

import time
from typing import NamedTuple, Optional

import jax
import numpy as np

from .._cache import LRU, Same
from .._controllers import HostController
from .._lqr import design_gain
from .._plant import check_plant, identity
from .._problem import TrackingProblem, disturbance_vertices
from .._trajectory import Trajectory
from .backends import make_backend
from .condensed import CondensedQP, Prediction
from .loop import MPCSolveError, cold_solve, run, step_vectors
from .qp import Constraints, tightening
from .settings import SOLVERS, MPCSettings
from .sparse import SparseQP
from .store import QPStore
from .warm_start import auto_mode

__all__ = ["MPC", "MPCSolveError", "QPData", "decoupled_mpc"]


#: ``formulation="auto"`` condenses only while the condensed QP is small and well conditioned:
#: at most this many variables ``N m`` with a shrinking horizon (one dense QP per horizon length
#: is built and factorised, so memory and set-up grow like ``N^3``: several GB at N = 800) ...
CONDENSED_MAX_VARIABLES = 200
#: ... or this many with a fixed (receding) horizon, where one dense QP serves every step ...
CONDENSED_MAX_VARIABLES_FIXED = 1000
#: ... and a condensed Hessian with ``cond(H) <=`` this (2-norm; the powers ``A^l B`` in
#: ``Gamma`` make it grow with the horizon on plants with slow modes). Measured on integrator
#: chains at dt = 0.3: DAQP on the condensed form is exact up to cond(H) = 6.2e10 (orders 5 and 6,
#: 50 nominal loops each, no failed step, J equal to quadprog's to 3.2e-11; results/mpc); at
#: dt = 1 it fails most steps from 7e12 (order 5, N = 60). The cut-off keeps a factor 3 below
#: the largest measured exact (it was 1e10, which sent the rate model's axis at N = 800,
#: cond(H) = 1.5e10, to PIQP at 1.85x DAQP's time a step; results/bench_mpc_rule.md); the
#: sparse form does not depend on it.
CONDENSED_MAX_CONDITION = 2e10
#: the backend ``solver="auto"`` takes for each formulation (the fastest exact ones measured)
AUTO_SOLVER = {"condensed": "daqp", "sparse": "piqp"}


class QPData(NamedTuple):
    """One step's QP in the standard form ``min 1/2 z'Hz + g'z`` s.t. ``A z = b``,
    ``lo <= C z <= hi``, ``lb <= z <= ub`` (dense arrays, for tests and inspection)."""

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lb: np.ndarray
    ub: np.ndarray


class MPC(HostController):
    """Trajectory-tracking MPC of eq. (14), a QP solved every step.

    Parameters
    ----------
    problem
        the `TrackingProblem` (plant, ``X``, ``U``, ``Q``, ``R``, ``horizon``).
    solver
        ``"auto"`` (default: DAQP on the condensed form, PIQP on the sparse one, the two
        fastest exact-enough backends measured in ``results/bench_mpc.md``), ``"proxsuite"``
        (ProxSuite's dense API on the condensed form, its sparse API on the sparse form),
        ``"daqp"``, ``"piqp"`` (their own APIs, workspaces kept) or a `qpsolvers` backend
        (``MPC.SOLVERS``), called cold each step.
    horizon
        ``N``; defaults to ``problem.horizon``.
    shrinking
        ``N_k = min(N, M - k)`` (default); else ``N_k = N`` with the reference held at ``r_M``.
    formulation
        ``"condensed"`` (the inputs only: a dense QP in ``N m`` variables whose Hessian holds the
        powers ``A^l B``), ``"sparse"`` (inputs and states, the dynamics as equalities: banded,
        linear cost in ``N``, conditioning independent of ``N``), or ``"auto"`` (default):
        condensed while ``N m <= CONDENSED_MAX_VARIABLES`` (200; ``CONDENSED_MAX_VARIABLES_FIXED
        = 1000`` with ``shrinking=False``) and ``cond(H) <= CONDENSED_MAX_CONDITION`` (2e10) at the
        full horizon, else sparse (the measurements behind the rule: ``results/bench_mpc.md``).
        ``self.formulation`` and ``self.choice`` say what was chosen and why. Measured on the whole
        step (the QP's vectors, the warm start, the solve; ``python experiments/bench_mpc.py
        --rule``, ``results/bench_mpc_rule.md``, receding horizon, 2 cores): at every ``N`` in
        {50, 100, 200, 400, 800} on the double integrator's axis, the rate model's axis and both
        rate axes as one QP (``n = 6``, ``m = 2``), the default was within 1.06x of the fastest
        backend run (it picked the fastest on every one: DAQP on the condensed form, but on the
        two-axis QP at ``N = 800``, 1600 variables, PIQP on the sparse form, 22 against 32 ms a
        step).
    tol
        Tolerance of the QP solves relative to the data's scale (default ``1e-9``): the iterative
        backends (ProxSuite, PIQP, the qpsolvers ones) stop when their primal and dual residuals
        are below ``eps_abs = tol * lambda_min(R) * (range of U)``, the stationarity residual an
        input error of ``tol`` times the input range makes (so the planned inputs are accurate to
        about ``tol`` of their range; OSQP and Clarabel also get ``eps_rel = tol``); the
        active-set backends (DAQP, quadprog, HiGHS) are exact up to their own feasibility
        tolerances. Measured: the closed-loop J of the default is within 1e-9 (relative) of
        quadprog's exact solve on every plant of ``tests/test_mpc_formulations.py``.
    warm_start
        ``"auto"`` (default): ``"shift"`` for DAQP, ``"none"`` for ProxSuite (measured under
        disturbances: a cold start was 4x faster than the shift; ``results/bench_mpc.md``).
        ``"shift"``: the previous solution shifted by one stage, ``(u_1..u_{N-1}, u_{N-1})`` (and
        the states, for the sparse form), with its multipliers shifted the same way (ProxSuite:
        its primal-dual initial guess; DAQP: the active set). With a shrinking horizon and no
        disturbance the shifted pair is the exact optimum of the next QP (Bellman).
        ``"shift_primal"``: the shifted primal only. ``"none"``: a cold start every step. The
        first step always starts cold; PIQP (an interior point method) and the qpsolvers
        backends always start cold.
    max_iter
        Iteration limit (ProxSuite outer iterations; PIQP at least 200; DAQP 100x); a step that
        reaches it counts as failed.
    on_failure
        ``"fallback"`` (default): a failed QP sets `Status.QP_FAILED` and applies the
        first input of the shifted previous solution (zero at the first step; ``0 in U``),
        projected onto ``U``; later steps keep shifting that plan until a QP succeeds.
        ``"raise"``: raise `MPCSolveError`.
    solver_options
        the backend's own settings, over those set from ``tol``: attributes of ProxSuite's or
        PIQP's ``settings`` (e.g. ``dict(eps_abs=1e-9, eps_rel=0.0)``), entries of DAQP's settings,
        or keyword arguments of ``qpsolvers.solve_problem``.
    u_tol
        a solver input outside ``U`` by more than this is projected onto ``U`` and the step
        is flagged `Status.SATURATED`.
    dense_backend
        ProxSuite dense factorisation, ``"PrimalDualLDLT"`` (default) or
        ``"PrimalLDLT"``/``"Automatic"``. Chosen explicitly because ``Automatic`` picks
        PrimalLDLT for the paper's shape (3 constraint rows per variable), which needed 55-5388
        iterations, varying run to run, where PrimalDualLDLT needs 4-30.
    tighten
        Constraint tightening under ``problem.W`` (robust, see the module's docstring).
    """

    #: the accepted ``solver=`` names
    SOLVERS = SOLVERS

    def __init__(
        self,
        problem: TrackingProblem,
        solver: str = "auto",
        horizon: Optional[int] = None,
        shrinking: bool = True,
        formulation: str = "auto",
        tol: float = 1e-9,
        warm_start: str = "auto",
        max_iter: int = 100,
        on_failure: str = "fallback",
        solver_options: Optional[dict] = None,
        u_tol: float = 1e-7,
        dense_backend: str = "PrimalDualLDLT",
        tighten: bool = False,
    ):
        if not isinstance(problem, TrackingProblem):
            raise ValueError(f"problem must be an icjax.TrackingProblem, got {type(problem).__name__}")
        self.settings = MPCSettings(
            solver=solver,
            horizon=horizon,
            shrinking=shrinking,
            formulation=formulation,
            tol=tol,
            warm_start=warm_start,
            max_iter=max_iter,
            on_failure=on_failure,
            solver_options=solver_options,
            u_tol=u_tol,
            dense_backend=dense_backend,
            tighten=tighten,
        )  # every option checked there, once
        N = problem.horizon if horizon is None else horizon
        self.problem, self.horizon, self.shrinking = problem, int(N), bool(shrinking)
        self.on_failure, self.u_tol, self.tol = on_failure, float(u_tol), float(tol)
        self.tighten = bool(tighten)
        self._xc, self._uc = self._constraints(problem, self.horizon, self.tighten)
        self._store = QPStore()  # the QPs by horizon length (one memory budget over every MPC)
        self._plants = LRU(4)  # (plant, output) -> their compiled batch functions
        self._pred: Optional[Prediction] = None
        self.formulation, self.choice = self._choose_formulation(formulation)
        self.solver = AUTO_SOLVER[self.formulation] if solver == "auto" else solver
        self.warm_start = auto_mode(self.solver) if warm_start == "auto" else warm_start
        self.eps_abs = self.tol * self._input_scale()
        self.backend = make_backend(self.solver, self.eps_abs, self.tol, int(max_iter), dense_backend, solver_options)

    @staticmethod
    def _constraints(problem, stages: int, tighten: bool):
        """`Constraints` of ``X`` and ``U``, tightened under ``W`` (Chisci et al.) when asked."""
        xc, uc = Constraints.of(problem.X, stages), Constraints.of(problem.U, stages)
        if not tighten:
            return xc, uc
        if problem.W is None:
            raise ValueError("tighten=True needs a disturbance set: problem.W is None")
        K = design_gain(problem.A, problem.B, problem.Q, problem.R)
        Ac, WV = problem.A + problem.B @ K, disturbance_vertices(problem.W)
        xt = (tightening(-xc.D, Ac, WV, stages), tightening(xc.D, Ac, WV, stages))
        ut = (tightening(-uc.D @ K, Ac, WV, stages), tightening(uc.D @ K, Ac, WV, stages))
        gap = min(np.min((xc.hi - xc.lo) - xt[0] - xt[1]), np.min((uc.hi - uc.lo) - ut[0] - ut[1]))
        if gap <= 0:
            raise ValueError(f"tighten=True: W is too large, the tightened constraints are empty (by {-gap:.3g})")
        return Constraints.of(problem.X, stages, xt), Constraints.of(problem.U, stages, ut)

    def _input_scale(self) -> float:
        """``lambda_min(R)`` times the widest range of a row of ``U``: the stationarity residual
        an input error of that range makes (the backends stop at ``tol`` times it)."""
        width = self._uc.hi - self._uc.lo
        width = float(np.max(width[np.isfinite(width)], initial=1.0))
        return float(np.linalg.eigvalsh(self.problem.R)[0]) * width

    def _choose_formulation(self, formulation: str) -> tuple[str, str]:
        """The formulation and a sentence on why (the rule of ``formulation="auto"``)."""
        if formulation != "auto":
            return formulation, "asked for"
        nv = self.horizon * self.problem.m
        cap = CONDENSED_MAX_VARIABLES if self.shrinking else CONDENSED_MAX_VARIABLES_FIXED
        if nv > cap:
            return "sparse", f"N m = {nv} > {cap} variables ({'shrinking' if self.shrinking else 'fixed'} horizon)"
        cond = self._condensed(self.horizon).hessian_condition()
        if cond > CONDENSED_MAX_CONDITION:
            return "sparse", f"cond(H) = {cond:.2g} > {CONDENSED_MAX_CONDITION:.0g} for the condensed form"
        return "condensed", f"N m = {nv} <= {cap} and cond(H) = {cond:.2g} <= {CONDENSED_MAX_CONDITION:.0g}"

    # ------------------------------------------------------------------ offline data
    def horizon_at(self, k: int, M: int) -> int:
        """``N_k``: ``min(N, M - k)`` when shrinking, else ``N``."""
        return min(self.horizon, M - k) if self.shrinking else self.horizon

    def _condensed(self, N: int) -> CondensedQP:
        p = self.problem
        if self._pred is None or self._pred.N < N:
            self._pred = Prediction(p.A, p.B, p.Q, self._xc.D, max(N, self.horizon))
        return CondensedQP(self._pred, N, p.R, self._xc, self._uc)

    def _qp(self, N: int):
        """The QP of horizon ``N`` (from this MPC's `QPStore`, built on first use)."""
        p = self.problem

        def build(N):
            return self._condensed(N) if self.formulation == "condensed" else SparseQP(p.A, p.B, p.Q, p.R, N, self._xc, self._uc)

        return self._store.get(N, build)

    def prepare(self, M: int) -> float:
        """Build offline every QP (and solver workspace) a run of ``M`` steps needs; returns the
        seconds it took. Optional: a run builds them lazily (that step's ``solve_time`` then
        includes the backend's setup). With shrinking, one QP per horizon length (about 200 MB
        of ProxSuite dense workspaces for ``N = M = 150``); `clear_cache` frees them."""
        t0 = time.perf_counter()
        for N in sorted({self.horizon_at(k, M) for k in range(M)}):
            self._store.workspace(self._qp(N), self.backend)
        return time.perf_counter() - t0

    def clear_cache(self) -> None:
        """Drop the per-horizon QP data and solver workspaces."""
        self._store.clear()

    # ------------------------------------------------------------------ inspection
    def qp_data(self, x, reference, k: int = 0) -> QPData:
        """The QP of step ``k`` at state ``x`` in the standard form (`QPData`, dense arrays).

        The cost of eq. (14) is ``2 (1/2 z'Hz + g'z) + const``; ``z`` starts with
        ``u_k .. u_{k+N_k-1}`` (condensed) or is ``(u_k, x_{k+1}, ..., x_{k+N_k})`` (sparse).
        For tests and inspection.
        """
        r = self._check_reference(reference)
        qp = self._qp(self.horizon_at(k, r.shape[0] - 1))
        v = step_vectors(qp, np.asarray(x, dtype=float)[None], r[None], k)
        dense = lambda M: M.toarray() if hasattr(M, "toarray") else np.asarray(M)
        return QPData(dense(qp.H), v.g[0], dense(qp.A), v.b[0], dense(qp.C), v.lo[0], v.hi[0], v.lb, v.ub)

    def solve_qp(self, x, reference, k: int = 0):
        """Solve the QP of step ``k`` at state ``x`` once, cold: ``(inputs (N_k, m), QPSolution)``
        (inputs None on failure)."""
        r = self._check_reference(reference)
        qp = self._qp(self.horizon_at(k, r.shape[0] - 1))
        v = step_vectors(qp, np.asarray(x, dtype=float)[None], r[None], k)
        sol = cold_solve(self, qp, v)
        return (None if sol.primal is None else self._inputs(qp, sol.primal)), sol

    def _inputs(self, qp, z) -> np.ndarray:
        """The planned inputs ``(N, m)`` of a solution ``z`` of either form."""
        m = self.problem.m
        return z.reshape(qp.N, -1)[:, :m]

    def project_u(self, v) -> np.ndarray:
        """Euclidean projection onto ``U`` (a clip when ``U`` is a box, else a small QP)."""
        v = np.asarray(v, dtype=float)
        if self._uc.box is not None:
            return np.clip(v, *self._uc.box)
        import proxsuite

        D, lo, hi = self._uc.D, self._uc.lo, self._uc.hi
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

    def simulate(self, x0, reference, w=None, plant=None, output=None) -> Trajectory:
        """Closed loop ``x_{k+1} = A x_k + B u_k (+ w_k)``, ``k = 0..M-1``: a batch of one.

        With ``plant=`` (the contract of `icjax._plant`: ``plant(x, u, w) -> x_next`` and
        ``output(x)``, pure JAX functions of one run) the loop is ``y_k = output(x_k)``, the QP at
        ``y_k``, ``x_{k+1} = plant(x_k, u_k, w_k)``; ``x0`` is the plant's state, ``Trajectory.x``
        the outputs and ``Trajectory.plant_x`` the plant's states. Returns a `Trajectory` of NumPy
        arrays with ``c`` zeros and ``solve_time[k]`` the seconds of step ``k``'s solver call (the
        backend's update and solve, plus its setup on a horizon's first use unless `prepare` ran).
        """
        r = self._check_reference(reference)
        M = r.shape[0] - 1
        x0 = np.asarray(x0, dtype=float)
        w = None if w is None else self._check_w(np.asarray(w, dtype=float)[None], M, plant, "w")
        x0 = self._check_x0s(x0[None], plant, output, w, "x0")
        batch = run(self, x0, r[None], n_threads=1, w=w, plant=plant, output=output)
        return jax.tree_util.tree_map(lambda a: a[0], batch)

    def simulate_batch(self, x0s, references, n_threads: Optional[int] = None, w=None, plant=None, output=None) -> Trajectory:
        """``B`` closed loops in lock-step, the ``B`` QPs of each step solved in parallel.

        ``x0s (B, n)`` (with ``plant=``: the plant's states ``(B, ...)``); ``references (B, M+1,
        n)``, or one ``(M+1, n)`` shared by all loops; ``w (B, M, ...)``. Loop ``b`` equals
        ``simulate(x0s[b], references[b])`` (same QPs, same shifted warm starts). With a backend
        that releases the GIL (ProxSuite, PIQP) the loops are split over ``n_threads`` (default
        ``os.cpu_count()``, at most ``B``) Python threads, each with its own workspace per
        horizon. ``solve_time[b, k]`` is step ``k``'s parallel solve time over ``B``.
        """
        n = self.problem.n
        x0s = np.asarray(x0s, dtype=float)
        if x0s.ndim < 1 or (plant is None and (x0s.ndim != 2 or x0s.shape[1] != n)):
            raise ValueError(f"x0s must have shape (B, {n}), got {x0s.shape}")
        refs = np.asarray(references, dtype=float)
        if refs.ndim == 2:
            refs = np.broadcast_to(refs, (len(x0s),) + refs.shape)
        if refs.ndim != 3 or refs.shape[0] != len(x0s):
            raise ValueError(f"reference batch must have shape ({len(x0s)}, M+1, {n}) or (M+1, {n}), got {np.shape(references)}")
        refs = np.stack([self._check_reference(r) for r in refs])
        if w is not None:
            w = self._check_w(np.asarray(w, dtype=float), refs.shape[1] - 1, plant, "w", batch=len(x0s))
        x0s = self._check_x0s(x0s, plant, output, w, "x0s")
        return run(self, x0s, refs, n_threads, w, plant=plant, output=output)

    def _check_w(self, w, M: int, plant, name: str, batch: Optional[int] = None) -> np.ndarray:
        """``w (B, M, ...)``: one sample per step; of the controller's state size without a plant."""
        B = w.shape[0] if batch is None else batch
        per_step = (self.problem.n,) if plant is None else w.shape[2:]
        if w.ndim < 2 or w.shape[:2] != (B, M) or w.shape[2:] != per_step:
            want = f"({B}, {M}, {self.problem.n})" if plant is None else f"({B}, {M}, ...)"
            shown = want if batch is not None else want.replace(f"({B}, ", "(", 1)
            raise ValueError(
                f"{name} must have shape {shown} (one disturbance per step), got {w.shape[1:] if batch is None else w.shape}"
            )
        if not np.all(np.isfinite(w)):
            raise ValueError(f"{name} contains NaN or inf")
        return w

    def _check_x0s(self, x0s, plant, output, w, name: str) -> np.ndarray:
        """Starts ``(B, ...)``: finite, and (their outputs) inside ``X``."""
        n = self.problem.n
        if plant is None:
            if output is not None:
                raise ValueError("output= needs plant=: without a plant model the loop runs on the controller's own state")
            if x0s.shape[1:] != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {x0s.shape[1:]}")
            ys = x0s
        else:
            with jax.enable_x64(True):  # the host loop runs the plant in float64, whatever the process's default
                check_plant(
                    plant, output, x0s.shape[1:], np.float64, n, self.problem.m, None if w is None else w.shape[2:], x_name=name
                )
            ys = self._compiled(plant, output)[1](x0s)
        for b, (x0, y0) in enumerate(zip(x0s, ys)):
            label = name if len(x0s) == 1 and name == "x0" else f"{name}[{b}]"
            if not np.all(np.isfinite(x0)):
                raise ValueError(f"{label} contains NaN or inf")
            viol = float(np.max(self.problem.X.F @ y0 - self.problem.X.g))
            if viol > 1e-9:
                what = "" if plant is None else " (its output)"
                raise ValueError(f"{label} = {x0}{what} is outside the state constraint set X (violation {viol:.3g})")
        return x0s

    def _compiled(self, plant, output):
        """``(advance, observe)``: the plant and the output over a batch, jitted once per pair of
        functions and called in float64 (the host loop's precision)."""

        def compile_pair():
            with jax.enable_x64(True):
                step = jax.jit(jax.vmap(plant))
                observe = jax.jit(jax.vmap(identity if output is None else output))

            def advance(x, u, w):
                with jax.enable_x64(True):
                    return np.asarray(step(x, u, w), dtype=float)

            def outputs(x):
                with jax.enable_x64(True):
                    return np.asarray(observe(x), dtype=float)

            return advance, outputs

        return self._plants.get((Same(plant), Same(output)), compile_pair)

    def __repr__(self) -> str:
        return (
            f"MPC(solver={self.solver!r}, formulation={self.formulation!r}, horizon={self.horizon}, "
            f"shrinking={self.shrinking}, tol={self.tol:g}, warm_start={self.warm_start!r}, tighten={self.tighten})"
        )


def decoupled_mpc(mpcs) -> MPC:
    """Per-axis MPCs as one host controller: the MPC of ``TrackingProblem.decoupled`` of their
    problems with their (equal) options. Its QP is the axes' QPs side by side (costs add,
    constraints are per axis), so its optimum is theirs; on a coupled plant (``plant=``) every
    axis then sees the same measured state at every step, as one loop must."""
    mpcs = list(mpcs)
    options = [m.settings.as_dict() for m in mpcs]
    if any(o != options[0] for o in options[1:]):
        differ = sorted(k for k in options[0] if any(o[k] != options[0][k] for o in options[1:]))
        raise ValueError(f"decoupled MPCs must share their options; they differ in {', '.join(differ)}")
    horizons = {m.horizon for m in mpcs}
    if len(horizons) != 1:
        raise ValueError(f"decoupled MPCs need one horizon, got {sorted(horizons)}")
    problem = TrackingProblem.decoupled([m.problem.with_horizon(m.horizon) for m in mpcs])
    return MPC(problem, **{**options[0], "horizon": None})
