"""The safety filter: project any input onto ``S(x) = {u in U : A x + B u in Omega}``.

Why it is safe (the proof, in short). ``Omega = Omega_low`` is positively invariant for
``A + B K_low`` with ``K_low Omega in U``. Hence for every ``x in Omega`` the input
``u = K_low x`` lies in ``U`` and maps ``x`` into ``Omega``: ``S(x)`` is non-empty. If
``x_0 in Omega`` and each applied input is a point of ``S(x_k)``, then ``x_{k+1} in Omega``
by the definition of ``S``; by induction ``x_k in Omega subset X`` and ``u_k in U`` for all
``k`` (constraint satisfaction), and ``S(x_k)`` stays non-empty (recursive feasibility).
Since ``Omega_low`` is the domain of IC/eIC, the interpolation LP stays feasible too.

``S(x) = {u : G u <= h(x)}`` with ``G = [F B; I; -I]``, ``h(x) = [g - F A x; u_max; -u_min]``.
For ``m = 1`` it is an interval with closed-form ends and the projection is a clip. For
``m >= 2`` the Euclidean projection is found exactly by enumerating the candidate active sets
``T`` with ``|T| <= m`` linearly independent rows (the projection onto each affine set
``G_T u = h_T``, precomputed pseudo-inverses) and keeping the closest feasible candidate:
the true projection is one of them, and every feasible candidate is at least as far away.
That costs ``O(sum_{s<=m} C(p, s))`` candidates, so it is offered for ``m <= 3``.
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

__all__ = ["SafetyFilter", "safety_filter", "FilterResult", "apply_filter", "MAX_FILTER_INPUTS"]

MAX_FILTER_INPUTS = 3


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SafetyFilter:
    """``S(x) = {u : G u <= h0 - H x}``; for ``m >= 2`` also the candidate active sets.

    Attributes:
        G: ``(p, m)`` rows ``[F B; Fu]`` (``Omega`` rows then ``U`` rows).
        H: ``(p, n)`` ``[F A; 0]``.
        h0: ``(p,)`` ``[g; gu]``.
        cand_rows: ``(T, m)`` row indices of each candidate active set (padded).
        cand_mask: ``(T, m)`` 1.0 on real rows.
        cand_pinv: ``(T, m, m)`` pseudo-inverse of ``G_T`` (columns per padded row).
        cand_proj: ``(T, m, m)`` projector ``G_T^+ G_T`` onto the row space.
    """

    G: np.ndarray
    H: np.ndarray
    h0: np.ndarray
    cand_rows: np.ndarray
    cand_mask: np.ndarray
    cand_pinv: np.ndarray
    cand_proj: np.ndarray


def safety_filter(A, B, omega: Polytope, U: Polytope) -> SafetyFilter:
    """Offline data of the filter onto ``{u in U : A x + B u in omega}``."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    F, g = np.asarray(omega.F), np.asarray(omega.g)
    Fu, gu = np.asarray(U.F), np.asarray(U.g)
    m = B.shape[1]
    if m > MAX_FILTER_INPUTS:
        raise ValueError(f"safe: the exact filter supports m <= {MAX_FILTER_INPUTS} inputs, got m = {m}")
    G = np.vstack([F @ B, Fu])
    H = np.vstack([F @ A, np.zeros((len(gu), A.shape[0]))])
    h0 = np.concatenate([g, gu])
    rows, masks, pinvs, projs = [], [], [], []
    if m >= 2:
        for size in range(1, m + 1):
            for T in itertools.combinations(range(len(h0)), size):
                GT = G[list(T)]
                if np.linalg.matrix_rank(GT, tol=1e-10 * max(1.0, np.abs(GT).max())) < size:
                    continue
                pinv = np.linalg.pinv(GT)  # (m, size)
                rows.append(list(T) + [0] * (m - size))
                masks.append([1.0] * size + [0.0] * (m - size))
                pinvs.append(np.hstack([pinv, np.zeros((m, m - size))]))
                projs.append(pinv @ GT)
    T = len(rows)
    return SafetyFilter(
        G=G,
        H=H,
        h0=h0,
        cand_rows=np.asarray(rows, dtype=np.int32).reshape(T, m),
        cand_mask=np.asarray(masks, dtype=float).reshape(T, m),
        cand_pinv=np.asarray(pinvs, dtype=float).reshape(T, m, m),
        cand_proj=np.asarray(projs, dtype=float).reshape(T, m, m),
    )


class FilterResult(NamedTuple):
    u: jax.Array  # the projection of the input onto S(x) (the input itself if S(x) is empty)
    changed: jax.Array  # bool: the filter moved the input
    empty: jax.Array  # bool: S(x) was empty (x outside Omega): nothing could be guaranteed


def apply_filter(f: SafetyFilter, x, u) -> FilterResult:
    """Euclidean projection of ``u`` onto ``S(x)`` (pure JAX, fixed cost)."""
    dtype = u.dtype
    G = jnp.asarray(f.G, dtype)
    h = jnp.asarray(f.h0, dtype) - jnp.asarray(f.H, dtype) @ x
    tol = tolerance(dtype, 1.0 + jnp.max(jnp.abs(h)))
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
        rows = jnp.asarray(f.cand_rows)
        mask = jnp.asarray(f.cand_mask, dtype)
        hT = h[rows] * mask  # (T, m)
        cand = u - jnp.einsum("tij,j->ti", jnp.asarray(f.cand_proj, dtype), u)
        cand = cand + jnp.einsum("tij,tj->ti", jnp.asarray(f.cand_pinv, dtype), hT)
        cand = jnp.concatenate([u[None, :], cand])  # "no active row" first
        feasible = jnp.all(cand @ G.T <= h + tol, axis=1)
        dist = jnp.where(feasible, jnp.sum((cand - u) ** 2, axis=1), jnp.inf)
        best = jnp.argmin(dist)
        empty = ~jnp.any(feasible)
        projected = cand[best]
    out = jnp.where(empty, u, projected)
    changed = jnp.any(jnp.abs(out - u) > tol)
    return FilterResult(u=out, changed=changed, empty=empty)
