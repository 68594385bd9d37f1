"""The condensed (dense) QP of the tracking MPC, eq. (14), for one horizon length: fixed data.

At step ``k`` with horizon ``N`` the MPC solves

    min_{u_k..u_{k+N-1}}  sum_{l=0}^{N-1} (x_{k+l}-r_{k+l})'Q(x_{k+l}-r_{k+l}) + u_{k+l}'R u_{k+l}
                          + (x_{k+N}-r_{k+N})'Q(x_{k+N}-r_{k+N})
    s.t.  x_{k+l+1} = A x_{k+l} + B u_{k+l},  x_{k+l} in X (l = 1..N),  u_{k+l} in U.

Eliminating the states (condensing), ``X = (x_{k+1}..x_{k+N}) = Phi x_k + Gamma U`` with
``U = (u_k..u_{k+N-1})``, gives the dense QP in the standard form of `icjax.mpc.qp`

    min_U  1/2 U'HU + g'U   s.t.  lo <= C U <= hi,  lb <= U <= ub,
    H = Gamma'Qbar Gamma + Rbar,   g = Wx x_k - Wr rbar,   Wr = Gamma'Qbar,   Wx = Wr Phi,
    C = [Dx_bar Gamma; Du_bar],    lo, hi = bounds of X (shifted by -Dx_bar Phi x_k) and of U,

(the cost is halved; ``Qbar = I (x) Q``, ``Rbar = I (x) R``; ``Dx``, ``Du`` are the facet rows of
``X`` and ``U`` with opposite facets merged into two-sided rows; state rows stage-major for
``l = 1..N``, then input rows for ``l = 0..N-1``). When ``U`` is a box its rows become the
variable bounds ``lb, ub`` instead. ``H`` and ``C`` depend only on ``N``; a step only forms ``g``
and the bounds. ``Gamma`` holds the powers ``A^l B``: for a plant with slow modes its
conditioning grows like ``A^N`` (`icjax.mpc.sparse` does not).
"""

from __future__ import annotations

import numpy as np

from .qp import Constraints, Layout, QPVectors

__all__ = ["Prediction", "CondensedQP"]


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

        self._GQG = None

    def blocks(self, N: int):
        n, m, px = self.n, self.m, self.px
        return (
            self.Phi[: N * n],
            self.Gamma[: N * n, : N * m],
            self.QG[: N * n, : N * m],
            self.DxG[: N * px, : N * m],
            self.DxPhi[: N * px],
        )

    def gamma_q_gamma(self, N: int) -> np.ndarray:
        """``Gamma' Qbar Gamma`` of horizon ``N``: the trailing ``(N m, N m)`` block of the longest
        horizon's (block Toeplitz structure: the cost of ``u_{j}..u_{N-1}`` over the states after
        them does not depend on where the window starts), so one product serves every ``N``."""
        if self._GQG is None:
            GQG = self.Gamma.T @ self.QG
            self._GQG = 0.5 * (GQG + GQG.T)  # exactly symmetric for the solvers' checks
        k = N * self.m
        return self._GQG[-k:, -k:]


class CondensedQP:
    """The QP data of one horizon length ``N`` (everything except ``x_k`` and the reference).

    ``xc``, ``uc``: `Constraints` of ``X`` and ``U`` (with their tightening per prediction
    step, Chisci, Rossiter and Zappa 2001, or zeros when nominal).
    """

    formulation = "condensed"

    def __init__(self, pred: Prediction, N: int, R, xc: Constraints, uc: Constraints):
        Phi, Gamma, QG, DxG, DxPhi = pred.blocks(N)
        self.N, self.m, self.n = N, R.shape[0], pred.n
        self.Wr = QG.T  # Gamma' Qbar (Qbar symmetric)
        self.Wx = self.Wr @ Phi
        self.H = pred.gamma_q_gamma(N) + np.kron(np.eye(N), 0.5 * (R + R.T))
        self.A = np.zeros((0, N * self.m))
        self.DxPhi = DxPhi
        lox, hix = xc.rows(range(1, N + 1))
        self.px = len(xc.lo)
        if uc.box is not None:  # input rows as variable bounds
            self.C, self.lo0, self.hi0 = DxG, lox, hix
            self.lb, self.ub = uc.bounds(range(N))
            self.layout = Layout(primal=(self.m,), eq=(), ineq=(self.px,))
        else:
            lou, hiu = uc.rows(range(N))
            self.C = np.vstack([DxG, np.kron(np.eye(N), uc.D)])
            self.lo0, self.hi0 = np.concatenate([lox, lou]), np.concatenate([hix, hiu])
            self.lb, self.ub = np.full(N * self.m, -np.inf), np.full(N * self.m, np.inf)
            self.layout = Layout(primal=(self.m,), eq=(), ineq=(self.px, len(uc.lo)))
        self.n_state_rows = DxG.shape[0]
        self.nv = N * self.m
        self.cache = {}  # per-backend solver data (workspaces), built lazily

    def vectors(self, X, rbar) -> QPVectors:
        """The step data of every loop at states ``X (B, n)`` with windows ``rbar (B, N n)``.

        ``g`` is one product per loop (a single (B, nN) x (nN, mN) GEMM took 1-15 ms instead of
        0.05 on a busy machine, multithreaded)."""
        g = np.empty((len(X), self.nv))
        for b in range(len(X)):
            g[b] = self.Wx @ X[b] - self.Wr @ rbar[b]
        lo, hi = np.tile(self.lo0, (len(X), 1)), np.tile(self.hi0, (len(X), 1))
        shift = X @ self.DxPhi.T
        lo[:, : self.n_state_rows] -= shift
        hi[:, : self.n_state_rows] -= shift
        return QPVectors(g=g, b=np.zeros((len(X), 0)), lo=lo, hi=hi, lb=self.lb, ub=self.ub)

    def hessian_condition(self) -> float:
        """``cond(H)`` in the 2-norm (eigenvalues of the symmetric ``H``; inf when singular)."""
        ev = np.linalg.eigvalsh(self.H)
        return float(ev[-1] / ev[0]) if ev[0] > 0 else np.inf
