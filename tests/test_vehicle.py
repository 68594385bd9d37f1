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
from icjax.examples import random_plant, weights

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


@pytest.mark.slow
def test_rate_model_is_the_double_integrator_with_its_command_as_a_state():
    """rate_integrator's first two rows are the double integrator driven by a + d; rate_plant is
    the cascade driven by the integrated command; the adapters put the commands where the rate
    model's state has them, and the reference of the commands is 0."""
    A3, B3 = q.rate_integrator(0.01)
    A2, B2 = q.double_integrator(0.01)
    x, d = np.array([0.3, -1.2, 0.7]), 0.4
    nxt = A3 @ x + B3[:, 0] * d
    np.testing.assert_allclose(nxt[:2], A2 @ x[:2] + B2[:, 0] * (x[2] + d), atol=1e-15)
    assert nxt[2] == x[2] + d
    casc, rate = q.cascade_plant(), q.rate_plant()
    x7 = np.asarray(q.hover_state(0.5, -0.2)) + np.array([0, 0, 0.05, 0.3, -0.1, 0.2, 0.0])
    x9 = np.asarray(q.rate_state(x7, [1.0, -0.5]))
    dd, w = np.array([0.3, -0.2]), np.array([0.1, 0.05])
    got = np.asarray(rate(x9, dd, w))
    np.testing.assert_array_equal(got[:7], np.asarray(casc(x7, np.array([1.3, -0.7]), w)))
    np.testing.assert_array_equal(got[7:], [1.3, -0.7])
    np.testing.assert_array_equal(np.asarray(q.rate_output(x9)), [x7[0], x7[3], 1.0, x7[1], x7[4], -0.5])
    r4 = np.arange(12.0).reshape(3, 4)
    r6 = np.asarray(q.rate_reference(r4))
    np.testing.assert_array_equal(r6[:, [0, 1, 3, 4]], r4)
    np.testing.assert_allclose(r6[:, [2, 5]], 400.0)  # (v_k - v_k-1) / dt, a_0 = a_1
    assert not np.asarray(q.rate_reference(r4, command="zero"))[:, [2, 5]].any()
    # A smooth reference so encoded is a trajectory of the rate model (to dt^3 |jerk| / 12 in p, exactly in
    # v and a), the zero command's is not (its speed's step is dt a_k)
    _, r_smooth = icjax.references.waypoint_family(M=400, limits=(3.0, 2.0))(jax.random.key(5))
    A3, B3 = (np.asarray(m) for m in q.rate_integrator(0.01))
    for command, p_tol, v_res in (("acceleration", 2e-5, 1e-12), ("zero", 1e-3, 1e-3)):
        rc = np.asarray(q.rate_reference(r_smooth, command=command))
        res = []
        for sl in (slice(0, 3), slice(3, 6)):
            x = rc[:, sl]
            d = np.diff(x[:, 2])[:, None]  # the command's change
            res.append(np.abs(x[1:] - x[:-1] @ A3.T - d @ B3.T).max(axis=0))
        res = np.max(res, axis=0)
        if command == "acceleration":
            assert res[0] <= p_tol and res[1] <= v_res and res[2] <= 1e-12, res
        else:
            assert res[1] > v_res, res
    fam = q.rate_family(icjax.references.waypoint_family(M=50, x0="plant", gusts=True))
    x0, r, w = fam(jax.random.key(2))
    assert x0.shape == (9,) and r.shape == (51, 6) and w.shape == (50, 2) and not np.asarray(x0[7:]).any()
    y0 = np.asarray(q.rate_output(x0))
    np.testing.assert_array_equal(y0[[0, 1, 3, 4]], np.asarray(r[0])[[0, 1, 3, 4]])  # at rest on the reference,
    assert not y0[[2, 5]].any()  # no command yet (the reference's a_0 = a_1: its first step's acceleration)
    lat, ver = q.vehicle_problems(100)
    assert lat.n == 3 and np.allclose(lat.U.box_bounds()[1], q.RATE_LIMIT)
    np.testing.assert_allclose(ver.X.box_bounds()[0], [-1.25, -5.0, q.ACCELERATION["vertical"][0]])
    assert q.vehicle_problems(100, model="double_integrator")[0].n == 2
    with pytest.raises(ValueError, match="model must be one of"):
        q.vehicle_problems(100, model="quadratic")
    with pytest.raises(ValueError, match="rate must be > 0"):
        q.vehicle_problems(100, rate=0.0)
    with pytest.raises(ValueError, match="r must have shape"):
        q.rate_reference(np.zeros((3, 6)))


#: the study's family (experiments/crazyflie.py): 5 waypoints up to 5 cm from the walls, 3 m/s
#: and 2 m/s^2, at rest 0.5 s before and 1 s after, gusts up to 1 m/s^2
FAMILY = dict(M=800, x0="plant", gusts=True, hold=(0.5, 1.0), limits=(3.0, 2.0), margin=0.05)


def _pv_box(W):
    """The (p, v) part of an axis's W (the rate model's W is zero on the command)."""
    h = W.box_bounds()[1][:2]
    return icjax.Polytope.box(-h, h)


#: runs of the fixture: the nominal IC leaves X on 61 of the first 64 (253 of 256), the plain
#: double integrator's mismatch leaves its W on 4 of them (10 of 256)
RUNS = 64


@pytest.fixture(scope="module")
def vehicle_runs():
    """`RUNS` runs of the study's family closed around the nonlinear cascade by IC with the
    8-second preview, on the rate model robust safe, and robust safe and nominal with the commands'
    reference 0 (not a trajectory of the model), and on the plain double integrator robust safe,
    on the same runs. The robust safe rate IC runs both references in one batch (one compiled loop)."""
    family = icjax.references.waypoint_family(**FAMILY)
    draw = jax.jit(jax.vmap(lambda i: family(jax.random.fold_in(jax.random.key(0), i))))
    x0, r, w = draw(jnp.arange(RUNS, dtype=jnp.int32))
    x9 = q.rate_state(x0)
    plant, output = q.loop_of("rate")
    out = {}
    robust = q.designs(800, kinds=("ic",), safe=True, robust=True, model="rate")["ic"].controller
    refs = jnp.concatenate([q.rate_reference(r, command=c) for c in ("acceleration", "zero")])
    both = icjax.simulate_batch(robust, jnp.concatenate([x9, x9]), refs, w=jnp.concatenate([w, w]), plant=plant, output=output)
    for i, name in enumerate(("robust safe", "robust safe, command reference 0")):
        out[name] = (robust, jax.tree_util.tree_map(lambda a, i=i: a[i * RUNS : (i + 1) * RUNS], both))
    nominal = q.designs(800, kinds=("ic",), safe=False, robust=False, model="rate")["ic"].controller
    out["nominal, command reference 0"] = (
        nominal,
        icjax.simulate_batch(nominal, x9, q.rate_reference(r, command="zero"), w=w, plant=plant, output=output),
    )
    di = q.designs(800, kinds=("ic",), safe=True, robust=True, model="double_integrator")["ic"].controller
    plant, output = q.loop_of("double_integrator")
    out["double integrator robust safe"] = (di, icjax.simulate_batch(di, x0, r, w=w, plant=plant, output=output))
    return out, np.asarray(r), np.asarray(w)


def _outside_W(ctrl, tr, model):
    """Per run, the steps whose one-step error of the design model (gusts included) left W."""
    pv = [0, 1, 3, 4] if model == "rate" else [0, 1, 2, 3]
    Wp = icjax.Polytope.product([_pv_box(q.disturbance_sets(model=model)[a]) for a in q.AXES])
    e = prediction_errors(np.asarray(tr.x), np.asarray(tr.u), np.asarray(ctrl.A), np.asarray(ctrl.B))
    return np.asarray(outside(e[..., pv], Wp)[1])


@pytest.mark.slow
@pytest.mark.xdist_group("vehicle_runs")  # one worker builds the fixture once (--dist loadgroup)
def test_robust_safe_ic_holds_on_the_vehicle_and_nominal_does_not(vehicle_runs):
    out, r, w = vehicle_runs
    viol = {}
    for name, (_, tr) in out.items():
        model = "double_integrator" if name.startswith("double") else "rate"
        problems = q.vehicle_problems(800, model=model)
        X = icjax.Polytope.product([p.X for p in problems])
        U = icjax.Polytope.product([p.U for p in problems])
        x, u = np.asarray(tr.x), np.asarray(tr.u)
        assert np.all(np.isfinite(x)) and np.asarray(tr.plant_x).shape == (RUNS, 801, 9 if model == "rate" else 7)
        vx = np.max(x @ np.asarray(X.F).T - np.asarray(X.g), axis=(1, 2))
        vu = np.max(u @ np.asarray(U.F).T - np.asarray(U.g), axis=(1, 2))
        viol[name] = int(np.sum((vx > 1e-9) | (vu > 1e-9)))
        print(name, "runs violating X or U:", viol[name], f"of {RUNS}; largest", float(max(vx.max(), vu.max())))
    assert viol["robust safe"] == 0
    # With the commands' reference 0 the reference is not a trajectory of the model (where it
    # accelerates): the published (nominal) IC leaves the workspace on these runs, the robust safe
    # IC fed the same reference does not.
    assert viol["robust safe, command reference 0"] == 0
    assert viol["nominal, command reference 0"] > 0
    # The guarantee's premise: every run starts in the domain (S_W(x_0) non-empty) and the
    # vehicle's one-step mismatch plus the gust stays in W. On the rate model both hold on every
    # run and step, so S_W(x) is never empty.
    ctrl, tr = out["robust safe"]
    assert not np.any(_outside_W(ctrl, tr, "rate"))
    assert not np.any((np.asarray(tr.status) & int(icjax.Status.EMPTY)) != 0)
    # On the plain double integrator the filter's braking swings the roll command faster than the
    # roll loop follows: the mismatch leaves that model's W on some of the same runs.
    ctrl_di, tr_di = out["double integrator robust safe"]
    n_di = int(np.sum(_outside_W(ctrl_di, tr_di, "double_integrator") > 0))
    print("double integrator robust safe: runs with e outside W", n_di)
    assert n_di > 0


@pytest.mark.slow
@pytest.mark.xdist_group("vehicle_runs")  # the fixture's worker: its nominal rate IC is designed there (q.designs caches it)
def test_ic_tracks_on_the_rate_model_when_the_reference_is_its_trajectory():
    """On the linear rate model (nominal designs, no gusts) with the commands' reference the
    reference's acceleration, IC never leaves its high gain (c = 0 on every step) and its cost is
    the LQR's; with the commands' reference 0 the reference is not a trajectory of the model, IC
    interpolates and its tracking LP is infeasible on some steps, at many times the LQR's cost."""
    family = icjax.references.waypoint_family(M=800, hold=(0.5, 1.0), limits=(3.0, 2.0), margin=0.05)
    r4 = jax.vmap(lambda i: family(jax.random.fold_in(jax.random.key(0), i)))(jnp.arange(4))[1]
    x0 = q.rate_reference(r4[:, :1], command="zero")[:, 0]  # at rest, no command yet
    ds = q.designs(800, kinds=("ic", "lqr"), safe=False, robust=False)
    commands = ("acceleration", "zero")
    refs = jnp.concatenate([q.rate_reference(r4, command=command) for command in commands])  # both in one batch
    cost = jax.vmap(icjax.tracking_cost, in_axes=(0, 0, 0, None, None))
    J, c, infeasible = {}, {}, {}
    for kind, d in ds.items():
        ctrl = d.controller
        tr = icjax.simulate_batch(ctrl, jnp.concatenate([x0, x0]), refs)
        for i, command in enumerate(commands):
            runs = slice(4 * i, 4 * (i + 1))
            J[command, kind] = np.asarray(cost(tr.x[runs], tr.u[runs], refs[runs], ctrl.Q, ctrl.R))
            c[command, kind] = np.asarray(tr.c[runs])
            infeasible[command, kind] = np.mean((np.asarray(tr.status[runs]) & int(icjax.Status.INFEASIBLE)) != 0)
    print({k: float(v.mean()) for k, v in J.items()}, infeasible)
    assert not np.any(c["acceleration", "ic"]) and infeasible["acceleration", "ic"] == 0
    np.testing.assert_allclose(J["acceleration", "ic"], J["acceleration", "lqr"], rtol=1e-9)
    assert np.mean(c["zero", "ic"] > 0) > 0.2 and infeasible["zero", "ic"] > 0  # measured: 33 %, 0.9 % of the steps
    assert np.all(J["zero", "ic"] > 10 * J["zero", "lqr"])


@pytest.mark.slow
@pytest.mark.xdist_group("vehicle_runs")
def test_mismatch_removes_the_gusts_exactly(vehicle_runs):
    """q.mismatch = the prediction errors less G w: on a plant that is the rate model driven by
    the command's change plus the gust it is 0 (so on the cascade it is the model's mismatch)."""
    ctrl = vehicle_runs[0]["robust safe"][0]
    A2, B2 = q.double_integrator(0.01)
    A4, B4 = np.kron(np.eye(2), A2), np.kron(np.eye(2), B2)
    idx = jnp.array([0, 3, 1, 4])  # where (y, v_y, z, v_z) sit in the vehicle's 7-state

    def ideal(x, a, w):  # the double integrators driven by the command plus the gust, in the vehicle's state
        return x.at[idx].set(A4 @ x[idx] + B4 @ (a + w))

    family = q.rate_family(icjax.references.waypoint_family(M=300, x0="plant", gusts=True, hold=(0.5, 1.0), limits=(3.0, 2.0)))
    e = q.mismatch(ctrl, family, 8, key=1, plant=ideal, block=4)  # closed through rate_plant(ideal)
    assert e.shape == (8, 300, 6)
    assert np.max(np.abs(e)) < 1e-12
    e_cascade = q.mismatch(ctrl, family, 8, key=1, block=4)  # the real vehicle: a mismatch, inside W
    hw = np.concatenate([q.RATE_HALF_WIDTHS[a] for a in q.AXES]) - np.tile(q.gust_half_widths(), 2)
    peak = np.max(np.abs(e_cascade), axis=(0, 1))
    assert 0 < peak.max() and np.all(peak[[0, 1, 3, 4]] <= hw) and np.all(peak[[2, 5]] == 0)
