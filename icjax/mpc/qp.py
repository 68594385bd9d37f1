"""The QP every MPC step solves, in one standard form shared by both formulations and every backend.

    min_z  1/2 z'Hz + g'z   s.t.   A z = b,   lo <= C z <= hi,   lb <= z <= ub.

A formulation (`CondensedQP`, `SparseQP`) fixes ``H, A, C`` and the bounds that do not move for
one horizon length ``N``; a step only forms the vectors (`QPVectors`) from ``x_k`` and the
reference window. Both formulations start ``z`` with ``u_k``, so the applied input is
``z[:m]`` whatever the form. Any part may be empty (no equalities in the condensed form, no
rows ``C`` when ``X`` and ``U`` are boxes in the sparse form).

A `Layout` says how each vector is cut into prediction stages, so that a solution can be
shifted by one stage into the next step's warm start (primal and multipliers alike).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from .._polytope import Polytope

__all__ = ["QPVectors", "Layout", "two_sided", "box_bounds", "tightening", "shift"]


class QPVectors(NamedTuple):
    """The step data of ``B`` QPs: ``g (B, nv)``, ``b (B, neq)``, ``lo, hi (B, nin)``; the variable
    bounds ``lb, ub (nv,)`` are fixed per horizon (``-inf``/``inf`` where a variable is free)."""

    g: np.ndarray
    b: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lb: np.ndarray
    ub: np.ndarray


class Layout(NamedTuple):
    """Stage blocks of each vector, as a tuple of block sizes per group (a group is ``N`` stages
    of one block size, groups concatenated): the primal ``z`` (and the box multipliers), the
    equality rows and the rows of ``C``."""

    primal: tuple
    eq: tuple
    ineq: tuple


def shift(prev: np.ndarray, groups: tuple, N_prev: int, N: int) -> np.ndarray:
    """The warm start of one vector: in each group drop the first stage of ``prev (B, ...)``,
    repeat the last, keep ``N`` stages; ``(B, N * sum(groups))``."""
    out, start = [], 0
    for block in groups:
        stages = prev[:, start : start + N_prev * block].reshape(prev.shape[0], N_prev, block)
        start += N_prev * block
        stages = stages[:, 1:] if N_prev > 1 else stages
        if stages.shape[1] < N:
            stages = np.concatenate([stages, np.repeat(stages[:, -1:], N - stages.shape[1], axis=1)], axis=1)
        out.append(stages[:, :N].reshape(prev.shape[0], -1))
    return np.concatenate(out, axis=1) if out else prev[:, :0]


def two_sided(P: Polytope) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``F x <= g`` as ``lo <= D x <= hi`` with unit rows; opposite facets share one row.

    A box ``[I; -I] x <= [ub; -lb]`` becomes ``lb <= I x <= ub``: half the constraint rows.
    Rows without an opposite get ``lo = -inf``.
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


def box_bounds(D, lo, hi) -> Optional[tuple[np.ndarray, np.ndarray]]:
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


def tightening(D, Ac, W_vertices, stages: int) -> np.ndarray:
    """``t[l, i] = sum_{s<l} h_W(D_i Ac^s)`` for ``l = 0 .. stages`` (``h_W`` over the vertices of ``W``):
    what the rows ``D`` lose at prediction step ``l`` to the disturbances of the steps before."""
    t = np.zeros((stages + 1, D.shape[0]))
    rows = np.asarray(D, dtype=float)
    for l in range(1, stages + 1):
        t[l] = t[l - 1] + np.max(rows @ W_vertices.T, axis=1)
        rows = rows @ Ac
    return t


class Constraints(NamedTuple):
    """``X`` and ``U`` of one problem as the MPC uses them: two-sided unit rows ``lo <= D v <= hi``,
    the per-coordinate box when the set is one (else None), and the tightening per prediction
    step ``(t_lo, t_hi)`` of shape ``(stages + 1, rows)`` (zeros when nominal)."""

    D: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    box: Optional[tuple]
    t_lo: np.ndarray
    t_hi: np.ndarray

    @classmethod
    def of(cls, P: Polytope, stages: int, tight=None) -> "Constraints":
        D, lo, hi = two_sided(P)
        t_lo, t_hi = (np.zeros((stages + 1, len(lo))),) * 2 if tight is None else tight
        return cls(D, lo, hi, box_bounds(D, lo, hi), t_lo, t_hi)

    def rows(self, stages) -> tuple[np.ndarray, np.ndarray]:
        """Tightened ``(lo, hi)`` of the rows at the prediction steps ``stages``, stage-major."""
        return (
            np.concatenate([self.lo + self.t_lo[l] for l in stages]) if len(stages) else self.lo[:0],
            np.concatenate([self.hi - self.t_hi[l] for l in stages]) if len(stages) else self.hi[:0],
        )

    def bounds(self, stages) -> tuple[np.ndarray, np.ndarray]:
        """The same as per-coordinate bounds (``self.box`` must exist): ``D`` is a signed permutation."""
        lo, hi = self.rows(stages)
        n = self.D.shape[1]
        coord = np.tile(np.argmax(np.abs(self.D), axis=1), len(stages)) + np.repeat(np.arange(len(stages)) * n, n)
        sign = np.tile(np.sign(self.D[np.arange(n), np.argmax(np.abs(self.D), axis=1)]), len(stages))
        lb, ub = np.empty(len(lo)), np.empty(len(lo))
        lb[coord] = np.where(sign > 0, lo, -hi)
        ub[coord] = np.where(sign > 0, hi, -lo)
        return lb, ub
