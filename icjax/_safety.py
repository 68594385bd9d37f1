"""The safety filter: project any input onto ``S(x) = {u in U : A x + B u in Omega}``.

Why it is safe (the proof, in short). ``Omega = Omega_low`` is positively invariant for
``A + B K_low`` with ``K_low Omega in U``. Hence for every ``x in Omega`` the input
``u = K_low x`` lies in ``U`` and maps ``x`` into ``Omega``: ``S(x)`` is non-empty. If
``x_0 in Omega`` and each applied input is a point of ``S(x_k)``, then ``x_{k+1} in Omega``
by the definition of ``S``; by induction ``x_k in Omega subset X`` and ``u_k in U`` for all
``k`` (constraint satisfaction), and ``S(x_k)`` stays non-empty (recursive feasibility).
Since ``Omega_low`` is the domain of IC/eIC, the interpolation LP stays feasible too.

With disturbances ``x+ = A x + B u + w``, ``w in W``: ``Omega`` is the *robust* set, so
``(A + B K_low) x + w in Omega`` for every ``w in W`` and ``K_low x in U`` for ``x in Omega``.
The filter projects onto ``S_W(x) = {u in U : A x + B u + W subset Omega}`` (each row of
``Omega`` tightened by ``h_W``), which contains ``K_low x`` and is therefore non-empty on
``Omega``; any ``u in S_W(x_k)`` gives ``x_{k+1} in Omega`` whatever ``w_k in W``, and the same
induction holds for every disturbance sequence in ``W``.

``S(x) = {u : G u <= h(x)}`` with ``G = [Fu; F B]``, ``h(x) = [gu; g - F A x]`` (the rows of
``U`` first, so that padding the set's rows leaves every row index of ``U`` in place). For
``m = 1`` it is an interval with closed-form ends and the projection is a clip. For ``m >= 2``
the Euclidean projection is found exactly by enumerating the candidate active sets ``T`` with
``|T| <= m`` linearly independent rows (the projection onto each affine set ``G_T u = h_T``,
pseudo-inverses ``G_T^+ = G_T' (G_T G_T')^{-1}``) and keeping the closest feasible candidate:
the true projection is one of them, and every feasible candidate is at least as far away.
That costs ``O(sum_{s<=m} C(p, s))`` candidates, so it is offered for ``m <= 3``.

*Discovery* (`discover_filter`) enumerates the candidate row sets (int arrays); *assembly*
(`assemble_filter`, pure JAX) builds ``G, H, h0`` and the pseudo-inverses from the set's rows.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope
from ._validate import tolerance

__all__ = ["SafetyFilter", "FilterStructure", "discover_filter", "assemble_filter", "apply_filter", "MAX_FILTER_INPUTS"]

MAX_FILTER_INPUTS = 3


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FilterStructure:
    """Candidate active sets of the projection (``m >= 2``; empty for ``m = 1``).

    Attributes
    ----------
    cand_rows
        ``(T, m)`` row indices into ``G`` of each candidate (padded with 0).
    cand_mask
        ``(T, m)`` True on real rows; a padding candidate has none.
    """

    cand_rows: np.ndarray
    cand_mask: np.ndarray


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SafetyFilter:
    """``S(x) = {u : G u <= h0 - H x}`` and the candidate projections.

    Attributes
    ----------
    G
        ``(p, m)`` rows ``[Fu; F B]``.
    H
        ``(p, n)`` ``[0; F A]``.
    h0
        ``(p,)`` ``[gu; g]``.
    cand_rows
        ``(T, m)`` row indices of each candidate active set.
    cand_mask
        ``(T, m)`` 1.0 on real rows.
    cand_pinv
        ``(T, m, m)`` ``G_T^+`` (columns per padded row, zero for padding).
    cand_proj
        ``(T, m, m)`` projector ``G_T^+ G_T`` onto the row space.
    """

    G: jax.Array
    H: jax.Array
    h0: jax.Array
    cand_rows: jax.Array
    cand_mask: jax.Array
    cand_pinv: jax.Array
    cand_proj: jax.Array


def _rows(A, B, omega: Polytope, U: Polytope, xp, W_vertices=None):
    """``G, H, h0`` of ``S(x)``; with disturbances the rows of ``omega`` are tightened by
    ``h_W(F_j) = max_{w in W} F_j w`` (``S_W(x) = {u in U : A x + B u + W in omega}``)."""
    F, g = xp.asarray(omega.F), xp.asarray(omega.g)
    Fu, gu = xp.asarray(U.F), xp.asarray(U.g)
    if W_vertices is not None:
        g = g - xp.max(F @ xp.asarray(W_vertices, F.dtype).T, axis=1)
    G = xp.concatenate([Fu, F @ B])
    H = xp.concatenate([xp.zeros((Fu.shape[0], A.shape[0]), F.dtype), F @ A])
    return G, H, xp.concatenate([gu, g])


def discover_filter(A, B, omega: Polytope, U: Polytope) -> FilterStructure:
    """The candidate active sets of the projection onto ``{u in U : A x + B u in omega}``."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    m = B.shape[1]
    if m > MAX_FILTER_INPUTS:
        raise ValueError(f"safe: the exact filter supports m <= {MAX_FILTER_INPUTS} inputs, got m = {m}")
    G, _, _ = _rows(A, B, omega, U, np)
    rows, masks = [], []
    if m >= 2:
        for size in range(1, m + 1):
            for T in itertools.combinations(range(G.shape[0]), size):
                GT = G[list(T)]
                if np.linalg.matrix_rank(GT, tol=1e-10 * max(1.0, np.abs(GT).max())) == size:
                    rows.append(list(T) + [0] * (m - size))
                    masks.append([True] * size + [False] * (m - size))
    return FilterStructure(
        cand_rows=np.asarray(rows, dtype=np.int32).reshape(len(rows), m),
        cand_mask=np.asarray(masks, dtype=bool).reshape(len(rows), m),
    )


def assemble_filter(fs: FilterStructure, A, B, omega: Polytope, U: Polytope, W_vertices=None) -> SafetyFilter:
    """The filter's arrays for the rows of ``omega`` (pure JAX); robust with ``W_vertices``."""
    F = jnp.asarray(omega.F)
    A, B = jnp.asarray(A, F.dtype), jnp.asarray(B, F.dtype)
    G, H, h0 = _rows(A, B, omega, U, jnp, W_vertices)
    mask = jnp.asarray(fs.cand_mask, F.dtype)
    GT = G[fs.cand_rows] * mask[..., None]  # (T, m, m), zero rows for padding
    # G_T G_T' + diag(1 - mask) is invertible and leaves the padded columns of G_T^+ zero.
    eye = jnp.eye(B.shape[1], dtype=F.dtype)
    gram = jnp.einsum("tim,tjm->tij", GT, GT) + eye * (1.0 - mask)[:, None, :]
    pinv = jnp.swapaxes(jnp.linalg.solve(gram, GT), -1, -2)  # G_T' gram^{-1} (gram symmetric)
    return SafetyFilter(G=G, H=H, h0=h0, cand_rows=fs.cand_rows, cand_mask=mask, cand_pinv=pinv, cand_proj=pinv @ GT)


class FilterResult(NamedTuple):
    u: jax.Array  # the projection of the input onto S(x) (the input itself if S(x) is empty)
    changed: jax.Array  # bool: the filter moved the input
    empty: jax.Array  # bool: S(x) was empty (x outside Omega): nothing could be guaranteed


def apply_filter(f: SafetyFilter, x, u) -> FilterResult:
    """Euclidean projection of ``u`` onto ``S(x)`` (pure JAX, fixed cost)."""
    G = f.G
    h = f.h0 - f.H @ x
    tol = tolerance(u.dtype, 1.0 + jnp.max(jnp.abs(h)))
    if u.shape[0] == 1:
        gcol = G[:, 0]
        pos, neg = gcol > tol, gcol < -tol
        safe = jnp.where(pos | neg, gcol, 1.0)
        hi = jnp.min(jnp.where(pos, h / safe, jnp.inf))
        lo = jnp.max(jnp.where(neg, h / safe, -jnp.inf))
        flat_ok = jnp.all(jnp.where(pos | neg, True, h >= -tol))
        empty = (lo > hi + tol) | ~flat_ok
        projected = jnp.clip(u, lo, jnp.maximum(lo, hi))
    else:
        hT = h[f.cand_rows] * f.cand_mask  # (T, m)
        cand = u - jnp.einsum("tij,j->ti", f.cand_proj, u) + jnp.einsum("tij,tj->ti", f.cand_pinv, hT)
        cand = jnp.concatenate([u[None, :], cand])  # "no active row" first
        feasible = jnp.all(cand @ G.T <= h + tol, axis=1)
        dist = jnp.where(feasible, jnp.sum((cand - u) ** 2, axis=1), jnp.inf)
        empty = ~jnp.any(feasible)
        projected = cand[jnp.argmin(dist)]
    out = jnp.where(empty, u, projected)
    changed = jnp.any(jnp.abs(out - u) > tol)
    return FilterResult(u=out, changed=changed, empty=empty)
