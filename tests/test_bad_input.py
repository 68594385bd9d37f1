"""Bad input on the public entry points (issue 30): every rule refuses its bad input with an error
that names the argument, and still takes good input; where a function is traced (it cannot
raise), the loop's `Status.NON_FINITE` flag shows what went wrong, and the summaries count such
runs as failed."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax import _monte_carlo, tuning
from icjax import disturbances as dist
from icjax import quadrotor as q
from icjax import references as refs

P = icjax.paper_problem()
QV, RV = icjax.PAPER_WEIGHTS["low"]
R20 = refs.sine(20)
W = icjax.Polytope.box([-0.05, -0.05], [0.05, 0.05])


@pytest.fixture(scope="module")
def ic():
    return icjax.design_ic(P)


@pytest.fixture(scope="module")
def safe_ic():
    return icjax.design_ic(P, safe=True)


def nan_beyond(limit, dtype=jnp.float64):
    """The paper's plant, returning NaN once ``|x_1| > limit``."""
    A, B = jnp.asarray(P.A, dtype), jnp.asarray(P.B, dtype)

    def plant(x, u, w):
        return jnp.where(jnp.abs(x[0]) > limit, jnp.nan, 1.0).astype(x.dtype) * (A @ x + B @ u + w)

    return plant


# ---------------------------------------------------------------------------- the NON_FINITE flag
def test_the_flag_fits_the_status_word():
    assert int(icjax.Status.NON_FINITE) == 64
    flags = [int(f) for f in icjax.Status if f]
    assert len(set(flags)) == len(flags) and max(flags) <= np.iinfo(np.int8).max  # STATUS_DTYPE is int8


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_a_nan_plant_is_flagged_from_the_first_non_finite_state(ic, dtype):
    r = refs.sine(60).astype(dtype)
    tr = icjax.simulate(ic, np.zeros(2, dtype), r, plant=nan_beyond(3.0, dtype))
    x, flagged = np.asarray(tr.x), np.asarray(tr.non_finite)
    assert x.dtype == dtype
    # x_j, the first NaN state, follows the first state beyond the limit: step j is the first flagged
    j = int(np.argmax(~np.all(np.isfinite(x), axis=1)))
    assert 1 < j < 50 and abs(x[j - 1, 0]) > 3.0 and np.all(np.abs(x[: j - 1, 0]) <= 3.0)
    assert not flagged[:j].any() and flagged[j:].all()
    s = icjax.summarize(tr, r, ic)
    assert int(s.non_finite) == flagged.sum() + 1  # and the final state x_M
    assert s.failed() and s.violating()


def test_a_nan_in_the_plant_state_that_the_output_hides_is_flagged(ic):
    A, B = jnp.asarray(P.A), jnp.asarray(P.B)

    def plant(x, u, w):  # a third, unobserved state that turns NaN once |x_1| > 3
        return jnp.concatenate([A @ x[:2] + B @ u + w, jnp.where(jnp.abs(x[0]) > 3.0, jnp.nan, x[2])[None]])

    tr = icjax.simulate(ic, np.zeros(3), refs.sine(60), plant=plant, output=lambda x: x[:2])
    assert np.all(np.isfinite(np.asarray(tr.x)))  # the controller never saw it
    flagged = np.asarray(tr.non_finite)
    assert flagged.any() and not flagged[0]
    j = int(np.argmax(np.isnan(np.asarray(tr.plant_x)[:, 2])))  # the first NaN plant state
    assert not flagged[:j].any() and flagged[j:].all()
    s = icjax.summarize(tr, refs.sine(60), ic)
    assert int(s.non_finite) == flagged.sum() + 1 and s.violating()  # + the plant's final state


def test_step_flags_a_non_finite_state(ic):
    state = icjax.init(ic, R20)
    step = jax.jit(icjax.step)
    _, _, good = step(ic, state, np.zeros(2))
    _, _, bad = step(ic, state, np.array([np.nan, 0.0]))
    assert not int(good.status) & icjax.Status.NON_FINITE and int(bad.status) & icjax.Status.NON_FINITE


def test_summarize_counts_non_finite_steps_without_the_bit(ic):
    """A trajectory of a loop that sets no bit (a host loop, one's own): found in x and u."""
    x = np.zeros((3, 21, 2))
    x[1, -1, 0] = np.inf  # only the final state
    x[2, 5:] = np.nan
    batch = icjax.Trajectory(x=x, u=np.zeros((3, 20, 1)), c=np.zeros((3, 20)), status=np.zeros((3, 20), np.int8))
    s = icjax.summarize(batch, np.zeros((3, 21, 2)), ic)
    np.testing.assert_array_equal(s.non_finite, [0, 1, 16])
    np.testing.assert_array_equal(s.failed(), [False, True, True])
    np.testing.assert_array_equal(s.violating(), [False, True, True])


def test_lp_controller_flags_a_nan_plant(ic):
    lp = icjax.LPController(ic)
    good = lp.simulate(np.zeros(2), R20, plant=nan_beyond(np.inf))
    bad = lp.simulate(np.zeros(2), R20, plant=nan_beyond(3.0))
    assert not np.any(good.non_finite) and np.any(bad.non_finite) and not bad.non_finite[0]


def test_a_traced_nan_reference_is_flagged(ic):
    r = R20.copy()
    r[7, 0] = np.nan
    with pytest.raises(ValueError, match="reference contains NaN or inf"):
        icjax.simulate(ic, np.zeros(2), r)
    tr = jax.jit(icjax.simulate)(ic, np.zeros(2), r)  # traced: checked by the loop, not before
    assert np.any(tr.non_finite) and not np.any(jax.jit(icjax.simulate)(ic, np.zeros(2), R20).non_finite)


def test_monte_carlo_counts_a_nan_plant_as_failing_runs(ic):
    family = refs.paper_family(ic.domain, N=30)
    study = icjax.monte_carlo(ic, family, 256, key=3, chunk=256, plant=nan_beyond(5.0), progress=False)
    s = study.summary
    failed = np.asarray(s.non_finite) > 0
    assert 0 < failed.sum() < 256  # the runs that went beyond |x_1| = 5, and those that did not
    np.testing.assert_array_equal(failed, ~np.isfinite(s.cost))
    table = study.table()
    assert table["runs with non-finite states or inputs"] == failed.sum() and np.isnan(table["mean J"])
    leaving = (np.asarray(s.violation_x) > 1e-7) | (np.asarray(s.violation_u) > 1e-7)
    assert table["runs violating X or U"] == np.sum(failed | leaving)  # every failed run, never clean
    assert np.all(np.isfinite(s.cost[~failed])) and not np.any(s.violating()[~failed] & ~leaving[~failed])
    assert tuning.bad_runs(s) >= failed.sum()


def test_the_mpc_flags_a_nan_plant():
    """The MPC's host loop: flagged from the first non-finite state, not before, and no solver
    error; the same plant without NaN is clean."""
    mpc = icjax.MPC(P.with_horizon(20))
    good = mpc.simulate(np.zeros(2), R20, plant=nan_beyond(np.inf))
    bad = mpc.simulate(np.zeros(2), R20, plant=nan_beyond(0.5))
    assert not np.any(good.non_finite) and not np.all(np.isfinite(bad.x))
    first = int(np.argmax(~np.isfinite(bad.x).all(axis=1)))  # the first NaN state
    assert 0 < first and not np.any(bad.non_finite[:first]) and np.all(bad.non_finite[first:])
    assert icjax.summarize(bad, R20, P).violating() and not icjax.summarize(good, R20, P).violating()


def test_the_mpc_takes_a_plant_without_x64():
    """Without x64 (JAX's default) the MPC's plant loop runs, in float64 as its host loop does."""
    plant = nan_beyond(np.inf, jnp.float32)
    with jax.enable_x64(False):
        tr = icjax.MPC(P.with_horizon(20)).simulate(np.zeros(2), R20, plant=lambda x, u, w: x + 0.0 * u[0] + w)
        tr32 = icjax.MPC(P.with_horizon(20)).simulate(np.zeros(2), R20, plant=plant)
    assert tr.x.dtype == np.float64 and np.all(np.isfinite(tr32.x)) and not np.any(tr32.non_finite)
    ref = icjax.MPC(P.with_horizon(20)).simulate(np.zeros(2), R20, plant=nan_beyond(np.inf))
    np.testing.assert_allclose(tr32.x, ref.x, atol=1e-4)  # the user's plant in float32 arrays, the loop in float64


# ---------------------------------------------------------------------------- float32
def test_designs_after_a_float32_plant_loop():
    """Without x64, a loop whose plant closes over a problem's NumPy ``A`` used to leave JAX's
    cache of that array in float32, and the next first-time design on the problem (the first
    trace of its assembly: here a horizon no other test uses) received it in its float64
    assembly (``RuntimeProgramInputMismatch``). (The controller is fresh too: JAX's cache would
    hand the float32 loop the float64 values of arrays an x64 trace has used, a hazard of
    switching x64 within one process that only this test does.)"""
    problem = dataclasses.replace(icjax.paper_problem(), horizon=37)  # fresh arrays, never seen by JAX
    ctrl = icjax.design_lqr(icjax.paper_problem())
    with jax.enable_x64(False):
        A, B = problem.A, problem.B
        tr = icjax.simulate(ctrl, np.zeros(2, np.float32), R20.astype(np.float32), plant=lambda x, u, w: A @ x + B @ u + w)
        assert tr.x.dtype == np.float32 and not np.any(tr.non_finite)
        lqr = icjax.design_lqr(problem)
    again = icjax.design_lqr(dataclasses.replace(icjax.paper_problem(), horizon=37))
    np.testing.assert_array_equal(lqr.laws[0].K, again.laws[0].K)
    assert lqr.laws[0].K.dtype == np.float64


# ---------------------------------------------------------------------------- the vehicle
@pytest.mark.parametrize(
    "bad, error",
    [
        (dict(mass=-0.03), ValueError),
        (dict(mass=0.0), ValueError),
        (dict(thrust_max=-0.6), ValueError),
        (dict(dt_inner=0.0), ValueError),
        (dict(inertia=np.nan), ValueError),
        (dict(roll_max=2.0), ValueError),
        (dict(dt=0.0105), ValueError),
        (dict(mass="light"), TypeError),
    ],
)
def test_vehicle_parameters(bad, error):
    name = next(iter(bad))
    with pytest.raises(error, match=f"CrazyflieParams.{name}|dt_inner"):
        q.CrazyflieParams(**bad)
    with pytest.raises(error):
        q.CrazyflieParams()._replace(**bad)
    good = q.CrazyflieParams(mass=0.035, thrust_max=0.7)
    assert good.mass == 0.035 and good._replace(mass=0.04).mass == 0.04


def test_attitude_gains_and_a_traced_parameter():
    for bad in (dict(kp=-0.3, ki=0.0, kd=0.003), dict(kp=0.3, ki=-1e-4, kd=0.003), dict(kp=0.3, ki=0.0, kd=-0.003)):
        with pytest.raises(ValueError, match=f"AttitudeGains.{[k for k, v in bad.items() if v < 0][0]}"):
            q.AttitudeGains(**bad)
    with pytest.raises(TypeError, match="params must be a CrazyflieParams"):
        q.cascade_plant(params=dict(mass=0.03))
    with pytest.raises(ValueError, match="bandwidth"):
        q.pd_gains(bandwidth=np.nan)
    hover = q.hover_state()
    assert np.all(np.isfinite(q.cascade_plant(attitude=q.AttitudeGains(kp=0.3, ki=0.0, kd=0.003))(hover, np.zeros(2))))
    # traced parameters pass unchecked (grad over the mass: at full thrust a heavier one climbs slower)
    climb = lambda m: q.cascade_plant(q.CrazyflieParams(mass=m))(hover, jnp.array([0.0, 20.0]))[4]
    assert float(jax.jit(jax.grad(climb))(0.03)) < 0


# ---------------------------------------------------------------------------- weights
def test_redesign_refuses_the_weights_a_design_refuses(ic):
    for low, match in (((-QV, RV), "low: Q must be positive semidefinite"), ((QV, 0 * RV), "low: R must be positive definite")):
        with pytest.raises(ValueError, match=match):
            icjax.design_ic(P, low=low)
        with pytest.raises(ValueError, match="redesign: " + match):
            icjax.redesign(ic, low=low)
    with pytest.raises(ValueError, match=r"redesign: high: Q must have shape \(2, 2\)"):
        icjax.redesign(ic, high=(np.eye(3), P.R))
    fresh = icjax.design_ic(P, low=(QV, 1.05 * RV))
    np.testing.assert_allclose(icjax.redesign(ic, low=(QV, 1.05 * RV)).domain.g, fresh.domain.g, rtol=1e-10)


def test_redesign_under_jit_cannot_raise_and_the_loop_flags_it(ic):
    """R = 0 traced: the redesign's arrays are NaN; the closed loop says so on every step."""
    loop = jax.jit(lambda scale: icjax.simulate(icjax.redesign(ic, low=(QV, scale * RV)), np.zeros(2), R20))
    assert not np.any(loop(1.0).non_finite)
    assert np.all(loop(0.0).non_finite)


def test_design_functions_refuse_bad_weights_and_options():
    with pytest.raises(ValueError, match="mid: R must be positive definite"):
        icjax.design_eic(P, mid=(P.Q, -P.R))
    with pytest.raises(ValueError, match="law: Q contains NaN or inf"):
        icjax.design_lqr(P, law=(np.full((2, 2), np.nan), P.R))
    with pytest.raises(TypeError, match="safe must be True or False, got 'yes'"):
        icjax.design_ic(P, safe="yes")
    assert icjax.design_lqr(P, law=(P.Q, 2 * P.R)).safe is False


def test_tune_refuses_bad_options_and_weights(ic, monkeypatch):
    weights_of = lambda th: {"low": (QV, jnp.exp(th["r"]) * RV)}
    theta = {"r": jnp.zeros(())}
    runs = (np.zeros((2, 2)), np.stack([R20, refs.step(20)]))
    bad = [
        (dict(lr=-0.5), ValueError, "lr must be a finite number > 0, got -0.5"),
        (dict(lr=np.nan), ValueError, "lr must be a finite number > 0, got nan"),
        (dict(lr="fast"), TypeError, "lr must be a finite number > 0, got 'fast'"),
        (dict(steps=-1), ValueError, "steps must be an integer >= 0"),
        (dict(penalty=np.inf), ValueError, "penalty must be a finite number >= 0"),
        (dict(weights_of=lambda th: {"low": (-QV, RV)}), ValueError, r"weights_of\(theta\)\['low'\]: Q must be positive"),
        (dict(weights_of=lambda th: {"mid": (QV, RV)}), ValueError, "has the weights high, low only"),
        (dict(theta={"r": jnp.array(np.nan)}), ValueError, r"theta\['r'\] must be finite"),
        (dict(controller=icjax.MPC(P)), TypeError, "controller must be a designed JAX controller"),
    ]
    for change, error, match in bad:
        args = dict(problem=P, controller=ic, weights_of=weights_of, theta=theta, x0s=runs[0], references=runs[1], steps=1)
        with pytest.raises(error, match=match):
            tuning.tune(**{**args, **change}, progress=False)

    class Checked(Exception):
        pass

    def stop(*args):  # good input passes every check and reaches the first design, where the test stops
        raise Checked

    monkeypatch.setattr(tuning, "pad", stop)
    with pytest.raises(Checked):
        tuning.tune(P, ic, weights_of, theta, *runs, steps=3, lr=0.1, penalty=0.0, progress=False)


# ---------------------------------------------------------------------------- references
def test_paper_family_and_fit_inside(ic):
    with pytest.raises(ValueError, match=r"direction must be a nonzero vector, got \[0, 0\]"):
        refs.paper_family(ic.domain, direction=[0, 0])
    with pytest.raises(ValueError, match=r"amplitude must be a pair \(lo, hi\)"):
        refs.paper_family(ic.domain, amplitude=(9.0, 2.0))
    with pytest.raises(TypeError, match="domain must be an icjax.Polytope"):
        refs.paper_family(np.eye(2))
    _, r = jax.jit(refs.paper_family(ic.domain, N=20, direction=[0.0, 1.0]))(jax.random.key(0))
    assert np.any(np.asarray(r)[:, 1] != 0) and np.all(np.asarray(r)[:, 0] == 0)
    for margin in (-1, 0.0, 1.5, np.nan):
        with pytest.raises(ValueError, match="margin must be a finite number in \\(0, 1\\]"):
            refs.fit_inside(R20, ic.domain, margin=margin)
    fitted = refs.fit_inside(R20, ic.domain, margin=0.5)
    assert np.all(ic.domain.violation(fitted / 0.5) <= 1e-9) and np.max(np.abs(fitted)) > 0


def test_random_references():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="count must be an integer >= 1, got 0"):
        refs.random_references(rng, 0)
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        refs.random_references(0, 3)
    with pytest.raises(ValueError, match="families must be a non-empty subset"):
        refs.random_references(rng, 3, families=("square",))
    r, names = refs.random_references(rng, 2, N=20)
    assert r.shape == (2, 21, 2) and names == ["sine", "step"]


def test_waypoint_family_limits_within_the_axes():
    with pytest.raises(ValueError, match=r"limits\[0\] \(the speed, within the axes' \|v\| <= 5\)"):
        refs.waypoint_family(limits=(100, 100))
    with pytest.raises(ValueError, match=r"limits\[1\] \(the acceleration"):
        refs.waypoint_family(limits=(4.0, 6.0))
    with pytest.raises(ValueError, match="margin must be a finite number >= 0"):
        refs.waypoint_family(margin=-0.1)
    assert callable(refs.waypoint_family(limits=(5.0, 5.0)))
    assert callable(refs.waypoint_family(limits=(8, 8), axis_limits=(10, 10)))


def test_min_jerk_times():
    for M in (None, 10):
        with pytest.raises(ValueError, match="times must be strictly increasing"):
            refs.min_jerk([[0.0, 0.0], [1.0, 1.0]], [0.0, 0.0], 0.01, M=M)
        p, v = refs.min_jerk([[0.0, 0.0], [1.0, 1.0]], [0.0, 0.1], 0.01, M=M)
        assert np.all(np.isfinite(np.asarray(p))) and np.allclose(np.asarray(p)[-1], 1.0)
    traced = jax.jit(lambda t: refs.min_jerk(jnp.array([[0.0, 0.0], [1.0, 1.0]]), t, 0.01, M=10)[0])
    assert np.any(np.isnan(np.asarray(traced(jnp.array([0.0, 0.0])))))  # traced: cannot raise (monte_carlo names the run)


# ---------------------------------------------------------------------------- disturbances
def test_disturbance_parameters():
    for sigma, error in ((np.nan, ValueError), (0.0, ValueError), (-0.5, ValueError), ("wide", TypeError)):
        with pytest.raises(error, match="sigma must be a finite number > 0"):
            dist.gaussian(W, sigma=sigma)
    assert np.all(np.isfinite(np.asarray(jax.jit(dist.gaussian(W, sigma=0.5), static_argnums=1)(jax.random.key(0), 5))))
    for kind in (dist.uniform, dist.vertex, dist.gaussian):
        with pytest.raises(TypeError, match="W must be an icjax.Polytope, got ndarray"):
            kind(np.eye(2))
        draw = kind(W)
        assert jax.eval_shape(lambda key: draw(key, 4), jax.random.key(1)).shape == (4, 2)  # noqa: B023
    with pytest.raises(ValueError, match=r"errors must have shape \(\.\.\., M, 2\) \(W is in R\^2\), got \(5, 3\)"):
        dist.outside(np.zeros((5, 3)), W)
    worst, steps = dist.outside(np.full((5, 2), 0.1), W)
    assert np.isclose(float(worst), 0.05) and int(steps) == 5


# ---------------------------------------------------------------------------- monte_carlo, decoupled
def test_monte_carlo_checks_its_arguments_before_compiling(ic, monkeypatch):
    family = refs.paper_family(ic.domain, N=20)
    compiled = []

    def compile_(*args, **kwargs):
        compiled.append(1)
        raise RuntimeError("compiling")

    monkeypatch.setattr(_monte_carlo, "_cached_device_chunk", compile_)
    bad = [
        (("not a controller", family, 10), {}, TypeError, "controller must be a JAX controller .* got str"),
        ((ic, "not a family", 10), {}, TypeError, "family must be a function"),
        ((ic, family, 10), dict(key=2**70), ValueError, r"key must be an int in \[-2\*\*63, 2\*\*63\)"),
        ((ic, family, 10), dict(summaries={"s": 3}), TypeError, r"summaries\['s'\] must be a function"),
        ((ic, family, 10), dict(summaries={"s": lambda tr: tr.x}), ValueError, r"summaries\['s'\]\(traj.*, ref.*\) failed"),
        ((ic, family, 10), dict(summaries={"s": lambda tr, r: (tr.x, r)}), ValueError, "must return one numeric array per run"),
        ((ic, family, 10), dict(summaries=[len]), TypeError, "summaries must be a dict"),
    ]
    for args, kwargs, error, match in bad:
        with pytest.raises(error, match=match):
            icjax.monte_carlo(*args, progress=False, **kwargs)
    assert not compiled
    # good arguments pass the checks and reach the compilation (where the test stops)
    with pytest.raises(RuntimeError, match="compiling"):
        icjax.monte_carlo(ic, family, 10, key=2**63 - 1, progress=False, summaries={"c": lambda tr, r: jnp.mean(tr.c, axis=0)})
    assert compiled


def test_decoupled_takes_a_sequence(ic):
    for bad in (None, ic.A, "ic"):
        with pytest.raises((TypeError, ValueError), match="controllers"):
            icjax.decoupled(bad)
    with pytest.raises(TypeError, match="controllers must be a sequence of controllers .* got NoneType"):
        icjax.decoupled(None)
    assert icjax.decoupled([ic, ic]).A.shape == (4, 4)


def test_export_c_checks_every_argument_before_writing(ic, tmp_path):
    """Each bad argument is refused by name and the directory stays empty; good ones write."""
    r = np.asarray(R20)
    bad_r = r.copy()
    bad_r[3, 1] = np.nan
    out = tmp_path / "c"
    for kwargs, error, match in (
        (dict(name=5), ValueError, r"name must be a C identifier \(a str\), got 5"),
        (dict(name="my-ctrl"), ValueError, "name must be a C identifier"),
        (dict(precision="half"), ValueError, "precision must be 'double' or 'float'"),
        (dict(reference=bad_r), ValueError, "reference contains NaN or inf"),
        (dict(reference=r[:, :1]), ValueError, r"reference must have shape \(M\+1, 2\)"),
        (dict(reference=r, x0=np.zeros(3)), ValueError, r"x0 must have shape \(2,\), got \(3,\)"),
        (dict(reference=r, x0=[np.inf, 0.0]), ValueError, "x0 contains NaN or inf"),
        (dict(x0=np.zeros(2)), ValueError, "x0 is the example program's start: it needs reference="),
    ):
        with pytest.raises(error, match=match):
            icjax.export_c(ic, out, **kwargs)
        assert not out.exists() or not any(out.iterdir()), kwargs  # nothing written
    with pytest.raises(TypeError, match="expected a JAX controller, got str"):
        icjax.export_c("ic", out)
    res = icjax.export_c(ic, out, name="ok", reference=r, x0=[0.5, 0.0])
    assert res["example"].exists() and res["source"].exists()
