"""The planar Crazyflie cascade against independent references (SciPy's ODE solver, a NumPy
re-implementation of the roll loop, finite differences, the ZOH of the continuous axis)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

from icjax import Polytope, TrackingProblem
from icjax import quadrotor as q

P = q.CrazyflieParams()


def _rhs(params, F, tau, w):
    """The body's ODE in NumPy, written from the model's equations (not from q.dynamics)."""
    m, g, I = params.mass, params.g, params.inertia

    def f(t, s):
        y, z, phi, vy, vz, om = s
        return [vy, vz, om, -F / m * np.sin(phi) + w[0], F / m * np.cos(phi) - g + w[1], tau / I]

    return f


def _reference_outer_step(x, u, w, params=P, gains=q.PUBLISHED_PID):
    """One outer step: exact mapping, then 10 x (roll PID, solve_ivp over 1 ms)."""
    ay, az = u
    F = np.clip(params.mass * np.hypot(ay, params.g + az), 0.0, params.thrust_max)
    phi_ref = np.clip(np.arctan2(-ay, params.g + az), -params.roll_max, params.roll_max)
    s, integral = np.array(x[:6], dtype=float), float(x[6])
    for _ in range(10):
        e = phi_ref - s[2]
        tau = np.clip(gains.kp * e + gains.ki * integral - gains.kd * s[5], -params.torque_max, params.torque_max)
        integral = np.clip(integral + params.dt_inner * e, -params.i_limit, params.i_limit)
        sol = solve_ivp(_rhs(params, F, tau, w), (0.0, params.dt_inner), s, method="DOP853", rtol=1e-10, atol=1e-12)
        s = sol.y[:, -1]
    return np.concatenate([s, [integral]])


def test_rk4_step_matches_solve_ivp():
    rng = np.random.default_rng(0)
    s = np.array([0.3, -0.2, 0.25, 1.2, -0.7, 4.0])
    w = np.array([0.4, -0.3])
    inputs = zip(rng.uniform(0.1, 0.6, 10), rng.uniform(-P.torque_max, P.torque_max, 10))
    s_rk4, s_ref = jnp.asarray(s), s
    for F, tau in inputs:  # the same piecewise-constant inputs over ten 1 ms intervals
        s_rk4 = q.rk4_step(s_rk4, F, tau, jnp.asarray(w), P.dt_inner, P)
        s_ref = solve_ivp(_rhs(P, F, tau, w), (0.0, P.dt_inner), s_ref, method="DOP853", rtol=1e-10, atol=1e-12).y[:, -1]
    assert np.max(np.abs(np.asarray(s_rk4) - s_ref)) < 1e-8
    assert np.max(np.abs(s_ref - s)) > 1e-3  # it moved


@pytest.mark.parametrize("u", [(1.5, -0.8), (-4.0, 3.0), (5.0, -5.0)])  # the last clips the roll reference
def test_cascade_step_matches_reference_loop(u):
    x = np.array([0.1, -0.2, 0.05, 0.3, -0.1, 2.0, 0.01])
    w = np.array([0.2, -0.5])
    plant = jax.jit(q.cascade_plant())
    got = np.asarray(plant(jnp.asarray(x), jnp.asarray(u), jnp.asarray(w)))
    ref = _reference_outer_step(x, np.asarray(u), w)
    assert np.max(np.abs(got - ref)) < 1e-8


def test_hover_stays_at_rest():
    plant = jax.jit(q.cascade_plant())
    for y, z in [(0.0, 0.0), (0.7, -0.3)]:
        x0 = q.hover_state(y, z)
        x = x0
        for _ in range(100):
            x = plant(x, jnp.zeros(2), jnp.zeros(2))
        np.testing.assert_array_equal(np.asarray(x0), [y, z, 0, 0, 0, 0, 0])
        assert np.max(np.abs(np.asarray(x - x0))) < 1e-12
        np.testing.assert_array_equal(np.asarray(q.output(x0)), [y, 0.0, z, 0.0])


def _run(plant, x0, u, steps):
    """States after each of ``steps`` outer steps with a constant command (``(steps, 7)``)."""

    def body(x, _):
        x = plant(x, u, jnp.zeros(2))
        return x, x

    return np.asarray(jax.jit(lambda x: jax.lax.scan(body, x, None, length=steps)[1])(x0))


def test_constant_lateral_acceleration_is_realised():
    a_cmd = 2.0
    xs = _run(q.cascade_plant(mapping="exact"), q.hover_state(), jnp.array([a_cmd, 0.0]), 150)
    t = P.dt * np.arange(1, 151)
    late = slice(50, 150)  # after the roll loop has settled (0.5 s >> its 60 ms)
    slope_y = np.polyfit(t[late], xs[late, 3], 1)[0]
    slope_z = np.polyfit(t[late], xs[late, 4], 1)[0]
    assert abs(slope_y - a_cmd) < 0.02 * a_cmd
    assert abs(slope_z) < 0.02 * a_cmd
    np.testing.assert_allclose(xs[-1, 2], np.arctan2(-a_cmd, P.g), atol=1e-4)
    # the small-angle map levels off sin/cos: a_y = g sin(a/g), a_z = g (cos(a/g) - 1) = -0.2 m/s^2
    xs = _run(q.cascade_plant(mapping="small_angle"), q.hover_state(), jnp.array([a_cmd, 0.0]), 150)
    slope_z = np.polyfit(t[late], xs[late, 4], 1)[0]
    np.testing.assert_allclose(slope_z, P.g * (np.cos(a_cmd / P.g) - 1.0), rtol=0.02)
    np.testing.assert_allclose(np.polyfit(t[late], xs[late, 3], 1)[0], P.g * np.sin(a_cmd / P.g), rtol=0.02)


def _roll_step(attitude, degrees, steps=300):
    """Roll response to a step of ``phi_ref`` at 1 ms resolution (outer step = inner step)."""
    fine = P._replace(dt=P.dt_inner)
    phi_ref = np.deg2rad(degrees)
    u = jnp.array([-P.g * np.tan(phi_ref), 0.0])  # the exact map's roll reference is phi_ref
    phi = _run(q.cascade_plant(fine, attitude=attitude), q.hover_state(), u, steps)[:, 2] / phi_ref
    outside = np.flatnonzero(np.abs(phi - 1.0) > 0.02)
    return phi.max() - 1.0, (outside.max() + 2) * fine.dt, phi[-1]  # overshoot, 2 % settling [s], final


def test_roll_step_settles():
    # published PID, small step (linear, torque unsaturated): 12.7 % overshoot, settles in 51 ms
    overshoot, settle, final = _roll_step("pid", 2.0)
    wn, zeta = np.sqrt(q.PUBLISHED_PID.kp / P.inertia), q.PUBLISHED_PID.kd / (2 * np.sqrt(q.PUBLISHED_PID.kp * P.inertia))
    assert abs(overshoot - np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))) < 0.02  # continuous 2nd order: 12.0 %
    assert 0.03 < settle < 0.06 and abs(settle - 4.0 / (zeta * wn)) < 0.02
    assert abs(final - 1.0) < 1e-3
    # the full 30 deg (torque saturated): 18 % overshoot, settled within 0.1 s
    overshoot, settle, final = _roll_step("pid", 30.0)
    assert overshoot < 0.2 and settle < 0.1 and abs(final - 1.0) < 1e-3
    # the PD alternative (100 rad/s, damping 0.8): ~1.5 % overshoot, settles in under 50 ms
    for degrees in (2.0, 30.0):
        overshoot, settle, final = _roll_step("pd", degrees)
        assert overshoot < 0.03 and settle < 0.05 and abs(final - 1.0) < 1e-3


def test_jit_and_vmap_over_states():
    plant = q.cascade_plant()
    rng = np.random.default_rng(1)
    X = jnp.asarray(rng.normal(scale=[0.5, 0.5, 0.2, 1.0, 1.0, 2.0, 0.01], size=(6, 7)))
    U = jnp.asarray(rng.uniform(-4, 4, size=(6, 2)))
    W = jnp.asarray(rng.uniform(-1, 1, size=(6, 2)))
    batched = jax.jit(jax.vmap(plant))(X, U, W)
    single = jax.jit(plant)
    one_by_one = np.stack([np.asarray(single(x, u, w)) for x, u, w in zip(X, U, W)])
    np.testing.assert_allclose(np.asarray(batched), one_by_one, rtol=1e-13, atol=1e-13)
    assert batched.shape == (6, 7)
    np.testing.assert_allclose(np.asarray(jax.vmap(q.output)(X)), np.asarray(X)[:, [0, 3, 1, 4]])


def test_grad_through_plant_matches_finite_differences():
    plant = jax.jit(q.cascade_plant())
    # near the roll reference so the torque is not clipped: a smooth point of the map
    x = jnp.array([0.1, -0.2, -0.09, 0.5, -0.3, 0.5, 0.0])
    u, w = jnp.array([1.0, 0.5]), jnp.array([0.1, -0.1])
    J = np.asarray(jax.jacrev(lambda u_: plant(x, u_, w))(u))
    eps = 1e-6
    J_fd = np.stack(
        [(np.asarray(plant(x, u + eps * e, w)) - np.asarray(plant(x, u - eps * e, w))) / (2 * eps) for e in jnp.eye(2)], axis=1
    )
    np.testing.assert_allclose(J, J_fd, rtol=1e-6, atol=1e-9)
    assert np.abs(J[3, 0]) > 1e-5 and np.abs(J[4, 1]) > 1e-3  # u reaches v_y and v_z
    g = jax.grad(lambda u_: jnp.sum(plant(x, u_, w)[:2] ** 2))(u)  # scalar grad works too
    assert np.all(np.isfinite(np.asarray(g)))


def test_gusts_statistics():
    rms, tau, bound, dt, M = 0.3, 0.5, 1.0, 0.01, 200_000
    w = np.asarray(jax.jit(lambda k: q.gusts(k, M, rms=rms, tau=tau, bound=bound, dt=dt))(jax.random.key(3)))
    assert w.shape == (M, 2)
    assert np.all(np.abs(w) <= bound)
    for axis in range(2):
        g = w[:, axis]
        np.testing.assert_allclose(np.sqrt(np.mean(g**2)), rms, rtol=0.05)
        rho1 = np.corrcoef(g[:-1], g[1:])[0, 1]
        np.testing.assert_allclose(-dt / np.log(rho1), tau, rtol=0.1)  # correlation time
        lag = int(round(tau / dt))
        assert abs(np.corrcoef(g[:-lag], g[lag:])[0, 1] - np.exp(-1.0)) < 0.05
    assert abs(np.corrcoef(w[:, 0], w[:, 1])[0, 1]) < 0.05  # independent axes
    # a tight bound clips, per axis
    tight = np.asarray(q.gusts(jax.random.key(0), 1000, rms=(1.0, 0.1), bound=(0.5, 1.0)))
    assert np.isclose(np.abs(tight[:, 0]).max(), 0.5) and np.abs(tight[:, 1]).max() < 0.5


def test_gusts_under_vmap_and_jit_are_deterministic():
    keys = jax.random.split(jax.random.key(7), 5)
    draw = jax.jit(jax.vmap(lambda k, r: q.gusts(k, 100, rms=r)))
    a = np.asarray(draw(keys, jnp.linspace(0.1, 0.5, 5)))
    b = np.asarray(draw(keys, jnp.linspace(0.1, 0.5, 5)))
    assert a.shape == (5, 100, 2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], a[1])
    with pytest.raises(ValueError, match="rms"):
        q.gusts(keys[0], 10, rms=-1.0)


def test_double_integrator_is_the_zoh():
    dt = 0.01
    A, B = q.double_integrator(dt)
    continuous = (np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.eye(2), np.zeros((2, 1)))
    Ad, Bd, *_ = cont2discrete(continuous, dt, "zoh")
    np.testing.assert_allclose(A, Ad, atol=1e-15)
    np.testing.assert_allclose(B, Bd, atol=1e-15)


def test_axis_problems():
    lateral, vertical = q.axis_problems(N=800)
    for prob, p_max in ((lateral, 2.0), (vertical, 1.25)):
        assert isinstance(prob, TrackingProblem) and prob.horizon == 800
        np.testing.assert_allclose(prob.A, q.double_integrator()[0])
        assert prob.X.contains(np.array([p_max, 5.0])) and not prob.X.contains(np.array([p_max + 0.01, 0.0]))
        assert not prob.X.contains(np.array([0.0, 5.01]))
        assert prob.U.contains(np.array([5.0])) and not prob.U.contains(np.array([-5.01]))
        np.testing.assert_array_equal(prob.Q, np.diag([1.0, 0.1]))
        np.testing.assert_array_equal(prob.R, [[0.01]])
    assert isinstance(lateral.X, Polytope)


def test_argument_errors():
    with pytest.raises(ValueError, match="mapping"):
        q.cascade_plant(mapping="linear")
    with pytest.raises(ValueError, match="attitude"):
        q.cascade_plant(attitude="lqr")
    with pytest.raises(ValueError, match="dt_inner"):
        q.cascade_plant(P._replace(dt_inner=3e-3))
    with pytest.raises(ValueError, match="lateral"):
        q.axis_problems(lateral=(2.0, 5.0))
    with pytest.raises(ValueError, match="bandwidth"):
        q.pd_gains(bandwidth=0.0)
