"""Polytope geometry against independent computations (HiGHS, explicit boxes)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax


def test_box_and_contains():
    P = icjax.Polytope.box([-1.0, -2.0], [3.0, 4.0])
    assert P.F.shape == (4, 2)
    assert bool(P.contains(np.array([0.0, 0.0])))
    assert not bool(P.contains(np.array([3.1, 0.0])))
    batch = np.array([[0.0, 0.0], [5.0, 0.0], [-1.0, 4.0]])
    np.testing.assert_array_equal(np.asarray(P.contains(batch)), [True, False, True])


def test_vertices_of_box_and_simplex():
    P = icjax.Polytope.box([-1.0, -2.0, 0.0], [1.0, 2.0, 3.0])
    V = P.vertices()
    assert len(V) == 8
    expected = {(a, b, c) for a in (-1, 1) for b in (-2, 2) for c in (0, 3)}
    assert {tuple(np.round(v, 9)) for v in V} == expected
    S = icjax.Polytope.from_arrays(np.vstack([-np.eye(3), np.ones((1, 3))]), np.r_[0, 0, 0, 1.0])
    assert len(S.vertices()) == 4


def test_chebyshev_center():
    centre, radius = icjax.Polytope.box([0.0, 0.0], [4.0, 2.0]).chebyshev_center()
    assert radius == pytest.approx(1.0)
    assert centre[1] == pytest.approx(1.0)


def test_redundancy_removal():
    F = np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [2.0, 0]])
    g = np.array([1.0, 1, 1, 1, 5, 2])  # rows 4 (x+y<=5) and 5 (a copy of row 0) are redundant
    P = icjax.Polytope.from_arrays(F, g)
    red = P.redundant_rows()
    np.testing.assert_array_equal(red[1:5], [False, False, False, True])
    assert red[0] != red[5]  # of two copies of one half-plane exactly one is kept
    assert P.minimal().n_facets == 4


def test_support_function():
    P = icjax.Polytope.box([-1.0, -2.0], [1.0, 2.0])
    np.testing.assert_allclose(P.support(np.array([[1.0, 1.0], [1.0, -2.0]])), [3.0, 5.0])


def test_polytope_is_a_pytree():
    P = icjax.Polytope.box([-1.0], [1.0])
    f = jax.jit(lambda P, x: P.contains(x))
    assert bool(f(P, jnp.array([0.5])))
    doubled = jax.tree_util.tree_map(lambda a: 2 * a, P)
    np.testing.assert_allclose(doubled.g, 2 * P.g)


@pytest.mark.parametrize(
    "F,g,match",
    [
        (np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([1.0, 1.0]), "unbounded"),
        (np.array([[1.0, 0.0], [-1.0, 0.0], [0, 1], [0, -1]]), np.array([-1.0, -1.0, 1, 1]), "empty"),
        (np.array([[1.0, 0.0], [-1.0, 0.0], [0, 1], [0, -1]]), np.array([0.0, 0.0, 1, 1]), "empty interior"),
    ],
)
def test_validate_rejects_bad_polytopes(F, g, match):
    with pytest.raises(ValueError, match=match):
        icjax.Polytope.from_arrays(F, g).validate("X")


def test_bad_shapes():
    with pytest.raises(ValueError, match="g must have shape"):
        icjax.Polytope(np.eye(2), np.ones(3))
    with pytest.raises(ValueError, match="empty box"):
        icjax.Polytope.box([1.0], [0.0])


def test_tracking_problem_validation():
    p = icjax.paper_problem()
    with pytest.raises(ValueError, match="X lives in R"):
        icjax.TrackingProblem(p.A, p.B, icjax.Polytope.box([-1.0], [1.0]), p.U, p.Q, p.R)
    with pytest.raises(ValueError, match="R must be positive definite"):
        icjax.TrackingProblem(p.A, p.B, p.X, p.U, p.Q, np.zeros((1, 1)))
    with pytest.raises(ValueError, match="not stabilisable"):
        icjax.TrackingProblem(np.diag([2.0, 0.5]), np.array([[0.0], [1.0]]), p.X, p.U, p.Q, p.R)
    unbounded = icjax.Polytope.from_arrays([[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0])
    with pytest.raises(ValueError, match="X: is unbounded"):
        icjax.TrackingProblem(p.A, p.B, unbounded, p.U, p.Q, p.R)
    with pytest.raises(ValueError, match="horizon"):
        icjax.TrackingProblem(p.A, p.B, p.X, p.U, p.Q, p.R, horizon=0)


def test_references_shapes_and_values():
    r = icjax.references.sine(150)
    assert r.shape == (151, 2)
    np.testing.assert_allclose(r[:, 0], 10 * np.sin(9 * np.pi * np.arange(151) / 150))
    s = icjax.references.step(150)
    assert s[74, 0] == -5 and s[75, 0] == 5
    t = icjax.references.triangle(150)
    assert t[0, 0] == -10 and t[75, 0] == 10 and t[150, 0] == -10
    assert np.all(r[:, 1] == 0) and np.all(s[:, 1] == 0) and np.all(t[:, 1] == 0)


def test_support_lp_equals_one_linprog_per_lp():
    """The warm-started HiGHS model of the set algorithms against a cold SciPy ``linprog`` on the
    same rows after every change (rows added, relaxed, dropped), with the infeasible and
    unbounded outcomes reported as ``linprog`` reports them."""
    from scipy.optimize import linprog

    from icjax._support_lp import LP_TOLERANCES, SupportLP

    rng = np.random.default_rng(3)
    F = rng.normal(size=(60, 3))
    g = rng.uniform(0.5, 1.5, size=60)
    lp = SupportLP(F, g)

    def cold(c):
        Fl, gl = lp.rows
        return linprog(c, A_ub=Fl, b_ub=gl, bounds=(None, None), method="highs", options=LP_TOLERANCES)

    worst = 0.0
    for k, c in enumerate(rng.normal(size=(40, 3))):
        if k % 10 == 3:
            lp.add_rows(rng.normal(size=(2, 3)), [0.3, 0.4])
        if k % 10 == 6:
            lp.set_bound(k, g[k] + 1.0)
        if k % 10 == 8:
            lp.set_bound(k, np.inf)
        res, ref = lp.solve(c), cold(c)
        assert res.status == ref.status == 0
        worst = max(worst, abs(res.fun - ref.fun) / max(1.0, abs(ref.fun)))
        Fl, gl = lp.rows
        assert np.max(Fl @ res.x - gl) <= 1e-9  # a feasible point attaining the value
        assert abs(c @ res.x - res.fun) <= 1e-12
    assert worst <= 1e-9, worst
    lp.add_rows(np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]), [-1.0, -1.0])  # x_1 <= -1 and x_1 >= 1
    assert lp.solve(np.ones(3)).status == cold(np.ones(3)).status == 2
    free = SupportLP(np.array([[1.0, 0.0, 0.0]]), [1.0])
    assert free.solve(np.array([1.0, 0.0, 0.0])).status == 3  # x_1 -> -inf
    # what HiGHS would reject without raising, or what would silently differ from the rows
    with pytest.raises(ValueError, match="rejected addRows"):
        free.add_rows(np.array([[1e16, 0.0, 0.0]]), [1.0])
    with pytest.raises(IndexError, match="row -1"):
        free.set_bound(-1, 0.5)
    with pytest.raises(ValueError, match=r"must be \(p, 3\)"):
        free.add_rows(np.ones((3, 2)), np.ones(2))
    with pytest.raises(ValueError, match="finite or \\+inf"):
        free.set_bound(0, -np.inf)
