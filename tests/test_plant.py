"""Closed loops around a plant model (``plant=``, ``output=``): the linear plant is today's loop,
a nonlinear plant equals a separately written Python loop of ``icjax.step`` (and the HiGHS loop
of ``LPController``), under jit, vmap and grad (against central differences), and bad plants
are named before anything is traced."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from axes import axis_controllers
from icjax import quadrotor as q

P = icjax.paper_problem()
A, B = P.A, P.B
SINE = icjax.references.sine(150)
KINDS = {"ic": icjax.design_ic, "eic": icjax.design_eic, "lqr": icjax.design_lqr}


@pytest.fixture(scope="module")
def designs():
    return {f"{k}{'-safe' if safe else ''}": f(P, safe=safe) for k, f in KINDS.items() for safe in (False, True)}


def linear(x, u, w):
    return A @ x + B @ u + w


def lagged(x, u, w):
    """The paper's plant behind a first-order actuator, with a soft nonlinearity: plant state
    ``(x1, x2, a)``, the controller sees ``(x1, x2)``."""
    s, a = x[:2], x[2]
    s_next = A @ s + B[:, 0] * a + 0.02 * jnp.sin(s) + w
    return jnp.concatenate([s_next, (0.6 * a + 0.4 * u[0])[None]])


def first_two(x):
    return x[:2]


def python_loop(ctrl, x0, r, w, plant, output):
    """The closed loop written out: ``icjax.step`` at ``output(x)``, then ``plant``, in Python."""
    step = jax.jit(lambda state, y: icjax.step(ctrl, state, y))  # closed over: a cheap dispatch per step
    plant, output = jax.jit(plant), jax.jit(output)
    state, x = icjax.init(ctrl, r), jnp.asarray(x0)
    xs, ys, us, cs, status = [x], [], [], [], []
    for k in range(len(r) - 1):
        y = output(x)
        u, state, info = step(state, y)
        x = plant(x, u, w[k])
        xs.append(x), ys.append(y), us.append(u), cs.append(info.c), status.append(int(info.status))
    ys.append(output(x))
    return np.array(xs), np.array(ys), np.array(us), np.array(cs), np.array(status)


def assert_same_loop(a, b, atol=1e-12):
    for field in ("x", "u", "c", "plant_x"):
        np.testing.assert_allclose(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)), atol=atol, err_msg=field)
    for field in ("status", "reference_outside", "pivots"):
        np.testing.assert_array_equal(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)), err_msg=field)


@pytest.mark.parametrize(
    "name", ["ic", "ic-safe", *(pytest.param(n, marks=pytest.mark.slow) for n in ("eic", "eic-safe")), "lqr", "lqr-safe"]
)
def test_a_linear_plant_is_the_default_loop(designs, name):
    """``plant = A x + B u + w`` gives today's closed loop to 1e-12, ``plant_x`` the same states
    and ``x`` their identity output; without a plant ``plant_x`` is None."""
    ctrl = designs[name]
    w = np.random.default_rng(0).uniform(-0.05, 0.05, (150, 2))
    x0 = 0.9 * ctrl.domain.vertices()[0]
    ref = icjax.simulate(ctrl, x0, SINE, w=w)
    got = icjax.simulate(ctrl, x0, SINE, w=w, plant=linear)
    assert ref.plant_x is None
    assert_same_loop(got, dataclasses.replace(ref, plant_x=ref.x))
    assert bool(np.any(ref.saturated))  # constraints act: not a trivially linear loop


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ic-safe", "eic"])
def test_a_linear_plant_is_the_default_loop_of_a_chunked_batch(designs, name):
    """300 runs (two chunks of 256, the last padded), with disturbances, and without them
    (the plant then gets zeros)."""
    ctrl = designs[name]
    rng = np.random.default_rng(0)
    refs, _ = icjax.references.random_references(rng, 300, N=60, domain=ctrl.domain)
    V = ctrl.domain.vertices()
    x0s = 0.9 * V[rng.integers(0, len(V), 300)]
    ws = rng.uniform(-0.05, 0.05, (300, 60, 2))
    for w in (ws, None):
        ref = icjax.simulate_batch(ctrl, x0s, refs, w=w)
        got = icjax.simulate_batch(ctrl, x0s, refs, w=w, plant=linear, output=lambda x: x)
        assert_same_loop(got, dataclasses.replace(ref, plant_x=ref.x))
        assert bool(np.any(ref.saturated))


@pytest.mark.parametrize("name", ["ic", pytest.param("eic-safe", marks=pytest.mark.slow), "lqr"])
def test_a_nonlinear_plant_equals_the_loop_written_out(designs, name):
    """x in the controller's coordinates (the outputs it saw), plant_x the plant's states, u, c
    and the status bits as a Python loop of icjax.step around the plant."""
    ctrl = designs[name]
    x0 = np.array([1.0, -0.5, 0.3])
    w = np.random.default_rng(1).uniform(-0.05, 0.05, (150, 2))
    tr = icjax.simulate(ctrl, x0, SINE, w=w, plant=lagged, output=first_two)
    xs, ys, us, cs, status = python_loop(ctrl, x0, SINE, w, lagged, first_two)
    assert tr.x.shape == (151, 2) and tr.plant_x.shape == (151, 3)
    np.testing.assert_allclose(np.asarray(tr.plant_x), xs, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.x), ys, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.u), us, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.c), cs, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(tr.status), status)
    # the lag changes the loop: not today's trajectory
    assert np.max(np.abs(np.asarray(tr.x) - np.asarray(icjax.simulate(ctrl, x0[:2], SINE, w=w).x))) > 0.1
    # summarize on the outputs is the cost (1) of the outputs
    J = float(icjax.summarize(tr, SINE, P).cost)
    assert J == pytest.approx(float(icjax.tracking_cost(ys, us, SINE, P.Q, P.R)), rel=1e-12)


def test_without_w_the_plant_gets_zeros_of_the_controller_size(designs):
    seen = []

    def plant(x, u, w):
        seen.append((w.shape, w.dtype))
        return lagged(x, u, w)

    tr = icjax.simulate(designs["ic"], np.array([1.0, -0.5, 0.3]), SINE, plant=plant, output=first_two)
    assert set(seen) == {((2,), np.dtype(np.float64))}
    xs = python_loop(designs["ic"], np.array([1.0, -0.5, 0.3]), SINE, np.zeros((150, 2)), lagged, first_two)[0]
    np.testing.assert_allclose(np.asarray(tr.plant_x), xs, atol=1e-12)


def test_the_lp_loop_takes_the_plant_too(designs):
    """LPController (HiGHS per step, NumPy loop) around the same plant: the same closed loop."""
    ctrl = designs["ic"]
    x0, w = np.array([1.0, -0.5, 0.3]), np.random.default_rng(2).uniform(-0.05, 0.05, (150, 2))
    tr = icjax.simulate(ctrl, x0, SINE, w=w, plant=lagged, output=first_two)
    lp = icjax.simulate(icjax.LPController(ctrl), x0, SINE, w=w, plant=lagged, output=first_two)
    np.testing.assert_allclose(lp.plant_x, np.asarray(tr.plant_x), atol=1e-7)
    np.testing.assert_allclose(lp.x, np.asarray(tr.x), atol=1e-7)
    np.testing.assert_array_equal(lp.status, np.asarray(tr.status))


@pytest.mark.slow
def test_jit_and_vmap_around_a_nonlinear_plant(designs):
    ctrl = designs["eic-safe"]
    rng = np.random.default_rng(3)
    x0s = np.concatenate([rng.uniform(-2, 2, (5, 2)), rng.uniform(-0.5, 0.5, (5, 1))], axis=1)
    refs = np.stack([SINE * a for a in (0.2, 0.4, 0.6, 0.8, 0.95)])
    ws = rng.uniform(-0.05, 0.05, (5, 150, 2))
    run = lambda x0, r, w: icjax.simulate(ctrl, x0, r, w=w, plant=lagged, output=first_two)
    mapped = jax.jit(jax.vmap(run))(x0s, refs, ws)
    batch = icjax.simulate_batch(ctrl, x0s, refs, w=ws, plant=lagged, output=first_two)
    assert_same_loop(mapped, batch)
    for i in range(5):
        single = run(x0s[i], refs[i], ws[i])
        assert_same_loop(jax.tree_util.tree_map(lambda a, i=i: a[i], batch), single)


@pytest.mark.slow
def test_gradient_through_a_nonlinear_plant(designs):
    """dJ/dx0 (the plant's start) and dJ/d log(R_low) through icjax.redesign: jax.grad equals
    central differences."""
    ctrl = designs["ic"]
    r = jnp.asarray(0.8 * SINE)

    def J(x0, log_r):
        c = icjax.redesign(ctrl, low=(ctrl.weights["low"][0], jnp.exp(log_r) * ctrl.weights["low"][1]))
        tr = icjax.simulate(c, x0, r, plant=lagged, output=first_two)
        return icjax.tracking_cost(tr.x, tr.u, r, P.Q, P.R)

    x0 = jnp.array([0.5, -0.2, 0.1])
    J_of = jax.jit(J)
    g, g_r = jax.jit(jax.grad(J, argnums=(0, 1)))(x0, 0.0)
    h = 1e-6
    fd = np.array([(J_of(x0 + h * e, 0.0) - J_of(x0 - h * e, 0.0)) / (2 * h) for e in jnp.eye(3)])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    assert np.all(np.abs(np.asarray(g)) > 1e-3)  # every coordinate of the plant's start matters
    fd_r = float((J_of(x0, h) - J_of(x0, -h)) / (2 * h))
    assert abs(float(g_r) - fd_r) <= 1e-4 * abs(fd_r) and abs(fd_r) > 1e-3


@pytest.mark.slow  # ~10-15 s; test_monte_carlo's plant study runs the same loop in the quick loop
def test_decoupled_axes_around_the_crazyflie_cascade():
    """The issue's case: one IC per axis (lateral, vertical) around the nonlinear 7-state
    cascade with gusts (w (M, 2) for a controller state of 4), close to the loop on the model.
    (That such a loop is the loop written out: test_a_nonlinear_plant_equals_the_loop_written_out
    for a plant, tests/test_decoupled.py for the parts, and test_monte_carlo's
    test_a_plant_study_equals_regenerated_runs for this decoupled controller, cascade and gusts.)"""
    axes = axis_controllers()
    ctrl = icjax.decoupled([axes["lateral-ic"], axes["vertical-ic-safe"]])
    plant = q.cascade_plant()
    x0, r, w = jax.jit(icjax.references.waypoint_family(M=100, x0="plant", gusts=True))(jax.random.key(4))
    tr = icjax.simulate(ctrl, x0, r, w=w, plant=plant, output=q.output)
    np.testing.assert_array_equal(np.asarray(tr.x), np.asarray(q.output(tr.plant_x)))
    assert tr.plant_x.shape == (101, 7) and tr.c.shape == (100, 2)
    # the vehicle flies as the axes' double-integrator model does (gusts and the roll loop
    # move it by a few cm), and it rolled: the cascade acted
    model = icjax.simulate(ctrl, q.output(x0), r)
    apart = np.max(np.abs(np.asarray(tr.x - model.x)[:, [0, 2]]))
    assert 1e-3 < apart < 0.06, apart
    assert np.max(np.abs(np.asarray(tr.plant_x[:, 2]))) > 0.05


def _state3(x, u, w):
    return x


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(plant=lambda x, u, w: x[:2]), r"plant\(x, u, w\) must return the next plant state, of x0's shape \(3,\)"),
        (
            dict(plant=lambda x, u, w: x.astype(jnp.float32)),
            r"plant\(x, u, w\) must return .* dtype float64; got shape \(3,\) and dtype float32",
        ),
        (dict(plant=lambda x, u, w: x @ u), r"plant\(x, u, w\) failed for x of shape \(3,\) \(x0\), u \(1,\) and w \(2,\)"),
        (dict(plant=_state3), r"output\(x\) must return the controller's state, shape \(2,\) .* got shape \(3,\) .*pass output="),
        (dict(plant=_state3, output=lambda x: x[:1]), r"output\(x\) must return the controller's state, shape \(2,\)"),
        (dict(plant=_state3, output=first_two, w=np.zeros((149, 2))), r"w must have shape \(150, \.\.\.\)"),
        (dict(plant="A x + B u"), "plant must be a function"),
    ],
)
def test_bad_plants_are_named(designs, kwargs, match):
    with pytest.raises(ValueError, match=match):
        icjax.simulate(designs["ic"], np.zeros(3), SINE, **kwargs)


def test_bad_plant_arguments_of_a_batch_and_without_a_plant(designs):
    with pytest.raises(ValueError, match="output= needs plant="):
        icjax.simulate(designs["ic"], np.zeros(2), SINE, output=first_two)
    with pytest.raises(ValueError, match=r"x0s must have shape \(B, \.\.\.\)"):
        icjax.simulate_batch(designs["ic"], np.zeros(()), SINE[None], plant=lagged, output=first_two)
    with pytest.raises(ValueError, match=r"w must have shape \(4, 150, \.\.\.\)"):
        icjax.simulate_batch(
            designs["ic"], np.zeros((4, 3)), np.stack([SINE] * 4), w=np.zeros((4, 2)), plant=lagged, output=first_two
        )
    with pytest.raises(ValueError, match=r"output\(x\) must return the controller's state, shape \(2,\)"):
        icjax.simulate_batch(designs["ic"], np.zeros((4, 3)), np.stack([SINE] * 4), plant=lagged)
    # the per-run shapes are checked under vmap too
    with pytest.raises(ValueError, match=r"plant\(x, u, w\) must return the next plant state"):
        jax.vmap(lambda x0: icjax.simulate(designs["ic"], x0, SINE, plant=lambda x, u, w: x[:2], output=first_two))(
            jnp.zeros((3, 3))
        )
