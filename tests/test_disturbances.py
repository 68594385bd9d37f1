"""Disturbances: robust invariant sets against support-function LPs, robust safe controllers
that hold X and U for every disturbance (while nominal designs do not), S_W projections,
nesting remedies, disturbed closed loops, the tightened MPC, and W = None = nominal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qpsolvers
from scipy.optimize import linprog

import icjax
from icjax._design import auto_low
from icjax._lqr import design_gain
from icjax._safety import apply_filter
from icjax.examples import integrator_chain, random_plant, weights

P = icjax.paper_problem()
W = icjax.Polytope.box([-0.05, -0.05], [0.05, 0.05])
PW = P.with_disturbance(W)


def support_lp(W, a):
    """h_W(a) = max_{w in W} a'w by HiGHS (independent of the vertices the library uses)."""
    res = linprog(-a, A_ub=W.F, b_ub=W.g, bounds=[(None, None)] * len(a), method="highs")
    assert res.status == 0
    return -res.fun


@pytest.mark.parametrize("gain", ["high", "low"])
def test_robust_set_rows_and_vertices(gain):
    """Each row (base i, power t) has the offset g0_i - sum_{s<t} h_W(F0_i Ac^s) (HiGHS), and every
    vertex v satisfies X, K v in U and Ac v + w in the set for every vertex w of W."""
    Q, R = icjax.PAPER_WEIGHTS[gain]
    K = design_gain(P.A, P.B, Q, R)
    S = icjax.max_invariant_set(P.A, P.B, K, P.X, P.U, W=W)
    nominal = icjax.max_invariant_set(P.A, P.B, K, P.X, P.U)
    assert S.n_facets == {"high": 8, "low": 34}[gain]  # DESIGN facts (box +-0.05)
    Ac = P.A + P.B @ K
    F0 = np.vstack([P.X.F, P.U.F @ K])
    g0 = np.concatenate([P.X.g, P.U.g])
    for j, (i, t) in enumerate(zip(S.base, S.power)):
        row = F0[i] @ np.linalg.matrix_power(Ac, int(t))
        tight = sum(support_lp(W, F0[i] @ np.linalg.matrix_power(Ac, s)) for s in range(int(t)))
        np.testing.assert_allclose(S.F[j] * np.linalg.norm(row), row, atol=1e-9)
        assert S.g[j] * np.linalg.norm(row) == pytest.approx(g0[i] - tight, abs=1e-9)
    V = S.vertices()
    assert np.all(P.X.violation(V) <= 1e-9) and np.all(P.U.violation(V @ K.T) <= 1e-9)
    for w in np.array([[a, b] for a in (-0.05, 0.05) for b in (-0.05, 0.05)]):
        assert np.all(S.violation(V @ Ac.T + w) <= 1e-9)
    assert np.all(nominal.violation(V) <= 1e-9)  # the robust set is inside the nominal one


def test_robust_set_empty_is_a_clear_error():
    with pytest.raises(ValueError, match="low: K: the robust invariant set is empty, W is too large .* by"):
        icjax.design_ic(P.with_disturbance(icjax.Polytope.box([-0.2, -0.2], [0.2, 0.2])))


def test_w_none_is_the_nominal_design_and_zero_w_the_nominal_loop():
    a, b = icjax.design_ic(P, safe=True), icjax.design_ic(PW.with_disturbance(None), safe=True)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    r = icjax.references.sine(150)
    plain, zero = icjax.simulate(a, np.zeros(2), r), icjax.simulate(a, np.zeros(2), r, w=np.zeros((150, 2)))
    np.testing.assert_array_equal(plain.x, zero.x)
    np.testing.assert_array_equal(plain.status, zero.status)


@pytest.mark.slow
def test_robust_redesign_is_exact_and_differentiable():
    ctrl = icjax.design_ic(PW, safe=True)
    red = icjax.redesign(ctrl, **ctrl.weights)
    for x, y in zip(jax.tree_util.tree_leaves(ctrl), jax.tree_util.tree_leaves(red)):
        x, y = np.asarray(x), np.asarray(y)
        assert np.abs(x.astype(float) - y.astype(float)).max(initial=0.0) <= 1e-12 * max(1.0, np.abs(x).max(initial=0.0))
    r = jnp.asarray(icjax.references.sine(150))
    w = icjax.disturbances.uniform(W)(jax.random.key(0), 150)

    def J(log_rv):
        c = icjax.redesign(ctrl, low=(jnp.asarray(icjax.PAPER_WEIGHTS["low"][0]), jnp.exp(log_rv) * jnp.eye(1)))
        tr = icjax.simulate(c, jnp.zeros(2), r, w=w)
        return icjax.tracking_cost(tr.x, tr.u, r, P.Q, P.R)

    x0, h = jnp.log(10.0), 1e-5
    g = float(jax.jit(jax.grad(J))(x0))
    fd = float((jax.jit(J)(x0 + h) - jax.jit(J)(x0 - h)) / (2 * h))
    assert g == pytest.approx(fd, rel=1e-4)


@pytest.mark.slow
def test_robust_filter_projection_matches_quadprog():
    """S_W(x) = {u in U : A x + B u + W in Omega_v} (rows tightened by h_W, by HiGHS here)."""
    q = random_plant(3, 2, 1).with_disturbance(icjax.Polytope.box(-0.02 * np.ones(3), 0.02 * np.ones(3)))
    hi, lo = weights(q)
    ctrl = icjax.design_ic(q, high=hi, low=lo, safe=True)
    S = ctrl.domain
    tight = np.array([support_lp(q.W, a) for a in S.F])
    G = np.vstack([q.U.F, S.F @ q.B])
    rng = np.random.default_rng(0)
    V = S.vertices()
    moved = 0
    for _ in range(200):
        x = rng.dirichlet(np.ones(len(V))) @ V * rng.uniform(0.5, 1.0)
        u = rng.uniform(-2, 2, 2)
        h = np.concatenate([q.U.g, S.g - tight - S.F @ q.A @ x])
        ref = qpsolvers.solve_qp(np.eye(2), -u, G, h, solver="quadprog")
        out = apply_filter(jax.tree_util.tree_map(jnp.asarray, ctrl.safety), jnp.asarray(x), jnp.asarray(u))
        assert ref is not None and not bool(out.empty)
        np.testing.assert_allclose(np.asarray(out.u), ref, atol=1e-8)
        moved += bool(out.changed)
    assert moved > 20


@pytest.mark.slow
def test_robust_safe_controllers_never_violate_under_disturbances():
    """4000 runs from 0.98 x a vertex of the robust Omega_v, vertex-switching disturbances: every
    robust safe controller has 0 runs violating X or U; the nominal designs (published and safe)
    do violate on the first 2000 of the same runs."""
    domain = icjax.design_ic(PW).domain
    family = icjax.references.paper_family(domain, N=60, starts="vertex", disturbance=icjax.disturbances.vertex(W))
    counts = {}
    for name, design in (("IC", icjax.design_ic), ("eIC", icjax.design_eic), ("LQR", icjax.design_lqr)):
        counts[f"robust {name} safe"] = icjax.monte_carlo(design(PW, safe=True), family, 4000, key=3, progress=False)
    for name, design, safe in (("IC", icjax.design_ic, False), ("IC", icjax.design_ic, True), ("LQR", icjax.design_lqr, True)):
        counts[f"nominal {name}{' safe' if safe else ''}"] = icjax.monte_carlo(
            design(P, safe=safe), family, 2000, key=3, progress=False
        )
    counts = {k: v.table()["runs violating X or U"] for k, v in counts.items()}
    assert all(v == 0 for k, v in counts.items() if k.startswith("robust")), counts
    assert all(v > 0 for k, v in counts.items() if k.startswith("nominal")), counts


@pytest.mark.slow
def test_tightened_mpc_holds_the_constraints():
    """References on the edge of X (|x1| = 10) under vertex-switching disturbances: the
    constraint-tightened MPC never violates X or U and its QPs stay feasible; the nominal MPC,
    which plans to the edge, is pushed over it."""
    prob = PW.with_horizon(40)
    draw_w = icjax.disturbances.vertex(W)

    def family(key):
        k1, k2, k3 = jax.random.split(key, 3)
        x0 = jax.random.uniform(k1, (2,), minval=-2.0, maxval=2.0)
        side = jnp.where(jax.random.uniform(k2) < 0.5, -10.0, 10.0)
        return x0, jnp.stack([jnp.full(41, side), jnp.zeros(41)], axis=1), draw_w(k3, 40)

    tight = icjax.monte_carlo(icjax.MPC(prob, tighten=True), family, 40, key=1, progress=False).table()
    nominal = icjax.monte_carlo(icjax.MPC(prob), family, 40, key=1, progress=False).table()
    assert tight["runs violating X or U"] == 0 and tight["runs with QP failures"] == 0, tight
    assert nominal["runs violating X or U"] > 0, nominal
    with pytest.raises(ValueError, match="needs a disturbance set"):
        icjax.MPC(P, tighten=True)


@pytest.mark.slow
def test_nesting_remedies_on_an_integrator_chain():
    """A 3rd-order chain whose natural low gain does not nest: "check" raises, "shrink" scales
    the high-gain set by the closed-form lambda (still invariant for the high gain), "auto"
    finds nested low-gain weights."""
    p = integrator_chain(3)
    low = (np.eye(3), 10.0 * np.eye(1))
    with pytest.raises(ValueError, match="not contained in Omega_low"):
        icjax.design_ic(p, low=low, nest="check")
    ctrl = icjax.design_ic(p, low=low)
    lam = float(ctrl.scales[1])
    assert 0.5 < lam < 1.0
    K = np.asarray(ctrl.high.K)
    V = ctrl.omega_high.vertices()
    assert np.all(ctrl.omega_low.violation(V) <= 1e-9)  # lambda Omega_high inside Omega_low ...
    assert np.max(ctrl.omega_low.violation(V / lam * 1.001)) > 0  # ... and not a larger one
    assert np.all(ctrl.omega_high.violation(V @ (p.A + p.B @ K).T) <= 1e-9)  # invariant (nominal)
    assert np.all(p.U.violation(V @ K.T) <= 1e-9)
    auto = icjax.design_ic(p, low="auto")
    assert float(auto.scales[1]) == 1.0 and np.all(auto.omega_low.violation(auto.omega_high.vertices()) <= 1e-9)
    with pytest.raises(ValueError, match="no low-gain weights of the grid nest"):
        auto_low(icjax.ICController, p, {"high": (p.Q, p.R)}, scales_q=(1.0,), scales_r=(10.0, 100.0))
    r = np.outer(np.sin(np.linspace(0, 6, 31)), [1.0, 0, 0])
    tr = icjax.simulate(ctrl, np.zeros(3), r)
    assert np.all(np.isfinite(np.asarray(tr.x)))


@pytest.mark.slow
def test_disturbance_generators_stay_in_w():
    diamond = icjax.Polytope.from_arrays([[1, 1], [-1, -1], [1, -1], [-1, 1]], [0.1] * 4)
    key = jax.random.key(0)
    for Wp in (W, diamond):
        for make in (icjax.disturbances.uniform, icjax.disturbances.vertex, icjax.disturbances.gaussian):
            w = np.asarray(make(Wp)(key, 20_000))
            assert w.shape == (20_000, 2) and np.max(Wp.violation(w)) <= 1e-12, make.__name__
        u = np.asarray(icjax.disturbances.uniform(Wp)(key, 20_000))
        assert np.abs(u.mean(axis=0)).max() < 3e-3  # uniform: mean at the centre
        v = np.asarray(icjax.disturbances.vertex(Wp)(key, 100))
        assert np.all(np.min(np.linalg.norm(v[:, None] - Wp.vertices()[None], axis=-1), axis=1) < 1e-12)
    with pytest.raises(ValueError, match=r"w must have shape \(150, 2\)"):
        icjax.simulate(icjax.design_lqr(P), np.zeros(2), icjax.references.sine(150), w=np.zeros((149, 2)))


def test_admissible_scale_of_a_scalar_loop():
    """x+ = 0.8 x + w (A = 1.1, K = -0.3), |x| <= 1: the maximal robust invariant set is
    |x| <= 1 - wbar (1 - 0.8^t) / 0.2 for every t, with an interior iff wbar < 0.2; with
    |w| <= 0.1 the largest admitted scale is 2 (to the tolerance, from below)."""
    from icjax.disturbances import admissible_scale

    A, B, K = np.array([[1.1]]), np.array([[1.0]]), np.array([[-0.3]])
    X, U = icjax.Polytope.box([-1.0], [1.0]), icjax.Polytope.box([-10.0], [10.0])
    s = admissible_scale(A, B, K, X, U, icjax.Polytope.box([-0.1], [0.1]), rel_tol=1e-4)
    assert 2.0 * (1 - 1e-4) <= s <= 2.0 + 1e-9, s
    s = admissible_scale(A, B, K, X, U, icjax.Polytope.box([-0.3], [0.3]), rel_tol=1e-4)  # W already too large
    assert 2.0 / 3.0 * (1 - 1e-4) <= s <= 2.0 / 3.0 + 1e-9, s
    with pytest.raises(ValueError, match="contain 0"):
        admissible_scale(A, B, K, X, U, icjax.Polytope.box([0.1], [0.2]))
    with pytest.raises(ValueError, match="no invariant set without disturbances"):
        admissible_scale(np.array([[1.1]]), B, np.array([[0.0]]), X, U, icjax.Polytope.box([-0.1], [0.1]))
    with pytest.raises(ValueError, match="rel_tol"):
        admissible_scale(A, B, K, X, U, icjax.Polytope.box([-0.1], [0.1]), rel_tol=0.0)
