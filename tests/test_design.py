"""The design pipeline: design = assemble(discover), redesign = assemble with the structure
kept (identity at the design weights, exact gradients), stack (vmap over designs), padding,
structure keys, and the tuner of ``icjax.tuning``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax import tuning
from icjax._design import pad
from icjax.examples import random_plant, weights

W = icjax.PAPER_WEIGHTS
PROBLEM = icjax.paper_problem()
REFS = {name: jnp.asarray(f(150)) for name, f in icjax.references.PAPER_REFERENCES.items()}


def _plants():
    yield "2d", PROBLEM, dict(high=W["high"], low=W["low"])
    for name, (n, m, seed) in (("3d", (3, 1, 1)), ("2-inputs", (3, 2, 1))):
        q = random_plant(n, m, seed)
        hi, lo = weights(q)
        yield name, q, dict(high=hi, low=lo)


def _specs():
    """``name -> (build, weights)`` of every design of the redesign test (built when a test asks:
    not at collection, which every worker does)."""
    out = {}
    for plant, problem, w in _plants():
        for safe in (False, True):
            tag = f"{plant}{' safe' if safe else ''}"
            out[f"{tag} IC"] = (lambda p=problem, s=safe, w=w: icjax.design_ic(p, safe=s, **w)), w
            lqr_w = dict(law=w["high"], low=w["low"])
            out[f"{tag} LQR"] = (lambda p=problem, s=safe, w=lqr_w: icjax.design_lqr(p, safe=s, **w)), lqr_w
            if plant == "2d":
                w3 = dict(w, mid=W["mid"])
                out[f"{tag} eIC"] = (lambda p=problem, s=safe, w=w3: icjax.design_eic(p, safe=s, **w)), w3
    return out


DESIGNS = _specs()


def relative_errors(a, b):
    """Per leaf ``max |a - b| / max(1, max |a|)``; the treedefs and int leaves must match."""
    la, ta = jax.tree_util.tree_flatten_with_path(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    out = {}
    for (path, x), y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, jax.tree_util.keystr(path)
        if not np.issubdtype(x.dtype, np.floating):
            assert np.array_equal(x, y), jax.tree_util.keystr(path)
        elif x.size:
            out[jax.tree_util.keystr(path)] = float(np.abs(x - y).max() / max(1.0, np.abs(x).max()))
    return out


#: in the full suite only: eIC, and IC beyond the 2-D plant (the quick loop keeps IC and the
#: LQR on the 2-D plant, safe and not, and the LQR on the others)
SLOW_REDESIGNS = ("2d eIC", "2d safe eIC", "3d IC", "3d safe IC", "2-inputs IC", "2-inputs safe IC", "2-inputs safe LQR")
QUICK_REDESIGNS = [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_REDESIGNS else n for n in DESIGNS]


@pytest.mark.parametrize("name", QUICK_REDESIGNS)
def test_redesign_at_the_design_weights_is_the_design(name):
    """IC, eIC, LQR, safe and not, on the 2-D, 3-D and two-input plants: leaf by leaf to 1e-12."""
    build, w = DESIGNS[name]
    ctrl = build()
    errors = relative_errors(ctrl, icjax.redesign(ctrl, **w))
    assert max(errors.values()) <= 1e-12, max(errors.items(), key=lambda kv: kv[1])


@pytest.mark.slow
def test_redesign_matches_a_fresh_design_while_the_structure_holds():
    ctrl = icjax.design_ic(PROBLEM)
    low = (W["low"][0] * np.diag([1.001, 1.0]), W["low"][1])  # 0.1% of Qv keeps the structure
    fresh = icjax.design_ic(PROBLEM, low=low)
    assert not icjax.structure_changed(ctrl, fresh)
    red = icjax.redesign(ctrl, low=low)  # the same controller up to the order of rows and vertices
    for r in REFS.values():
        np.testing.assert_allclose(icjax.simulate(red, jnp.zeros(2), r).x, icjax.simulate(fresh, jnp.zeros(2), r).x, atol=1e-9)
    # 10% drops rows of Omega_low: the key must see it (and redesign then is not the design).
    low = (W["low"][0] * np.diag([1.1, 1.0]), W["low"][1])
    fresh = icjax.design_ic(PROBLEM, low=low)
    assert fresh.omega_low.n_facets != ctrl.omega_low.n_facets
    assert icjax.structure_changed(ctrl, fresh)
    assert not icjax.structure_changed(fresh, icjax.design_ic(PROBLEM, low=low))
    # safety adds the filter's candidates (2 inputs) to the key
    q = random_plant(3, 2, 1)
    hi, lo = weights(q)
    assert icjax.structure_changed(icjax.design_ic(q, high=hi, low=lo), icjax.design_ic(q, high=hi, low=lo, safe=True))


def test_redesign_rejects_unknown_weights():
    with pytest.raises(ValueError, match="ICController takes high=, low= only"):
        icjax.redesign(icjax.design_ic(PROBLEM), mid=W["mid"])
    with pytest.raises(ValueError, match="high must be a pair"):
        icjax.redesign(icjax.design_ic(PROBLEM), high=np.eye(2))


# ---------------------------------------------------------------------------- stack and traces
def _eight_weights():
    rng = np.random.default_rng(0)
    for _ in range(8):
        yield (W["low"][0] * np.diag(rng.uniform(0.5, 2.0, 2)), W["low"][1] * rng.uniform(0.5, 2.0))


@pytest.mark.slow
def test_stack_of_eight_designs_under_vmap_equals_separate_runs():
    ctrls = [icjax.design_ic(PROBLEM, low=low, safe=True) for low in _eight_weights()]
    assert len({tuple(c.structure.sizes().values()) for c in ctrls}) > 1  # really different structures
    stacked = icjax.stack(ctrls)
    r = REFS["sine"]
    x0 = jnp.array([1.0, -0.5])
    one = jax.jit(jax.vmap(icjax.simulate, in_axes=(0, None, None)))(stacked, x0, r)
    refs = jnp.stack([REFS[k] for k in ("sine", "step", "triangle")] * 3)[:8]
    x0s = jnp.tile(x0, (8, 1))
    each = jax.jit(jax.vmap(icjax.simulate, in_axes=(0, 0, 0)))(stacked, x0s, refs)
    sizes = {k: max(c.structure.sizes()[k] for c in ctrls) for k in ctrls[0].structure.sizes()}
    for i, c in enumerate(ctrls):
        # each design padded to the stack's sizes (one compiled loop for all eight); the first and
        # the last as designed too (padding is inert: test_padding_is_inert)
        padded = pad(c, sizes)
        for single in [icjax.simulate(padded, x0, r)] + ([icjax.simulate(c, x0, r)] if i in (0, 7) else []):
            np.testing.assert_allclose(one.x[i], single.x, atol=1e-10)
            np.testing.assert_array_equal(one.status[i], single.status)
        if i in (0, 3, 7):  # each reference of its own
            np.testing.assert_allclose(each.x[i], icjax.simulate(padded, x0, refs[i]).x, atol=1e-10)
    with pytest.raises(ValueError, match="controllers\\[1\\] is a SaturatedLQR"):
        icjax.stack([ctrls[0], icjax.design_lqr(PROBLEM)])


def test_two_redesigned_controllers_share_one_trace():
    ctrl = icjax.design_ic(PROBLEM)
    a = icjax.redesign(ctrl, low=(0.9 * W["low"][0], W["low"][1]))
    b = icjax.redesign(ctrl, low=(1.1 * W["low"][0], W["low"][1]))
    traces = []

    @jax.jit
    def cost(c, r):
        traces.append(1)  # runs once per trace, not per call
        tr = icjax.simulate(c, jnp.zeros(2), r)
        return icjax.tracking_cost(tr.x, tr.u, r, PROBLEM.Q, PROBLEM.R)

    Ja, Jb = float(cost(a, REFS["step"])), float(cost(b, REFS["step"]))
    assert len(traces) == 1 and Ja != Jb
    # a fresh design with a different structure, padded to the same sizes, shares it too
    other = icjax.design_ic(PROBLEM, low=(W["low"][0] * np.diag([1.1, 1.0]), W["low"][1]), sizes=ctrl.structure.sizes())
    assert icjax.structure_changed(ctrl, other)
    cost(other, REFS["step"])
    assert len(traces) == 1


@pytest.mark.slow
def test_padding_is_inert():
    """A design padded beyond need (rows, vertices, facets, cells, filter candidates) runs the
    same closed loop where the filter acts (two inputs), and redesigns to itself."""
    q = random_plant(3, 2, 1)
    hi, lo = weights(q)
    ctrl = icjax.design_ic(q, high=hi, low=lo, safe=True)
    padded = icjax.design_ic(q, high=hi, low=lo, safe=True, sizes={k: v + 5 for k, v in ctrl.structure.sizes().items()})
    assert padded.omega_low.F.shape[0] == ctrl.omega_low.F.shape[0] + 5
    assert padded.omega_low.n_facets == ctrl.omega_low.n_facets
    rng = np.random.default_rng(1)
    V = ctrl.omega_low.vertices()
    x0s = 0.999 * V[rng.integers(0, len(V), 24)]
    refs = np.repeat(0.98 * V[rng.integers(0, len(V), 24)][:, None], 31, axis=1)
    a, b = icjax.simulate_batch(ctrl, x0s, refs), icjax.simulate_batch(padded, x0s, refs)
    assert np.asarray(a.filtered).any()
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)
    np.testing.assert_array_equal(a.status, b.status)
    assert max(relative_errors(padded, icjax.redesign(padded, high=hi, low=lo)).values()) <= 1e-12
    # the closed form's cells are ragged: "cells" counts all facets' cells, "window" the most of one
    sizes = ctrl.structure.sizes()
    pair = ctrl.pairs[0]
    assert sizes["pair0.cells"] == pair.n_cells_total == pair.cell_pinv.shape[0] and sizes["pair0.window"] == pair.n_cells
    assert padded.pairs[0].n_cells == pair.n_cells + 5 and padded.pairs[0].cell_pinv.shape[0] == pair.n_cells_total + 5
    with pytest.raises(ValueError, match="cannot pad a window"):
        ctrl.structure.pad({"pair0.window": pair.n_cells - 1})


def test_grow_sizes_keeps_a_window_of_one_cell():
    """The tuner's sizes: a closed form's window of one cell stays 1 (no cell selection), larger
    windows go to even counts; every other size (the flat cells too) to the quantum."""
    got = tuning.grow_sizes({"pair0.facets": 20, "pair0.cells": 21, "pair0.window": 1, "set0.rows": 9})
    assert got == {"pair0.facets": 24, "pair0.cells": 24, "pair0.window": 1, "set0.rows": 16}
    assert tuning.grow_sizes({"pair0.window": 3}, got)["pair0.window"] == 4
    assert tuning.grow_sizes({"pair0.cells": 22}, got) == got  # what suffices stays


# ---------------------------------------------------------------------------- gradients
def _theta(names):
    parts = {n: np.r_[np.diag(W[n][0]), np.diag(W[n][1])] for n in ("high", "mid", "low")}
    return jnp.asarray(np.log(np.concatenate([parts[n] for n in names])))


def _weights(theta, names):
    e = jnp.exp(theta)  # paper plant: Q 2x2 diagonal, R 1x1 per law
    return {name: (jnp.diag(e[3 * i : 3 * i + 2]), jnp.diag(e[3 * i + 2 : 3 * i + 3])) for i, name in enumerate(names)}


def _fd_check(ctrl, names, refs, h=1e-6, rtol=1e-4):
    """Gradient of J wrt the log-diagonals vs central differences (both through redesign)."""

    def loss(theta, r):
        tr = icjax.simulate(icjax.redesign(ctrl, **_weights(theta, names)), jnp.zeros(2), r)
        return icjax.tracking_cost(tr.x, tr.u, r, PROBLEM.Q, PROBLEM.R)

    vg, f = jax.jit(jax.value_and_grad(loss)), jax.jit(loss)
    theta = _theta(names)
    worst = 0.0
    # h = 1e-6 in log space: rounding error ~ eps J / h ~ 1e-8 J, truncation ~ h^2; a kink of
    # the piecewise-smooth J (saturation, active facet) within +-h would show as a mismatch.
    for r in refs:
        g = np.asarray(vg(theta, r)[1])
        fd = np.array([(f(theta + h * e, r) - f(theta - h * e, r)) / (2 * h) for e in np.eye(len(theta))])
        rel = np.abs(fd - g) / np.maximum(np.abs(g), 1e-3 * np.abs(g).max())
        worst = max(worst, float(rel.max()))
    assert worst < rtol, worst


@pytest.mark.slow
def test_gradient_ic_all_paper_references():
    """IC, high and low weights (6 log-diagonals), sine / step / triangle."""
    _fd_check(icjax.design_ic(PROBLEM), ("high", "low"), list(REFS.values()))


@pytest.mark.slow
def test_gradient_safe_ic_and_eic():
    """Safe IC on the sine (the filter is active there) and eIC (all three laws) on the step."""
    safe = icjax.design_ic(PROBLEM, safe=True)
    assert np.asarray(icjax.simulate(safe, np.zeros(2), REFS["sine"]).filtered).any()
    _fd_check(safe, ("high", "low"), [REFS["sine"]])
    _fd_check(icjax.design_eic(PROBLEM), ("high", "mid", "low"), [REFS["step"]])


@pytest.mark.slow
# ---------------------------------------------------------------------------- tuning
def test_tuner_lowers_the_training_loss():
    """``icjax.tuning.tune`` (Adam, penalties, fresh designs between steps) on a tiny set."""
    base = icjax.design_ic(PROBLEM, safe=True)
    refs, _ = icjax.references.random_references(np.random.default_rng(3), 6, N=150, domain=base.omega_low)
    x0s = np.zeros((6, 2))

    def weights_of(theta):
        return {"low": (jnp.diag(jnp.exp(theta["q"])), jnp.diag(jnp.exp(theta["r"])))}

    theta0 = {"q": np.log(np.diag(W["low"][0])), "r": np.log(np.diag(W["low"][1]))}
    res = tuning.tune(PROBLEM, base, weights_of, theta0, x0s, refs, steps=3, lr=0.05, progress=False)
    J = res.history["mean_J"]
    assert J[-1] < J[0] - 1e-3 * J[0] and res.history["rejected"] == 0
    # the returned controller is the fresh design at the final weights and reproduces the loss
    summary = tuning.evaluate(PROBLEM, res.controller, x0s, refs)
    assert np.mean(summary.cost) == pytest.approx(J[-1], rel=1e-9)
    assert tuning.bad_runs(summary) == 0
