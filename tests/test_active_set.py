"""The warm-started active-set (dual simplex) solve of LP (24)-(27): exact against HiGHS for
n = 2, 3, 5, 8 (random, degenerate and infeasible samples), closed loops equal to the HiGHS loop and
to the closed form, gradients, the pivot limit, and designs without vertex enumeration."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax._lp_loop import solve_pair_lp
from icjax.examples import integrator_chain, random_plant, weights
from lp_reference import BAND, agrees, pair_lp_margin

P = icjax.paper_problem()


def plant(n):
    """The paper's example for n = 2; a random plant of tests/systems.py otherwise."""
    if n == 2:
        return P, {}
    q = random_plant(n, 1, n)
    hi, lo = weights(q)
    return q, dict(high=hi, low=lo)


def samples(domain, count, rng):
    """States inside, on the boundary (a facet) and outside the domain; references inside and
    on its boundary."""
    F, g = np.asarray(domain.F), np.asarray(domain.g)
    n = F.shape[1]
    d = rng.standard_normal((count, n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    Fd = d @ F.T
    radius = np.min(np.where(Fd > 0, g / np.where(Fd > 0, Fd, 1.0), np.inf), axis=1)  # to the boundary along d
    scale = rng.choice([0.3, 0.7, 1.0, 1.0, 1.3, 2.0], count)  # 1.0: exactly on a facet
    x = d * (radius * scale)[:, None]
    e = rng.standard_normal((count, n))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    Fe = e @ F.T
    r_rad = np.min(np.where(Fe > 0, g / np.where(Fe > 0, Fe, 1.0), np.inf), axis=1)
    r = e * (r_rad * rng.choice([0.0, 0.5, 0.9, 1.0], count))[:, None]  # 1.0: r on the boundary
    return x, r, scale


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 3, 5, 8])  # the paper, the closed loops' n = 3 and 8, and n = 5
def test_active_set_equals_highs(n):
    problem, kw = plant(n)
    ctrl = icjax.design_ic(problem, solver="active_set", **kw)
    assert ctrl.structure.sets[0].vertex_rows.shape[0] == 0  # no vertex enumeration of Omega_v
    rng = np.random.default_rng(n)
    x, r, scale = samples(ctrl.domain, 300, rng)
    dec = jax.jit(jax.vmap(lambda x, r: icjax.interpolate(ctrl, x, r)))(jnp.asarray(x), jnp.asarray(r))
    dec = jax.tree.map(np.asarray, dec)  # read per sample below: NumPy, not a JAX dispatch per index
    outer, inner = ctrl.sets
    counts = {"feasible": 0, "infeasible": 0, "boundary": 0, "undecided": 0}
    for i in range(len(x)):
        ref = solve_pair_lp(outer, inner, x[i], np.zeros(n), r[i])
        feasible = bool(dec.feasible[i])
        assert agrees(feasible, ref, outer, inner, x[i], np.zeros(n), r[i]), (i, scale[i], feasible)
        counts["undecided"] += feasible != (ref is not None)  # on the boundary to rounding
        counts["infeasible"] += not feasible and ref is None
        if not feasible:
            continue
        # a feasible answer, even one HiGHS rounds the other way, must come with a valid decomposition
        counts["feasible"] += ref is not None
        counts["boundary"] += ref is not None and scale[i] == 1.0
        c = float(dec.c[i])
        if ref is not None:
            assert abs(c - ref[0]) <= 1e-9, (i, c, ref[0])
        # the decomposition: x = c outer + (1 - c) inner, outer in Omega_v, inner - r in Omega_o
        recon = c * np.asarray(dec.outer[i]) + (1 - c) * np.asarray(dec.inner[i])
        np.testing.assert_allclose(recon, x[i], atol=1e-9)
        if c > 1e-9:
            assert outer.violation(np.asarray(dec.outer[i])) <= 1e-9
        if c < 1 - 1e-9:
            assert inner.violation(np.asarray(dec.inner[i]) - r[i]) <= 1e-9
    assert counts["feasible"] > 50 and counts["infeasible"] > 25 and counts["boundary"] > 10, counts
    assert counts["undecided"] <= 0.05 * len(x), counts  # disagreements are rare (rounding), not a rule


def test_feasibility_margin_separates_inside_boundary_and_outside():
    """The margin that may excuse a disagreement (tests/lp_reference.py) is inside the band only
    for a start on the domain's boundary: at 0.7 and 1.3 times the distance to it, it decides."""
    ctrl = icjax.design_ic(P, solver="active_set")
    outer, inner = ctrl.sets
    x, r, _ = samples(ctrl.domain, 40, np.random.default_rng(0))
    F, g = np.asarray(ctrl.domain.F), np.asarray(ctrl.domain.g)
    for xi in x[:10]:
        on = xi / np.max(F @ xi / g)  # exactly on a facet, up to rounding
        t = [pair_lp_margin(outer, inner, s * on, np.zeros(2), np.zeros(2)) for s in (0.7, 1.0, 1.3)]
        assert t[0] < -BAND and abs(t[1]) <= BAND and t[2] > BAND, t


@pytest.mark.slow
def test_both_lps_of_eic_equal_highs():
    """eIC's two LPs, (Omega_v, Omega_s + r) and (Omega_s + r, Omega_o + r), each solved by the active
    set from a cold start: c to 1e-9 and feasibility equal to HiGHS on states inside, on and outside."""
    from icjax._controllers import _solve
    from icjax._online import cast

    ctrl = cast(icjax.design_eic(P, solver="active_set"), jnp.float64)
    rng = np.random.default_rng(7)
    x, r, _ = samples(ctrl.domain, 200, rng)
    cold = ctrl.initial_memory()
    for i, (po, io) in enumerate([(lambda r: 0 * r, lambda r: r), (lambda r: r, lambda r: r)]):
        sol = jax.jit(jax.vmap(lambda x, r, i=i: _solve(ctrl, i, x, r, cold[i])))(jnp.asarray(x), jnp.asarray(r))
        sol = jax.tree.map(np.asarray, sol)
        outer, inner = ctrl.sets[i], ctrl.sets[i + 1]
        feasible = 0
        for k in range(len(x)):
            ref = solve_pair_lp(outer, inner, x[k], po(r[k]), io(r[k]))
            assert agrees(bool(sol.feasible[k]), ref, outer, inner, x[k], po(r[k]), io(r[k])), (i, k)
            if ref is not None and bool(sol.feasible[k]):
                feasible += 1
                assert abs(float(sol.c[k]) - ref[0]) <= 1e-9, (i, k, float(sol.c[k]), ref[0])
        assert 25 < feasible < len(x), (i, feasible)  # both outcomes exercised


@pytest.mark.slow
@pytest.mark.parametrize("n", [3, 8])
def test_closed_loop_equals_the_highs_loop(n):
    """J to 1e-8 against icjax.LPController (HiGHS every step) on random plants, warm starts on."""
    problem, kw = plant(n)
    ctrl = icjax.design_ic(problem, solver="active_set", **kw)
    family = icjax.references.paper_family(
        ctrl.domain, N=40, starts="inside", direction=np.ones(n) / np.sqrt(n), amplitude=(0.5, 2.0), level=(-1.0, 1.0)
    )
    x0, refs = jax.jit(jax.vmap(family))(jax.random.split(jax.random.key(n), 6))
    tr = icjax.simulate_batch(ctrl, x0, refs)
    assert float(jnp.mean(tr.pivots)) < 2.0 and not np.any(tr.max_pivots)  # warm starts: few pivots
    lp = icjax.LPController(ctrl)
    for i in range(6):
        ref = icjax.simulate(lp, np.asarray(x0[i]), np.asarray(refs[i]))
        J = float(icjax.tracking_cost(tr.x[i], tr.u[i], refs[i], problem.Q, problem.R))
        J_ref = float(icjax.tracking_cost(ref.x, ref.u, refs[i], problem.Q, problem.R))
        assert abs(J - J_ref) <= 1e-8 * J_ref, (i, J, J_ref)
        np.testing.assert_array_equal(np.asarray(tr.infeasible[i]), ref.infeasible)


@pytest.mark.parametrize(
    "design,safe",
    [(icjax.design_ic, False), (icjax.design_ic, True), (icjax.design_eic, True)],
    ids=["ic-published", "ic-safe", "eic-safe"],
)
@pytest.mark.slow
def test_active_set_and_closed_form_give_the_same_closed_loop(design, safe):
    x0s = np.array([[0.0, 0.0], [6.0, -2.0], [-9.5, 4.5]])  # the last one outside Omega_v
    refs = np.stack([icjax.references.sine(150), icjax.references.step(150), icjax.references.triangle(150)])
    a = icjax.simulate_batch(design(P, safe=safe, solver="closed_form"), x0s, refs)
    b = icjax.simulate_batch(design(P, safe=safe, solver="active_set"), x0s, refs)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), atol=1e-10)
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    assert np.any(np.asarray(b.infeasible) | np.asarray(b.empty))  # the outside start was exercised


@pytest.mark.slow
def test_three_d_closed_form_and_active_set_agree():
    """On every state a 3-D closed loop visits, both exact solvers find the same optimal c and a
    valid decomposition. The optimal (outer, inner) need not be unique (a face of the LP's
    optimum, e.g. from a start on a corner of X), so the two closed loops may differ there; the
    optimum value c may not."""
    problem, kw = plant(3)
    cf, aset = icjax.design_ic(problem, solver="closed_form", **kw), icjax.design_ic(problem, solver="active_set", **kw)
    family = icjax.references.paper_family(
        cf.domain, N=40, direction=np.ones(3) / np.sqrt(3), amplitude=(0.5, 2.0), level=(-1, 1)
    )
    x0, refs = jax.jit(jax.vmap(family))(jax.random.split(jax.random.key(0), 64))
    tr = icjax.simulate_batch(cf, x0, refs)
    steps = tr.x.shape[1] - 1
    x, r = tr.x[:, :-1].reshape(-1, 3), refs[:, :steps].reshape(-1, 3)
    both = jax.jit(jax.vmap(lambda x, r: (icjax.interpolate(cf, x, r), icjax.interpolate(aset, x, r))))
    a, b = both(x, r)
    np.testing.assert_array_equal(np.asarray(a.feasible), np.asarray(b.feasible))
    ok = np.asarray(a.feasible)
    np.testing.assert_allclose(np.asarray(b.c)[ok], np.asarray(a.c)[ok], atol=1e-9)
    recon = np.asarray(b.c)[:, None] * np.asarray(b.outer) + (1 - np.asarray(b.c))[:, None] * np.asarray(b.inner)
    np.testing.assert_allclose(recon[ok], np.asarray(x)[ok], atol=1e-9)
    outer, inner = aset.sets
    assert np.max(outer.violation(np.asarray(b.outer)[ok])) <= 1e-9
    assert np.max(inner.violation((np.asarray(b.inner) - np.asarray(r))[ok])) <= 1e-9
    assert ok.sum() > 1000


@pytest.mark.slow
def test_gradient_through_the_active_set_loop():
    """d J / d log(Rv) through redesign and the active-set closed loop equals a central difference."""
    ctrl = icjax.design_ic(P, solver="active_set")
    r = jnp.asarray(icjax.references.sine(150))
    Qv = jnp.asarray(icjax.PAPER_WEIGHTS["low"][0])

    def J(log_rv):
        c = icjax.redesign(ctrl, low=(Qv, jnp.exp(log_rv) * jnp.eye(1)))
        tr = icjax.simulate(c, jnp.array([0.5, -0.2]), r)
        return icjax.tracking_cost(tr.x, tr.u, r, P.Q, P.R)

    x0, h = jnp.log(10.0), 1e-5
    g = float(jax.jit(jax.grad(J))(x0))
    fd = float((jax.jit(J)(x0 + h) - jax.jit(J)(x0 - h)) / (2 * h))
    assert np.isfinite(g) and g == pytest.approx(fd, rel=1e-5)
    # and with respect to the reference, through the LP solution (the other path of the gradient)
    amp = lambda a: icjax.tracking_cost(*(lambda tr: (tr.x, tr.u))(icjax.simulate(ctrl, jnp.zeros(2), a * r)), a * r, P.Q, P.R)  # noqa: E731
    ga = float(jax.jit(jax.grad(amp))(0.8))
    fa = float((jax.jit(amp)(0.8 + 1e-6) - jax.jit(amp)(0.8 - 1e-6)) / 2e-6)
    assert ga == pytest.approx(fa, rel=1e-5)


@pytest.mark.slow
def test_pivot_limit_is_flagged_and_falls_back():
    ctrl = icjax.design_ic(P, solver="active_set")
    tight = dataclasses.replace(ctrl, pairs=(dataclasses.replace(ctrl.pairs[0], max_pivots=1),))
    tr = icjax.simulate(tight, np.array([6.0, -2.0]), icjax.references.sine(150))
    assert np.any(tr.max_pivots) and np.all(np.isfinite(np.asarray(tr.x)))
    assert not np.any(np.asarray(tr.max_pivots) & np.asarray(tr.infeasible))  # a separate bit
    np.testing.assert_array_equal(np.asarray(tr.c)[np.asarray(tr.max_pivots)], 1.0)  # the low-gain fallback


@pytest.mark.slow
def test_auto_picks_by_dimension_and_designs_an_order_8_chain_quickly():
    assert type(icjax.design_ic(P).pair).__name__ == "InterpolationPair"  # n = 2: closed form
    chain = integrator_chain(8)
    ctrl = icjax.design_ic(chain, low=(np.eye(8), 10.0 * np.eye(1)))  # n = 8: active set, shrink
    assert type(ctrl.pair).__name__ == "ActiveSetPair" and float(ctrl.scales[1]) < 1.0
    tr = icjax.simulate(ctrl, np.zeros(8), np.outer(np.sin(np.linspace(0, 6, 61)), np.eye(8)[0]))
    assert np.all(np.isfinite(np.asarray(tr.x))) and not np.any(tr.max_pivots)


@pytest.mark.slow
def test_auto_keeps_the_closed_form_only_while_it_is_cheap():
    """``"auto"`` at n = 4: the 4-chain's closed form pads every step to its largest facet's cells
    (above the flop budget), so the active set is chosen; the triple integrator keeps the closed form (n <= 3 always does)."""
    from icjax._design import AUTO_MAX_FLOPS
    from icjax.pairs.closed_form import step_flops

    low3, low4 = (np.eye(3), 10.0 * np.eye(1)), (np.eye(4), 10.0 * np.eye(1))
    cf4 = icjax.design_ic(integrator_chain(4), low=low4, solver="closed_form")
    assert step_flops(cf4.structure.pairs[0]) > AUTO_MAX_FLOPS
    assert type(icjax.design_ic(integrator_chain(4), low=low4).pair).__name__ == "ActiveSetPair"
    cf3 = icjax.design_ic(integrator_chain(3), low=low3)
    assert type(cf3.pair).__name__ == "InterpolationPair" and step_flops(cf3.structure.pairs[0]) <= AUTO_MAX_FLOPS


def test_closed_form_failure_is_a_clear_error():
    """Qhull failing (here on flat sets, as it does on the ill-conditioned vertex sets of large
    plants) surfaces as ClosedFormError, a ValueError that says what failed, not a QhullError."""
    from icjax.pairs.closed_form import discover_pair

    rng = np.random.default_rng(0)
    flat = np.hstack([rng.standard_normal((12, 2)), np.zeros((12, 1))])  # in the plane x3 = 0
    with pytest.raises(icjax.ClosedFormError, match="Qhull"):
        discover_pair(flat, 0.5 * flat)
    assert issubclass(icjax.ClosedFormError, ValueError)
