"""The sparse (banded) QP of the tracking MPC, eq. (14), for one horizon length: fixed data.

The states stay variables and the dynamics become equalities (the paper's Section III names this
form beside the condensed one):

    z = (u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N)          (stage l = (u_l, x_{l+1}), m + n entries)
    min_z  1/2 z'Hz + g'z,   H = blkdiag(R, Q, R, Q, ...),   g = (0, -Q r_{k+1}, 0, -Q r_{k+2}, ...)
    s.t.   x_{l+1} - A x_l - B u_l = 0   (l = 0 .. N-1; for l = 0 the right-hand side is A x_k,
           the nominal disturbance w = 0),
           x_{l+1} in X,  u_l in U       (as variable bounds where X, U are boxes, else rows of C).

The cost is halved as in the condensed form (``2 (1/2 z'Hz + g'z) + const`` is eq. (14)).
``H`` is block diagonal and the equalities are block bidiagonal, so the KKT system is banded:
its factorisation costs ``O(N (n + m)^3)`` and no power of ``A`` appears, so its conditioning
does not grow with the horizon (the condensed ``Gamma`` holds ``A^l B`` up to ``l = N - 1``).
Only ``g`` and the first ``n`` entries of ``b`` change from step to step.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .qp import Constraints, Layout, QPVectors

__all__ = ["SparseQP"]


class SparseQP:
    """The QP data of one horizon length ``N``; ``xc``, ``uc`` as in `CondensedQP`."""

    formulation = "sparse"

    def __init__(self, A, B, Q, R, N: int, xc: Constraints, uc: Constraints):
        n, m = B.shape
        s = n + m
        self.N, self.n, self.m, self.nv = N, n, m, N * s
        self.Ad = np.asarray(A, float)
        self.Q = np.asarray(Q, float)
        self.H = sp.block_diag([sp.block_diag([R, Q])] * N, format="csc")
        # x_{l+1} - A x_l - B u_l = 0: row block l, columns of u_l, x_{l+1} and x_l (l >= 1)
        rows, cols, vals = [], [], []

        def put(r0, c0, M):
            i, j = np.nonzero(M)
            rows.extend(r0 + i)
            cols.extend(c0 + j)
            vals.extend(M[i, j])

        for l in range(N):
            put(l * n, l * s, -B)
            put(l * n, l * s + m, np.eye(n))
            if l > 0:
                put(l * n, (l - 1) * s + m, -A)
        self.A = sp.csc_matrix((vals, (rows, cols)), shape=(N * n, self.nv))
        # bounds of the variables where X, U are boxes, rows of C where they are not
        lb, ub = np.full((N, s), -np.inf), np.full((N, s), np.inf)
        c_rows, lo, hi = [], [], []
        if uc.box is not None:
            ulb, uub = uc.bounds(range(N))
            lb[:, :m], ub[:, :m] = ulb.reshape(N, m), uub.reshape(N, m)
        if xc.box is not None:
            xlb, xub = xc.bounds(range(1, N + 1))
            lb[:, m:], ub[:, m:] = xlb.reshape(N, n), xub.reshape(N, n)
        pu = 0 if uc.box is not None else len(uc.lo)
        px = 0 if xc.box is not None else len(xc.lo)
        for l in range(N):  # stage l: the rows of u_l, then those of x_{l+1}
            if pu:
                c_rows.append(
                    sp.hstack([sp.csr_matrix((pu, l * s)), sp.csr_matrix(uc.D), sp.csr_matrix((pu, self.nv - l * s - m))])
                )
                a, b = uc.rows([l])
                lo.append(a), hi.append(b)
            if px:
                c_rows.append(
                    sp.hstack([sp.csr_matrix((px, l * s + m)), sp.csr_matrix(xc.D), sp.csr_matrix((px, self.nv - (l + 1) * s))])
                )
                a, b = xc.rows([l + 1])
                lo.append(a), hi.append(b)
        self.C = sp.vstack(c_rows, format="csc") if c_rows else sp.csc_matrix((0, self.nv))
        self.lo0 = np.concatenate(lo) if lo else np.zeros(0)
        self.hi0 = np.concatenate(hi) if hi else np.zeros(0)
        self.lb, self.ub = lb.ravel(), ub.ravel()
        self.layout = Layout(primal=(s,), eq=(n,), ineq=((pu + px,) if pu + px else ()))
        self.cache = {}

    def vectors(self, X, rbar) -> QPVectors:
        """The step data of every loop at states ``X (B, n)`` with windows ``rbar (B, N n)``."""
        Bn, n, m, N = len(X), self.n, self.m, self.N
        g = np.zeros((Bn, N, n + m))
        g[:, :, m:] = -(rbar.reshape(Bn, N, n) @ self.Q.T)
        b = np.zeros((Bn, N * n))
        b[:, :n] = X @ self.Ad.T
        return QPVectors(
            g=g.reshape(Bn, -1),
            b=b,
            lo=np.broadcast_to(self.lo0, (Bn, len(self.lo0))),
            hi=np.broadcast_to(self.hi0, (Bn, len(self.hi0))),
            lb=self.lb,
            ub=self.ub,
        )
