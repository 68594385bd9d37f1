"""The facet walk (``solver="facet_walk"``) against HiGHS and against the closed form's full scan:
the same c and decomposition, a certificate on every sample, the capped fallback, grad, loops."""

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax._linalg import cast
from icjax._qemu import jax_law
from icjax.examples import random_plant, states_and_references, weights
from icjax.pairs.closed_form import assemble_pair, solve_pair
from icjax.pairs.facet_walk import discover_walk, walk_pair
from test_export_c import CC, build, random_states
from test_interpolation import check_against_highs


class Walked(NamedTuple):
    c: jax.Array
    z: jax.Array
    feasible: jax.Array
    certified: jax.Array
    fell_back: jax.Array
    moves: jax.Array


def walker(ctrl, i: int = 0):
    """Pair ``i`` of ``ctrl`` (a facet-walk design) solved by the walk at ``(x, r)``, cold."""
    pair = cast(ctrl.pairs[i], jnp.float64)
    outer, inner = ctrl.sets[i], ctrl.sets[i + 1]

    def solve(x, r):
        po = jnp.zeros_like(x) if i == 0 else r
        c, z, feasible, certified, fell_back, _, moves, _ = walk_pair(pair, outer, po, inner, r, x, -jnp.ones((), jnp.int32))
        return Walked(c, z, feasible, certified, fell_back, moves)

    return jax.jit(jax.vmap(solve))


@pytest.fixture(
    scope="module", params=[pytest.param("paper", marks=pytest.mark.slow), pytest.param("3d", marks=pytest.mark.slow)]
)
def designs(request):
    if request.param == "paper":
        p, kw = icjax.paper_problem(), {}
    else:
        p = random_plant(3, 1, 1)
        hi, lo = weights(p)
        kw = dict(high=hi, low=lo)
    return icjax.design_ic(p, solver="closed_form", **kw), icjax.design_ic(p, solver="facet_walk", **kw)


def test_walk_is_exact_against_highs_and_equals_the_scan(designs):
    """c within 1e-9 of HiGHS with a valid decomposition (feasible or not), certified wherever
    feasible (no fallback), and bit for bit the closed form's full scan."""
    cf, fw = designs
    n = cf.A.shape[0]
    x, r = states_and_references(cf.omega_low.vertices(), 1500, seed=11)
    walked = walker(fw)
    feas, infeas = check_against_highs(x, r, fw.omega_low, fw.omega_high, lambda r: 0 * r, lambda r: r, walked)
    assert feas > 300 and infeas > 100
    w = walked(jnp.asarray(x), jnp.asarray(r))
    scan = jax.jit(jax.vmap(lambda x, r: solve_pair(cast(cf.pairs[0], jnp.float64), x, jnp.zeros(n), r)))(
        jnp.asarray(x), jnp.asarray(r)
    )
    feasible = np.asarray(scan.feasible)
    np.testing.assert_array_equal(np.asarray(w.feasible), feasible)
    assert np.all(np.asarray(w.certified)[feasible])  # the fallback is never taken on these
    np.testing.assert_array_equal(np.asarray(w.c)[feasible], np.asarray(scan.c)[feasible])
    np.testing.assert_array_equal(np.asarray(w.z)[feasible], np.asarray(scan.z)[feasible])
    assert int(np.max(w.moves)) > 0  # the walk really moves (it does not start at the optimum)


def test_the_cap_falls_back_to_the_outer_law_and_is_flagged():
    """With no moves allowed the walk certifies only where its start is optimal (exact there);
    elsewhere it falls back to c = 1, z = x (the outer law: feasible where x is in Omega_v),
    flagged; outside Omega_v it is infeasible, not flagged. In the closed loop the capped steps
    are flagged MAX_PIVOTS and the safe IC still keeps X and U, where the uncapped walk
    reproduces the closed form's loop."""
    p = icjax.paper_problem()
    fw = icjax.design_ic(p, solver="facet_walk", safe=True)
    capped = dataclasses.replace(fw, pairs=tuple(dataclasses.replace(q, max_steps=0) for q in fw.pairs))
    x, r = states_and_references(fw.omega_low.vertices(), 1500, seed=12)
    full, cut = walker(fw)(jnp.asarray(x), jnp.asarray(r)), walker(capped)(jnp.asarray(x), jnp.asarray(r))
    fell = ~np.asarray(cut.certified)
    in_outer = np.asarray(fw.omega_low.contains(jnp.asarray(x)))
    assert np.sum(fell & in_outer) > 50  # the fallback is exercised where it is feasible
    np.testing.assert_array_equal(np.asarray(cut.fell_back), fell & in_outer)
    np.testing.assert_array_equal(np.asarray(cut.c)[fell], 1.0)
    np.testing.assert_array_equal(np.asarray(cut.z)[fell], x[fell])
    np.testing.assert_array_equal(np.asarray(cut.feasible), np.asarray(full.feasible) | (fell & in_outer))
    np.testing.assert_array_equal(np.asarray(cut.feasible)[fell], in_outer[fell])
    moved = np.asarray(full.moves) > 0
    ok = ~fell & ~moved & (np.asarray(full.c) > 1e-9)  # certified at the start, c > 0: no move needed
    assert ok.sum() > 50 and np.all(fell[moved & np.asarray(full.feasible) & (np.asarray(full.c) > 1e-9)])
    np.testing.assert_array_equal(np.asarray(cut.c)[ok], np.asarray(full.c)[ok])  # certified: exact anyway

    cf = icjax.design_ic(p, solver="closed_form", safe=True)
    ref = icjax.references.sine(150)
    x0 = jnp.array([-6.0, 0.5])
    t_cf, t_fw, t_cut = (icjax.simulate(c, x0, ref) for c in (cf, fw, capped))
    np.testing.assert_array_equal(np.asarray(t_fw.x), np.asarray(t_cf.x))
    assert not np.any(np.asarray(t_fw.max_pivots))
    assert np.any(np.asarray(t_cut.max_pivots))  # the cap is taken, and flagged
    X, U = p.X, p.U
    assert float(np.max(np.asarray(t_cut.x) @ np.asarray(X.F).T - np.asarray(X.g))) <= 1e-9
    assert float(np.max(np.asarray(t_cut.u) @ np.asarray(U.F).T - np.asarray(U.g))) <= 1e-9


@pytest.mark.slow
def test_status_bits_equal_the_closed_forms():
    """Steps the scan calls infeasible (the unsafe IC leaves its domain on the paper's sine) are
    INFEASIBLE for the walk too, not MAX_PIVOTS, for IC and for eIC (whose inner pair has no
    certificate wherever x - r is outside Omega_s); the trajectories are the same."""
    p = icjax.paper_problem()
    ref = icjax.references.sine(150)
    for make in (icjax.design_ic, icjax.design_eic):
        for safe in (False, True):
            a = icjax.simulate(make(p, safe=safe), jnp.zeros(2), ref)
            b = icjax.simulate(make(p, safe=safe, solver="facet_walk"), jnp.zeros(2), ref)
            np.testing.assert_array_equal(np.asarray(b.x), np.asarray(a.x))
            np.testing.assert_array_equal(np.asarray(b.status), np.asarray(a.status), err_msg=f"{make.__name__} safe={safe}")
            if make is icjax.design_ic and not safe:
                assert np.any(np.asarray(a.infeasible))  # the case that tells INFEASIBLE from MAX_PIVOTS


@pytest.mark.slow
def test_gradient_equals_the_closed_forms():
    """d c / d x through the walk (c recomputed from the final facet) equals the scan's."""
    p = icjax.paper_problem()
    cf, fw = icjax.design_ic(p, solver="closed_form"), icjax.design_ic(p, solver="facet_walk")
    x, r = states_and_references(cf.omega_low.vertices(), 400, seed=13)
    grad = lambda ctrl: jax.jit(jax.vmap(jax.grad(lambda x, r: icjax.interpolate(ctrl, x, r).c)))  # noqa: E731
    g_cf, g_fw = grad(cf)(jnp.asarray(x), jnp.asarray(r)), grad(fw)(jnp.asarray(x), jnp.asarray(r))
    c = np.asarray(jax.vmap(lambda x, r: icjax.interpolate(cf, x, r).c)(jnp.asarray(x), jnp.asarray(r)))
    inside = (c > 1e-6) & (c < 1 - 1e-6)
    assert inside.sum() > 100 and np.any(np.abs(np.asarray(g_cf))[inside] > 1e-3)
    np.testing.assert_allclose(np.asarray(g_fw)[inside], np.asarray(g_cf)[inside], rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_eic_walks_both_pairs():
    """eIC's two pairs by the walk: the interpolation equals the closed form's everywhere."""
    p = icjax.paper_problem()
    cf, fw = icjax.design_eic(p), icjax.design_eic(p, solver="facet_walk")
    x, r = states_and_references(cf.omega_low.vertices(), 1500, seed=14)
    dec = lambda ctrl: jax.jit(jax.vmap(lambda x, r: icjax.interpolate(ctrl, x, r)))  # noqa: E731
    a, b = dec(cf)(jnp.asarray(x), jnp.asarray(r)), dec(fw)(jnp.asarray(x), jnp.asarray(r))
    for field in ("pair", "c", "outer", "inner", "feasible"):
        np.testing.assert_array_equal(np.asarray(getattr(b, field)), np.asarray(getattr(a, field)), err_msg=field)


@pytest.mark.slow
def test_walk_on_the_rate_models_lateral_sets():
    """The rate model's lateral sets (6,704 facets, degree up to ~135): the walk is certified on
    every feasible sample and equals the full scan, evaluating a small part of the facets."""
    with np.load(Path(__file__).parent / "data" / "rate_lateral_pair.npz") as z:
        Vp, Vo = z["Vp"], z["Vo"]
    ws = discover_walk(Vp, Vo)
    assert ws.sizes()["facets"] == 6704 and 84 <= len(np.unique(ws.start))
    from scipy.spatial import ConvexHull

    from icjax import Polytope

    outer, inner = (Polytope.from_arrays(h.equations[:, :-1], -h.equations[:, -1]) for h in (ConvexHull(Vp), ConvexHull(Vo)))
    walk = ws.assemble(outer, jnp.asarray(Vp), jnp.asarray(Vo))
    pair = assemble_pair(ws.closed, jnp.asarray(Vp), jnp.asarray(Vo))
    x, r = states_and_references(Vp, 2000, 6)
    last = -jnp.ones((), jnp.int32)
    w = jax.jit(jax.vmap(lambda x, r: walk_pair(walk, outer, jnp.zeros(3), inner, r, x, last)))(jnp.asarray(x), jnp.asarray(r))
    s = jax.jit(jax.vmap(lambda x, r: solve_pair(pair, x, jnp.zeros(3), r)))(jnp.asarray(x), jnp.asarray(r))
    feasible = np.asarray(s.feasible)
    assert feasible.sum() > 1000
    np.testing.assert_array_equal(np.asarray(w[2]), feasible)
    assert np.all(np.asarray(w[3])[feasible]) and not np.any(np.asarray(w[4]))
    np.testing.assert_array_equal(np.asarray(w[0])[feasible], np.asarray(s.c)[feasible])
    moves = np.asarray(w[6])
    degree = np.sum(np.asarray(ws.neighbours) >= 0, axis=1)
    assert moves.max() < 256 and moves.mean() < 30, (moves.mean(), moves.max())
    assert degree.mean() < 10


@pytest.mark.slow
def test_walk_designs_of_different_sets_stack(tmp_path):
    """Two walk designs of different sets (facets, degree, start set padded to the larger) run
    under vmap exactly as apart; the padded member of the stack exports to C (its padding facets
    left out) whose step equals the JAX step of the unpadded design."""
    p = icjax.paper_problem()
    a = icjax.design_ic(p, solver="facet_walk")
    b = icjax.design_ic(p, low=(np.diag([1.0, 0.5]), np.array([[20.0]])), solver="facet_walk")
    assert a.pairs[0].pair.n_facets == 28 and b.pairs[0].pair.n_facets == 18  # b's facets and graph are padded
    both = icjax.stack([a, b])
    ref = icjax.references.sine(150)
    tr = jax.vmap(lambda c, x0, r: icjax.simulate(c, x0, r))(both, jnp.zeros((2, 2)), jnp.stack([ref, ref]))
    for i, c in enumerate((a, b)):
        np.testing.assert_array_equal(np.asarray(tr.x[i]), np.asarray(icjax.simulate(c, jnp.zeros(2), ref).x))
    if CC is None:
        pytest.skip("no C compiler on this machine")
    padded = jax.tree.map(lambda leaf: leaf[1], both)
    call, _ = build(padded, tmp_path)
    x, refs = random_states(b, count=100)
    u_jax, _ = jax_law(b, x, refs, np.float64)
    u_c = np.array([call(x[i], refs[i].ravel())[0] for i in range(len(x))])
    np.testing.assert_allclose(u_c, u_jax, atol=1e-12)
