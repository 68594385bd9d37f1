"""The MPC's two formulations and its default on plants where the condensed QP is ill-conditioned.

The reference is quadprog's exact (Goldfarb-Idnani) solve of the condensed QP, as the issue asks;
where quadprog's condensed solve is out of reach (N = 800 with a shrinking horizon: one dense QP
per horizon length) it is DAQP's exact solve of the condensed form. Every comparison runs the
same closed loops (same starts, references and disturbances).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import icjax
import icjax.quadrotor
from icjax import MPC
from icjax.examples import integrator_chain, mpc_runs, random_plant


def costs(traj, refs, problem) -> np.ndarray:
    e = traj.x - refs
    return np.einsum("bki,ij,bkj->b", e, problem.Q, e) + np.einsum("bki,ij,bkj->b", traj.u, problem.R, traj.u)


def chain(order: int, N: int) -> icjax.TrackingProblem:
    p = integrator_chain(order, dt=0.3)
    return icjax.TrackingProblem(p.A, p.B, p.X, p.U, p.Q, p.R, horizon=N)


def vertex_w(problem, runs: int, M: int, seed: int) -> np.ndarray:
    corner = problem.W.g[: problem.n]  # a symmetric box: [I; -I] w <= [c; c]
    return np.random.default_rng(seed).choice([-1.0, 1.0], size=(runs, M, problem.n)) * corner


def compare(problem, x0s, refs, w=None, tighten=False, **configs):
    """Closed loops of quadprog (condensed) and of each configuration: their costs and failures."""
    ref = MPC(problem, solver="quadprog", formulation="condensed", tighten=tighten).simulate_batch(x0s, refs, w=w)
    assert not ref.qp_failed.any()
    J0 = costs(ref, refs, problem)
    out = {}
    for name, kw in configs.items():
        tr = MPC(problem, tighten=tighten, **kw).simulate_batch(x0s, refs, w=w)
        out[name] = (np.max(np.abs(costs(tr, refs, problem) - J0) / J0), int(tr.qp_failed.sum()), tr)
    return out


FORMS = dict(
    default={},
    condensed=dict(formulation="condensed"),
    sparse=dict(formulation="sparse"),
    proxsuite_sparse=dict(solver="proxsuite", formulation="sparse"),
)


@pytest.mark.slow
@pytest.mark.parametrize("order, N", [(4, 150), (5, 120), (6, 90), (8, 60)])
def test_default_never_fails_on_integrator_chains(order, N):
    """dt = 0.3 chains (cond(H) of the condensed form 7.7e9 .. 6.2e10): the default (DAQP on the
    condensed form where cond(H) <= 2e10, orders 4 and 8, else PIQP on the sparse form) and the
    other exact backends on both forms have no failed step and
    the cost of quadprog's exact condensed solve to 1e-6; the other exact backends on both forms
    agree. (`experiments/mpc_formulations.py` runs 50 loops of each.)"""
    problem = chain(order, N)
    x0s, refs = mpc_runs(problem, 3, 150, seed=order)
    # the default is the auto solver of the form it picks: its loop is that form's loop, step for step
    default, picked = MPC(problem), MPC(problem, formulation=MPC(problem).formulation)
    assert (default.solver, default.formulation, default.warm_start) == (picked.solver, picked.formulation, picked.warm_start)
    res = compare(problem, x0s, refs, **{k: v for k, v in FORMS.items() if k != "default"})
    for name, (rel, failed, _) in res.items():
        assert failed == 0, name
        assert rel <= 1e-6, (name, rel)


def test_piqp_stall_at_its_rounding_floor_is_accepted():
    """Run 13, step 17 of experiments/mpc_formulations.py on the 8-chain (cond(H) 1.1e10; the
    sparse form on PIQP, the default there while the cut-off was 1e10): PIQP stopped at max_iter with a primal residual of 2.6e-9 against
    eps_abs = 2e-9, and the step was flagged QP_FAILED. Accepted within 10 eps_abs, its first input
    equals DAQP's exact active-set solve of the condensed QP (quadprog, 6e-7 away on its own
    loop, calls this state infeasible: it lies on the edge of the feasible set)."""
    problem = chain(8, 60)
    x0s, refs = mpc_runs(problem, 50, 150, seed=11)
    mpc = MPC(problem, solver="piqp", formulation="sparse")
    tr = mpc.simulate(x0s[13], refs[13])
    assert int(tr.qp_failed.sum()) == 0
    x17 = np.asarray(tr.x)[17]
    u, sol = mpc.solve_qp(x17, refs[13], 17)
    u_exact, sol_exact = MPC(problem, solver="daqp", formulation="condensed").solve_qp(x17, refs[13], 17)
    assert sol.ok and sol_exact.ok
    np.testing.assert_allclose(u[0], u_exact[0], atol=1e-6)  # the applied input (later moves of the plan are ill-determined)


@pytest.mark.parametrize("order, N", [(5, 120), (8, 60)])
def test_proxsuite_condensed_fails_where_the_default_does_not(order, N):
    """The contrast: ProxSuite on the condensed form (the former default) fails every step of the
    full-horizon QPs of the chains, where the default solves them all."""
    problem = chain(order, N)
    x0s, refs = mpc_runs(problem, 1, N, seed=order)
    refs = refs[:, :11]  # 10 steps, each the full horizon N (receding)
    bad = MPC(problem, solver="proxsuite", formulation="condensed", shrinking=False).simulate_batch(x0s, refs)
    good = MPC(problem, shrinking=False).simulate_batch(x0s, refs)
    assert bad.qp_failed.sum() >= 5 and not good.qp_failed.any()


@pytest.mark.parametrize("plant", ["paper", "3-D"])
@pytest.mark.parametrize("tighten", [False, True])
def test_formulations_agree(plant, tighten):
    """Paper example and the 3-D plant, nominal and constraint-tightened under W with vertex
    disturbances: sparse = condensed = quadprog to 1e-6 in J, no failed step."""
    if plant == "paper":
        problem, W, N = icjax.paper_problem(), 0.05, 60
    else:
        problem, W, N = random_plant(3, 1, 1), 0.02, 30
    problem = icjax.TrackingProblem(problem.A, problem.B, problem.X, problem.U, problem.Q, problem.R, horizon=N)
    w = None
    if tighten:
        problem = problem.with_disturbance(icjax.Polytope.box(-W * np.ones(problem.n), W * np.ones(problem.n)))
    probe = MPC(problem, solver="quadprog", formulation="condensed", tighten=tighten)
    x0s, refs = mpc_runs(problem, 3, N, seed=7, mpc=probe)
    if tighten:
        w = vertex_w(problem, len(x0s), N, seed=3)
    res = compare(problem, x0s, refs, w=w, tighten=tighten, **FORMS)
    for name, (rel, failed, tr) in res.items():
        assert failed == 0, name
        assert rel <= 1e-6, (name, rel)
        if tighten:  # the robust MPC holds X under every disturbance sequence in W
            assert np.max(problem.X.F @ tr.x.reshape(-1, problem.n).T - problem.X.g[:, None]) <= 1e-7


@pytest.mark.slow
def test_horizon_800_disturbed():
    """N = 800 on the Crazyflie axis (double integrator at 0.01 s, |p| <= 2, |v| <= 5, |a| <= 5),
    1000 steps of a disturbed closed loop (vertex-switching gusts of +-1 m/s^2), shrinking: the
    default (sparse form, by size) solves every step, and the input it applies equals DAQP's exact
    condensed solve of the same QP to 1e-6 at 23 of its states (N_k from 800 down to 1). (The
    exact loop itself took 94 s: DAQP sets up a new 800-variable workspace at every length.)"""
    A, B = icjax.quadrotor.double_integrator(0.01)
    problem = icjax.TrackingProblem(
        A,
        B,
        icjax.Polytope.box([-2.0, -5.0], [2.0, 5.0]),
        icjax.Polytope.box([-5.0], [5.0]),
        np.diag([1.0, 0.05]),
        np.array([[2e-3]]),
        horizon=800,
    )
    M = 1000
    t = np.arange(M + 1) * 0.01
    om = 2 * np.pi * 0.25
    r = np.stack([1.6 * np.sin(om * t), 1.6 * om * np.cos(om * t)], axis=1)
    w = np.random.default_rng(0).choice([-1.0, 1.0], size=(M, 2)) * [0.5e-4, 1e-2]
    default = MPC(problem)
    assert default.formulation == "sparse" and "N m = 800" in default.choice
    tr = default.simulate(np.zeros(2), r, w=w)
    assert not tr.qp_failed.any()
    exact = MPC(problem, solver="daqp", formulation="condensed")
    steps = [0, 1, 50, 100, 150, 199, 200, 201, *range(250, 1000, 50)]  # N_k = 800 on the first 201
    for k in steps:
        u, sol = default.solve_qp(np.asarray(tr.x)[k], r, k)
        u_exact, sol_exact = exact.solve_qp(np.asarray(tr.x)[k], r, k)
        assert sol.ok and sol_exact.ok, k
        np.testing.assert_allclose(np.asarray(tr.u)[k], u_exact[0], atol=1e-6, err_msg=f"step {k}")
        np.testing.assert_allclose(u[0], u_exact[0], atol=1e-6, err_msg=f"step {k}")
    assert len(steps) == 23
    # the constraints hold (the gusts are small enough for this loop; MPC is nominal here)
    assert np.all(np.abs(tr.u) <= 5 + 1e-7)


def test_auto_rule():
    """The documented rule: condensed while small and well conditioned, else sparse."""
    paper = icjax.paper_problem()
    assert MPC(paper).formulation == "condensed" and MPC(paper).solver == "daqp"
    assert MPC(chain(5, 120)).formulation == "sparse" and "cond(H) = 6.2e+10" in MPC(chain(5, 120)).choice
    assert MPC(chain(8, 60)).formulation == "condensed"  # cond(H) = 1.1e10, under the cut-off 2e10
    A, B = icjax.quadrotor.double_integrator(0.01)
    axis = icjax.TrackingProblem(
        A,
        B,
        icjax.Polytope.box([-2.0, -5.0], [2.0, 5.0]),
        icjax.Polytope.box([-5.0], [5.0]),
        np.diag([1.0, 0.05]),
        np.array([[2e-3]]),
        horizon=400,
    )
    assert MPC(axis).formulation == "sparse" and MPC(axis).solver == "piqp"  # shrinking: one QP per length
    assert MPC(axis, shrinking=False).formulation == "condensed"  # fixed horizon: one dense QP
    assert MPC(paper, solver="proxsuite").warm_start == "none" and MPC(paper).warm_start == "shift"


def test_bad_arguments():
    p = icjax.paper_problem()
    with pytest.raises(ValueError, match="formulation"):
        MPC(p, formulation="banded")
    with pytest.raises(ValueError, match="tol"):
        MPC(p, tol=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        MPC(p, max_iter=0)
    with pytest.raises(ValueError, match="has no setting 'eps_nope'"):
        MPC(p, solver="proxsuite", solver_options=dict(eps_nope=1.0))
    with pytest.raises(ValueError, match="has no setting 'eps_nope'"):
        MPC(p, solver="daqp", solver_options=dict(eps_nope=1.0))


def test_rate_axis_at_800_condenses_and_equals_the_sparse_solve():
    """The rate model's axis at N = 800 (cond(H) = 1.5e10, under the cut-off 2e10; it went to
    PIQP at 1.85x DAQP's time a step while the cut-off was 1e10): the default is DAQP on the condensed form,
    its disturbed receding loop fails no step and has the J of PIQP's sparse solve, an
    independent backend on the other form, to 1e-7; both axes as one QP (1600 variables) stay
    sparse."""
    lateral, vertical = icjax.quadrotor.vehicle_problems(800, model="rate")
    default = MPC(lateral, shrinking=False)
    assert (default.solver, default.formulation) == ("daqp", "condensed") and "cond(H) = 1.5e+10" in default.choice
    M = 60
    t = np.arange(M + 1) * 0.01
    om = 2 * np.pi * 0.25
    r = np.stack([1.5 * np.sin(om * t), 1.5 * om * np.cos(om * t), -1.5 * om**2 * np.sin(om * t)], axis=1)
    w = np.random.default_rng(2).choice([-1.0, 1.0], size=(M, 3)) * [1.2e-4, 0.017, 0.0]
    sparse = MPC(lateral, shrinking=False, solver="piqp", formulation="sparse")
    trs = [mpc.simulate(np.zeros(3), r, w=w) for mpc in (default, sparse)]
    J = [float(np.sum((tr.x - r) @ lateral.Q * (tr.x - r)) + np.sum(tr.u @ lateral.R * tr.u)) for tr in trs]
    assert not any(tr.qp_failed.any() for tr in trs)
    assert abs(J[0] - J[1]) <= 1e-7 * J[1], J
    both = MPC(
        icjax.TrackingProblem(
            scipy.linalg.block_diag(lateral.A, vertical.A),
            scipy.linalg.block_diag(lateral.B, vertical.B),
            icjax.Polytope.product([lateral.X, vertical.X]),
            icjax.Polytope.product([lateral.U, vertical.U]),
            scipy.linalg.block_diag(lateral.Q, vertical.Q),
            scipy.linalg.block_diag(lateral.R, vertical.R),
            horizon=800,
            tail=lateral.tail,
        ),
        shrinking=False,
    )
    assert both.formulation == "sparse" and "N m = 1600 > 1000" in both.choice
