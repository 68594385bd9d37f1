"""LQR gains and the tracking feedforward, eqs. (5)-(13), in JAX.

``dlqr`` solves the DARE (5) by the structure-preserving doubling algorithm (pure JAX, a
fixed number of iterations, so it works under ``jit``/``vmap``) and differentiates it
implicitly: for ``P = (A+BK)'P(A+BK) + Q + K'RK`` at the optimal ``K`` (envelope theorem),

    dP = Ac' dP Ac + dQ + K' dR K + (dA + dB K)' P Ac + Ac' P (dA + dB K),   Ac = A + B K,

a Stein equation solved exactly (Kronecker form, ``n`` is small).

The tracking law (8) is ``u_k = K x_k + l_k`` with (corrected eqs. (9)-(13))

    l_k = sum_{i=1}^{min(N, M-k)} Lbar_i r_{k+i},   Lbar_i = S^{-1} B' (Ac')^{i-1} Q,   S = R + B'PB.

The paper's (10) writes ``A' + K B'``; it means ``Ac'``. The first term multiplies
``r_{k+1}`` (not ``r_k``). The window stops at the end of the reference, ``r_M`` included:
this is exactly the optimum of the unconstrained problem (1) with ``r_k = 0`` beyond ``M``
and stationary cost-to-go ``x'Px`` (equivalently ``b_{M+1} = 0`` in the recursion (10)).
That is the paper's convention (``tail="zero"``): it steers towards the origin over the last
``~1 / |log rho(Ac)|`` steps. ``tail="hold"`` (a vehicle that hovers where the reference ends)
instead reads ``r_k = r_M`` for ``k > M`` inside the window: ``l_k = sum_{i=1}^{N} Lbar_i r_{k+i}``
with the held samples, i.e. the zero-tail law on the reference extended by ``N`` copies of
``r_M``, as a C step given a held preview computes it.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ._linalg import cast, split_float32, two_prod, two_sum
from ._validate import as_matrix, check_pd, check_psd, check_stabilizable

__all__ = [
    "dlqr",
    "tracking_gains",
    "TrackingLQR",
    "tracking_lqr",
    "design_gain",
    "gains_of",
    "feedforward",
    "feedforwards",
    "check_lqr_design",
]

_SDA_ITERATIONS = 48  # quadratic convergence: error ~ rho(Ac)^(2^k); 48 covers rho = 1 - 1e-12


def _is_traced(*arrays) -> bool:
    return any(isinstance(a, jax.core.Tracer) for a in arrays)


def check_lqr_design(A, B, Q, R, names=("A", "B", "Q", "R")) -> tuple[np.ndarray, ...]:
    """Design-time checks of ``dlqr``'s inputs; raises ``ValueError`` naming the argument."""
    nA, nB, nQ, nR = names
    A = as_matrix(A, nA)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"{nA} must be square, got shape {A.shape}")
    B = as_matrix(np.reshape(np.asarray(B, dtype=float), (n, -1)) if np.ndim(B) == 1 else B, nB)
    if B.shape[0] != n:
        raise ValueError(f"{nB} must have {n} rows to match {nA}, got shape {B.shape}")
    m = B.shape[1]
    Q = as_matrix(Q, nQ, (n, n))
    R = as_matrix(R, nR, (m, m))
    check_psd(Q, nQ)
    check_pd(R, nR)
    check_stabilizable(A, B, f"({nA}, {nB})")
    # Detectability of (Q, A) on the unit circle is needed for a stabilising solution.
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ValueError(f"no stabilising DARE solution for these {nQ}, {nR}: {err}") from None
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    rho = max(abs(np.linalg.eigvals(A + B @ K)))
    if not np.isfinite(rho) or rho >= 1.0:
        raise ValueError(f"the DARE solution is not stabilising (spectral radius of A+BK = {rho:.6g})")
    return A, B, Q, R


def _sda(A, B, Q, R):
    """Structure-preserving doubling: ``H_k -> P`` quadratically (Chu, Fan, Lin 2005)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    G0 = B @ jnp.linalg.solve(R, B.T)

    def step(_, carry):
        Ak, G, H = carry
        W = eye + G @ H
        WiA = jnp.linalg.solve(W, Ak)
        WiG = jnp.linalg.solve(W, G)
        G = G + Ak @ WiG @ Ak.T
        H = H + Ak.T @ H @ WiA
        return Ak @ WiA, 0.5 * (G + G.T), 0.5 * (H + H.T)

    _, _, P = jax.lax.fori_loop(0, _SDA_ITERATIONS, step, (A, G0, Q))
    return P


def _gain(A, B, R, P):
    """Eq. (7): ``K = -(R + B'PB)^{-1} B'PA``."""
    return -jnp.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def _solve_stein(Ac, M):
    """``X = Ac' X Ac + M`` by its Kronecker form (row-major ``vec``)."""
    n = Ac.shape[0]
    lhs = jnp.eye(n * n, dtype=Ac.dtype) - jnp.kron(Ac.T, Ac.T)
    return jnp.linalg.solve(lhs, M.reshape(-1)).reshape(n, n)


@jax.custom_jvp
def _dare(A, B, Q, R):
    return _sda(A, B, Q, R)


@_dare.defjvp
def _dare_jvp(primals, tangents):
    A, B, Q, R = primals
    dA, dB, dQ, dR = tangents
    P = _dare(A, B, Q, R)
    K = _gain(A, B, R, P)
    Ac = A + B @ K
    dAc = dA + dB @ K
    M = dQ + K.T @ dR @ K + dAc.T @ P @ Ac + Ac.T @ P @ dAc
    dP = _solve_stein(Ac, 0.5 * (M + M.T))
    return P, dP


def dlqr(A, B, Q, R):
    """Infinite-horizon discrete LQR, eqs. (5)-(7), in JAX.

    Works under ``jit``/``vmap``; ``jax.grad`` flows to ``A, B, Q, R`` by implicit
    differentiation of the DARE. Concrete (untraced) inputs are validated first; traced inputs
    are not (a non-stabilisable system then gives non-finite values).

    Parameters
    ----------
    A, B, Q, R : array
        Plant and weights.

    Returns
    -------
    K : array (m, n)
        The gain, ``u = K x`` (the paper's sign).
    P : array (n, n)
        The stabilising solution of the DARE (5).

    Raises
    ------
    ValueError
        Naming the argument: shapes, ``Q`` not PSD, ``R`` not PD, ``(A, B)`` not
        stabilisable, or no stabilising solution.

    Examples
    --------
    >>> p = icjax.paper_problem()
    >>> K, P = icjax.dlqr(p.A, p.B, p.Q, p.R)
    >>> K.shape, P.shape
    ((1, 2), (2, 2))
    >>> bool(np.all(np.abs(np.linalg.eigvals(p.A + p.B @ K)) < 1))   # u = K x stabilises
    True
    """
    if not _is_traced(A, B, Q, R):
        A, B, Q, R = check_lqr_design(A, B, Q, R)
    A, B, Q, R = (jnp.asarray(a) for a in (A, B, Q, R))
    B = B.reshape(A.shape[0], -1)
    P = _dare(A, B, Q, R)
    return _gain(A, B, R, P), P


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrackingLQR:
    """One tracking LQR law ``kappa(x, k) = K x + l_k`` (eq. (8)).

    Attributes
    ----------
    K
        ``(m, n)`` state feedback.
    P
        ``(n, n)`` DARE solution.
    Ac
        ``(n, n)`` closed-loop matrix ``A + B K``.
    ff
        ``(m, n)`` ``S^{-1} B'`` with ``S = R + B'PB``.
    Q
        ``(n, n)`` the state weight that defines the feedforward.
    horizon
        feedforward window ``N`` (static).
    tail
        ``"zero"`` (the paper's) or ``"hold"``: the reference past its end (module docstring; static).
    """

    K: jax.Array
    P: jax.Array
    Ac: jax.Array
    ff: jax.Array
    Q: jax.Array
    horizon: int = dataclasses.field(metadata=dict(static=True))
    tail: str = dataclasses.field(default="zero", metadata=dict(static=True))


#: What a law assumes of the reference past ``r_M`` (module docstring).
TAILS = ("zero", "hold")


def check_tail(tail) -> str:
    if tail not in TAILS:
        raise ValueError(f"tail must be one of {TAILS}, got {tail!r}")
    return tail


def _law(A, B, Q, R, P, horizon: int, xp, tail: str = "zero") -> TrackingLQR:
    """Assemble the law from a DARE solution ``P`` with array module ``xp`` (NumPy or JAX)."""
    S = R + B.T @ P @ B
    K = -xp.linalg.solve(S, B.T @ P @ A)
    return TrackingLQR(K=K, P=P, Ac=A + B @ K, ff=xp.linalg.solve(S, B.T), Q=Q, horizon=int(horizon), tail=check_tail(tail))


def tracking_lqr(A, B, Q, R, horizon: int, tail: str = "zero") -> TrackingLQR:
    """The tracking LQR law of weights ``(Q, R)`` in JAX (differentiable; see ``dlqr``)."""
    _, P = dlqr(A, B, Q, R)
    A, B, Q, R = (jnp.asarray(a) for a in (A, B, Q, R))
    return _law(A, B.reshape(A.shape[0], -1), Q, R, P, horizon, jnp, tail)


def design_gain(A, B, Q, R) -> np.ndarray:
    """The LQR gain ``K`` in float64 NumPy (DARE by ``scipy.linalg``), validated: what offline
    discovery (Algorithm 1) builds the invariant sets with."""
    A, B, Q, R = check_lqr_design(A, B, Q, R)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return _law(A, B, Q, R, 0.5 * (P + P.T), 1, np).K


def tracking_gains(A, B, Q, R, horizon: int):
    """Feedforward gains ``Lbar``, shape ``(horizon+1, m, n)``, ``Lbar[0] = 0`` (eqs. (12)-(13) corrected)."""
    return gains_of(tracking_lqr(A, B, Q, R, horizon))


def gains_of(law: TrackingLQR):
    """``Lbar`` of a law, shape ``(horizon+1, m, n)``: ``Lbar_i = S^{-1} B' (Ac')^{i-1} Q``."""

    def power(M, _):
        return law.Ac.T @ M, law.ff @ M

    _, blocks = jax.lax.scan(power, law.Q, None, length=law.horizon)
    return jnp.concatenate([jnp.zeros((1,) + blocks.shape[1:], blocks.dtype), blocks])


def _window_sum(law: TrackingLQR, reference):
    """Eq. (12) with the window truncated at ``N`` and at ``r_M``: ``(M, m)`` for ``(M+1, n)``."""
    M, N = reference.shape[0] - 1, law.horizon
    Lbar = gains_of(law)[1:]  # (N, m, n), Lbar_i for i = 1..N
    padded = jnp.concatenate([reference, jnp.zeros((N, reference.shape[1]), reference.dtype)])
    idx = jnp.arange(M)[:, None] + jnp.arange(1, N + 1)[None, :]  # r_{k+i}, zero past r_M
    return jnp.einsum("imn,kin->km", Lbar, padded[idx])


def feedforward(law: TrackingLQR, reference):
    """The feedforward sequence ``l_0, ..., l_{M-1}`` of eqs. (9)-(13) (corrected, module docstring).

    ``l_k`` depends on the reference only, so it is computed once per reference, outside the
    closed loop: by the backward recursion (10) in ``O(M n^2)`` when the window covers the
    rest of the reference (``N >= M``), else by the explicit window sum (12).

    Parameters
    ----------
    law : TrackingLQR
    reference : array (M+1, n)

    Returns
    -------
    array (M, m)
        In the dtype of the reference.

    Examples
    --------
    >>> p = icjax.paper_problem()
    >>> law = icjax.tracking_lqr(p.A, p.B, p.Q, p.R, p.horizon)
    >>> icjax.feedforward(law, icjax.references.sine(150)).shape    # l_0 .. l_149
    (150, 1)
    """
    return feedforwards((law,), reference)[0]


def feedforwards(laws, reference) -> tuple:
    """``feedforward`` of several laws, sharing one backward scan; time-major batches allowed.

    ``reference`` is ``(M+1, ..., n)``: any batch axes sit after time, so a batch of
    references needs no transposition between this scan and the closed loop. Returns one
    ``(M, ..., m)`` array per law, in the reference's dtype. The recursions of the laws are
    independent, so they run stacked in a single ``lax.scan`` (the loop, not the arithmetic, is
    the cost).

    In float32 the recursion runs in double-float arithmetic (``hi + lo`` pairs, error-free
    sums and products), and the laws' matrices enter as ``hi + lo`` splits of their own
    (float64) values: a plain float32 recursion over an 800-step preview lost ~1e-6 of the
    feedforward's size (rounding of ``Ac`` compounded over the window), more than the generated
    C's compensated window sum; this one matches the float64 law to ~1e-8 (measured on the
    Crazyflie's axis). Float64 is the plain recursion.
    """
    reference = jnp.asarray(reference)
    out = _feedforwards_zero_tail(laws, reference)
    return tuple(l if law.tail == "zero" else l + _held_tail(law, reference) for law, l in zip(laws, out))


def _held_tail(law: TrackingLQR, reference):
    """What ``tail="hold"`` adds to ``l_k``: ``sum_{i=M-k+1}^{N} Lbar_i r_M`` (0 where the window
    ends inside the reference), from the suffix sums ``T_j = sum_{i=j}^{N} Lbar_i``."""
    M, N = reference.shape[0] - 1, law.horizon
    Lbar = gains_of(cast(law, reference.dtype))  # (N+1, m, n), Lbar[0] = 0
    T = jnp.concatenate([jnp.cumsum(Lbar[::-1], axis=0)[::-1], jnp.zeros_like(Lbar[:1])])  # T[j], j = 0..N+1
    first = jnp.minimum(M - jnp.arange(M) + 1, N + 1)  # the first held sample of step k's window
    return jnp.einsum("kmn,...n->k...m", T[first], reference[-1])


def _feedforwards_zero_tail(laws, reference) -> tuple:
    M = reference.shape[0] - 1
    if any(law.horizon < M for law in laws):
        laws = [cast(law, reference.dtype) for law in laws]
        flat = reference.reshape(M + 1, -1, reference.shape[-1])
        per_law = [jax.vmap(partial(_window_sum, law), in_axes=1, out_axes=1)(flat) for law in laws]
        return tuple(l.reshape((M,) + reference.shape[1:-1] + (l.shape[-1],)) for l in per_law)
    flat = reference.reshape(M + 1, -1, reference.shape[-1])  # (M+1, B, n)
    mats = [jnp.stack([law.Ac.T for law in laws]), jnp.stack([law.Q for law in laws]), jnp.stack([law.ff for law in laws])]
    if reference.dtype == jnp.float32:
        l = _recursion_float32(*mats, flat)
    else:
        AcT, Q, ff = (a.astype(reference.dtype) for a in mats)  # (L, n, n), (L, n, n), (L, m, n)

        def apply(Mats, v):  # (L, p, k) applied to (L, B, k) -> (L, B, p), unrolled over k (small)
            return sum(Mats[:, None, :, j] * v[:, :, j, None] for j in range(Mats.shape[-1]))

        # w_k = -b_k: w_{M+1} = 0, w_k = Ac' w_{k+1} + Q r_k;  l_k = S^{-1} B' w_{k+1}.
        def back(w, r):
            w = apply(AcT, w) + apply(Q, jnp.broadcast_to(r, (len(laws),) + r.shape))
            return w, apply(ff, w)

        w0 = jnp.zeros((len(laws),) + flat.shape[1:], reference.dtype)
        _, l = jax.lax.scan(back, w0, flat[1:], reverse=True)  # (M, L, B, m)
    return tuple(l[:, i].reshape((M,) + reference.shape[1:-1] + (l.shape[-1],)) for i in range(len(laws)))


def _recursion_float32(AcT, Q, ff, flat):
    """The backward recursion of `feedforwards` in double-float arithmetic: ``(M, L, B, m)`` float32."""
    splits = [split_float32(a) for a in (AcT, Q, ff)]
    L = AcT.shape[0]

    def apply(M, v):  # (hi, lo) matrices (L, p, k) times (hi, lo) vectors (L, B, k) -> (hi, lo) (L, B, p)
        (Mh, Ml), (vh, vl) = M, v
        s = c = None
        for j in range(Mh.shape[-1]):
            a, b = Mh[:, None, :, j], vh[:, :, j, None]
            p, e = two_prod(a, b)
            e = e + (a * vl[:, :, j, None] + Ml[:, None, :, j] * b)  # the lo parts, first order
            if s is None:
                s, c = p, e
            else:
                s, t = two_sum(s, p)
                c = c + t + e
        return two_sum(s, c)

    def add(x, y):
        s, e = two_sum(x[0], y[0])
        return two_sum(s, e + x[1] + y[1])

    def back(w, r):
        r = jnp.broadcast_to(r, (L,) + r.shape)
        w = add(apply(splits[0], w), apply(splits[1], (r, jnp.zeros_like(r))))
        lh, ll = apply(splits[2], w)
        return w, lh + ll

    zero = jnp.zeros((L,) + flat.shape[1:], jnp.float32)
    _, l = jax.lax.scan(back, (zero, zero), flat[1:], reverse=True)
    return l
