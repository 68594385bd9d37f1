"""icjax.decoupled: one controller per axis equals its parts simulated separately (x, u, c,
status, flags), in the step API, under jit and vmap, in the summaries, redesigned by part
(with gradients against central differences), stacked, and its argument errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from axes import axis_controllers
from icjax.examples import random_plant, weights

P = icjax.paper_problem()


#: the module's designs (combos) are built once, on one worker; all of it is slow (the designs
#: alone take 20 s), the quick loop's decoupled checks are the C export's (test_export_c)
pytestmark = [pytest.mark.xdist_group("decoupled"), pytest.mark.slow]


@pytest.fixture(scope="module")
def combos():
    """Two Crazyflie axes (IC; safe IC), and parts of different kinds, sizes and horizons:
    the paper's eIC (n = 2, N = 150, c of two) and a safe LQR of the 3-D plant (N = 30)."""
    axes = axis_controllers()
    q = random_plant(3, 1, 1)
    hi, lo = weights(q)
    return {
        "axes": [axes["lateral-ic"], axes["vertical-ic-safe"]],
        "mixed": [icjax.design_eic(P), icjax.design_lqr(q, law=hi, low=lo, safe=True)],
    }


def draws(parts, count, M, seed=0):
    """Starts near the boundary of each part's Omega_v and references inside (or beyond) it."""
    rng = np.random.default_rng(seed)
    x0s, refs = [], []
    t = np.arange(M + 1) / M
    for part in parts:
        V = part.domain.vertices()
        x0s.append(rng.uniform(0.5, 1.0, (count, 1)) * V[rng.integers(0, len(V), count)])
        amp = rng.uniform(0.3, 1.1, (count, 1, 1)) * V[rng.integers(0, len(V), count)][:, None, :]
        refs.append(amp * np.sin(2 * np.pi * rng.uniform(0.5, 2.0, (count, 1, 1)) * t[None, :, None]))
    return np.concatenate(x0s, axis=1), np.concatenate(refs, axis=2)


def separate(parts, dec, x0s, refs):
    """The parts' closed loops, each on its own block."""
    return [icjax.simulate_batch(p, x0s[:, s], refs[:, :, s]) for p, s in zip(parts, dec.state_slices)]


def assert_equals_parts(tr, parts, dec, runs, atol=1e-12):
    status = 0
    for i, (run, s, us, c) in enumerate(zip(runs, dec.state_slices, dec.input_slices, dec.split_c(tr.c))):
        np.testing.assert_allclose(np.asarray(tr.x)[..., s], np.asarray(run.x), atol=atol, err_msg=f"x of part {i}")
        np.testing.assert_allclose(np.asarray(tr.u)[..., us], np.asarray(run.u), atol=atol, err_msg=f"u of part {i}")
        np.testing.assert_allclose(np.asarray(c), np.asarray(run.c), atol=atol, err_msg=f"c of part {i}")
        status = status | np.asarray(run.status)
    np.testing.assert_array_equal(np.asarray(tr.status), status)
    np.testing.assert_array_equal(
        np.asarray(tr.reference_outside), np.any([np.asarray(r.reference_outside) for r in runs], axis=0)
    )
    np.testing.assert_array_equal(np.asarray(tr.pivots), sum(np.asarray(r.pivots) for r in runs))


@pytest.mark.slow
@pytest.mark.parametrize("combo", ["axes", "mixed"])
def test_equals_the_parts_simulated_separately(combos, combo):
    parts = combos[combo]
    dec = icjax.decoupled(parts)
    x0s, refs = draws(parts, 6, 120)
    tr = icjax.simulate_batch(dec, x0s, refs)
    runs = separate(parts, dec, x0s, refs)
    assert_equals_parts(tr, parts, dec, runs)
    flags = np.asarray(tr.status)
    assert np.any(flags & icjax.Status.SATURATED)  # the comparison of the bits is not vacuous
    if combo == "mixed":
        assert tr.c.shape == (6, 120, 3) and np.any(flags & icjax.Status.FILTERED)
        assert dec.horizon == 150 and dec.safe is False and np.shape(dec.A) == (5, 5)
    # single runs, and the cost (1) and violations of the combined problem: the parts' sum and max
    single = icjax.simulate(dec, x0s[0], refs[0])
    assert_equals_parts(single, parts, dec, [jax.tree_util.tree_map(lambda a: a[0], r) for r in runs])
    s = icjax.summarize(tr, refs, dec)
    per_part = [icjax.summarize(r, refs[:, :, sl], p) for r, sl, p in zip(runs, dec.state_slices, parts)]
    np.testing.assert_allclose(np.asarray(s.cost), sum(np.asarray(p.cost) for p in per_part), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(s.violation_x), np.max([np.asarray(p.violation_x) for p in per_part], axis=0))
    np.testing.assert_array_equal(np.asarray(s.saturated), np.asarray(np.sum(tr.saturated, axis=-1)))


@pytest.mark.slow
def test_step_api_equals_the_parts_steps(combos):
    parts = combos["mixed"]
    dec = icjax.decoupled(parts)
    x0s, refs = draws(parts, 1, 40, seed=1)
    r, x = refs[0], x0s[0]
    step = jax.jit(icjax.step)
    state = icjax.init(dec, r)
    states = [icjax.init(p, r[:, s]) for p, s in zip(parts, dec.state_slices)]
    for _ in range(45):  # past the end of the reference too
        u, state, info = step(dec, state, x)
        status = 0
        for i, (p, s, us, c) in enumerate(zip(parts, dec.state_slices, dec.input_slices, dec.split_c(info.c))):
            ui, states[i], info_i = step(p, states[i], x[s])
            np.testing.assert_allclose(np.asarray(u[us]), np.asarray(ui), atol=1e-12)
            np.testing.assert_allclose(np.asarray(c), np.asarray(info_i.c), atol=1e-12)
            status |= int(info_i.status)
        assert int(info.status) == status
        x = np.asarray(dec.A) @ x + np.asarray(dec.B) @ np.asarray(u)


def test_under_jit_and_vmap(combos):
    parts = combos["axes"]
    dec = icjax.decoupled(parts)
    x0s, refs = draws(parts, 4, 80, seed=2)
    mapped = jax.jit(jax.vmap(icjax.simulate, in_axes=(None, 0, 0)))(dec, x0s, refs)
    batch = icjax.simulate_batch(dec, x0s, refs)
    for field in ("x", "u", "c"):
        np.testing.assert_allclose(np.asarray(getattr(mapped, field)), np.asarray(getattr(batch, field)), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(mapped.status), np.asarray(batch.status))


@pytest.mark.slow
def test_redesign_by_part_and_its_gradient(combos):
    """redesign(dec, parts=[...]) is the decoupled redesign of the parts; at the parts' own
    weights it is dec; dJ/d(a part's weight) through it equals a central difference."""
    parts = combos["axes"]
    dec = icjax.decoupled(parts)
    Q, R = parts[0].weights["high"]
    same = icjax.redesign(dec, parts=[dict(high=(Q, R)), None])
    for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(dec)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12 * np.max(np.abs(np.asarray(b)), initial=1.0))
    x0s, refs = draws(parts, 1, 80, seed=3)
    x0, r = jnp.asarray(x0s[0]), jnp.asarray(refs[0])
    other = icjax.redesign(dec, parts=[dict(high=(Q, 2.0 * R)), None])
    expected = icjax.decoupled([icjax.redesign(parts[0], high=(Q, 2.0 * R)), parts[1]])
    np.testing.assert_allclose(icjax.simulate(other, x0, r).x, icjax.simulate(expected, x0, r).x, atol=1e-12)
    assert not icjax.structure_changed(dec, other)
    # the gradient by part, through the vertical axis's saturated LQR (its assembly is the cheap one)
    dec = icjax.decoupled([parts[0], axis_controllers()["vertical-lqr-safe"]])
    Ql, Rl = dec.parts[1].weights["law"]

    def J(log_r):
        c = icjax.redesign(dec, parts=[None, dict(law=(Ql, jnp.exp(log_r) * Rl))])
        tr = icjax.simulate(c, x0, r)
        return icjax.tracking_cost(tr.x, tr.u, r, dec.Q, dec.R)

    f = jax.jit(J)
    g = float(jax.jit(jax.grad(J))(0.0))
    h = 1e-6
    fd = float((f(h) - f(-h)) / (2 * h))
    assert abs(g - fd) <= 1e-5 * abs(fd) and abs(fd) > 1e-4, (g, fd)


def test_redesign_arguments(combos):
    dec = icjax.decoupled(combos["axes"])
    with pytest.raises(ValueError, match=r"parts must be a sequence of 2 entries .* got 1 entries"):
        icjax.redesign(dec, parts=[None])
    with pytest.raises(ValueError, match=r"takes parts=\[\.\.\.\] .* got high="):
        icjax.redesign(dec, high=combos["axes"][0].weights["high"])
    with pytest.raises(ValueError, match=r"parts\[1\] must be a dict of weights"):
        icjax.redesign(dec, parts=[None, (np.eye(2), np.eye(1))])
    with pytest.raises(ValueError, match=r"ICController takes high=, low= only, got \[.mid.\]"):
        icjax.redesign(dec, parts=[dict(mid=combos["axes"][0].weights["high"]), None])
    with pytest.raises(ValueError, match="parts= is for icjax.decoupled controllers"):
        icjax.redesign(combos["axes"][0], parts=[None])


def test_stack_of_decoupled_controllers_under_vmap(combos):
    parts = combos["axes"]
    dec = icjax.decoupled(parts)
    Q, R = parts[0].weights["high"]
    other = icjax.redesign(dec, parts=[dict(high=(Q, 3.0 * R)), None])
    stacked = icjax.stack([dec, other])
    x0s, refs = draws(parts, 1, 80, seed=4)
    both = jax.jit(jax.vmap(icjax.simulate, in_axes=(0, None, None)))(stacked, x0s[0], refs[0])
    for i, c in enumerate((dec, other)):
        single = icjax.simulate(c, x0s[0], refs[0])
        np.testing.assert_allclose(np.asarray(both.x[i]), np.asarray(single.x), atol=1e-12)
        np.testing.assert_array_equal(np.asarray(both.status[i]), np.asarray(single.status))
    assert not np.allclose(np.asarray(both.x[0]), np.asarray(both.x[1]))
    with pytest.raises(ValueError, match=r"controllers\[1\] is not a DecoupledController of 2 parts"):
        icjax.stack([dec, parts[0]])


def test_nested_parts_are_flattened_and_errors_are_named(combos):
    a, b = combos["axes"]
    assert icjax.decoupled([icjax.decoupled([a]), b]).parts == (a, b)
    with pytest.raises(ValueError, match="at least one controller"):
        icjax.decoupled([])
    with pytest.raises(TypeError, match=r"controllers\[1\] is a MPC"):
        icjax.decoupled([a, icjax.MPC(P)])
    with pytest.raises(ValueError, match=r"controllers\[0\] is a stack of designs"):
        icjax.decoupled([icjax.stack([a, a]), b])
    with pytest.raises(ValueError, match="a sequence of controllers, got a single controller"):
        icjax.decoupled(a)
    with pytest.raises(TypeError, match="does not interpolate"):
        icjax.interpolate(icjax.decoupled([a, b]), np.zeros(4), np.zeros(4))
