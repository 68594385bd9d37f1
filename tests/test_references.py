"""The Crazyflie references: shapes, the workspace, speed and acceleration limits by finite
differences of the positions, waypoints hit at rest, the JAX family under jit and vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icjax import quadrotor, references

DT = 0.01


def _fd(r, dt=DT):
    """Speeds (central) and accelerations (second differences) of the positions ``(..., S, 4)``."""
    p = r[..., [0, 2]]
    v = (p[..., 2:, :] - p[..., :-2, :]) / (2 * dt)
    a = (p[..., 2:, :] - 2 * p[..., 1:-1, :] + p[..., :-2, :]) / dt**2
    return v, a


def test_crazyflie_step():
    r = references.crazyflie_step()
    assert r.shape == (801, 4)
    np.testing.assert_array_equal(r[[0, 99, 100, 800], 0], [0.0, 0.0, 1.5, 1.5])  # t = 1 s is k = 100
    np.testing.assert_array_equal(r[[0, 199, 200, 800], 2], [0.0, 0.0, -0.5, -0.5])
    np.testing.assert_array_equal(r[:, [1, 3]], 0.0)
    assert references.crazyflie_step(M=400, dt=0.02)[50, 0] == 1.5 and references.crazyflie_step(M=400, dt=0.02)[49, 0] == 0.0


def test_figure_eight_limits():
    r = references.figure_eight()
    assert r.shape == (801, 4)
    assert np.max(np.abs(r[:, 0])) <= 1.5 + 1e-12 < 2.0 and np.max(np.abs(r[:, 2])) <= 0.75 + 1e-12 < 1.25
    v, a = _fd(r)
    # velocity references are the derivatives of the positions (central difference, O(dt^2))
    np.testing.assert_allclose(v, r[1:-1][:, [1, 3]], atol=1e-3)
    omega = 2 * np.pi / 8.0
    np.testing.assert_allclose(np.max(np.abs(r[:, [1, 3]]), axis=0), [1.5 * omega, 1.5 * omega], rtol=1e-9)
    np.testing.assert_allclose(np.max(np.abs(a), axis=0), [1.5 * omega**2, 3.0 * omega**2], rtol=1e-3)
    assert np.all(np.abs(v) < 5.0) and np.all(np.abs(a) < 5.0)
    np.testing.assert_allclose(r[0], [0.0, 1.5 * omega, 0.0, 1.5 * omega])
    np.testing.assert_allclose(r[-1], r[0], atol=1e-12)  # one closed loop
    # 1.5 loops in 8 s still fit (4.2 m/s^2 on z); 2 loops ask 4 x 1.85 = 7.4 m/s^2
    assert references.figure_eight(periods=1.5).shape == (801, 4)
    with pytest.raises(ValueError, match="periods"):
        references.figure_eight(periods=2.0)
    with pytest.raises(ValueError, match="amplitude"):
        references.figure_eight(amplitude=(2.1, 0.5))


def test_min_jerk_hits_waypoints_at_rest():
    W = np.array([[0.0, 0.0], [1.0, -0.5], [-1.2, 0.8], [-1.2, -0.2]])
    times = np.array([0.0, 1.0, 2.5, 3.2])
    p, v = references.min_jerk(W, times, DT)
    assert p.shape == v.shape == (321, 2)
    k = np.rint(times / DT).astype(int)
    np.testing.assert_allclose(p[k], W, atol=1e-12)
    np.testing.assert_allclose(v[k], 0.0, atol=1e-12)
    # the velocities are the positions' derivative; each segment's peaks are the quintic's
    # (central differences err by dt^2/6 jerk: 3e-3 m/s on the short, 0.7 s segment)
    np.testing.assert_allclose((p[2:] - p[:-2]) / (2 * DT), v[1:-1], atol=5e-3)
    a = (p[2:] - 2 * p[1:-1] + p[:-2]) / DT**2
    for j in range(3):
        d, T = np.linalg.norm(W[j + 1] - W[j]), times[j + 1] - times[j]
        seg = slice(k[j], k[j + 1] + 1)
        np.testing.assert_allclose(np.max(np.linalg.norm(v[seg], axis=1)), 1.875 * d / T, rtol=1e-3)
        np.testing.assert_allclose(np.max(np.linalg.norm(a[k[j] : k[j + 1] - 1], axis=1)), 5.774 * d / T**2, rtol=1e-2)
    # with M: JAX, jit-able, the last waypoint held after the end
    pj, vj = jax.jit(lambda t: references.min_jerk(jnp.asarray(W), t, DT, M=400))(jnp.asarray(times))
    np.testing.assert_allclose(np.asarray(pj[:321]), p, atol=1e-12)
    np.testing.assert_allclose(np.asarray(pj[321:]), np.broadcast_to(W[-1], (80, 2)), atol=1e-12)
    np.testing.assert_allclose(np.asarray(vj[321:]), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="times"):
        references.min_jerk(W, times[::-1], DT)


def test_waypoint_family_respects_the_limits_under_jit_and_vmap():
    speed, accel, margin = 4.0, 3.0, 0.25
    family = references.waypoint_family(limits=(speed, accel), margin=margin)
    keys = jax.random.split(jax.random.key(0), 64)
    x0, r = jax.jit(jax.vmap(family))(keys)
    x0, r = np.asarray(x0), np.asarray(r)
    assert x0.shape == (64, 4) and r.shape == (64, 801, 4)
    np.testing.assert_array_equal(x0, r[:, 0])
    np.testing.assert_array_equal(r[:, 0, [1, 3]], 0.0)  # at rest at the start
    assert np.all(np.abs(r[..., 0]) <= 2.0 - margin) and np.all(np.abs(r[..., 2]) <= 1.25 - margin)
    v, a = _fd(r)
    assert np.max(np.linalg.norm(v, axis=-1)) <= speed * (1 + 1e-3)
    assert np.max(np.linalg.norm(a, axis=-1)) <= accel * (1 + 1e-2)
    assert np.max(np.linalg.norm(a, axis=-1)) > 0.5 * accel  # the limit is approached, not just respected
    np.testing.assert_allclose(v, r[:, 1:-1][..., [1, 3]], atol=2e-3)  # consistent velocity references
    assert np.all(np.ptp(r[..., 0], axis=1) > 0.05)  # every draw moves
    # deterministic per key, different across keys
    x0_again, r_again = jax.jit(family)(keys[5])
    np.testing.assert_array_equal(np.asarray(r_again), r[5])
    assert not np.allclose(r[0], r[1])


@pytest.mark.slow
def test_waypoint_family_plant_start_and_gusts():
    key = jax.random.key(4)
    _, r = jax.jit(references.waypoint_family())(key)
    x0, r_p = jax.jit(references.waypoint_family(x0="plant", start="origin"))(key)
    assert x0.shape == (7,)
    np.testing.assert_array_equal(np.asarray(x0), np.asarray(quadrotor.hover_state(r_p[0, 0], r_p[0, 2])))
    np.testing.assert_array_equal(np.asarray(r_p[0]), 0.0)
    x0_g, r_g, w = jax.jit(references.waypoint_family(gusts=dict(rms=0.1, bound=0.2)))(key)
    np.testing.assert_array_equal(np.asarray(r_g), np.asarray(r))  # gusts leave the reference
    assert w.shape == (800, 2) and np.max(np.abs(np.asarray(w))) <= 0.2 and np.std(np.asarray(w)) > 0.01
    _, _, w_default = jax.jit(references.waypoint_family(gusts=True))(key)
    assert np.max(np.abs(np.asarray(w_default))) <= 1.0
    custom = lambda k, M: jnp.ones((M, 2))
    np.testing.assert_array_equal(np.asarray(jax.jit(references.waypoint_family(gusts=custom))(key)[2]), 1.0)
    bad_arguments = (
        dict(x0="state"),
        dict(start="corner"),
        dict(n_waypoints=1),
        dict(gusts="strong"),
        dict(limits=(0.0, 1.0)),
        dict(min_duration=0.0),
    )
    for bad in bad_arguments:
        with pytest.raises(ValueError, match=next(iter(bad))):
            references.waypoint_family(**bad)
