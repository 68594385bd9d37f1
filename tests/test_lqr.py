"""dlqr against scipy.linalg, implicit gradients against finite differences, tracking gains."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import icjax
from icjax._lqr import gains_of, tracking_gains


def random_system(n, m, seed):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n)) * 0.6
    B = rng.standard_normal((n, m))
    L = rng.standard_normal((n, n))
    Q = L @ L.T / n + 0.1 * np.eye(n)
    S = rng.standard_normal((m, m))
    R = S @ S.T + 0.5 * np.eye(m)
    return A, B, Q, R


def riccati_residual(A, B, Q, R, P):
    S = R + B.T @ P @ B
    return A.T @ P @ A + Q - A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A) - P


@pytest.mark.parametrize("n,m,seed", [(2, 1, 0), (3, 1, 1), (4, 2, 2), (5, 2, 3), (6, 3, 4), (6, 1, 5)])
def test_dlqr_matches_scipy(n, m, seed):
    A, B, Q, R = random_system(n, m, seed)
    K, P = dlqr_np(A, B, Q, R)
    P_ref = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_ref = -np.linalg.solve(R + B.T @ P_ref @ B, B.T @ P_ref @ A)
    scale = np.abs(P_ref).max()
    assert np.abs(P - P_ref).max() <= 1e-9 * scale
    assert np.abs(K - K_ref).max() <= 1e-9 * max(1.0, np.abs(K_ref).max())
    assert np.abs(riccati_residual(A, B, Q, R, P)).max() <= 1e-9 * scale
    assert max(abs(np.linalg.eigvals(A + B @ K))) < 1.0


def dlqr_np(A, B, Q, R):
    K, P = icjax.dlqr(A, B, Q, R)
    return np.asarray(K), np.asarray(P)


def test_dlqr_paper_example():
    p = icjax.paper_problem()
    K, P = dlqr_np(p.A, p.B, p.Q, p.R)
    P_ref = scipy.linalg.solve_discrete_are(p.A, p.B, p.Q, p.R)
    np.testing.assert_allclose(P, P_ref, rtol=1e-12)
    assert np.abs(riccati_residual(p.A, p.B, p.Q, p.R, P)).max() < 1e-10


def test_dlqr_under_jit_and_vmap():
    A, B, Q, R = random_system(3, 1, 7)
    scales = jnp.array([0.5, 1.0, 2.0])
    K_batch, P_batch = jax.jit(jax.vmap(lambda s: icjax.dlqr(A, B, s * Q, R)))(scales)
    for i, s in enumerate(np.asarray(scales)):
        P_ref = scipy.linalg.solve_discrete_are(A, B, s * Q, R)
        np.testing.assert_allclose(P_batch[i], P_ref, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("n,m,seed", [(2, 1, 0), (4, 2, 2)])
def test_dlqr_gradients_match_central_differences(n, m, seed):
    A, B, Q, R = random_system(n, m, seed)
    rng = np.random.default_rng(seed + 100)
    wK, wP = rng.standard_normal((m, n)), rng.standard_normal((n, n))

    def loss(logq, logr):
        Qd = Q + jnp.diag(jnp.exp(logq))
        Rd = R + jnp.diag(jnp.exp(logr))
        K, P = icjax.dlqr(A, B, Qd, Rd)
        return jnp.sum(wK * K) + jnp.sum(wP * P)

    x = (jnp.zeros(n), jnp.zeros(m))
    grads = jax.grad(loss, argnums=(0, 1))(*x)
    loss = jax.jit(loss)  # the differences: one compiled evaluation each (the doubling's loop is long)
    h = 1e-6
    for arg in range(2):
        for i in range(x[arg].size):
            e = np.zeros(x[arg].size)
            e[i] = h
            plus = [np.asarray(v) for v in x]
            minus = [np.asarray(v) for v in x]
            plus[arg] = plus[arg] + e
            minus[arg] = minus[arg] - e
            fd = (loss(*plus) - loss(*minus)) / (2 * h)
            assert abs(grads[arg][i] - fd) <= 1e-6 * max(1.0, abs(fd)), (arg, i, grads[arg][i], fd)


@pytest.mark.slow
def test_dlqr_gradient_wrt_dynamics():
    A, B, Q, R = random_system(3, 1, 11)
    w = np.random.default_rng(1).standard_normal((3, 3))
    f = lambda A_: jnp.sum(w * icjax.dlqr(A_, B, Q, R)[1])
    g = jax.grad(f)(jnp.asarray(A))
    f = jax.jit(f)
    h = 1e-6
    for i, j in [(0, 0), (1, 2), (2, 1)]:
        E = np.zeros((3, 3))
        E[i, j] = h
        fd = (f(A + E) - f(A - E)) / (2 * h)
        assert abs(g[i, j] - fd) <= 1e-6 * max(1.0, abs(fd))


def test_tracking_gains_direct():
    """Lbar_i = (R + B'PB)^{-1} B' ((A+BK)')^{i-1} Q, computed here with explicit powers."""
    A, B, Q, R = random_system(3, 2, 3)
    L = np.asarray(tracking_gains(A, B, Q, R, 6))
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    S = R + B.T @ P @ B
    K = -np.linalg.solve(S, B.T @ P @ A)
    Ac = A + B @ K
    assert L.shape == (7, 2, 3)
    np.testing.assert_array_equal(L[0], 0.0)
    for i in range(1, 7):
        direct = np.linalg.solve(S, B.T @ np.linalg.matrix_power(Ac.T, i - 1) @ Q)
        np.testing.assert_allclose(L[i], direct, rtol=1e-10, atol=1e-12)


def test_feedforward_recursion_equals_window_sum():
    A, B, Q, R = random_system(3, 1, 4)
    rng = np.random.default_rng(0)
    r = rng.standard_normal((21, 3))
    law = icjax.tracking_lqr(A, B, Q, R, horizon=20)
    l_rec = np.asarray(icjax.feedforward(law, r))  # N >= M: backward recursion
    Lbar = np.asarray(gains_of(law))
    l_sum = np.array([sum(Lbar[i] @ r[k + i] for i in range(1, 21 - k)) for k in range(20)])
    np.testing.assert_allclose(l_rec, l_sum, rtol=1e-10, atol=1e-12)
    # A short window (N < M) truncates the sum at N and at the end of the reference.
    short = icjax.tracking_lqr(A, B, Q, R, horizon=5)
    l_short = np.asarray(icjax.feedforward(short, r))
    ref = np.array([sum(Lbar[i] @ r[k + i] for i in range(1, min(5, 20 - k) + 1)) for k in range(20)])
    np.testing.assert_allclose(l_short, ref, rtol=1e-10, atol=1e-12)


def test_tracking_law_solves_the_unconstrained_problem():
    """u_k = K x_k + l_k is the optimum of (1) without constraints when the cost-to-go after
    M is x'Px with zero reference: a finite least-squares problem over u_0..u_M, solved here
    directly from the stacked prediction matrices."""
    A, B, Q, R = random_system(3, 2, 5)
    n, m, M = 3, 2, 12
    rng = np.random.default_rng(2)
    r = rng.standard_normal((M + 1, n))
    x0 = rng.standard_normal(n)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    # decision u_0..u_M, states x_1..x_{M+1}; cost sum_{k=0}^{M} |x_k - r_k|_Q^2 + |u_k|_R^2 + x_{M+1}'P x_{M+1}
    T = M + 1
    Phi = np.vstack([np.linalg.matrix_power(A, k) for k in range(1, T + 1)])
    Gam = np.zeros((T * n, T * m))
    for k in range(1, T + 1):
        for j in range(k):
            Gam[(k - 1) * n : k * n, j * m : (j + 1) * m] = np.linalg.matrix_power(A, k - 1 - j) @ B
    W = scipy.linalg.block_diag(*([Q] * M + [P]))
    target = np.concatenate([r[1:].reshape(-1), np.zeros(n)])  # r_1..r_M, then 0 (x'Px)
    H = Gam.T @ W @ Gam + np.kron(np.eye(T), R)
    g = Gam.T @ W @ (Phi @ x0 - target)
    u_opt = np.linalg.solve(H, -g).reshape(T, m)
    # closed loop of the tracking law
    law = icjax.tracking_lqr(A, B, Q, R, horizon=M)
    l = np.asarray(icjax.feedforward(law, r))
    x = x0
    for k in range(M):
        u = np.asarray(law.K) @ x + l[k]
        np.testing.assert_allclose(u, u_opt[k], rtol=1e-9, atol=1e-10)
        x = A @ x + B @ u
    np.testing.assert_allclose(np.asarray(law.K) @ x, u_opt[M], rtol=1e-9, atol=1e-10)


def test_tracking_lqr_against_scipy():
    """The law's K, P, Ac and S^{-1}B' from the JAX DARE against scipy.linalg."""
    p = icjax.paper_problem()
    law = icjax.tracking_lqr(p.A, p.B, p.Q, p.R, 150)
    P = scipy.linalg.solve_discrete_are(p.A, p.B, p.Q, p.R)
    S = p.R + p.B.T @ P @ p.B
    K = -np.linalg.solve(S, p.B.T @ P @ p.A)
    for got, want in ((law.K, K), (law.P, P), (law.Ac, p.A + p.B @ K), (law.ff, np.linalg.solve(S, p.B.T))):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(R=np.array([[0.0]])), "R must be positive definite"),
        (dict(R=np.array([[-1.0]])), "R must be positive definite"),
        (dict(Q=np.array([[1.0, 2.0], [0.0, 1.0]])), "Q must be symmetric"),
        (dict(Q=-np.eye(2)), "Q must be positive semidefinite"),
        (dict(Q=np.eye(3)), r"Q must have shape \(2, 2\)"),
        (dict(B=np.array([[1.0], [0.0]]), A=np.array([[1.0, 0.0], [0.0, 1.5]])), "not stabilisable"),
        (dict(B=np.ones((3, 1))), "B must have 2 rows"),
        (dict(A=np.ones((2, 3))), "A must be square"),
        (dict(Q=np.array([[np.nan, 0], [0, 1]])), "Q contains NaN"),
    ],
)
def test_dlqr_bad_input(kwargs, match):
    args = dict(A=np.array([[1.0, 1.0], [0.0, 1.0]]), B=np.array([[1.0], [0.3]]), Q=np.eye(2), R=np.eye(1))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        icjax.dlqr(args["A"], args["B"], args["Q"], args["R"])


def test_dlqr_no_stabilising_solution():
    # (A, B) is stabilisable but (Q, A) has an unobservable mode on the unit circle: the
    # optimal gain leaves that mode at 1, so no stabilising DARE solution exists.
    A = np.diag([1.0, 0.5])
    with pytest.raises(ValueError, match="stabilising"):
        icjax.dlqr(A, np.eye(2), np.diag([0.0, 1.0]), np.eye(2))


def test_float32_feedforward_is_compensated():
    """Float32 feedforwards (the double-float recursion over the designed float64 law) equal the
    float64 ones to the float32 rounding of the result (a few ulps) at an 800-step preview, where
    a plain float32 recursion (written out here in NumPy) is several times further off."""
    from icjax import quadrotor as q

    lateral, _ = q.axis_problems(N=800)
    law = icjax.tracking_lqr(lateral.A, lateral.B, lateral.Q, lateral.R, 800)
    t = np.arange(801) * 0.01
    r = np.stack([1.6 * np.sin(2 * np.pi * 0.25 * t), 1.6 * 2 * np.pi * 0.25 * np.cos(2 * np.pi * 0.25 * t)], axis=1)
    l64 = np.asarray(icjax.feedforward(law, r))
    l32 = np.asarray(icjax.feedforward(law, r.astype(np.float32)))
    assert l32.dtype == np.float32
    ulp = np.spacing(np.float32(np.abs(l64).max()))
    err = np.abs(l32 - l64).max()
    assert err <= 1.0 * ulp, (err, ulp)
    f = np.float32
    AcT, Q, ff = (np.asarray(a, f) for a in (law.Ac.T, law.Q, law.ff))
    w, plain = np.zeros(2, f), np.zeros((800, 1), f)
    for k in range(800, 0, -1):  # w_k = Ac' w_{k+1} + Q r_k, l_{k-1} = ff w_k
        w = AcT @ w + Q @ r[k].astype(f)
        plain[k - 1] = ff @ w
    assert np.abs(plain - l64).max() > 2 * err


@pytest.mark.parametrize(
    "N", [7, *(pytest.param(N, marks=pytest.mark.slow) for N in (30, 45))]
)  # the window inside the reference, = M, past it
def test_held_tail_is_the_zero_tail_law_on_the_held_reference(N):
    """tail="hold": l_k = sum_{i<=N} Lbar_i r_{k+i} with r_k = r_M past the end, i.e. the paper's
    (zero-tail) law on the reference extended by N copies of r_M, for one reference and a
    time-major batch; and the window sum written out by hand."""
    from icjax._lqr import feedforwards, gains_of

    problem = icjax.paper_problem(horizon=N)
    zero = icjax.tracking_lqr(problem.A, problem.B, problem.Q, problem.R, N)
    hold = icjax.tracking_lqr(problem.A, problem.B, problem.Q, problem.R, N, tail="hold")
    rng = np.random.default_rng(N)
    r = rng.normal(size=(31, 3, 2))  # M = 30, a batch of 3 after time
    extended = np.concatenate([r, np.repeat(r[-1:], N, axis=0)])
    (l_hold,) = feedforwards((hold,), r)
    (l_ext,) = feedforwards((zero,), extended)
    np.testing.assert_allclose(np.asarray(l_hold), np.asarray(l_ext)[:30], rtol=1e-12, atol=1e-12)
    Lbar = np.asarray(gains_of(zero))
    by_hand = np.array([sum(Lbar[i] @ extended[k + i, 0] for i in range(1, N + 1)) for k in range(30)])
    np.testing.assert_allclose(np.asarray(l_hold)[:, 0], by_hand, rtol=1e-10, atol=1e-12)
    # the held tail differs from the paper's where the window passes r_M
    (l_zero,) = feedforwards((zero,), r)
    assert np.max(np.abs(np.asarray(l_zero - l_hold))[-1]) > 1e-3


def test_tail_is_validated_and_kept_by_the_designs():
    p = icjax.paper_problem()
    with pytest.raises(ValueError, match="tail must be one of"):
        dataclasses.replace(p, tail="mirror")
    held = dataclasses.replace(p, tail="hold")
    ic = icjax.design_ic(held)
    assert ic.tail == "hold" and all(law.tail == "hold" for law in ic.laws)
    Qv, Rv = icjax.PAPER_WEIGHTS["low"]
    assert icjax.redesign(ic, low=(Qv, 1.05 * Rv)).tail == "hold"
    with pytest.raises(ValueError, match="one tail"):
        icjax.TrackingProblem.decoupled([p, held])
    # the hold tail keeps a loop that ends at rest away from the origin there; the paper's pulls it back
    r = np.zeros((151, 2))
    r[:, 0] = 3.0
    x0 = np.array([3.0, 0.0])
    end_zero = np.asarray(icjax.simulate(icjax.design_lqr(p), x0, r).x)[-1]
    end_hold = np.asarray(icjax.simulate(icjax.design_lqr(held), x0, r).x)[-1]
    assert abs(end_hold[0] - 3.0) < 1e-9 and abs(end_zero[0] - 3.0) > 0.1
