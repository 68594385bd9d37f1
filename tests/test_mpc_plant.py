"""The MPC's host loop around a plant model (``plant=``, ``output=``) and per-axis MPCs as one."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax import MPC, references
from icjax import quadrotor as q


@pytest.fixture(scope="module")
def paper():
    return icjax.paper_problem(horizon=40)


def test_linear_plant_equals_the_model_loop(paper):
    """``plant = A x + B u + w`` gives today's loop to 1e-12, nominal and disturbed, one and a batch."""
    A, B = paper.A, paper.B
    plant = lambda x, u, w: A @ x + B @ u + w
    r = references.sine(40, amplitude=6.0)
    w = np.random.default_rng(0).uniform(-0.05, 0.05, (40, 2))
    mpc = MPC(paper)
    for wk in (None, w):
        ref = mpc.simulate(np.zeros(2), r, w=wk)
        got = mpc.simulate(np.zeros(2), r, w=wk, plant=plant)
        np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.u, ref.u, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got.status, ref.status)
        np.testing.assert_allclose(got.plant_x, got.x, rtol=0, atol=0)  # output = identity
        assert ref.plant_x is None
    x0s = np.array([[0.0, 0.0], [2.0, -1.0]])
    batch = mpc.simulate_batch(x0s, r, w=np.stack([w, -w]), plant=plant)
    for b in range(2):
        one = mpc.simulate(x0s[b], r, w=(w, -w)[b])
        np.testing.assert_allclose(batch.x[b], one.x, rtol=0, atol=1e-12)


def test_outputs_and_plant_states():
    """A plant with a state the controller does not see (an input lag): ``x`` holds the outputs,
    ``plant_x`` the plant's states, and the loop is the written-out one."""
    p = icjax.paper_problem(horizon=20)
    A, B = p.A, p.B

    def plant(x, u, w):  # x = (x1, x2, u_prev): the input acts one step late
        return jnp.concatenate([A @ x[:2] + B @ x[2:] + w, u])

    output = lambda x: x[:2]
    r = references.step(20, low=-2.0, high=2.0)
    mpc = MPC(p)
    tr = mpc.simulate(np.zeros(3), r, plant=plant, output=output)
    assert tr.plant_x.shape == (21, 3) and tr.x.shape == (21, 2)
    np.testing.assert_array_equal(tr.x, tr.plant_x[:, :2])
    x = np.zeros(3)
    for k in range(20):  # the same loop by hand, from the MPC's own QP solves
        U, sol = mpc.solve_qp(x[:2], r, k)
        np.testing.assert_allclose(tr.u[k], U[0], atol=1e-8)
        x = np.concatenate([A @ x[:2] + B @ x[2:], tr.u[k]])
    np.testing.assert_allclose(tr.plant_x[-1], x, atol=1e-12)


def test_bad_plant_arguments(paper):
    r = references.sine(40)
    mpc = MPC(paper)
    with pytest.raises(ValueError, match="output= needs plant="):
        mpc.simulate(np.zeros(2), r, output=lambda x: x)
    with pytest.raises(ValueError, match="plant"):
        mpc.simulate(np.zeros(2), r, plant=lambda x, u, w: x[:1])
    with pytest.raises(ValueError, match="w must have shape"):
        mpc.simulate(np.zeros(2), r, w=np.zeros((39, 2)), plant=lambda x, u, w: x)
    with pytest.raises(ValueError, match="outside the state constraint set X"):
        mpc.simulate(np.array([20.0, 0.0]), r, plant=lambda x, u, w: x)


@pytest.mark.slow
def test_decoupled_mpcs_equal_the_axes_alone():
    """Per-axis MPCs as one (`icjax.decoupled`): one MPC on the block-diagonal problem, whose
    closed loop equals the two axes simulated separately."""
    lateral, vertical = q.axis_problems(N=30)
    mpcs = [MPC(lateral), MPC(vertical)]
    both = icjax.decoupled(mpcs)
    assert isinstance(both, MPC) and both.problem.n == 4 and both.problem.m == 2
    ry = references.min_jerk(np.array([[0.0], [1.5]]), np.array([0.0, 0.6]), 0.01, M=60)
    rz = references.min_jerk(np.array([[0.0], [-0.5]]), np.array([0.1, 0.6]), 0.01, M=60)
    ref_y = np.stack([ry[0][:, 0], ry[1][:, 0]], axis=1)
    ref_z = np.stack([rz[0][:, 0], rz[1][:, 0]], axis=1)
    together = both.simulate(np.zeros(4), np.concatenate([ref_y, ref_z], axis=1))
    alone = [m.simulate(np.zeros(2), r) for m, r in zip(mpcs, (ref_y, ref_z))]
    np.testing.assert_allclose(together.x, np.concatenate([a.x for a in alone], axis=1), atol=1e-9)
    np.testing.assert_allclose(together.u, np.concatenate([a.u for a in alone], axis=1), atol=1e-9)
    with pytest.raises(ValueError, match="differ in solver"):
        icjax.decoupled([MPC(lateral), MPC(vertical, solver="piqp")])
    with pytest.raises(TypeError):
        icjax.decoupled([MPC(lateral), icjax.design_lqr(icjax.paper_problem())])  # an MPC beside a JAX controller


def test_decoupled_mpc_flies_the_cascade():
    """The two-axis MPC around the nonlinear Crazyflie cascade: the loop runs (outputs in x, the
    7-state vehicle in plant_x), no failed QP, and it follows the step scenario."""
    lateral, vertical = q.axis_problems(N=50)
    mpc = icjax.decoupled([MPC(lateral), MPC(vertical)])
    r = references.crazyflie_step(M=300)
    tr = mpc.simulate(q.hover_state(), r, plant=q.cascade_plant(), output=q.output)
    assert tr.plant_x.shape == (301, 7) and tr.x.shape == (301, 4)
    np.testing.assert_allclose(tr.x, np.asarray(q.output(tr.plant_x)), atol=0)
    assert not tr.qp_failed.any()
    assert abs(tr.x[-1, 0] - 1.5) < 0.05 and abs(tr.x[-1, 2] + 0.5) < 0.05  # arrived (y, z)


@pytest.mark.slow
def test_monte_carlo_of_the_mpc_around_a_plant():
    """`monte_carlo` of an MPC with ``plant=``: the runs of the study are its own closed loops."""
    lateral, vertical = q.axis_problems(N=30)
    mpc = icjax.decoupled([MPC(lateral), MPC(vertical)])
    family = references.waypoint_family(M=60, x0="plant", n_waypoints=2)
    plant = q.cascade_plant()
    study = icjax.monte_carlo(mpc, family, 3, key=5, plant=plant, output=q.output, progress=False)
    for i in range(3):
        x0, r = family(jax.random.fold_in(jax.random.key(5), i))
        tr = mpc.simulate(np.asarray(x0), np.asarray(r), plant=plant, output=q.output)
        J = float(icjax.tracking_cost(tr.x, tr.u, np.asarray(r), mpc.problem.Q, mpc.problem.R))
        assert study.summary.cost[i] == pytest.approx(J, rel=1e-12)
