"""``redesign``: identity at the design weights, exact gradients through the closed loop
(central finite differences, also through ``redesign``), structure checks, padding, tuning."""

import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax._redesign import dynamic, grow_sizes, redesign, sizes_of, structure_changed, structure_of

sys.path.insert(0, str(Path(__file__).parent))
from systems import random_plant, weights  # noqa: E402

W = icjax.PAPER_WEIGHTS
PROBLEM = icjax.paper_problem()
REFS = {name: jnp.asarray(f(150)) for name, f in icjax.references.PAPER_REFERENCES.items()}


@pytest.fixture(scope="module")
def designs():
    return {
        "ic": (icjax.design_ic(PROBLEM), dict(high=W["high"], low=W["low"])),
        "safe ic": (icjax.design_ic(PROBLEM, safe=True), dict(high=W["high"], low=W["low"])),
        "eic": (icjax.design_eic(PROBLEM), dict(high=W["high"], mid=W["mid"], low=W["low"])),
        "safe lqr": (icjax.design_lqr(PROBLEM, safe=True), dict(weights=W["high"], low=W["low"])),
    }


def leaf_errors(a, b):
    """Per-leaf max |a - b| (booleans must be equal); the treedefs must match."""
    la, ta = jax.tree_util.tree_flatten_with_path(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    out = {}
    for (path, x), y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, jax.tree_util.keystr(path)
        if x.dtype == bool:
            assert np.array_equal(x, y), jax.tree_util.keystr(path)
        elif x.size:
            out[jax.tree_util.keystr(path)] = (float(np.abs(x - y).max()), float(np.abs(x).max()))
    return out


_redesign_jit = jax.jit(redesign)  # one compile per controller kind (eager is op-by-op, slower)


@pytest.mark.parametrize("name", ["ic", "safe ic", "eic", "safe lqr"])
def test_identity_at_design_weights(designs, name):
    """Same controller (every leaf to 1e-10) at the weights it was designed for, under jit."""
    ctrl, kw = designs[name]
    errors = leaf_errors(ctrl, _redesign_jit(ctrl, **kw))
    worst = max(errors.items(), key=lambda kv: kv[1][0])
    assert worst[1][0] < 1e-10, worst


def test_identity_two_inputs_safe():
    """3-D plant with two inputs: the filter's candidate pseudo-inverses are re-derived too.
    Ill-conditioned cells amplify rounding (numpy's pinv vs JAX's differ by eps * cond), so
    the bound is relative to each leaf's size."""
    problem = random_plant(3, 2, seed=0)
    hi, lo = weights(problem)
    ctrl = icjax.design_ic(problem, high=hi, low=lo, safe=True)
    assert ctrl.safety.cand_rows.shape[0] > 0
    for key, (err, size) in leaf_errors(ctrl, _redesign_jit(ctrl, high=hi, low=lo)).items():
        assert err <= 1e-10 * max(1.0, size), key
    # Padded beyond need (rows, vertices, facets, cells, filter candidates): the same closed
    # loop where the filter acts (starts at vertices of Omega_v, references at others).
    padded, st = dynamic(ctrl, {k: v + 5 for k, v in grow_sizes(sizes_of(ctrl)).items()})
    rng = np.random.default_rng(1)
    V = ctrl.omega_low.vertices()
    x0s = 0.999 * V[rng.integers(0, len(V), 24)]
    refs = np.repeat(0.98 * V[rng.integers(0, len(V), 24)][:, None], 31, axis=1)
    a, b = icjax.simulate_batch(ctrl, x0s, refs), icjax.simulate_batch(padded, x0s, refs)
    assert np.asarray(a.filtered).any()
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.filtered, b.filtered)
    again = icjax.simulate_batch(jax.jit(lambda c, s: redesign(c, high=hi, low=lo, structure=s))(padded, st), x0s, refs)
    np.testing.assert_allclose(again.x, a.x, atol=1e-9)


def test_padded_controller_is_inert_and_redesigns(designs):
    """``dynamic``: the padded controller runs the same closed loop, and ``redesign`` with
    the structure as data returns it at the design weights."""
    for name in ("safe ic", "eic"):
        ctrl, kw = designs[name]
        padded, st = dynamic(ctrl)
        refs, x0s = jnp.stack(list(REFS.values())), jnp.zeros((3, 2))
        a, b = icjax.simulate_batch(ctrl, x0s, refs), icjax.simulate_batch(padded, x0s, refs)
        for field in ("x", "u", "c", "saturated", "infeasible", "filtered", "reference_outside"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        again = jax.jit(lambda c, s, kw: redesign(c, structure=s, **kw))(padded, st, kw)
        assert max(e for e, _ in leaf_errors(padded, again).values()) < 1e-10


def test_structure_changed_and_redesign_matches_fresh_design(designs):
    ctrl, _ = designs["ic"]
    assert not structure_changed(ctrl, ctrl)
    assert not structure_changed(ctrl, icjax.design_ic(PROBLEM))
    # A 0.1% change of Qv keeps the structure: redesign is then the fresh design.
    low = (W["low"][0] * np.diag([1.001, 1.0]), W["low"][1])
    fresh = icjax.design_ic(PROBLEM, low=low)
    assert not structure_changed(ctrl, fresh)
    red = _redesign_jit(ctrl, low=low)
    for r in REFS.values():
        a, b = icjax.simulate(red, jnp.zeros(2), r), icjax.simulate(fresh, jnp.zeros(2), r)
        np.testing.assert_allclose(a.x, b.x, atol=1e-9)
    # 10% drops rows of Omega_low: the check must see it.
    low = (W["low"][0] * np.diag([1.1, 1.0]), W["low"][1])
    fresh = icjax.design_ic(PROBLEM, low=low)
    assert fresh.omega_low.F.shape[0] != ctrl.omega_low.F.shape[0]
    assert structure_changed(ctrl, fresh)
    assert structure_of(fresh) == structure_of(icjax.design_ic(PROBLEM, low=low))


# ---------------------------------------------------------------------------- gradients
def _theta(names):
    parts = {
        "high": np.r_[np.diag(W["high"][0]), np.diag(W["high"][1])],
        "mid": np.r_[np.diag(W["mid"][0]), np.diag(W["mid"][1])],
        "low": np.r_[np.diag(W["low"][0]), np.diag(W["low"][1])],
    }
    return jnp.asarray(np.log(np.concatenate([parts[n] for n in names])))


def _weights(theta, names):
    out, e = {}, jnp.exp(theta)
    for i, name in enumerate(names):  # paper plant: Q 2x2 diagonal, R 1x1 per law
        out[name] = (jnp.diag(e[3 * i : 3 * i + 2]), jnp.diag(e[3 * i + 2 : 3 * i + 3]))
    return out


def _fd_check(ctrl, names, refs, h=1e-6, rtol=1e-4):
    """Gradient of J wrt the log-diagonals vs central differences (both through redesign)."""

    def loss(theta, r):
        tr = icjax.simulate(redesign(ctrl, **_weights(theta, names)), jnp.zeros(2), r)
        return icjax.tracking_cost(tr.x, tr.u, r, PROBLEM.Q, PROBLEM.R)

    vg, f = jax.jit(jax.value_and_grad(loss)), jax.jit(loss)
    theta = _theta(names)
    worst = 0.0
    # h = 1e-6 in log space: rounding error ~ eps J / h ~ 1e-8 J, truncation ~ h^2; a kink of
    # the piecewise-smooth J (saturation, active facet) within +-h would show as a mismatch.
    for r in refs:
        _, g = vg(theta, r)
        g = np.asarray(g)
        eye = np.eye(len(theta))
        fd = np.array([(f(theta + h * e, r) - f(theta - h * e, r)) / (2 * h) for e in eye])
        rel = np.abs(fd - g) / np.maximum(np.abs(g), 1e-3 * np.abs(g).max())
        worst = max(worst, float(rel.max()))
    assert worst < rtol, worst
    return worst


def test_gradient_ic_all_paper_references(designs):
    """IC, high and low weights (6 log-diagonals), sine / step / triangle: measured ~1e-6
    (rounding of the h = 1e-6 differences; ~1e-8 at h = 1e-4, so no kink is near)."""
    _fd_check(designs["ic"][0], ("high", "low"), list(REFS.values()))


def test_gradient_safe_ic_and_eic(designs):
    """Safe IC on the sine (the filter is active there) and eIC (all three laws) on the step."""
    _fd_check(designs["safe ic"][0], ("high", "low"), [REFS["sine"]])
    _fd_check(designs["eic"][0], ("high", "mid", "low"), [REFS["step"]])


# ---------------------------------------------------------------------------- tuning
def test_gradient_steps_with_redesign_lower_training_loss():
    """A dependency-free tuner: normalised gradient steps on log(Qv, Rv), the offline design
    re-run between steps and taken over when its structure changes (padded, one compile)."""
    base = icjax.design_ic(PROBLEM)
    refs, _ = icjax.references.random_references(np.random.default_rng(5), 9, N=150, domain=base.omega_low)
    x0s, refs = jnp.zeros((9, 2)), jnp.asarray(refs)

    def loss(theta, ctrl, st):
        e = jnp.exp(theta)
        c = redesign(ctrl, low=(jnp.diag(e[:2]), jnp.diag(e[2:])), structure=st)
        tr = icjax.simulate_batch(c, x0s, refs)
        return jnp.mean(icjax.tracking_cost(tr.x, tr.u, refs, PROBLEM.Q, PROBLEM.R))

    vg = jax.jit(jax.value_and_grad(loss))
    theta = _theta(("low",))
    current, sizes = base, grow_sizes(sizes_of(base))
    tmpl, st = dynamic(current, sizes)
    losses, changes = [], 0
    for _ in range(4):
        value, g = vg(theta, tmpl, st)
        losses.append(float(value))
        theta = theta - 0.05 * g / jnp.linalg.norm(g)
        e = np.exp(np.asarray(theta))
        fresh = icjax.design_ic(PROBLEM, low=(np.diag(e[:2]), np.diag(e[2:])))
        if structure_changed(current, fresh):
            changes += 1
            current = fresh
            tmpl, st = dynamic(fresh, grow_sizes(sizes_of(fresh), sizes))
    losses.append(float(vg(theta, tmpl, st)[0]))
    assert losses[-1] < losses[0] - 1e-3 * losses[0], losses
    assert all(b < a for a, b in zip(losses, losses[1:])), losses
    # The loss at the final weights through redesign equals that of their fresh design.
    e = np.exp(np.asarray(theta))
    fresh = icjax.design_ic(PROBLEM, low=(np.diag(e[:2]), np.diag(e[2:])))
    tr = icjax.simulate_batch(fresh, x0s, refs)
    J = np.asarray(icjax.tracking_cost(tr.x, tr.u, refs, PROBLEM.Q, PROBLEM.R))
    assert J.mean() == pytest.approx(losses[-1], rel=1e-9)


def _tuner():
    path = Path(__file__).parents[1] / "experiments" / "tune_weights.py"
    spec = importlib.util.spec_from_file_location("tune_weights", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_experiment_tuner_lowers_training_loss():
    """The experiment's Adam tuner (penalties, re-design, step control) on a tiny set."""
    tw = _tuner()
    base = icjax.design_ic(PROBLEM, safe=True)
    refs, _ = icjax.references.random_references(np.random.default_rng(3), 6, N=150, domain=base.omega_low)
    train = (jnp.zeros((6, 2)), jnp.asarray(refs))
    theta, hist = tw.tune(PROBLEM, True, tw.initial_theta(False), train, steps=3, lr=0.05, label="test")
    assert hist["mean_J"][-1] < hist["mean_J"][0] - 1e-3 * hist["mean_J"][0]
    assert hist["rejected"] == 0
    tuned = tw.design(PROBLEM, theta, safe=True)
    tr = icjax.simulate_batch(tuned, train[0], train[1])
    J = np.asarray(icjax.tracking_cost(tr.x, tr.u, train[1], PROBLEM.Q, PROBLEM.R))
    assert J.mean() == pytest.approx(hist["mean_J"][-1], rel=1e-9)
