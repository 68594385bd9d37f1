"""Exact closed-form solution of the interpolation LP (24)-(27), for any state dimension.

For polytopes ``P`` and ``O`` with offsets ``p`` and ``o`` the LP

    min c  s.t.  x = z + (x - z),  z in c (P + p),  x - z in (1 - c)(O + o),  0 <= c <= 1

(IC: ``P = Omega_v``, ``p = 0``, ``O = Omega_o``, ``o = r``; with ``z = zv`` it is LP (24)-(27))
is solved without an iterative solver. The normal fan of ``cP + (1-c)O`` does not change
with ``c in (0, 1)`` or with translation, so with the facet normals ``a_j`` of ``P + O``
(Minkowski sum) and support functions ``h_P``, ``h_O``:

    x in c(P+p) + (1-c)(O+o)  <=>  num_j <= c den_j  for all j,
    num_j = a_j'x - h_O(a_j) - a_j'o,   den_j = h_P(a_j) + a_j'p - h_O(a_j) - a_j'o,

    c* = max(0, max_{den_j>0} num_j/den_j),
    feasible <=> c* <= min(1, min_{den_j<0} num_j/den_j)  and  num_j <= 0 where den_j = 0.

The decomposition follows from the active facet ``j*``: ``x`` lies on the face
``c F_P(a) + (1-c) F_O(a)``, and every point of that face is a non-negative combination

    z = V_P lam + c p,   x - z = V_O mu + (1-c) o,   1'lam = c,   1'mu = 1 - c

over a *cell*: ``n + 1`` affinely independent vertices taken from the two faces (a basic
solution of this small feasibility system always exists, Caratheodory). Online, all cells
of ``j*`` are evaluated and the one with the largest smallest weight is kept (the cells are
stored ragged, facet by facet, so the tables hold each facet's own cells only). Everything is
fixed-size arithmetic: branch-free under ``vmap``, differentiable almost everywhere.

*Discovery* (`discover_pair`, NumPy/SciPy) finds the combinatorial structure: the facets of
``P + O`` (Qhull over pairwise vertex sums), per facet ``n - 1`` in-face vertex differences
that span it and one vertex of each face, and the cells (a triangulation of the Cayley
polytope of the two faces). Vertices are numbered ``0..V_P-1`` for ``P`` then on for ``O``
("stacked"). *Assembly* (`assemble_pair`, pure JAX) computes every array from the vertices:

    a_j = s_j cof(D_j) / |cof(D_j)|,   D_j = [v_t - v_s]_{(s,t) in edges_j}   (generalised cross
          product of the recorded differences; the orientation s_j = +-1 is recorded too)
    h_P(a_j) = a_j' v at the recorded vertex of F_P(a_j) (likewise h_O)
    cell weights = pinv([V; 1_P'; 1_O']),   cell_map = V diag(1_P) pinv,
    tol_scale = 1 + max|h_P| + max|h_O|.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError

from .._linalg import matvec
from .._validate import tolerance
from ._protocol import Method, Pair, PairPlan, PairResult, operations
from ._protocol import pad_leading as _pad

__all__ = [
    "ClosedFormError",
    "InterpolationPair",
    "PairStructure",
    "PairSolution",
    "discover_pair",
    "minkowski_hull",
    "decompose_on_facet",
    "assemble_pair",
    "solve_pair",
    "step_flops",
]

MAX_CELLS = 4096  # per facet, before giving up on a (very degenerate) face pair


class ClosedFormError(ValueError):
    """The closed form cannot be built for these sets (Qhull failed, or a facet or cell is
    numerically degenerate); ``solver="active_set"`` needs no vertices and still applies."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairStructure(PairPlan):
    """Facets and cells of an interpolation pair as (padded) int arrays over stacked vertices.

    The cells are *ragged*: one flat list, facet ``j``'s ``cell_count[j]`` cells from
    ``cell_start[j]`` on, so a face pair with hundreds of cells costs its own cells only (a
    table padded to the worst facet grew with ``J`` times that facet's count).

    Attributes
    ----------
    facet_edges
        ``(J, n-1, 2)`` in-face vertex pairs ``(s, t)`` spanning facet ``j``.
    facet_outer
        ``(J,)`` a vertex of the outer face ``F_P(a_j)``.
    facet_inner
        ``(J,)`` a vertex of the inner face ``F_O(a_j)``.
    facet_sign
        ``(J,)`` ``+-1``, the outward orientation of the cofactor normal.
    facet_valid
        ``(J,)`` False for padding facets.
    cell_start, cell_count
        ``(J,)`` where facet ``j``'s cells start in the flat list and how many it has (0 for
        padding facets).
    cell_columns
        ``(K, n+1)`` the vertices of each cell (all facets' cells, facet by facet).
    cell_valid
        ``(K,)`` False for padding cells.
    cell_slot
        ``(C,)`` ``0 .. C-1``, ``C`` the most cells of one facet: the window an online step
        reads at its active facet (its length is the only size the step's cost depends on).
    """

    facet_edges: np.ndarray
    facet_outer: np.ndarray
    facet_inner: np.ndarray
    facet_sign: np.ndarray
    facet_valid: np.ndarray
    cell_start: np.ndarray
    cell_count: np.ndarray
    cell_columns: np.ndarray
    cell_valid: np.ndarray
    cell_slot: np.ndarray

    def sizes(self) -> dict:
        return {
            "facets": int(np.shape(self.facet_edges)[0]),
            "cells": int(np.shape(self.cell_columns)[0]),
            "window": int(np.shape(self.cell_slot)[0]),
        }

    def pad(self, sizes: dict, restack) -> "PairStructure":
        J, K, C = sizes["facets"], sizes["cells"], sizes["window"]
        if C < np.shape(self.cell_slot)[0]:  # a narrower window would never read a facet's last cells
            raise ValueError(f"cannot pad a window of {np.shape(self.cell_slot)[0]} cells down to {C}")
        return PairStructure(
            facet_edges=_pad(restack(self.facet_edges), (J,), 0),
            facet_outer=_pad(self.facet_outer, (J,), 0),
            facet_inner=_pad(restack(self.facet_inner), (J,), 0),
            facet_sign=_pad(self.facet_sign, (J,), 1),
            facet_valid=_pad(self.facet_valid, (J,), False),
            cell_start=_pad(self.cell_start, (J,), 0),
            cell_count=_pad(self.cell_count, (J,), 0),
            cell_columns=_pad(restack(self.cell_columns), (K,), 0),
            cell_valid=_pad(self.cell_valid, (K,), False),
            cell_slot=np.arange(C, dtype=np.int32),
        )

    def facet_cells(self, j: int) -> np.ndarray:
        """The cells of facet ``j``: ``(cell_count[j], n+1)`` vertex indices (offline)."""
        start = int(self.cell_start[j])
        return np.asarray(self.cell_columns)[start : start + int(self.cell_count[j])]

    def key(self, name):
        """The facets as sets of named vertices, each with its cells (sets of named vertices)."""
        facets = []
        for j in np.flatnonzero(np.asarray(self.facet_valid)):
            verts = {*np.asarray(self.facet_edges[j]).ravel().tolist(), int(self.facet_outer[j]), int(self.facet_inner[j])}
            cells = frozenset(frozenset(name(int(v)) for v in cols) for cols in self.facet_cells(j))
            facets.append((frozenset(name(v) for v in verts), cells))
        return frozenset(facets)

    def assemble(self, outer, V_outer, V_inner) -> "InterpolationPair":
        return assemble_pair(self, V_outer, V_inner)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InterpolationPair(Pair):
    """Online data for interpolating between ``P`` (outer, ``c = 1``) and ``O`` (inner, ``c = 0``).

    Attributes
    ----------
    normals
        ``(J, n)`` unit facet normals ``a_j`` of ``P + O`` (zero for padding).
    h_outer
        ``(J,)`` ``h_P(a_j)``.
    h_inner
        ``(J,)`` ``h_O(a_j)``.
    cell_pinv
        ``(K, n+1, n+2)`` pseudo-inverse of ``[V; 1_P'; 1_O']``: the cell weights (ragged: facet
        ``j``'s cells from ``cell_start[j]`` on, ``cell_count[j]`` of them).
    cell_map
        ``(K, n, n+2)`` ``V diag(1_P) pinv``: ``z - c p`` from the right-hand side.
    cell_start, cell_count
        ``(J,)`` int: facet ``j``'s cells in the flat arrays.
    cell_slot
        ``(C,)`` ``0 .. C-1``: the window read at the active facet (``C`` the most cells of a facet).
    tol_scale
        ``()`` ``1 + max|h_P| + max|h_O|``, the size that tolerances scale with.
    """

    normals: jax.Array
    h_outer: jax.Array
    h_inner: jax.Array
    cell_pinv: jax.Array
    cell_map: jax.Array
    cell_start: jax.Array
    cell_count: jax.Array
    cell_slot: jax.Array
    tol_scale: jax.Array

    @property
    def n_facets(self) -> int:
        """Real facets of ``P + O`` (padding not counted; offline)."""
        return int(np.sum(np.any(np.asarray(self.normals) != 0, axis=-1)))

    @property
    def n_cells(self) -> int:
        """The most cells of one facet (the window a step reads)."""
        return self.cell_slot.shape[-1]

    @property
    def n_cells_total(self) -> int:
        """Cells of all facets (padding not counted; offline)."""
        return int(np.sum(np.asarray(self.cell_count)))

    SOLVER = "closed_form"

    def initial_memory(self, outer_rows, inner_rows, n, dtype):
        return None

    def solve(self, outer, outer_offset, inner, inner_offset, x, memory) -> PairResult:
        s = solve_pair(self, x, outer_offset, inner_offset)
        return PairResult(s.c, s.z, s.feasible, jnp.zeros((), bool), memory, jnp.zeros((), jnp.int32))

    def describe(self) -> dict:
        return {"solver": self.SOLVER, "facets": self.n_facets, "cells": int(self.n_cells), "cells_total": self.n_cells_total}

    @classmethod
    def c_data(cls, ctrl, precision: str = "double"):
        """The members of ``struct closed_form`` (icjax/_c/closed_form.c): the pairs' facets padded
        to a common count (padding is inert). With one cell per facet (``nc = 1``), cell ``j`` of
        pair ``p`` is at ``p nj + j`` and no cell selection is made (no weights, no starts, no
        counts: null pointers); with more, every pair's cells in one flat list, facet ``j``'s
        ``cell_count[p][j]`` of them from ``cell_start[p][j]`` on (not padded to the worst facet)."""
        J = max(np.shape(p.normals)[0] for p in ctrl.pairs)
        C = max(p.n_cells for p in ctrl.pairs)
        n = np.shape(ctrl.A)[0]
        members = dict(
            nj=J,
            nc=C,
            normals=np.stack([_pad(p.normals, (J,), 0) for p in ctrl.pairs]),
            h_outer=np.stack([_pad(p.h_outer, (J,), 0) for p in ctrl.pairs]),
            h_inner=np.stack([_pad(p.h_inner, (J,), 0) for p in ctrl.pairs]),
            tol_scale=np.asarray([np.asarray(p.tol_scale) for p in ctrl.pairs]),
        )
        if C == 1:  # the cell of facet j is the facet's own: laid out as the facets are
            cell_map = np.stack([_pad(np.asarray(p.cell_map)[np.asarray(p.cell_start)], (J,), 0) for p in ctrl.pairs])
            members.update(cell_start=None, cell_count=None, cell_pinv=None, cell_map=cell_map)
        else:
            starts, counts, pinv, cmap, offset = [], [], [], [], 0
            for p in ctrl.pairs:
                start, count = np.asarray(p.cell_start), np.asarray(p.cell_count)
                take = np.concatenate([np.arange(s0, s0 + k0) for s0, k0 in zip(start, count)]).astype(int)
                local = np.concatenate([[0], np.cumsum(count)[:-1]])  # the starts once padding cells are dropped
                starts.append(_pad(offset + local, (J,), 0))
                counts.append(_pad(count, (J,), 0))
                pinv.append(np.asarray(p.cell_pinv)[take])
                cmap.append(np.asarray(p.cell_map)[take])
                offset += take.size
            members.update(
                cell_start=np.stack(starts).astype(np.int32),
                cell_count=np.stack(counts).astype(np.int32),
                cell_pinv=np.concatenate(pinv),
                cell_map=np.concatenate(cmap),
            )
            assert members["cell_pinv"].shape[-2:] == (n + 1, n + 2)
        return members, {"cell_start": "int", "cell_count": "int"}

    @classmethod
    def c_operations(cls, ctrl) -> np.ndarray:
        """One ``closed_form_solve`` (icjax/_c/closed_form.c): J facets, at worst C cells at the
        active facet (the facet with the most)."""
        n = np.shape(ctrl.A)[0]
        J = max(np.shape(p.normals)[0] for p in ctrl.pairs)
        C = max(p.n_cells for p in ctrl.pairs)
        facet = operations(mul=2 * n, add=4 * n + 3)
        ops = operations(mul=1)  # tol
        ops = ops + J * (facet + operations(div=1, cmp=2))  # the coefficient: ratios and their maximum
        ops = ops + operations(cmp=2)  # the clip to [0, 1]
        ops = ops + J * (facet + operations(mul=1, add=1, cmp=1))  # feasibility, facets recomputed
        ops = ops + n * operations(mul=2, add=3) + operations(add=1)  # the right-hand side
        if C > 1:  # the cell of the active facet: weights, their minimum, the best cell
            ops = ops + C * ((n + 1) * operations(mul=n + 2, add=n + 2, cmp=1) + operations(cmp=1))
        return ops + n * operations(mul=n + 3, add=n + 3, cmp=1)  # the decomposition z


def cofactor_normal(D, xp=jnp):
    """A normal of the hyperplane spanned by the rows of ``D (..., n-1, n)``: the generalised
    cross product ``a_i = (-1)^i det(D without column i)`` (smooth, no SVD)."""
    n = D.shape[-1]
    if n == 2:
        return xp.stack([D[..., 0, 1], -D[..., 0, 0]], axis=-1)
    cols = [np.delete(np.arange(n), i) for i in range(n)]
    return xp.stack([(-1.0) ** i * xp.linalg.det(D[..., :, cols[i]]) for i in range(n)], axis=-1)


# ---------------------------------------------------------------------------- discovery
def minkowski_hull(Vp: np.ndarray, Vo: np.ndarray) -> ConvexHull:
    """Qhull's hull of all pairwise sums of ``Vp`` and ``Vo``: ``conv(Vp) + conv(Vo)``, its
    facets split into simplices (`ClosedFormError` where Qhull fails)."""
    sums = np.unique((Vp[:, None, :] + Vo[None, :, :]).reshape(-1, Vp.shape[1]), axis=0)
    try:
        return ConvexHull(sums)
    except QhullError:
        # Many coplanar sums (parallel faces) can defeat Qhull's default merging; allow wide
        # merges (every facet is verified in discover_pair).
        try:
            return ConvexHull(sums, qhull_options="Qt Q12")
        except QhullError as err:
            raise ClosedFormError(f"interpolation: Qhull failed on the Minkowski sum ({str(err).splitlines()[0]})") from None


def _minkowski_normals(hull: ConvexHull) -> np.ndarray:
    """Unit facet normals of the Minkowski sum from its `minkowski_hull` (simplices merged)."""
    normals = hull.equations[:, :-1]
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    # Qhull splits non-simplicial facets into simplices: merge equal normals.
    _, idx = np.unique(np.round(normals, 9), axis=0, return_index=True)
    return normals[np.sort(idx)]


def _cells(points: np.ndarray, outer: np.ndarray, normal: np.ndarray) -> list:
    """Mixed cells covering ``c face_p + (1-c) face_o`` for every ``c in [0, 1]`` (Cayley trick).

    ``points`` are the face vertices, ``outer`` marks those of ``face_p``. The Cayley polytope
    ``conv({(y, 1) : y in face_p} U {(y, 0) : y in face_o})`` (``y`` in coordinates of the facet
    hyperplane) is ``n``-dimensional; its slice at height ``c`` is ``c face_p + (1-c) face_o``,
    so the simplices of a triangulation that touch both heights are cells whose slices cover
    the facet. Returns the cells as index arrays into ``points``.
    """
    n = normal.size
    basis = np.linalg.svd(normal[None, :])[2][1:]  # (n-1, n), orthonormal basis of normal-perp
    coords = points @ basis.T
    spread = max(1.0, float(np.ptp(coords))) if coords.size else 1.0
    cayley = np.hstack([coords, spread * outer[:, None]])
    try:
        simplices = [np.arange(n + 1)] if len(cayley) == n + 1 else Delaunay(cayley, qhull_options="Qbb Qc Qz Q12 Qt").simplices
    except QhullError as err:
        raise ClosedFormError(f"interpolation: Qhull failed on the cells of a facet ({str(err).splitlines()[0]})") from None
    cells = []
    for s in simplices:
        mask = outer[s]
        if mask.all() or not mask.any():
            continue
        system = np.vstack([points[s].T, mask, 1.0 - mask])  # (n+2, n+1)
        sv = np.linalg.svd(system, compute_uv=False)
        if sv[-1] > 1e-10 * sv[0]:  # a flat simplex of the triangulation covers nothing
            cells.append(np.asarray(s))
    if len(cells) > MAX_CELLS:
        raise ClosedFormError(f"interpolation: a facet needs {len(cells)} > {MAX_CELLS} cells")
    return cells


def _spanning_edges(points: np.ndarray, n_outer: int, n: int, tol: float = 1e-7) -> list:
    """``n - 1`` index pairs (within one face) whose differences span the facet, well conditioned.

    Candidates are differences from each face's first vertex; each accepted one must keep the
    chosen set's smallest singular value above ``tol`` of the largest (longest first).
    """
    cand = [(0, i) for i in range(1, n_outer)] + [(n_outer, i) for i in range(n_outer + 1, len(points))]
    diffs = [points[t] - points[s] for s, t in cand]
    chosen, rows = [], []
    for k in np.argsort([-np.linalg.norm(d) for d in diffs], kind="stable"):
        sv = np.linalg.svd(np.vstack(rows + [diffs[k]]), compute_uv=False)
        if sv[-1] > tol * sv[0]:
            chosen.append(cand[k])
            rows.append(diffs[k])
        if len(chosen) == n - 1:
            break
    return chosen


def _orthogonal_edges(points: np.ndarray, n_outer: int, n: int) -> list:
    """``n - 1`` index pairs (within one face) chosen greedily for conditioning: each the in-face
    difference (over all pairs of a face's vertices) with the largest part orthogonal to those
    chosen before. The fallback of `_spanning_edges`, whose candidates from each face's first
    vertex can all be nearly parallel (a face whose vertices lie close to a line, as on the
    rate model's robust sets)."""
    groups = (range(n_outer), range(n_outer, len(points)))
    cand = [(s, t) for g in groups for i, s in enumerate(g) for t in list(g)[i + 1 :]]
    if not cand:
        return []
    residual = np.array([points[t] - points[s] for s, t in cand])
    chosen = []
    for _ in range(n - 1):
        k = int(np.argmax(np.linalg.norm(residual, axis=1)))
        u = residual[k] / max(np.linalg.norm(residual[k]), 1e-300)
        chosen.append(cand[k])
        residual = residual - np.outer(residual @ u, u)
    return chosen


def discover_pair(Vp: np.ndarray, Vo: np.ndarray, tol: float = 1e-9, hull: ConvexHull | None = None) -> PairStructure:
    """The structure of the closed-form solve for ``x in c conv(Vp) + (1-c) conv(Vo)``.

    ``Vp``, ``Vo``: vertices of two bounded, full-dimensional polytopes in ``R^n``, ``n >= 2``,
    in the order of their `SetStructure` (the stacked numbering). Every facet is verified:
    its recorded edges must reproduce Qhull's normal. ``hull``: their `minkowski_hull`, if the
    caller has it already (the facets come in its order).
    """
    n = Vp.shape[1]
    if n < 2 or Vo.shape[1] != n:
        raise ValueError("interpolation: both polytopes must live in the same R^n with n >= 2")
    V = np.vstack([Vp, Vo])
    normals = _minkowski_normals(minkowski_hull(Vp, Vo) if hull is None else hull)
    hp_all, ho_all = normals @ Vp.T, normals @ Vo.T
    scale = max(1.0, np.abs(V).max())
    edges, outer_v, inner_v, signs, cells = [], [], [], [], []
    for j, a in enumerate(normals):
        idx_p = np.flatnonzero(hp_all[j] >= hp_all[j].max() - tol * scale)
        idx_o = len(Vp) + np.flatnonzero(ho_all[j] >= ho_all[j].max() - tol * scale)
        face = np.concatenate([idx_p, idx_o])  # stacked vertex indices of the face pair
        span = np.vstack([V[idx_p[1:]] - V[idx_p[0]], V[idx_o[1:]] - V[idx_o[0]]])
        if np.linalg.matrix_rank(span, tol=1e-7 * scale) != n - 1:
            raise ClosedFormError(
                f"interpolation: Qhull returned a facet of P + O that is not (n-1)-dimensional "
                f"(normal {a}); the sets are numerically too degenerate"
            )
        for choose in (_spanning_edges, _orthogonal_edges):  # the first rule where it verifies (its results stay as they were)
            e = [(face[s], face[t]) for s, t in choose(V[face], len(idx_p), n)]
            cof = cofactor_normal(np.array([V[t] - V[s] for s, t in e]), np) if len(e) == n - 1 else np.zeros(n)
            sign = 1 if cof @ a >= 0 else -1
            if np.abs(sign * cof / max(np.linalg.norm(cof), 1e-300) - a).max() <= 1e-6:
                break
        else:
            raise ClosedFormError(f"interpolation: no well-conditioned edges span facet {j} of P + O (degenerate sets)")
        c = [face[s] for s in _cells(V[face], (face < len(Vp)).astype(float), a)]
        if not c:
            raise ClosedFormError(f"interpolation: facet {j} of the Minkowski sum has no cell (degenerate)")
        edges.append(e)
        outer_v.append(idx_p[0])
        inner_v.append(idx_o[0])
        signs.append(sign)
        cells.append(c)
    J, C = len(normals), max(len(c) for c in cells)
    count = np.array([len(c) for c in cells], dtype=np.int32)
    return PairStructure(
        facet_edges=np.asarray(edges, dtype=np.int32).reshape(J, n - 1, 2),
        facet_outer=np.asarray(outer_v, dtype=np.int32),
        facet_inner=np.asarray(inner_v, dtype=np.int32),
        facet_sign=np.asarray(signs, dtype=np.int8),
        facet_valid=np.ones(J, dtype=bool),
        cell_start=np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int32),
        cell_count=count,
        cell_columns=np.concatenate([np.asarray(c, dtype=np.int32).reshape(-1, n + 1) for c in cells]),
        cell_valid=np.ones(int(count.sum()), dtype=bool),
        cell_slot=np.arange(C, dtype=np.int32),
    )


def step_flops(ps: PairStructure) -> int:
    """Floating-point operations of one `solve_pair` on this structure: ``2 (J n + C (n+1)(n+2))``
    (facet ratios, then the window of ``C`` cells at the active facet: the facet with the most
    cells sets the cost of every step)."""
    J, C = np.shape(ps.facet_valid)[0], np.shape(ps.cell_slot)[0]
    n = np.shape(ps.cell_columns)[-1] - 1
    return int(2 * (J * n + (C * (n + 1) * (n + 2) if C > 1 else 0) + n * (n + 2)))


# ---------------------------------------------------------------------------- assembly (JAX)
def assemble_pair(ps: PairStructure, V_outer, V_inner) -> InterpolationPair:
    """Every array of the pair from the vertices of the two sets (pure JAX; see module docstring)."""
    V = jnp.concatenate([V_outer, V_inner])
    n = V.shape[1]
    fvalid = ps.facet_valid
    D = V[ps.facet_edges[..., 1]] - V[ps.facet_edges[..., 0]]  # (J, n-1, n)
    D = jnp.where(fvalid[:, None, None], D, jnp.eye(n - 1, n, dtype=V.dtype))  # padding: no 0/0
    cof = cofactor_normal(D) * ps.facet_sign[:, None]
    normals = jnp.where(fvalid[:, None], cof / jnp.linalg.norm(cof, axis=1, keepdims=True), 0.0)
    h_outer = jnp.where(fvalid, jnp.sum(normals * V[ps.facet_outer], axis=1), 0.0)
    h_inner = jnp.where(fvalid, jnp.sum(normals * V[ps.facet_inner], axis=1), 0.0)

    cvalid = ps.cell_valid  # (K,), the cells of all facets
    is_outer = ((ps.cell_columns < V_outer.shape[0]) & cvalid[:, None]).astype(V.dtype)  # (K, n+1)
    points = jnp.where(cvalid[:, None, None], jnp.swapaxes(V[ps.cell_columns], -1, -2), 0.0)  # (K, n, n+1)
    system = jnp.concatenate([points, is_outer[:, None, :], 1.0 - is_outer[:, None, :]], axis=-2)
    # Padding cells get a harmless full-rank system (then zeroed), so no NaN reaches grad.
    system = jnp.where(cvalid[:, None, None], system, jnp.eye(n + 2, n + 1, dtype=V.dtype))
    pinv = jnp.where(cvalid[:, None, None], jnp.linalg.pinv(system), 0.0)
    return InterpolationPair(
        normals=normals,
        h_outer=h_outer,
        h_inner=h_inner,
        cell_pinv=pinv,
        cell_map=jnp.einsum("cnk,ck,ckl->cnl", points, is_outer, pinv),
        cell_start=jnp.asarray(ps.cell_start),
        cell_count=jnp.asarray(ps.cell_count),
        cell_slot=jnp.asarray(ps.cell_slot),
        tol_scale=1.0 + jnp.max(jnp.abs(h_outer)) + jnp.max(jnp.abs(h_inner)),
    )


# ---------------------------------------------------------------------------- the online solve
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


def decompose_on_facet(pair: InterpolationPair, j, c, x, outer_offset, inner_offset, weight: bool = False):
    """``(z, w)``: the decomposition on facet ``j`` at ``c`` by the best of its cells (the one
    whose smallest weight is largest), ``z = V_P lam + c p``; ``w`` that smallest weight when
    ``weight`` (else None where a facet has one cell: no weights are computed)."""
    # weights = pinv @ [x - c p - (1-c) o; c; 1 - c]. Products of tiny per-sample matrices are
    # written as broadcast-and-sum: under vmap a batched dot of (3 x 4) matrices runs element by
    # element on CPU. (jnp views: a pair may hold NumPy arrays, e.g. a design taken to the
    # host, and NumPy cannot be indexed by a traced facet)
    rhs = jnp.concatenate([x - c * outer_offset - (1.0 - c) * inner_offset, jnp.stack([c, 1.0 - c])])
    cell_map, start = jnp.asarray(pair.cell_map), jnp.asarray(pair.cell_start)[j]
    if pair.n_cells == 1 and not weight:
        best, top = start, None  # generic facets (always in 2-D): one cell, no selection
    else:
        # A contiguous window of C cells holding the facet's (a slice, not a gather: at the end
        # of the flat list it starts earlier), the slots outside the facet's masked.
        slot = jnp.asarray(pair.cell_slot)
        first = jnp.clip(start, 0, cell_map.shape[0] - slot.shape[0])
        weights = jnp.sum(jax.lax.dynamic_slice_in_dim(jnp.asarray(pair.cell_pinv), first, slot.shape[0]) * rhs, axis=-1)
        own = (first + slot >= start) & (first + slot < start + jnp.asarray(pair.cell_count)[j])
        score = jnp.where(own, jnp.min(weights, axis=1), -jnp.inf)  # (C,)
        k, top = _first_argmax(score)
        best = first + k
    return jnp.sum(cell_map[best] * rhs, axis=-1) + c * outer_offset, top


def solve_pair(pair: InterpolationPair, x, outer_offset, inner_offset) -> PairSolution:
    """Closed-form optimum of ``min c`` s.t. ``x in c(P + outer_offset) + (1-c)(O + inner_offset)``.

    Pure JAX, fixed cost ``O(J n + C n^2)``; the pair's arrays must have the dtype of ``x``.
    If infeasible, ``feasible`` is False and ``c, z`` are still finite (the clipped
    coefficient and its decomposition attempt).
    """
    a = pair.normals
    num = matvec(a, x - inner_offset) - pair.h_inner
    den = pair.h_outer - pair.h_inner + matvec(a, outer_offset - inner_offset)
    # One tolerance per pair: offsets (references) live inside the sets, so the set size is the
    # scale (a per-sample tolerance was measured to cost 20% of the closed loop).
    tol = tolerance(x.dtype, pair.tol_scale)
    pos = den > tol
    j_star, c_raw = _first_argmax(jnp.where(pos, num / jnp.where(pos, den, 1.0), -jnp.inf))
    c = jnp.clip(c_raw, 0.0, 1.0)
    # Feasible iff x in c P' + (1-c) O' at the clipped optimum: num_j <= c den_j for all j
    # (covers den_j < 0, den_j = 0 and c_raw > 1 at once).
    feasible = jnp.all(num <= c * den + tol)

    z_face, _ = decompose_on_facet(pair, j_star, c, x, outer_offset, inner_offset)
    # c = 0: nothing on the outer side (x - inner_offset in O, the high-gain region).
    z = jnp.where(c > 0.0, z_face, jnp.zeros_like(x))
    return PairSolution(c=c, z=z, feasible=feasible)


#: discovery of the closed form: every vertex of both sets, then `discover_pair`
METHOD = Method(needs_vertices=True, discover=lambda V_outer, V_inner, outer: discover_pair(V_outer, V_inner))
