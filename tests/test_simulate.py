"""The jitted closed loop against a plain NumPy + HiGHS loop; vmap, flags and bad input."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax

P = icjax.paper_problem()
REFS = {name: f(150) for name, f in icjax.references.PAPER_REFERENCES.items()}


@pytest.fixture(scope="module")
def controllers():
    return {"ic": icjax.design_ic(P), "eic": icjax.design_eic(P), "lqr": icjax.design_lqr(P)}


def cost(tr, r):
    return float(icjax.tracking_cost(tr.x, tr.u, r, P.Q, P.R))


@pytest.mark.parametrize("kind", ["ic", "eic"])
@pytest.mark.parametrize("ref", list(REFS))
def test_closed_loop_equals_numpy_highs_loop(controllers, kind, ref):
    ctrl, r = controllers[kind], REFS[ref]
    tr = icjax.simulate(ctrl, np.zeros(2), r)
    lp = icjax.simulate(icjax.LPController(ctrl), np.zeros(2), r)  # HiGHS per step, window-sum feedforward
    x_ref = np.asarray(lp.x)
    J, J_ref = cost(tr, r), cost(lp, r)
    assert abs(J - J_ref) <= 1e-8 * J_ref, (J, J_ref)
    np.testing.assert_allclose(np.asarray(tr.x), x_ref, atol=1e-7)
    # no state or input constraint violated on the paper's references
    assert np.all(P.X.violation(np.asarray(tr.x)) <= 1e-9)
    assert np.all(P.U.violation(np.asarray(tr.u)) <= 1e-12)
    np.testing.assert_array_equal(np.asarray(tr.status), lp.status)


def test_saturated_lqr_is_the_clipped_tracking_law(controllers):
    ctrl, r = controllers["lqr"], REFS["sine"]
    tr = icjax.simulate(ctrl, np.zeros(2), r)
    l = np.asarray(icjax.feedforward(ctrl.law, r))
    x = np.zeros(2)
    for k in range(150):
        u = np.clip(np.asarray(ctrl.law.K) @ x + l[k], -1, 1)
        np.testing.assert_allclose(np.asarray(tr.u[k]), u, atol=1e-10)
        x = P.A @ x + P.B @ u
    assert bool(np.any(tr.saturated))


def test_trajectory_shapes_and_flags(controllers):
    r = REFS["step"]
    tr = icjax.simulate(controllers["eic"], np.zeros(2), r)
    assert tr.x.shape == (151, 2) and tr.u.shape == (150, 1) and tr.c.shape == (150, 2)
    assert tr.saturated.shape == tr.infeasible.shape == tr.filtered.shape == (150,)
    tr = icjax.simulate(controllers["ic"], np.zeros(2), r)
    assert tr.c.shape == (150,)
    assert np.all((np.asarray(tr.c) >= 0) & (np.asarray(tr.c) <= 1))


@pytest.mark.parametrize("kind", ["ic", "eic", "lqr"])
def test_vmap_equals_loop_of_single_runs(controllers, kind):
    ctrl = controllers[kind]
    rng = np.random.default_rng(0)
    refs = np.stack([REFS["sine"] * a for a in (0.3, 0.6, 0.9)] + [REFS["step"]])
    x0s = rng.uniform(-1, 1, (4, 2))
    batch = jax.jit(jax.vmap(lambda x0, r: icjax.simulate(ctrl, x0, r)))(x0s, refs)
    for i in range(4):
        single = icjax.simulate(ctrl, x0s[i], refs[i])
        np.testing.assert_allclose(np.asarray(batch.x[i]), np.asarray(single.x), atol=1e-12)
        np.testing.assert_array_equal(np.asarray(batch.infeasible[i]), np.asarray(single.infeasible))


def test_start_outside_the_domain_is_flagged_and_finite(controllers):
    x0 = np.array([9.9, 4.9])  # inside X, outside Omega_v
    assert not bool(controllers["ic"].omega_low.contains(x0))
    for kind in ("ic", "eic"):
        tr = icjax.simulate(controllers[kind], x0, REFS["sine"])
        assert bool(tr.infeasible[0])
        assert np.all(np.isfinite(np.asarray(tr.x))) and np.all(np.isfinite(np.asarray(tr.u)))


def test_reference_outside_the_domain_is_flagged(controllers):
    r = REFS["step"].copy()
    r[100:110] = [9.5, 4.5]  # inside X, outside Omega_v
    assert not np.any(controllers["ic"].omega_low.contains(r[100:110]))
    tr = icjax.simulate(controllers["ic"], np.zeros(2), r)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(tr.reference_outside)), np.arange(100, 110))
    ok = icjax.simulate(controllers["ic"], np.zeros(2), REFS["step"])
    assert not bool(np.any(ok.reference_outside))


@pytest.mark.parametrize(
    "x0,r,match",
    [
        (np.zeros(2), np.full((151, 2), np.nan), "reference contains NaN"),
        (np.zeros(2), np.zeros((151, 3)), r"reference must have shape \(M\+1, 2\) with M >= 1, got \(151, 3\)"),
        (np.zeros(2), np.zeros(151), r"reference must have shape \(M\+1, 2\) with M >= 1, got \(151,\)"),
        (np.zeros(2), np.zeros((1, 2)), r"reference must have shape \(M\+1, 2\) with M >= 1, got \(1, 2\)"),
        (np.zeros(2), np.zeros((2, 151, 2)), r"reference must have shape \(M\+1, 2\) with M >= 1, got \(2, 151, 2\)"),
        (np.zeros(3), np.zeros((151, 2)), r"x0 must have shape \(2,\), got \(3,\)"),
        (np.zeros((1, 2)), np.zeros((151, 2)), r"x0 must have shape \(2,\), got \(1, 2\)"),
        (np.array([np.inf, 0.0]), np.zeros((151, 2)), "x0 contains NaN"),
    ],
)
def test_bad_input(controllers, x0, r, match):
    with pytest.raises(ValueError, match=match):
        icjax.simulate(controllers["ic"], x0, r)


@pytest.mark.parametrize(
    "x0s,refs,w,match",
    [
        (np.zeros(2), np.zeros((1, 151, 2)), None, r"x0s must have shape \(B, 2\), got \(2,\)"),
        (np.zeros((4, 3)), np.zeros((4, 151, 2)), None, r"x0s must have shape \(B, 2\), got \(4, 3\)"),
        (
            np.zeros((4, 2)),
            np.zeros((3, 151, 2)),
            None,
            r"references must have shape \(4, M\+1, 2\) with M >= 1, got \(3, 151, 2\)",
        ),
        (np.zeros((4, 2)), np.zeros((151, 2)), None, r"references must have shape \(4, M\+1, 2\)"),
        (np.zeros((4, 2)), np.zeros((4, 1, 2)), None, r"references must have shape \(4, M\+1, 2\) with M >= 1"),
        (np.zeros((4, 2)), np.zeros((4, 151, 2)), np.zeros((4, 151, 2)), r"w must have shape \(4, 150, 2\)"),
        (np.zeros((4, 2)), np.full((4, 151, 2), np.inf), None, "references contains NaN or inf"),
    ],
)
def test_bad_batch_input(controllers, x0s, refs, w, match):
    with pytest.raises(ValueError, match=match):
        icjax.simulate_batch(controllers["ic"], x0s, refs, w=w)


def test_w_of_a_reference_that_is_not_2d_names_the_reference(controllers):
    with pytest.raises(ValueError, match=r"reference must have shape \(M\+1, 2\)"):
        icjax.simulate(controllers["lqr"], np.zeros(2), np.zeros(151), w=np.zeros((150, 2)))


@pytest.mark.parametrize("shape", [(151, 3), (151,), (1, 2), (0, 2), (2, 151, 2)])
def test_init_names_a_reference_of_the_wrong_shape(controllers, shape):
    for kind in ("ic", "lqr"):
        with pytest.raises(ValueError, match=rf"reference must have shape \(M\+1, 2\) with M >= 1, got {re.escape(str(shape))}"):
            icjax.init(controllers[kind], np.zeros(shape))


@pytest.mark.parametrize("shape", [(3,), (), (1, 2)])
def test_step_names_a_state_of_the_wrong_length(controllers, shape):
    ctrl = controllers["eic"]
    state = icjax.init(ctrl, REFS["sine"])
    want = rf"x must have shape \(2,\), got {re.escape(str(shape))}"
    with pytest.raises(ValueError, match=want):
        icjax.step(ctrl, state, np.zeros(shape))
    with pytest.raises(ValueError, match=want):  # at trace time under jit
        jax.jit(icjax.step)(ctrl, state, jnp.zeros(shape))
    with pytest.raises(ValueError, match=want):  # vmap: the per-example shape is named
        jax.vmap(lambda x: icjax.step(ctrl, state, x))(jnp.zeros((5,) + shape))


def test_step_names_a_state_reference_of_the_wrong_shape(controllers):
    ctrl = controllers["ic"]
    state = icjax.init(ctrl, REFS["sine"])._replace(reference=jnp.zeros((151, 3)))
    with pytest.raises(ValueError, match=r"state.reference must have shape \(M\+1, 2\) with M >= 1, got \(151, 3\)"):
        icjax.step(ctrl, state, np.zeros(2))


@pytest.mark.slow
def test_step_under_jit_and_vmap_with_the_checks(controllers):
    """The checks read static shapes only: vmap over states and x (per-example shapes), and
    over a stacked controller (leading axis on every array), gives the single jitted steps."""
    ctrl = controllers["ic"]
    refs = jnp.stack([REFS["sine"] * a for a in (0.3, 0.6, 0.9)])
    xs = jnp.array([[0.5, -0.2], [-1.0, 0.3], [2.0, 0.0]])
    states = jax.vmap(lambda r: icjax.init(ctrl, r))(refs)
    us, next_states, infos = jax.jit(jax.vmap(lambda s, x: icjax.step(ctrl, s, x)))(states, xs)
    assert us.shape == (3, 1) and next_states.reference.shape == (3, 151, 2)
    step = jax.jit(icjax.step)
    for i in range(3):
        u, state, info = step(ctrl, icjax.init(ctrl, refs[i]), xs[i])
        np.testing.assert_allclose(np.asarray(us[i]), np.asarray(u), atol=1e-12)
        assert int(infos.status[i]) == int(info.status) and int(next_states.k[i]) == int(state.k) == 1
    stacked = icjax.stack([ctrl, ctrl])
    state = icjax.init(ctrl, refs[0])
    both, _, _ = jax.vmap(icjax.step, in_axes=(0, None, None))(stacked, state, xs[0])
    np.testing.assert_allclose(np.asarray(both), np.tile(np.asarray(us[0]), (2, 1)), atol=1e-12)


def test_tracking_cost_is_eq1():
    rng = np.random.default_rng(0)
    x, u, r = rng.standard_normal((6, 2)), rng.standard_normal((5, 1)), rng.standard_normal((6, 2))
    Q, R = np.diag([1.0, 2.0]), np.array([[3.0]])
    direct = sum((x[k] - r[k]) @ Q @ (x[k] - r[k]) + u[k] @ R @ u[k] for k in range(5))
    direct += (x[5] - r[5]) @ Q @ (x[5] - r[5])
    assert float(icjax.tracking_cost(x, u, r, Q, R)) == pytest.approx(direct, rel=1e-12)


def test_step_api_in_a_python_loop_equals_simulate(controllers):
    """init/step driven from Python (as on hardware) gives simulate's inputs and status, and
    holds r_M with zero feedforward past the end of the reference."""
    for kind in ("ic", "eic"):
        ctrl, r = controllers[kind], REFS["sine"]
        tr = icjax.simulate(ctrl, np.zeros(2), r)
        state = icjax.init(ctrl, r)
        step = jax.jit(icjax.step)
        x = np.zeros(2)
        for k in range(150):
            u, state, info = step(ctrl, state, x)
            np.testing.assert_allclose(np.asarray(u), np.asarray(tr.u[k]), atol=1e-12)
            assert int(info.status) == int(tr.status[k])
            x = P.A @ x + P.B @ np.asarray(u)
        u_end, _, _ = step(ctrl, state, x)  # k = 150 = M: reference held, no feedforward
        again, _, _ = step(ctrl, state._replace(k=state.k + 5), x)
        np.testing.assert_array_equal(np.asarray(u_end), np.asarray(again))


@pytest.mark.slow
def test_the_trajectory_records_the_deciding_pair(controllers):
    """Trajectory.pair: eIC's deciding pair at every step is the one `interpolate` picks at that
    step's state (1 exactly where the Omega_s-Omega_o LP is feasible), IC's is 0 and the LQR's
    -1; a decoupled controller records one per part, the parts' own."""
    r = REFS["sine"]
    tr = icjax.simulate(controllers["eic"], np.zeros(2), r)
    pair = np.asarray(tr.pair)
    assert pair.dtype == np.int8 and pair.shape == (150,) and set(np.unique(pair)) == {0, 1}  # both pairs decide on the sine
    dec = jax.vmap(lambda x, rk: icjax.interpolate(controllers["eic"], x, rk))(tr.x[:-1], jnp.asarray(r[:-1]))
    np.testing.assert_array_equal(pair, np.asarray(dec.pair))
    c = np.asarray(tr.c)
    assert np.all(c[pair == 1, 0] == 0) and np.all(c[pair == 0, 1] == 0)  # the other pair's coefficient is 0
    assert not np.any(icjax.simulate(controllers["ic"], np.zeros(2), r).pair)
    assert np.all(np.asarray(icjax.simulate(controllers["lqr"], np.zeros(2), r).pair) == -1)
    both = icjax.decoupled([controllers["eic"], controllers["lqr"]])
    tr2 = icjax.simulate(both, np.zeros(4), np.concatenate([r, r], axis=1))
    np.testing.assert_array_equal(np.asarray(tr2.pair), np.stack([pair, np.full(150, -1)], axis=1))
    assert icjax.MPC(P.with_horizon(10)).simulate(np.zeros(2), r[:11]).pair is None  # host controllers: none


def test_status_bits_and_boolean_views(controllers):
    tr = icjax.simulate(controllers["ic"], np.zeros(2), REFS["sine"])
    status = np.asarray(tr.status)
    assert status.dtype == np.int8
    np.testing.assert_array_equal(np.asarray(tr.saturated), (status & icjax.Status.SATURATED) != 0)
    np.testing.assert_array_equal(np.asarray(tr.infeasible), (status & icjax.Status.INFEASIBLE) != 0)
    assert int(np.sum(tr.infeasible)) == 9 and bool(np.any(tr.saturated))  # README: 9 infeasible steps on the sine
    assert not np.any(tr.filtered) and not np.any(tr.empty) and not np.any(tr.qp_failed)


@pytest.mark.parametrize("kind", ["ic", pytest.param("eic", marks=pytest.mark.slow), "lqr"])
def test_grad_through_the_closed_loop(controllers, kind):
    """d J / d (reference amplitude) by jax.grad equals a central difference."""
    ctrl = controllers[kind]
    r0 = jnp.asarray(REFS["sine"])

    def J(a):
        tr = icjax.simulate(ctrl, jnp.array([0.5, -0.2]), a * r0)
        return icjax.tracking_cost(tr.x, tr.u, a * r0, P.Q, P.R)

    g = float(jax.grad(J)(0.8))
    h = 1e-6
    fd = float((J(0.8 + h) - J(0.8 - h)) / (2 * h))
    assert np.isfinite(g) and abs(g - fd) <= 1e-6 * abs(fd)
