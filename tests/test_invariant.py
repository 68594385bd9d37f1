"""Maximal positively invariant sets (Algorithm 1): constraints, invariance, minimality, maximality."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

import icjax
from icjax._lqr import design_gain
from icjax._sets import assemble_set, set_structure
from icjax.examples import random_plant, weights


def _cases():
    p = icjax.paper_problem()
    yield "paper-high", p, icjax.PAPER_WEIGHTS["high"]
    yield "paper-low", p, icjax.PAPER_WEIGHTS["low"]
    for n, seed in ((3, 1), (4, 3)):
        q = random_plant(n, 1, seed)
        hi, lo = weights(q)
        yield f"{n}d-high", q, hi
        yield f"{n}d-low", q, lo


CASES = list(_cases())


@pytest.fixture(scope="module", params=CASES, ids=[c[0] for c in CASES])
def designed(request):
    _, p, (Q, R) = request.param
    K = design_gain(p.A, p.B, Q, R)
    return p, K, icjax.max_invariant_set(p.A, p.B, K, p.X, p.U)


def test_constraints_hold_at_vertices(designed):
    p, K, S = designed
    V = S.vertices()
    assert np.all(p.X.violation(V) <= 1e-9)
    assert np.all(p.U.violation(V @ K.T) <= 1e-9)


def test_vertices_map_into_the_set(designed):
    p, K, S = designed
    Ac = p.A + p.B @ K
    assert np.all(S.violation(S.vertices() @ Ac.T) <= 1e-9)


def test_no_redundant_row(designed):
    _, _, S = designed
    F, g = np.asarray(S.F), np.asarray(S.g)
    for i in range(len(g)):
        others = np.delete(np.arange(len(g)), i)
        res = linprog(-F[i], A_ub=F[others], b_ub=g[others], bounds=[(None, None)] * F.shape[1], method="highs")
        # Without row i the set grows beyond row i (or becomes unbounded): row i is needed.
        assert res.status == 3 or -res.fun > g[i] + 1e-7


def test_maximality(designed):
    """A point just outside any facet leaves X x KU within finitely many steps of A+BK."""
    p, K, S = designed
    Ac = p.A + p.B @ K
    V = S.vertices()
    F, g = np.asarray(S.F), np.asarray(S.g)
    for j in range(len(g)):
        face = V[np.abs(V @ F[j] - g[j]) <= 1e-7]
        x = face.mean(axis=0) + 1e-4 * F[j]  # just outside facet j, inside every other facet
        left = False
        for _ in range(S.iterations + 5):
            if p.X.violation(x) > 0 or p.U.violation(K @ x) > 0:
                left = True
                break
            x = Ac @ x
        assert left, f"facet {j}: a point outside stayed admissible, the set is not maximal"


def test_structure_reassembles_the_facets(designed):
    """Assembly from the recorded (base row, power) structure, powers by repeated squaring."""
    p, K, S = designed
    st, _ = set_structure(S, vertices=False)
    P = assemble_set(st, p.A, p.B, jnp.asarray(K), p.X, p.U)
    np.testing.assert_allclose(np.asarray(P.F), S.F, atol=1e-12)
    np.testing.assert_allclose(np.asarray(P.g), S.g, atol=1e-12)


def test_paper_facet_counts():
    p = icjax.paper_problem()
    counts = {}
    for name, (Q, R) in icjax.PAPER_WEIGHTS.items():
        K = design_gain(p.A, p.B, Q, R)
        counts[name] = icjax.max_invariant_set(p.A, p.B, K, p.X, p.U).n_facets
    # DESIGN facts, checked independently of this implementation: Omega_v 22, Omega_o 6.
    assert counts["high"] == 6 and counts["low"] == 22


@pytest.mark.slow
def test_facets_are_differentiable_in_K():
    p = icjax.paper_problem()
    K = design_gain(p.A, p.B, p.Q, p.R)
    S = icjax.max_invariant_set(p.A, p.B, K, p.X, p.U)
    st, _ = set_structure(S, vertices=False)
    w = np.random.default_rng(0).standard_normal(S.F.shape)
    f = lambda K_: jnp.sum(w * assemble_set(st, p.A, p.B, K_, p.X, p.U).F)
    g = jax.grad(f)(jnp.asarray(K))
    h = 1e-6
    for j in range(2):
        E = np.zeros_like(K)
        E[0, j] = h
        fd = (f(K + E) - f(K - E)) / (2 * h)
        assert abs(g[0, j] - fd) <= 1e-6 * max(1.0, abs(fd))


def test_unstable_gain_is_rejected():
    p = icjax.paper_problem()
    with pytest.raises(ValueError, match="not Schur stable"):
        icjax.max_invariant_set(p.A, p.B, np.zeros((1, 2)), p.X, p.U)


def test_non_convergence_is_reported():
    p = icjax.paper_problem()
    K = design_gain(p.A, p.B, *icjax.PAPER_WEIGHTS["low"])
    with pytest.raises(ValueError, match="did not converge within max_iter=2"):
        icjax.max_invariant_set(p.A, p.B, K, p.X, p.U, max_iter=2)
