"""Exactness and robustness of the trajectory-tracking MPC (eq. (14)), float64 throughout.

The oracle is built here independently of `icjax.mpc`: the full optimal control problem of
eq. (1) with the states kept as variables (dynamics as equality constraints, no condensing),
solved as ONE QP by quadprog (Goldfarb-Idnani, exact active set), or DAQP where quadprog's
degeneracy limit is hit. With horizon ``N = M`` and a shrinking horizon the MPC closed loop must
reproduce that optimum (Bellman's principle), so its cost is compared to it directly.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
import qpsolvers
import quadprog

import icjax
from icjax import MPC, MPCSolveError, references

PAPER_OPTIMA = {"step": 118.0, "triangle": 291.3, "sine": 280.9}  # quoted in the issue (x0 = 0)


# ------------------------------------------------------------------------------ the oracle
def ocp_qp(problem, x0, r, N, k=0):
    """Eq. (14) at step ``k`` (``N`` steps, reference held at ``r_M``) over ``z = (u_0..u_{N-1},
    x_1..x_N)``: ``min 1/2 z'Pz + q'z`` s.t. ``Aeq z = beq`` (dynamics), ``G z <= h``."""
    A, B, Q, R = problem.A, problem.B, problem.Q, problem.R
    n, m = B.shape
    M = r.shape[0] - 1
    ref = r[np.minimum(np.arange(k + 1, k + N + 1), M)]
    nu, nz = N * m, N * (m + n)
    P = np.zeros((nz, nz))
    q = np.zeros(nz)
    Aeq = np.zeros((N * n, nz))
    beq = np.zeros(N * n)
    Gs, hs = [], []
    for l in range(N):
        iu = slice(l * m, (l + 1) * m)
        ix = slice(nu + l * n, nu + (l + 1) * n)
        P[iu, iu] = 2 * R
        P[ix, ix] = 2 * Q
        q[ix] = -2 * Q @ ref[l]
        # x_{l+1} - A x_l - B u_l = 0, x_0 given
        Aeq[l * n : (l + 1) * n, ix] = np.eye(n)
        Aeq[l * n : (l + 1) * n, iu] = -B
        if l == 0:
            beq[:n] = A @ x0
        else:
            Aeq[l * n : (l + 1) * n, nu + (l - 1) * n : nu + l * n] = -A
        Gx = np.zeros((problem.X.F.shape[0], nz))
        Gx[:, ix] = problem.X.F
        Gu = np.zeros((problem.U.F.shape[0], nz))
        Gu[:, iu] = problem.U.F
        Gs += [Gx, Gu]
        hs += [problem.X.g, problem.U.g]
    # U-independent part of eq. (14): the l = 0 state term and the r'Qr of every stage
    const = float((x0 - r[k]) @ Q @ (x0 - r[k]) + sum(ref[l] @ Q @ ref[l] for l in range(N)))
    return P, q, Aeq, beq, np.vstack(Gs), np.concatenate(hs), const


def solve_ocp(problem, x0, r, N=None, k=0, solver="quadprog"):
    """Optimal inputs ``(N, m)`` and cost of eq. (14) (eq. (1) when ``k = 0``, ``N = M``)."""
    M = r.shape[0] - 1
    N = M - k if N is None else N
    P, q, Aeq, beq, G, h, const = ocp_qp(problem, x0, r, N, k)
    if solver == "quadprog":
        C = np.vstack([Aeq, -G]).T  # quadprog: min 1/2 z'Pz - a'z s.t. C'z >= b, first meq equal
        z = quadprog.solve_qp(P, -q, C, np.concatenate([beq, -h]), meq=Aeq.shape[0])[0]
    else:
        z = qpsolvers.solve_qp(P, q, G, h, Aeq, beq, solver=solver)
        assert z is not None, f"oracle {solver} failed"
    m = problem.m
    assert np.abs(Aeq @ z - beq).max() < 1e-9 and (G @ z - h).max() < 1e-9
    return z[: N * m].reshape(N, m), float(0.5 * z @ P @ z + q @ z + const)


def J_of(traj, r, problem):
    # eq. (1) through the package's own tracking_cost, in float64 (locally, no global config)
    with jax.enable_x64(True):
        return float(icjax.tracking_cost(traj.x, traj.u, r, problem.Q, problem.R))


def assert_constraints(traj, problem, tol=1e-7):
    X, U = problem.X, problem.U
    assert (X.F @ traj.x.T - X.g[:, None]).max() <= tol
    assert (U.F @ traj.u.T - U.g[:, None]).max() <= tol


@pytest.fixture(scope="module")
def problem():
    return icjax.paper_problem()


@pytest.fixture(scope="module")
def mpc150(problem):
    # one controller for the three full-length runs: its 150 QPs are built once
    return MPC(problem, horizon=150)


def hard_reference(M=40):
    """Sine beyond X (|r1| = 15 > 10): position bound active for ~15 steps, degenerate active sets."""
    return references.sine(M, amplitude=15.0, periods=1.0)


# ------------------------------------------------------------------------------ exactness
@pytest.mark.parametrize("name", ["step", "triangle", "sine"])
def test_proxsuite_full_horizon_equals_ocp(problem, mpc150, name):
    r = references.PAPER_REFERENCES[name](150)
    x0 = np.zeros(2)
    _, J_opt = solve_ocp(problem, x0, r)
    assert J_opt == pytest.approx(PAPER_OPTIMA[name], abs=0.06)
    traj = mpc150.simulate(x0, r)
    J = J_of(traj, r, problem)
    assert abs(J - J_opt) <= 1e-9 * J_opt, (J, J_opt)
    assert not traj.qp_failed.any() and not traj.saturated.any() and not traj.filtered.any()
    assert_constraints(traj, problem, tol=1e-9)
    assert traj.x.shape == (151, 2) and traj.u.shape == (150, 1) and traj.c.shape == (150,)
    assert traj.solve_time.shape == (150,) and np.all(traj.solve_time > 0)


@pytest.mark.parametrize("solver", MPC.SOLVERS)
def test_every_backend_full_horizon_equals_ocp(problem, solver):
    """Short runs (M = N = 30) on two paper references: input constraints active."""
    x0 = np.zeros(2)
    for r in (references.step(30), references.triangle(30)):
        _, J_opt = solve_ocp(problem, x0, r)
        traj = MPC(problem, solver=solver, horizon=30).simulate(x0, r)
        assert not traj.qp_failed.any(), solver
        assert abs(J_of(traj, r, problem) - J_opt) <= 1e-6 * J_opt, solver
        assert_constraints(traj, problem, tol=1e-7)


@pytest.mark.parametrize("solver", MPC.SOLVERS)
def test_every_backend_with_active_state_constraints(problem, solver):
    """Reference outside X: the position bound is active and the active sets are degenerate
    (30 active rows of rank 29 at k = 7). quadprog (Goldfarb-Idnani needs independent active
    constraints) and OSQP (iteration limit) fail on some steps: those are flagged, the fallback
    (shifted previous plan) is applied and the cost stays within 0.1% of the optimum."""
    r = hard_reference()
    x0 = np.zeros(2)
    _, J_opt = solve_ocp(problem, x0, r, solver="daqp")
    traj = MPC(problem, solver=solver, horizon=40).simulate(x0, r)
    assert abs(J_of(traj, r, problem) - J_opt) <= 1e-3 * J_opt, solver
    assert_constraints(traj, problem, tol=1e-6)
    if solver in ("osqp", "quadprog"):
        assert traj.qp_failed.sum() <= 5
    else:
        assert not traj.qp_failed.any(), solver
        assert abs(J_of(traj, r, problem) - J_opt) <= 1e-6 * J_opt, solver


@pytest.mark.parametrize("warm_start", ["shift", "shift_primal", "none"])
def test_warm_start_modes_same_cost(problem, warm_start):
    r = hard_reference()
    _, J_opt = solve_ocp(problem, np.zeros(2), r, solver="daqp")
    traj = MPC(problem, horizon=40, warm_start=warm_start).simulate(np.zeros(2), r)
    assert not traj.qp_failed.any()
    assert abs(J_of(traj, r, problem) - J_opt) <= 1e-8 * J_opt


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_step_qp_is_the_ocp(problem, formulation):
    """The step QP (standard form) describes the oracle's QP (states as variables, its own
    ordering) for a fixed horizon with the reference held at r_M: the same cost up to a constant
    (compared on differences between random input sequences) and the same feasibility test."""
    rng = np.random.default_rng(0)
    r = references.sine(20)
    mpc = MPC(problem, horizon=8, shrinking=False, formulation=formulation)

    def rollout(x, U):  # x_1..x_N along the dynamics
        xs, xk = [], x
        for u in U:
            xk = problem.A @ xk + problem.B @ np.atleast_1d(u)
            xs.append(xk)
        return np.array(xs)

    def ours(x, U):  # the variables of the formulation
        if formulation == "condensed":
            return U
        return np.concatenate([np.concatenate([np.atleast_1d(u), xn]) for u, xn in zip(U, rollout(x, U))])

    n_feasible = 0
    for k in (0, 7, 15):  # k = 15: the window runs past r_M = r_20
        x = rng.uniform([-8, -4], [8, 4])
        qp = mpc.qp_data(x, r, k)
        P, q, Aeq, beq, G, h, _ = ocp_qp(problem, x, r, 8, k)
        U0 = np.zeros(8)
        z0, w0 = np.concatenate([U0, rollout(x, U0).ravel()]), ours(x, U0)
        for _ in range(10):
            U = rng.uniform(-1.2, 1.2, size=8) * rng.uniform(0, 1)
            z, v = np.concatenate([U, rollout(x, U).ravel()]), ours(x, U)
            assert abs(Aeq @ z - beq).max() < 1e-12
            assert qp.A.shape[0] == 0 or abs(qp.A @ v - qp.b).max() < 1e-12  # the dynamics hold
            dJ_oracle = (0.5 * z @ P @ z + q @ z) - (0.5 * z0 @ P @ z0 + q @ z0)
            dJ_ours = 2.0 * ((0.5 * v @ qp.H @ v + qp.g @ v) - (0.5 * w0 @ qp.H @ w0 + qp.g @ w0))  # halved cost
            assert dJ_ours == pytest.approx(dJ_oracle, rel=1e-10, abs=1e-8)
            feas_oracle = bool(np.all(G @ z <= h + 1e-12))
            Cv = qp.C @ v
            feas_ours = bool(
                np.all(Cv <= qp.hi + 1e-12)
                and np.all(Cv >= qp.lo - 1e-12)
                and np.all(v <= qp.ub + 1e-12)
                and np.all(v >= qp.lb - 1e-12)
            )
            assert feas_ours == feas_oracle
            n_feasible += feas_oracle
    assert 0 < n_feasible < 30  # both outcomes were exercised


@pytest.mark.parametrize("solver", ["proxsuite", "quadprog", "daqp"])
def test_step_qp_agrees_with_direct_dense_solve(problem, solver):
    """Short fixed horizon (N = 10, reference held past r_M): the step QP solution equals the
    oracle's at several states of a closed loop, including the last steps."""
    r = references.triangle(40)
    mpc = MPC(problem, solver=solver, horizon=10, shrinking=False)
    traj = mpc.simulate(np.zeros(2), r)
    assert not traj.qp_failed.any()
    for k in (0, 5, 17, 33, 39):
        U_opt, _ = solve_ocp(problem, traj.x[k], r, N=10, k=k)
        U, sol = mpc.solve_qp(traj.x[k], r, k)
        assert sol.ok
        # 1e-5 of the input bound: ProxSuite stops at a relative residual of 1e-9 of data ~1e5
        np.testing.assert_allclose(U, U_opt, atol=1e-5)
        # the closed loop (warm-started) applied the same first input
        np.testing.assert_allclose(traj.u[k], U_opt[0], atol=1e-5)


@pytest.mark.parametrize(
    "solver, formulation",
    [("proxsuite", "condensed"), ("proxsuite", "sparse"), ("daqp", "condensed"), ("piqp", "sparse"), ("piqp", "condensed")],
)
def test_kkt_residuals(problem, solver, formulation):
    """The primal-dual solutions satisfy the KKT conditions of the step QP in the standard form:
    ``H z + g + A'y + C'z_C + z_b = 0``, feasibility, and complementarity (``z_i > 0`` only on an
    active upper bound, ``z_i < 0`` only on an active lower bound), rows and bounds alike."""
    r = hard_reference()
    mpc = MPC(problem, horizon=40, solver=solver, formulation=formulation)
    traj = mpc.simulate(np.zeros(2), r)
    n_active = 0
    for k in (0, 4, 7, 12, 25, 38):
        qp = mpc.qp_data(traj.x[k], r, k)
        _, sol = mpc.solve_qp(traj.x[k], r, k)
        assert sol.ok
        z = sol.primal
        Cz = qp.C @ z
        # tolerances relative to the data, as the solvers' own criteria are (the condensed H has
        # entries ~1e5, its multipliers reach ~1e4)
        scale = max(1.0, np.abs(qp.g).max(), np.abs(qp.H @ z).max())
        size = max(
            1.0,
            np.abs(
                np.concatenate([qp.lo, qp.hi, qp.lb, qp.ub, qp.b])[
                    np.isfinite(np.concatenate([qp.lo, qp.hi, qp.lb, qp.ub, qp.b]))
                ]
            ).max(),
        )
        stat = qp.H @ z + qp.g + qp.A.T @ sol.y + qp.C.T @ sol.z + sol.zb
        assert np.abs(stat).max() <= 1e-7 * scale
        assert qp.A.shape[0] == 0 or np.abs(qp.A @ z - qp.b).max() <= 1e-9 * size
        for val, lo, hi, mult in ((Cz, qp.lo, qp.hi, sol.z), (z, qp.lb, qp.ub, sol.zb)):
            assert (val - hi).max(initial=0) <= 1e-9 * size and (lo - val).max(initial=0) <= 1e-9 * size
            up, low = np.maximum(mult, 0), np.maximum(-mult, 0)
            gap_hi, gap_lo = np.where(np.isfinite(hi), hi - val, 0), np.where(np.isfinite(lo), val - lo, 0)
            assert (
                np.max(up * gap_hi, initial=0) <= 1e-9 * scale * size and np.max(low * gap_lo, initial=0) <= 1e-9 * scale * size
            )
            assert np.all(up[~np.isfinite(hi)] == 0) and np.all(low[~np.isfinite(lo)] == 0)
            n_active += int((np.abs(mult) > 1e-6).sum())
    assert n_active > 0  # the check is not vacuous


def test_shrinking_false_differs_and_holds_reference(problem):
    r = references.step(30)
    short = MPC(problem, horizon=5, shrinking=False).simulate(np.zeros(2), r)
    full = MPC(problem, horizon=30).simulate(np.zeros(2), r)
    assert not short.qp_failed.any()
    assert J_of(short, r, problem) > J_of(full, r, problem) + 1e-6  # a 5-step horizon is worse
    assert MPC(problem, horizon=5, shrinking=False).horizon_at(29, 30) == 5
    assert MPC(problem, horizon=5).horizon_at(28, 30) == 2


# ------------------------------------------------------------------------------ bad input, infeasibility
def test_bad_inputs(problem):
    mpc = MPC(problem, horizon=10)
    r = references.sine(10)
    with pytest.raises(ValueError, match="outside the state constraint set X"):
        mpc.simulate(np.array([10.5, 0.0]), r)
    with pytest.raises(ValueError, match="x0"):
        mpc.simulate(np.zeros(3), r)
    with pytest.raises(ValueError, match="x0"):
        mpc.simulate(np.array([np.nan, 0.0]), r)
    bad = r.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="reference"):
        mpc.simulate(np.zeros(2), bad)
    bad[3, 0] = np.inf
    with pytest.raises(ValueError, match="reference"):
        mpc.simulate(np.zeros(2), bad)
    with pytest.raises(ValueError, match="reference"):
        mpc.simulate(np.zeros(2), r[:, :1])
    with pytest.raises(ValueError, match="reference"):
        mpc.simulate(np.zeros(2), r[:1])
    with pytest.raises(ValueError, match="solver"):
        MPC(problem, solver="cvxopt-nope")
    with pytest.raises(ValueError, match="horizon"):
        MPC(problem, horizon=0)
    with pytest.raises(ValueError, match="warm_start"):
        MPC(problem, warm_start="previous")


@pytest.mark.parametrize("solver", ["proxsuite", "quadprog", "clarabel"])
def test_infeasible_qp_is_flagged(problem, solver):
    """Tight U (|u| <= 0.01) and x0 = (9.5, 4) in X: no input keeps the position below 10 next
    step, the QP is infeasible. The step is flagged, the fallback (shifted previous plan, zero
    at the first step, projected onto U) is applied, or MPCSolveError with on_failure='raise'."""
    tight = icjax.TrackingProblem(
        A=problem.A,
        B=problem.B,
        X=problem.X,
        U=icjax.Polytope.box([-0.01], [0.01]),
        Q=problem.Q,
        R=problem.R,
        horizon=5,
    )
    x0 = np.array([9.5, 4.0])
    r = np.zeros((6, 2))
    U, sol = MPC(tight, solver=solver).solve_qp(x0, r, 0)
    assert not sol.ok and U is None
    traj = MPC(tight, solver=solver).simulate(x0, r)
    assert traj.qp_failed[0]
    np.testing.assert_array_equal(traj.u[0], [0.0])
    assert np.all(np.abs(traj.u) <= 0.01 + 1e-12)  # whatever happens next, inputs stay in U
    with pytest.raises(MPCSolveError, match="k = 0"):
        MPC(tight, solver=solver, on_failure="raise").simulate(x0, r)
    # in a batch, next to a feasible loop: the same flags and fallbacks as one by one
    x0s = np.array([x0, [0.0, 0.0]])
    mpc = MPC(tight, solver=solver)
    batch = mpc.simulate_batch(x0s, r, n_threads=2)
    for b in range(2):
        loop = mpc.simulate(x0s[b], r)
        np.testing.assert_array_equal(batch.qp_failed[b], loop.qp_failed)
        np.testing.assert_allclose(batch.u[b], loop.u, atol=1e-8)
    assert batch.qp_failed[0, 0] and not batch.qp_failed[1].any()


def test_out_of_u_solution_is_clipped_and_flagged(problem):
    """u_tol < 0 makes every input 'outside U': the applied input is the projection (here the
    input itself when inside) and the step is flagged saturated."""
    r = references.step(10)
    traj = MPC(problem, horizon=10).simulate(np.zeros(2), r)
    strict = MPC(problem, horizon=10, u_tol=-1.0).simulate(np.zeros(2), r)
    assert strict.saturated.all() and not traj.saturated.any()
    np.testing.assert_allclose(strict.u, np.clip(traj.u, -1, 1), atol=1e-12)


# ------------------------------------------------------------------------------ batch
@pytest.mark.parametrize("n_threads", [1, 2])
def test_simulate_batch_equals_loop(problem, n_threads):
    rng = np.random.default_rng(3)
    x0s = rng.uniform([-3, -1], [3, 1], size=(5, 2))
    refs = np.stack([references.sine(40, amplitude=a, periods=1.5) for a in rng.uniform(4, 12, 5)])
    mpc = MPC(problem, horizon=40)
    loop = [mpc.simulate(x0s[b], refs[b]) for b in range(5)]
    batch = mpc.simulate_batch(x0s, refs, n_threads=n_threads)
    assert batch.x.shape == (5, 41, 2) and batch.u.shape == (5, 40, 1) and batch.solve_time.shape == (5, 40)
    for b in range(5):
        np.testing.assert_allclose(batch.x[b], loop[b].x, atol=1e-8)
        np.testing.assert_allclose(batch.u[b], loop[b].u, atol=1e-8)
        np.testing.assert_array_equal(batch.qp_failed[b], loop[b].qp_failed)
    # one shared reference is broadcast
    shared = mpc.simulate_batch(x0s[:2], refs[0], n_threads=n_threads)
    np.testing.assert_allclose(shared.x[1], mpc.simulate(x0s[1], refs[0]).x, atol=1e-8)


def test_simulate_batch_qpsolvers_and_validation(problem):
    mpc = MPC(problem, solver="daqp", horizon=20)
    r = references.step(20)
    x0s = np.array([[0.0, 0.0], [1.0, -0.5]])
    batch = mpc.simulate_batch(x0s, r)
    np.testing.assert_allclose(batch.x[1], mpc.simulate(x0s[1], r).x, atol=1e-12)
    with pytest.raises(ValueError, match="x0s"):
        mpc.simulate_batch(np.zeros(2), r)
    with pytest.raises(ValueError, match=r"x0s\[1\]"):
        mpc.simulate_batch(np.array([[0.0, 0.0], [11.0, 0.0]]), r)
    with pytest.raises(ValueError, match="reference"):
        mpc.simulate_batch(x0s, np.stack([r, r, r]))


def test_qp_caches_share_one_budget(monkeypatch):
    """Several MPCs with shrinking horizons hold at most CACHE_BYTES of QPs together (a study of
    MPCs at N = 100..800 ran out of memory with a budget per MPC), and still solve exactly."""
    from icjax.mpc import store

    problem = icjax.paper_problem(horizon=40)
    r = references.sine(40)
    mpcs = [MPC(problem), MPC(problem, formulation="sparse"), MPC(problem, solver="quadprog")]
    budget = 3 * max(store.nbytes(m._qp(40)) for m in mpcs)
    for m in mpcs:
        m.clear_cache()
    monkeypatch.setattr(store, "CACHE_BYTES", budget)
    costs = []
    for m in mpcs:
        tr = m.simulate(np.zeros(2), r)
        costs.append(float(icjax.tracking_cost(tr.x, tr.u, r, problem.Q, problem.R)))
        assert sum(o._store.nbytes for o in mpcs) <= budget
    assert len(mpcs[0]._store) < 40  # evicted (40 horizon lengths were built)
    np.testing.assert_allclose(costs, costs[2], rtol=1e-7)
