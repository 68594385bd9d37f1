"""The Crazyflie's outer-loop designs (icjax.quadrotor.designs) on the nonlinear cascade, and the
tools that size their disturbance sets (icjax.disturbances.prediction_errors, fit_box, outside).

The guarantee is shown where it must hold, on the nonlinear vehicle with gusts, beside the nominal
design on the same runs, which leaves the workspace; the mismatch that W must cover is measured
on the same loops, so a W too small for the vehicle would show here as runs outside W."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax import quadrotor as q
from icjax.disturbances import fit_box, outside, prediction_errors
from systems import random_plant, weights

P = q.CrazyflieParams()


def test_prediction_errors_recover_the_disturbance():
    """On the linear model itself the one-step errors are exactly the disturbance sequence."""
    rng = np.random.default_rng(3)
    problem = random_plant(3, m=1, seed=3)
    high, low = weights(problem)
    ic = icjax.design_ic(problem, high=high, low=low)
    r = np.zeros((41, 3))
    w = rng.uniform(-0.01, 0.01, (40, 3))
    tr = icjax.simulate(ic, np.zeros(3), r, w=w)
    e = prediction_errors(np.asarray(tr.x), np.asarray(tr.u), problem.A, problem.B)
    assert isinstance(e, np.ndarray)
    np.testing.assert_allclose(e, w, atol=1e-12)
    e_jax = jax.jit(prediction_errors)(tr.x, tr.u, problem.A, problem.B)  # the JAX path (a monte_carlo summary)
    np.testing.assert_allclose(np.asarray(e_jax), w, atol=1e-12)
    with pytest.raises(ValueError, match=r"x \(..., M\+1, n\) and u"):
        prediction_errors(np.asarray(tr.x)[:-1], np.asarray(tr.u), problem.A, problem.B)


def test_fit_box_and_outside():
    rng = np.random.default_rng(0)
    e = rng.normal(size=(7, 50, 2)) * np.array([1e-4, 2e-2])
    extra = np.array([5e-5, 0.01])
    W = fit_box(e, margin=1.5, extra=extra)
    lo, hi = W.box_bounds()
    np.testing.assert_allclose(hi, 1.5 * np.abs(e).reshape(-1, 2).max(axis=0) + extra, rtol=1e-15)
    np.testing.assert_allclose(lo, -hi)
    v, n = outside(e, W)
    assert v.shape == (7,) and np.all(np.asarray(v) < 0) and np.all(np.asarray(n) == 0)
    # outside against a direct count: errors of one run pushed past the box on chosen steps
    e2 = e.copy()
    e2[3, [4, 9, 30], 1] = 1.01 * hi[1] + np.array([0.0, 1e-3, 2e-3])
    v2, n2 = outside(e2, W)
    assert int(n2[3]) == 3 and int(np.sum(np.asarray(n2))) == 3
    np.testing.assert_allclose(float(v2[3]), e2[3, 30, 1] - hi[1], rtol=1e-12)
    for bad, match in (
        (dict(margin=0.9), "margin must be >= 1"),
        (dict(extra=[-1.0, 0.0]), "extra must be finite"),
        (dict(extra=[1.0, 2.0, 3.0]), "extra"),
    ):
        with pytest.raises(ValueError, match=match):
            fit_box(e, **bad)
    with pytest.raises(ValueError, match="NaN or inf"):
        fit_box(np.array([[np.nan, 0.0]]))


def test_acceleration_boxes_are_realized_by_the_cascade():
    """Every corner of the designs' input box maps to a roll reference inside the roll clip and a
    thrust inside [0, F_max]: the outer commands are realisable in steady state."""
    (ly, uy), (lz, uz) = q.ACCELERATION["lateral"], q.ACCELERATION["vertical"]
    assert uy <= q.realizable_lateral(lz) and -ly <= q.realizable_lateral(lz)
    for ay in (ly, uy):
        for az in (lz, uz):
            F, phi = q.thrust_and_roll(jnp.array([ay, az]))
            assert 0.0 < float(F) < P.thrust_max
            assert abs(float(phi)) < P.roll_max
            # the body's acceleration at that roll and thrust is the command
            np.testing.assert_allclose(
                [-float(F) / P.mass * np.sin(float(phi)), float(F) / P.mass * np.cos(float(phi)) - P.g], [ay, az], atol=1e-12
            )
    with pytest.raises(ValueError, match="vertical_min"):
        q.realizable_lateral(-20.0)


#: the study's family (experiments/crazyflie.py): 5 waypoints anywhere in the workspace, walls
#: included, 3 m/s and 2 m/s^2, at rest 0.5 s before and 1 s after, gusts up to 1 m/s^2
FAMILY = dict(M=800, x0="plant", gusts=True, hold=(0.5, 1.0), limits=(3.0, 2.0), margin=0.0)


@pytest.fixture(scope="module")
def vehicle_runs():
    """256 runs of the study's family closed around the nonlinear cascade by IC with the 8-second
    preview, robust safe and nominal, on the same runs."""
    family = icjax.references.waypoint_family(**FAMILY)
    draw = jax.jit(jax.vmap(lambda i: family(jax.random.fold_in(jax.random.key(0), i))))
    x0, r, w = draw(jnp.arange(256, dtype=jnp.int32))
    plant = q.cascade_plant()
    out = {}
    for name, robust, safe in (("robust safe", True, True), ("nominal", False, False)):
        ctrl = q.designs(800, kinds=("ic",), safe=safe, robust=robust)["ic"].controller
        out[name] = (ctrl, icjax.simulate_batch(ctrl, x0, r, w=w, plant=plant, output=q.output))
    return out, np.asarray(r), np.asarray(w)


@pytest.mark.slow
def test_robust_safe_ic_holds_on_the_vehicle_and_nominal_does_not(vehicle_runs):
    out, r, w = vehicle_runs
    problems = q.vehicle_problems(800)
    X = icjax.Polytope.product([p.X for p in problems])
    U = icjax.Polytope.product([p.U for p in problems])
    viol = {}
    for name, (_, tr) in out.items():
        x, u = np.asarray(tr.x), np.asarray(tr.u)
        assert np.all(np.isfinite(x)) and np.asarray(tr.plant_x).shape == (256, 801, 7)
        vx = np.max(x @ np.asarray(X.F).T - np.asarray(X.g), axis=(1, 2))
        vu = np.max(u @ np.asarray(U.F).T - np.asarray(U.g), axis=(1, 2))
        viol[name] = int(np.sum((vx > 1e-9) | (vu > 1e-9)))
        print(name, "runs violating X or U:", viol[name], "of 256; largest", float(max(vx.max(), vu.max())))
    assert viol["robust safe"] == 0
    assert viol["nominal"] > 0  # the same runs leave the workspace without the robust design
    # The guarantee's premise is that the vehicle's one-step mismatch plus the gust stays in W.
    # Where it did, the state never left the robust safe set (S_W(x) never empty); where the
    # filter's braking at a wall swung the roll command faster than the roll loop follows, the
    # mismatch left W (experiments/crazyflie.py counts those runs) and only margin remains.
    ctrl, tr = out["robust safe"]
    A4, B4 = np.asarray(ctrl.A), np.asarray(ctrl.B)
    Wp = icjax.Polytope.product([q.disturbance_sets()[a] for a in q.AXES])
    _, n_out = outside(prediction_errors(np.asarray(tr.x), np.asarray(tr.u), A4, B4), Wp)
    inside = np.asarray(n_out) == 0
    empty = np.any((np.asarray(tr.status) & int(icjax.Status.EMPTY)) != 0, axis=1)
    print("robust safe: runs with e outside W", int(np.sum(~inside)), "runs with S_W(x) empty", int(np.sum(empty)))
    assert np.sum(inside) >= 0.8 * inside.size
    assert not np.any(empty[inside])


@pytest.mark.slow
def test_mismatch_removes_the_gusts_exactly(vehicle_runs):
    """q.mismatch = the prediction errors less B w: on a plant that is the double integrators
    driven by the command plus the gust it is 0 (so on the cascade it is the model's mismatch)."""
    ctrl = vehicle_runs[0]["robust safe"][0]
    A4, B4 = np.asarray(ctrl.A), np.asarray(ctrl.B)
    idx = jnp.array([0, 3, 1, 4])  # where q.output reads (y, v_y, z, v_z) in the 7-state

    def ideal(x, u, w):  # the design model with the gust as an extra acceleration, in the vehicle's state
        return x.at[idx].set(A4 @ q.output(x) + B4 @ (u + w))

    family = icjax.references.waypoint_family(M=300, x0="plant", gusts=True, hold=(0.5, 1.0), limits=(3.0, 2.0))
    e = q.mismatch(ctrl, family, 8, key=1, plant=ideal, block=4)
    assert e.shape == (8, 300, 4)
    assert np.max(np.abs(e)) < 1e-12
    e_cascade = q.mismatch(ctrl, family, 8, key=1, block=4)  # the real vehicle: a mismatch, inside W
    hw = np.concatenate([q.DISTURBANCE_HALF_WIDTHS[a] for a in q.AXES]) - np.tile(q.gust_half_widths(), 2)
    assert 0 < np.max(np.abs(e_cascade)) and np.all(np.max(np.abs(e_cascade), axis=(0, 1)) <= hw)
