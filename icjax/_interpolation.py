"""Exact closed-form solution of the interpolation LP (24)-(27), for any state dimension.

For polytopes ``P`` and ``O`` with offsets ``p`` and ``o`` the LP

    min c  s.t.  x = z + (x - z),  z in c (P + p),  x - z in (1 - c)(O + o),  0 <= c <= 1

(IC: ``P = Omega_v``, ``p = 0``, ``O = Omega_o``, ``o = r``; with ``z = zv`` it is LP (24)-(27))
is solved without an iterative solver. The normal fan of ``cP + (1-c)O`` does not change
with ``c in (0, 1)`` or with translation, so with the facet normals ``a_j`` of ``P + O``
(Minkowski sum, found offline by Qhull over pairwise vertex sums) and support functions
``h_P``, ``h_O``:

    x in c(P+p) + (1-c)(O+o)  <=>  num_j <= c den_j  for all j,
    num_j = a_j'x - h_O(a_j) - a_j'o,   den_j = h_P(a_j) + a_j'p - h_O(a_j) - a_j'o,

    c* = max(0, max_{den_j>0} num_j/den_j),
    feasible <=> c* <= min(1, min_{den_j<0} num_j/den_j)  and  num_j <= 0 where den_j = 0.

The decomposition follows from the active facet ``j*``: ``x`` lies on the face
``c F_P(a) + (1-c) F_O(a)``, and every point of that face is a non-negative combination

    z = V_P lam + c p,   x - z = V_O mu + (1-c) o,   1'lam = c,   1'mu = 1 - c

over a *cell*: ``n + 1`` affinely independent vertices taken from the two faces (a basic
solution of this small feasibility system always exists, Caratheodory). Each facet's cells
and the pseudo-inverses of their ``(n+2) x (n+1)`` systems are precomputed; online, all cells
of ``j*`` are evaluated and the one with the largest smallest weight is kept. Everything is
fixed-size arithmetic: branch-free under ``vmap``, differentiable almost everywhere.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError

from ._linalg import matvec
from ._polytope import Polytope
from ._validate import tolerance

__all__ = ["InterpolationPair", "interpolation_pair", "PairSolution", "solve_pair", "max_cells"]

max_cells = 4096  # per facet, before giving up on a (very degenerate) face pair


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InterpolationPair:
    """Offline data for interpolating between ``P`` (outer, ``c = 1``) and ``O`` (inner, ``c = 0``).

    Attributes:
        normals: ``(J, n)`` unit facet normals ``a_j`` of ``P + O``.
        h_outer: ``(J,)`` ``h_P(a_j)``.
        h_inner: ``(J,)`` ``h_O(a_j)``.
        cell_points: ``(J, C, n, n+1)`` the cell's vertices (columns), from ``P`` or ``O``.
        cell_is_outer: ``(J, C, n+1)`` 1.0 where the column is a vertex of ``P``.
        cell_pinv: ``(J, C, n+1, n+2)`` pseudo-inverse of ``[V; 1_P'; 1_O']``: the cell weights.
        cell_map: ``(J, C, n, n+2)`` ``V diag(1_P) pinv``: ``z - c p`` from the right-hand side.
        cell_valid: ``(J, C)`` False for padding.
        tol_scale: scalar ``1 + max|h_P| + max|h_O|``, the size that tolerances scale with.

    Combinatorial structure (static; ``icjax.redesign`` rebuilds every array above from the
    two H-representations with it, as a differentiable function of the sets). Vertices are
    numbered ``0..len(outer_vertex_rows)-1`` for ``P``, then on for ``O`` ("stacked").

        outer_vertex_rows: per vertex of ``P``, the ``n`` rows of ``P``'s H-representation
            whose intersection it is (``F[rows] v = g[rows]``).
        inner_vertex_rows: the same for ``O``.
        facet_outer_vertices: per facet ``j``, the (stacked) indices of the vertices of
            ``F_P(a_j)``; ``h_outer[j] = a_j' v`` at the first one.
        facet_inner_vertices: the same for ``F_O(a_j)``.
        facet_edges: per facet, ``n - 1`` pairs ``(s, t)`` of stacked indices (within one
            face) whose differences ``v_t - v_s`` span the facet's hyperplane.
        cell_columns: per facet, per valid cell, the ``n + 1`` stacked vertex indices of the
            columns of ``cell_points``.
    """

    normals: np.ndarray
    h_outer: np.ndarray
    h_inner: np.ndarray
    cell_points: np.ndarray
    cell_is_outer: np.ndarray
    cell_pinv: np.ndarray
    cell_map: np.ndarray
    cell_valid: np.ndarray
    tol_scale: np.ndarray
    outer_vertex_rows: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    inner_vertex_rows: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    facet_outer_vertices: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    facet_inner_vertices: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    facet_edges: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    cell_columns: tuple = dataclasses.field(default=(), metadata=dict(static=True))

    @property
    def n_facets(self) -> int:
        return self.normals.shape[0]

    @property
    def n_cells(self) -> int:
        return self.cell_valid.shape[1]


def _minkowski_normals(Vp: np.ndarray, Vo: np.ndarray) -> np.ndarray:
    """Unit facet normals of ``conv(Vp) + conv(Vo)`` (Qhull on all pairwise sums, merged)."""
    sums = np.unique((Vp[:, None, :] + Vo[None, :, :]).reshape(-1, Vp.shape[1]), axis=0)
    try:
        hull = ConvexHull(sums)
    except QhullError:
        # Many coplanar sums (parallel faces) can defeat Qhull's default merging; allow wide
        # merges and let interpolation_pair verify every facet it gets.
        hull = ConvexHull(sums, qhull_options="Qt Q12")
    normals = hull.equations[:, :-1]
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    # Qhull splits non-simplicial facets into simplices: merge equal normals.
    _, idx = np.unique(np.round(normals, 9), axis=0, return_index=True)
    return normals[np.sort(idx)]


def _cells(face_p: np.ndarray, face_o: np.ndarray, normal: np.ndarray):
    """Mixed cells covering ``c face_p + (1-c) face_o`` for every ``c in [0, 1]`` (Cayley trick).

    The Cayley polytope ``conv({(y, 1) : y in face_p} U {(y, 0) : y in face_o})`` (``y`` in
    coordinates of the facet hyperplane, ``n-1`` of them) is ``n``-dimensional; its slice at
    height ``c`` is ``c face_p + (1-c) face_o``, so the simplices of any triangulation of it
    that touch both heights are cells whose slices cover the facet: ``n+1`` affinely
    independent columns, one block from each face. Each cell is ``(points, mask, pinv,
    indices)`` with ``indices`` into ``[face_p; face_o]``.
    """
    n = normal.size
    basis = np.linalg.svd(normal[None, :])[2][1:]  # (n-1, n), orthonormal basis of normal-perp
    coords = np.vstack([face_p, face_o]) @ basis.T
    spread = max(1.0, float(np.ptp(coords))) if coords.size else 1.0
    height = np.r_[np.ones(len(face_p)), np.zeros(len(face_o))]
    cayley = np.hstack([coords, spread * height[:, None]])
    if len(cayley) == n + 1:
        simplices = [np.arange(n + 1)]
    else:
        simplices = Delaunay(cayley, qhull_options="Qbb Qc Qz Q12 Qt").simplices
    points = np.vstack([face_p, face_o])
    cells = []
    for s in simplices:
        mask = height[s]
        if mask.all() or not mask.any():
            continue
        system = np.vstack([points[s].T, mask, 1.0 - mask])  # (n+2, n+1)
        sv = np.linalg.svd(system, compute_uv=False)
        if sv[-1] <= 1e-10 * sv[0]:
            continue  # a flat simplex of the triangulation covers nothing
        cells.append((points[s].T, mask, np.linalg.pinv(system), tuple(int(i) for i in s)))
    if len(cells) > max_cells:
        raise ValueError(f"interpolation: a facet needs {len(cells)} > {max_cells} cells")
    return cells


def _vertex_rows(P: Polytope, V: np.ndarray, tol: float):
    """Per vertex, ``n`` linearly independent rows of ``P`` active at it (the most active first).

    A simple vertex has exactly ``n`` active rows; at a degenerate one (more than ``n``) any
    independent ``n`` of them define it, chosen greedily by increasing residual. None if some
    vertex has no such rows (numerically degenerate): the structure is then not recorded.
    """
    F, g = np.asarray(P.F, dtype=float), np.asarray(P.g, dtype=float)
    norms = np.linalg.norm(F, axis=1)
    F, g = F / norms[:, None], g / norms  # residuals and ranks in unit rows
    n = F.shape[1]
    scale = max(1.0, float(np.abs(V).max()))
    out = []
    for v in V:
        resid = np.abs(F @ v - g)
        chosen = []
        for i in np.argsort(resid, kind="stable"):
            if resid[i] > 1e3 * tol * scale:
                break
            trial = F[chosen + [int(i)]]
            if np.linalg.matrix_rank(trial, tol=1e-9) == len(chosen) + 1:
                chosen.append(int(i))
            if len(chosen) == n:
                break
        if len(chosen) < n:
            return None
        out.append(tuple(chosen))
    return tuple(out)


def _spanning_edges(face_p: np.ndarray, face_o: np.ndarray, n: int, tol: float) -> tuple:
    """``n - 1`` pairs of (stacked-face) indices whose differences span the facet, well conditioned.

    Candidates are differences within one face (from its first vertex); each accepted one
    must keep the chosen set's smallest singular value above ``tol`` of the largest.
    """
    cand = [(0, i) for i in range(1, len(face_p))]
    cand += [(len(face_p), len(face_p) + i) for i in range(1, len(face_o))]
    points = np.vstack([face_p, face_o])
    diffs = [points[t] - points[s] for s, t in cand]
    # Longest differences first: they give the best-conditioned normal.
    order = np.argsort([-np.linalg.norm(d) for d in diffs], kind="stable")
    chosen, rows = [], []
    for k in order:
        trial = np.vstack(rows + [diffs[k]])
        sv = np.linalg.svd(trial, compute_uv=False)
        if sv[-1] > tol * sv[0]:
            chosen.append(cand[k])
            rows.append(diffs[k])
        if len(chosen) == n - 1:
            break
    return tuple(chosen)


def interpolation_pair(outer: Polytope, inner: Polytope, tol: float = 1e-9) -> InterpolationPair:
    """Precompute the closed-form solve for ``x in c outer + (1-c) inner`` (offsets given online).

    ``outer`` and ``inner`` must be bounded, full-dimensional polytopes in the same ``R^n``,
    ``n >= 2``.
    """
    Vp, Vo = outer.vertices(), inner.vertices()
    n = Vp.shape[1]
    if n < 2 or Vo.shape[1] != n:
        raise ValueError("interpolation_pair: both polytopes must live in the same R^n with n >= 2")
    normals = _minkowski_normals(Vp, Vo)
    hp_all, ho_all = normals @ Vp.T, normals @ Vo.T
    h_outer, h_inner = hp_all.max(axis=1), ho_all.max(axis=1)
    scale = max(1.0, np.abs(Vp).max(), np.abs(Vo).max())
    per_facet, faces, edges = [], [], []
    for j in range(len(normals)):
        idx_p = np.flatnonzero(hp_all[j] >= h_outer[j] - tol * scale)
        idx_o = np.flatnonzero(ho_all[j] >= h_inner[j] - tol * scale)
        face_p, face_o = Vp[idx_p], Vo[idx_o]
        stacked = np.concatenate([idx_p, len(Vp) + idx_o])  # face index -> stacked vertex index
        faces.append((stacked, len(idx_p)))
        span = np.vstack([face_p[1:] - face_p[0], face_o[1:] - face_o[0]])
        if np.linalg.matrix_rank(span, tol=1e-7 * scale) != n - 1:
            raise ValueError(
                f"interpolation_pair: Qhull returned a facet of P + O that is not (n-1)-dimensional "
                f"(normal {normals[j]}); the sets are numerically too degenerate"
            )
        cells = _cells(face_p, face_o, normals[j])
        if not cells:
            raise ValueError(f"interpolation_pair: facet {j} of the Minkowski sum has no cell (degenerate)")
        per_facet.append(cells)
        edges.append(tuple((int(stacked[a]), int(stacked[b])) for a, b in _spanning_edges(face_p, face_o, n, 1e-7)))
    C = max(len(c) for c in per_facet)
    J = len(normals)
    points = np.zeros((J, C, n, n + 1))
    is_outer = np.zeros((J, C, n + 1))
    pinv = np.zeros((J, C, n + 1, n + 2))
    valid = np.zeros((J, C), dtype=bool)
    for j, cells in enumerate(per_facet):
        for i, (pts, mask, pv, _) in enumerate(cells):
            points[j, i], is_outer[j, i], pinv[j, i], valid[j, i] = pts, mask, pv, True
    cell_map = np.einsum("jcnk,jck,jckl->jcnl", points, is_outer, pinv)
    tol_scale = np.asarray(1.0 + np.abs(h_outer).max() + np.abs(h_inner).max())
    # The combinatorial structure, for icjax.redesign (left empty where it is not well defined).
    rows_p, rows_o = _vertex_rows(outer, Vp, tol), _vertex_rows(inner, Vo, tol)
    structure = {}
    if rows_p is not None and rows_o is not None and all(len(e) == n - 1 for e in edges):
        structure = dict(
            outer_vertex_rows=rows_p,
            inner_vertex_rows=rows_o,
            facet_outer_vertices=tuple(tuple(int(i) for i in st[:k]) for st, k in faces),
            facet_inner_vertices=tuple(tuple(int(i) for i in st[k:]) for st, k in faces),
            facet_edges=tuple(edges),
            cell_columns=tuple(
                tuple(tuple(int(st[i]) for i in cell[3]) for cell in cells) for cells, (st, _) in zip(per_facet, faces)
            ),
        )
    return InterpolationPair(normals, h_outer, h_inner, points, is_outer, pinv, cell_map, valid, tol_scale, **structure)


class PairSolution(NamedTuple):
    """Optimum of the pair LP: ``x = z + (x - z)``, ``z = c x_outer``, ``x - z = (1-c) x_inner``."""

    c: jax.Array  # the smallest feasible coefficient (clipped to [0, 1])
    z: jax.Array  # c * x_outer
    feasible: jax.Array  # bool


def _first_argmax(values):
    """Index of the first maximum. Two plain reductions: XLA's CPU ``argmax`` (a variadic
    reduce) measured 4x slower than this in the closed loop."""
    top = jnp.max(values)
    idx = jnp.arange(values.shape[0])
    return jnp.min(jnp.where(values == top, idx, values.shape[0] - 1)), top


def solve_pair(pair: InterpolationPair, x, outer_offset, inner_offset) -> PairSolution:
    """Closed-form optimum of ``min c`` s.t. ``x in c(P + outer_offset) + (1-c)(O + inner_offset)``.

    Pure JAX, fixed cost ``O(J n + C n^2)``. If infeasible, ``feasible`` is False and ``c, z``
    are still finite (the clipped coefficient and its decomposition attempt).
    """
    dtype = x.dtype
    a = jnp.asarray(pair.normals, dtype)
    shift = matvec(a, outer_offset - inner_offset)
    h_outer, h_inner = jnp.asarray(pair.h_outer, dtype), jnp.asarray(pair.h_inner, dtype)
    num = matvec(a, x - inner_offset) - h_inner
    den = h_outer - h_inner + shift
    # One tolerance per pair: offsets (references) live inside the sets, so the set size is the
    # scale (a per-sample tolerance was measured to cost 20% of the closed loop).
    tol = tolerance(dtype, jnp.asarray(pair.tol_scale, dtype))
    pos = den > tol
    j_star, c_raw = _first_argmax(jnp.where(pos, num / jnp.where(pos, den, 1.0), -jnp.inf))
    c = jnp.clip(c_raw, 0.0, 1.0)
    # Feasible iff x in c P' + (1-c) O' at the clipped optimum: num_j <= c den_j for all j
    # (covers den_j < 0, den_j = 0 and c_raw > 1 at once).
    feasible = jnp.all(num <= c * den + tol)

    # Decomposition on the active facet j*: weights = pinv @ [x - c p - (1-c) o; c; 1 - c].
    rhs = jnp.concatenate([x - c * outer_offset - (1.0 - c) * inner_offset, jnp.stack([c, 1.0 - c])])
    # Products of tiny per-sample matrices are written as broadcast-and-sum: under vmap a
    # batched dot of (3 x 4) matrices runs element by element on CPU.
    if pair.n_cells == 1:
        best = 0  # generic facets (always in 2-D): one cell, no selection
    else:
        weights = jnp.sum(jnp.asarray(pair.cell_pinv, dtype)[j_star] * rhs, axis=-1)  # (C, n+1)
        score = jnp.where(jnp.asarray(pair.cell_valid)[j_star], jnp.min(weights, axis=1), -jnp.inf)
        best, _ = _first_argmax(score)
    z_face = jnp.sum(jnp.asarray(pair.cell_map, dtype)[j_star, best] * rhs, axis=-1) + c * outer_offset
    # c = 0: nothing on the outer side (x - inner_offset in O, the high-gain region).
    z = jnp.where(c > 0.0, z_face, jnp.zeros_like(x))
    return PairSolution(c=c, z=z, feasible=feasible)
