"""The condensed dense QP of the tracking MPC (eq. (14)) for one horizon length: fixed data.

At step ``k`` with horizon ``N`` the MPC solves

    min_{u_k..u_{k+N-1}}  sum_{l=0}^{N-1} (x_{k+l}-r_{k+l})'Q(x_{k+l}-r_{k+l}) + u_{k+l}'R u_{k+l}
                          + (x_{k+N}-r_{k+N})'Q(x_{k+N}-r_{k+N})
    s.t.  x_{k+l+1} = A x_{k+l} + B u_{k+l},  x_{k+l} in X (l = 1..N),  u_{k+l} in U.

Eliminating the states (condensing), ``X = (x_{k+1}..x_{k+N}) = Phi x_k + Gamma U`` with
``U = (u_k..u_{k+N-1})``, gives the dense QP

    min_U  1/2 U'HU + g'U   s.t.  lo <= C U <= hi,
    H = Gamma'Qbar Gamma + Rbar,   g = Wx x_k - Wr rbar,   Wr = Gamma'Qbar,   Wx = Wr Phi,
    C = [Dx_bar Gamma; Du_bar],    lo, hi = bounds of X (shifted by -Dx_bar Phi x_k) and of U,

(the cost is halved; ``Qbar = I (x) Q``, ``Rbar = I (x) R``; ``Dx``, ``Du`` are the facet rows of
``X`` and ``U`` with opposite facets merged into two-sided rows; state rows stage-major for
``l = 1..N``, then input rows for ``l = 0..N-1``). ``H`` and ``C`` depend only on ``N``; a step
only forms ``g`` and the bounds.
"""

from __future__ import annotations

import numpy as np

from ._polytope import Polytope

__all__ = ["two_sided", "box_bounds", "Prediction", "CondensedQP"]


def two_sided(P: Polytope) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``F x <= g`` as ``lo <= D x <= hi`` with unit rows; opposite facets share one row.

    A box ``[I; -I] x <= [ub; -lb]`` becomes ``lb <= I x <= ub``: half the constraint rows, which
    is what ProxSuite's two-sided form is made for. Rows without an opposite get ``lo = -inf``.
    """
    F, g = np.asarray(P.F, dtype=float), np.asarray(P.g, dtype=float)
    norms = np.linalg.norm(F, axis=1)
    F, g = F / norms[:, None], g / norms
    used = np.zeros(len(g), dtype=bool)
    D, lo, hi = [], [], []
    for i in range(len(g)):
        if used[i]:
            continue
        used[i] = True
        j = next((j for j in range(i + 1, len(g)) if not used[j] and np.allclose(F[j], -F[i], rtol=0, atol=1e-12)), None)
        D.append(F[i])
        hi.append(g[i])
        lo.append(-np.inf if j is None else -g[j])
        if j is not None:
            used[j] = True
    return np.array(D), np.array(lo), np.array(hi)


def box_bounds(D, lo, hi):
    """``(lb, ub)`` per coordinate if the two-sided rows ``lo <= D u <= hi`` are a box, else None."""
    m = D.shape[1]
    if D.shape[0] != m or not np.all(np.isfinite(lo)):
        return None
    coord = np.argmax(np.abs(D), axis=1)
    if sorted(coord) != list(range(m)) or not np.allclose(np.abs(D), np.eye(m)[coord], rtol=0, atol=1e-12):
        return None
    sign = np.sign(D[np.arange(m), coord])
    lb, ub = np.empty(m), np.empty(m)
    lb[coord] = np.where(sign > 0, lo, -hi)
    ub[coord] = np.where(sign > 0, hi, -lo)
    return lb, ub


class Prediction:
    """``Phi (nN, n)``, block lower-triangular Toeplitz ``Gamma (nN, mN)``, ``Qbar Gamma``,
    ``Dx_bar Gamma`` and ``Dx_bar Phi`` of the longest horizon; shorter ones are leading blocks."""

    def __init__(self, A, B, Q, Dx, N: int):
        n, m = B.shape
        powers = [np.eye(n)]
        for _ in range(N):
            powers.append(A @ powers[-1])
        self.Phi = np.vstack(powers[1:])
        Gamma = np.zeros((N * n, N * m))
        for d in range(N):  # block (l, j) = A^(l-j) B, l >= j (block row l is x_{l+1})
            blk = powers[d] @ B
            for j in range(N - d):
                Gamma[(j + d) * n : (j + d + 1) * n, j * m : (j + 1) * m] = blk
        G3 = Gamma.reshape(N, n, N * m)
        self.Gamma, self.N, self.n, self.m, self.px = Gamma, N, n, m, Dx.shape[0]
        self.QG = np.einsum("ij,ljk->lik", Q, G3).reshape(N * n, N * m)
        self.DxG = np.einsum("ij,ljk->lik", Dx, G3).reshape(-1, N * m)
        self.DxPhi = np.einsum("ij,ljk->lik", Dx, self.Phi.reshape(N, n, n)).reshape(-1, n)

    def blocks(self, N: int):
        n, m, px = self.n, self.m, self.px
        return (self.Phi[: N * n], self.Gamma[: N * n, : N * m], self.QG[: N * n, : N * m],
                self.DxG[: N * px, : N * m], self.DxPhi[: N * px])


def tightening(D, Ac, W_vertices, stages: int):
    """``t[l, i] = sum_{s<l} h_W(D_i Ac^s)`` for ``l = 0 .. stages`` (``h_W`` over the vertices of ``W``):
    what the rows ``D`` lose at prediction step ``l`` to the disturbances of the steps before."""
    t = np.zeros((stages + 1, D.shape[0]))
    rows = np.asarray(D, dtype=float)
    for l in range(1, stages + 1):
        t[l] = t[l - 1] + np.max(rows @ W_vertices.T, axis=1)
        rows = rows @ Ac
    return t


class CondensedQP:
    """The QP data of one horizon length ``N`` (everything except ``x_k`` and the reference).

    ``tight`` (constraint tightening, Chisci, Rossiter and Zappa 2001): ``(x_lo, x_hi, u_lo,
    u_hi)``, per prediction step ``l`` the amounts the two-sided state rows (``l = 1..N``) and
    input rows (``l = 0..N-1``) are tightened by; None: nominal.
    """

    def __init__(self, pred: Prediction, N: int, R, x_rows, u_rows, tight=None):
        Phi, Gamma, QG, DxG, DxPhi = pred.blocks(N)
        (_, lox, hix), (Du, lou, hiu) = x_rows, u_rows
        self.N, self.m = N, R.shape[0]
        self.Wr = QG.T  # Gamma' Qbar (Qbar symmetric)
        self.Wx = self.Wr @ Phi
        H = Gamma.T @ QG + np.kron(np.eye(N), R)
        self.H = 0.5 * (H + H.T)  # exactly symmetric for the solvers' checks
        self.DxPhi = DxPhi
        self.C = np.vstack([DxG, np.kron(np.eye(N), Du)])
        self.lo0 = np.concatenate([np.tile(lox, N), np.tile(lou, N)])
        self.hi0 = np.concatenate([np.tile(hix, N), np.tile(hiu, N)])
        if tight is not None:
            x_lo, x_hi, u_lo, u_hi = tight
            self.lo0 += np.concatenate([x_lo[1 : N + 1].ravel(), u_lo[:N].ravel()])
            self.hi0 -= np.concatenate([x_hi[1 : N + 1].ravel(), u_hi[:N].ravel()])
        self.n_state_rows = DxG.shape[0]
        self.px, self.pu = len(lox), len(lou)
        self.nv = N * self.m
        self.cache = {}  # per-backend solver data (workspaces, one-sided forms), built lazily

    def linear_terms(self, X, rbar):
        """``g`` of every loop: ``X (B, n)``, ``rbar (B, N n)``; one product per loop (a single
        (B, nN) x (nN, mN) GEMM took 1-15 ms instead of 0.05 on a busy machine, multithreaded)."""
        out = np.empty((len(X), self.nv))
        for b in range(len(X)):
            out[b] = self.Wx @ X[b] - self.Wr @ rbar[b]
        return out

    def bounds(self, X):
        """``lo, hi (B, rows)`` of every loop at states ``X (B, n)``."""
        lo, hi = np.tile(self.lo0, (len(X), 1)), np.tile(self.hi0, (len(X), 1))
        shift = X @ self.DxPhi.T
        lo[:, : self.n_state_rows] -= shift
        hi[:, : self.n_state_rows] -= shift
        return lo, hi
