"""Maximal positively invariant set of ``x+ = (A + B K) x`` under ``x in X``, ``K x in U``.

Algorithm 1 of the paper (Gilbert and Tan, 1991): with ``Ac = A + BK`` and the base rows
``F0 = [Fx; Fu K]``, ``g0 = [gx; gu]``,

    O_t = {x : F0 Ac^s x <= g0, s = 0..t},   O_inf = O_t at the first t with O_{t+1} = O_t,

checked by one LP (HiGHS) per candidate row ``F0[i] Ac^{t+1}``: a row that does not cut the
current set is implied by it and is never added, so the H-representation stays small. The
result keeps its *structure*, which base row ``i`` and power ``t`` each facet came from, so
that ``invariant_facets`` can re-evaluate the facets as a differentiable function of ``K``
(rows normalised to unit length in both places).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope, _linprog

__all__ = ["InvariantSet", "max_invariant_set", "invariant_facets"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InvariantSet(Polytope):
    """A maximal positively invariant set, with the structure of its facets.

    Row ``j`` is ``F0[base_rows[j]] Ac^powers[j] / norm`` with ``F0 = [Fx; Fu K]``.
    ``iterations`` is the ``t`` at which Algorithm 1 stopped. ``X`` and ``U`` are the
    constraint sets it was built from (kept so that ``invariant_facets`` / ``icjax.redesign``
    can re-evaluate the rows for another gain without the problem at hand; None if unknown).
    """

    base_rows: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    powers: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    iterations: int = dataclasses.field(default=0, metadata=dict(static=True))
    X: Optional[Polytope] = None
    U: Optional[Polytope] = None

    def __repr__(self) -> str:
        return f"InvariantSet(n={self.F.shape[1]}, facets={self.F.shape[0]}, iterations={self.iterations})"


def _base_rows(K, X: Polytope, U: Polytope, xp=np):
    F0 = xp.concatenate([xp.asarray(X.F), xp.asarray(U.F) @ K], axis=0)
    g0 = xp.concatenate([xp.asarray(X.g), xp.asarray(U.g)])
    return F0, g0


def max_invariant_set(A, B, K, X: Polytope, U: Polytope, max_iter: int = 500, tol: float = 1e-9) -> InvariantSet:
    """Algorithm 1: the maximal positively invariant set of ``A + BK`` in ``X`` with ``Kx in U``.

    Returns an ``InvariantSet`` (a ``Polytope``) in minimal H-representation with unit rows.
    Raises ``ValueError`` if ``A + BK`` is not Schur stable, or if the set has not converged
    within ``max_iter`` steps (then it is not finitely determined, or converges too slowly).
    """
    A, B, K = (np.asarray(a, dtype=float) for a in (A, B, K))
    B = B.reshape(A.shape[0], -1)
    K = K.reshape(B.shape[1], A.shape[0])
    Ac = A + B @ K
    rho = max(abs(np.linalg.eigvals(Ac)))
    if rho >= 1.0:
        raise ValueError(f"K: A + B K is not Schur stable (spectral radius {rho:.6g}); no bounded invariant set")
    F0, g0 = _base_rows(K, X, U)
    norms0 = np.linalg.norm(F0, axis=1)
    if np.any(norms0 == 0):
        raise ValueError("X/U: a constraint row (or a row of Fu K) is zero")

    rows = [(i, 0) for i in range(len(g0))]
    F_cur, g_cur = F0 / norms0[:, None], g0 / norms0
    power = np.eye(A.shape[0])
    for t in range(1, max_iter + 1):
        power = power @ Ac
        cand = F0 @ power
        added = False
        for i in range(len(g0)):
            norm = np.linalg.norm(cand[i])
            if norm <= 1e-14 * norms0[i]:
                if g0[i] < 0:
                    raise ValueError("X/U: the invariant set is empty")
                continue  # Ac^t has killed this direction: the row reads 0 <= g
            a, b = cand[i] / norm, g0[i] / norm
            res = _linprog(-a, F_cur, g_cur)
            if res.status != 0:
                raise ValueError(f"X/U: invariant-set LP failed at t={t} ({res.message})")
            if -res.fun > b + tol * max(1.0, abs(b)):
                F_cur, g_cur = np.vstack([F_cur, a]), np.append(g_cur, b)
                rows.append((i, t))
                added = True
        if not added:
            break
    else:
        raise ValueError(
            f"max_invariant_set did not converge within max_iter={max_iter} steps "
            f"(spectral radius of A+BK = {rho:.6g}); raise max_iter or check the design"
        )
    keep = ~Polytope(F_cur, g_cur).redundant_rows(tol)
    kept = [rows[j] for j in np.flatnonzero(keep)]
    return InvariantSet(
        F=F_cur[keep],
        g=g_cur[keep],
        base_rows=tuple(int(i) for i, _ in kept),
        powers=tuple(int(p) for _, p in kept),
        iterations=t,
        X=Polytope(np.asarray(X.F, dtype=float), np.asarray(X.g, dtype=float)),
        U=Polytope(np.asarray(U.F, dtype=float), np.asarray(U.g, dtype=float)),
    )


def invariant_facets(structure: InvariantSet, A, B, K, X: Polytope, U: Polytope):
    """Re-evaluate ``(F, g)`` of ``structure`` for a new gain ``K`` (pure JAX, differentiable).

    Row ``j`` is ``F0(K)[i_j] (A + B K)^{t_j}`` normalised to unit length, ``g0[i_j]`` scaled
    alike. Valid while the combinatorial structure does not change (near the design ``K``).
    """
    A, B = jnp.asarray(A), jnp.asarray(B)
    Ac = A + B @ K
    F0, g0 = _base_rows(K, X, U, xp=jnp)
    t_max = max(structure.powers, default=0)

    def next_power(Pw, _):
        return Pw @ Ac, Pw

    _, powers = jax.lax.scan(next_power, jnp.eye(A.shape[0], dtype=Ac.dtype), None, length=t_max + 1)
    base = np.asarray(structure.base_rows, dtype=int)
    rows = jnp.einsum("jn,jnk->jk", F0[base], powers[np.asarray(structure.powers, dtype=int)])
    norms = jnp.linalg.norm(rows, axis=1)
    return rows / norms[:, None], g0[base] / norms
