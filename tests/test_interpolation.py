"""The closed-form coefficient against SciPy's HiGHS on random (x, r), in 2-D, 3-D and 4-D."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax._linalg import cast
from icjax._lp_loop import solve_pair_lp
from icjax.examples import random_plant, states_and_references, weights
from icjax.pairs.closed_form import solve_pair as _solve_pair
from lp_reference import agrees


@pytest.fixture(scope="module")
def paper_ic():
    return icjax.design_ic(icjax.paper_problem())


@pytest.fixture(scope="module", params=[(3, 1, 1), (4, 1, 3), (3, 2, 1)], ids=["3d", "4d", "3d-2in"])
def other_ic(request):
    n, m, seed = request.param
    p = random_plant(n, m, seed)
    hi, lo = weights(p)
    return icjax.design_ic(p, high=hi, low=lo, solver="closed_form")  # the closed form itself, at n = 3 and 4


def solve_pair(pair, x, outer_offset, inner_offset):
    """The online solve on the pair's arrays cast to the dtype of ``x`` (as simulate does)."""
    return _solve_pair(cast(pair, x.dtype), x, outer_offset, inner_offset)


def random_states(ctrl, count, seed):
    """States around and beyond Omega_v (some infeasible), references inside Omega_v."""
    return states_and_references(ctrl.omega_low.vertices(), count, seed)


def check_against_highs(x, r, outer, inner, outer_off, inner_off, decompose):
    dec = decompose(jnp.asarray(x), jnp.asarray(r))
    n_feasible = n_infeasible = 0
    for i in range(len(x)):
        ref = solve_pair_lp(outer, inner, x[i], outer_off(r[i]), inner_off(r[i]))
        c, z, feasible = float(dec.c[i]), np.asarray(dec.z[i]), bool(dec.feasible[i])
        assert agrees(feasible, ref, outer, inner, x[i], outer_off(r[i]), inner_off(r[i])), f"feasibility disagrees at sample {i}"
        if ref is None or not feasible:
            n_infeasible += ref is None
            assert np.all(np.isfinite(z)) and np.isfinite(c)
            continue
        n_feasible += 1
        assert abs(c - ref[0]) <= 1e-9, (i, c, ref[0])
        # decomposition x = z + (x - z), z = c x_out, x_out in outer + p, x - z = (1-c) x_in
        if c > 1e-6:
            assert outer.violation(z / c - outer_off(r[i])) <= 1e-9
        if c < 1 - 1e-6:
            assert inner.violation((x[i] - z) / (1 - c) - inner_off(r[i])) <= 1e-9
    return n_feasible, n_infeasible


@pytest.mark.slow
def test_paper_example_exact_on_4k_samples(paper_ic):
    x, r = random_states(paper_ic, 4000, 0)
    f = jax.jit(jax.vmap(lambda x, r: solve_pair(paper_ic.pair, x, jnp.zeros(2), r)))
    feas, infeas = check_against_highs(x, r, paper_ic.omega_low, paper_ic.omega_high, lambda r: 0 * r, lambda r: r, f)
    assert feas > 400 and infeas > 400  # both cases really exercised


@pytest.mark.slow
def test_other_dimensions_exact(other_ic):
    n = other_ic.A.shape[0]
    x, r = random_states(other_ic, 2000, 1)
    f = jax.jit(jax.vmap(lambda x, r: solve_pair(other_ic.pair, x, jnp.zeros(n), r)))
    feas, infeas = check_against_highs(x, r, other_ic.omega_low, other_ic.omega_high, lambda r: 0 * r, lambda r: r, f)
    assert feas > 300 and infeas > 300


@pytest.mark.slow
def test_eic_pairs_exact():
    eic = icjax.design_eic(icjax.paper_problem())
    x, r = random_states(eic, 1000, 2)
    f_vs = jax.jit(jax.vmap(lambda x, r: solve_pair(eic.pair_low_mid, x, jnp.zeros(2), r)))
    check_against_highs(x, r, eic.omega_low, eic.omega_mid, lambda r: 0 * r, lambda r: r, f_vs)
    f_so = jax.jit(jax.vmap(lambda x, r: solve_pair(eic.pair_mid_high, x, r, r)))
    check_against_highs(x, r, eic.omega_mid, eic.omega_high, lambda r: r, lambda r: r, f_so)


def test_interpolate_decomposition(paper_ic):
    x, r = random_states(paper_ic, 500, 3)
    dec = jax.vmap(lambda x, r: icjax.interpolate(paper_ic, x, r))(jnp.asarray(x), jnp.asarray(r))
    c = np.asarray(dec.c)[:, None]
    feasible = np.asarray(dec.feasible)
    assert feasible.any() and not feasible.all() and np.all(np.asarray(dec.pair) == 0)
    recon = c * np.asarray(dec.outer) + (1 - c) * np.asarray(dec.inner)
    np.testing.assert_allclose(recon[feasible], x[feasible], atol=1e-9)
    assert np.all(paper_ic.omega_low.violation(np.asarray(dec.outer)[feasible]) <= 1e-9)
    assert np.all(paper_ic.omega_high.violation(np.asarray(dec.inner)[feasible] - r[feasible]) <= 1e-9)
    # infeasible: the low-gain fallback, finite values
    assert np.all(np.asarray(dec.c)[~feasible] == 1.0)
    np.testing.assert_allclose(np.asarray(dec.outer)[~feasible], x[~feasible])


@pytest.mark.slow
def test_eic_decomposition_picks_the_deciding_pair():
    """eIC: x - r in Omega_s decides the s-o pair (both parts shifted), else the v-s pair."""
    eic = icjax.design_eic(icjax.paper_problem())
    x, r = random_states(eic, 500, 4)
    dec = jax.vmap(lambda x, r: icjax.interpolate(eic, x, r))(jnp.asarray(x), jnp.asarray(r))
    in_mid = np.asarray(eic.omega_mid.contains(x - r))
    np.testing.assert_array_equal(np.asarray(dec.pair) == 1, in_mid)
    assert in_mid.any() and (~in_mid).any()
    ok = np.asarray(dec.feasible)
    c = np.asarray(dec.c)[:, None]
    np.testing.assert_allclose((c * np.asarray(dec.outer) + (1 - c) * np.asarray(dec.inner))[ok], x[ok], atol=1e-9)
    mid = in_mid & ok
    assert np.all(eic.omega_mid.violation(np.asarray(dec.outer)[mid] - r[mid]) <= 1e-9)
    assert np.all(eic.omega_high.violation(np.asarray(dec.inner)[mid] - r[mid]) <= 1e-9)


def test_high_gain_region_gives_zero(paper_ic):
    r = np.array([3.0, 0.0])
    x = r + 0.5 * paper_ic.omega_high.vertices()[0]
    dec = icjax.interpolate(paper_ic, jnp.asarray(x), jnp.asarray(r))
    assert float(dec.c) == 0.0 and bool(dec.feasible)


def test_coefficient_gradient_matches_finite_differences(paper_ic):
    r = jnp.array([2.0, 0.0])
    x0 = jnp.array([-7.0, 2.5])
    c_of = lambda x: icjax.interpolate(paper_ic, x, r).c
    assert 0 < float(c_of(x0)) < 1
    g = jax.grad(c_of)(x0)
    h = 1e-6
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        fd = (c_of(x0 + e) - c_of(x0 - e)) / (2 * h)
        assert abs(g[i] - fd) <= 1e-6 * max(1.0, abs(fd))


@pytest.mark.slow
def test_discovery_on_the_rate_models_lateral_sets(monkeypatch):
    """The vertices of the rate model's robust IC sets on the lateral axis (Omega_v 652, Omega_o
    164; ``tests/data/rate_lateral_pair.npz``, as `discover_pair` received them from
    ``icjax.quadrotor.designs(kinds=("ic",), solver="closed_form")``): on one facet of the sum the
    in-face differences from each face's first vertex are nearly parallel, and discovery failed
    there. It builds now; the tables hold each facet's own cells; c is HiGHS's."""
    from scipy.spatial import ConvexHull

    import icjax.pairs.closed_form as cf
    from icjax import Polytope

    with np.load(Path(__file__).parent / "data" / "rate_lateral_pair.npz") as z:
        Vp, Vo = z["Vp"], z["Vo"]
    ps = cf.discover_pair(Vp, Vo)
    count = np.asarray(ps.cell_count)
    assert ps.sizes() == {"facets": 6704, "cells": int(count.sum()), "window": int(count.max())}
    assert int(count.max()) > 100 and np.mean(count == 1) > 0.8  # a few many-cell facets: padding would be 100x
    with monkeypatch.context() as m:  # the first rule alone fails (the second is what makes it build)
        m.setattr(cf, "_orthogonal_edges", lambda *a: [])
        with pytest.raises(cf.ClosedFormError, match="no well-conditioned edges span facet"):
            cf.discover_pair(Vp, Vo)

    pair = cf.assemble_pair(ps, jnp.asarray(Vp), jnp.asarray(Vo))
    outer, inner = (Polytope.from_arrays(h.equations[:, :-1], -h.equations[:, -1]) for h in (ConvexHull(Vp), ConvexHull(Vo)))
    x, r = states_and_references(Vp, 300, 5)
    f = jax.jit(jax.vmap(lambda x, r: solve_pair(pair, x, jnp.zeros(3), r)))
    feas, infeas = check_against_highs(x, r, outer, inner, lambda r: 0 * r, lambda r: r, f)
    assert feas > 50 and infeas > 50
