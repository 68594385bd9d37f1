"""The facet walk: the closed form's exact solve without scanning every facet (issue 28, part 3).

The closed form (`icjax.pairs.closed_form`) finds ``c* = max_{den_j > 0} num_j / den_j`` by
evaluating all ``J`` facets of ``P + O``; on the rate model's sets that is 6.7k facets, the whole
cost of a step. For a fixed ``x`` the ratios ``l_j = num_j / den_j`` are the lower hull of the
Cayley polytope seen from ``x``, so ``c*`` is reached by an ascent over the facet graph of
``P + O`` (two facets are neighbours when they share a ridge):

* **start**: the region ``c = 0`` (``x - o`` in ``O``) is tested first on ``O``'s rows (then
  ``c = 0``, ``z = 0``, exact); else the walk starts at the best of the facets with ``O``'s facet
  normals (the neighbours of the region ``c = 0``) and of the last step's final facet (the
  memory: consecutive states of a closed loop end on the same or a nearby facet);
* **ascent**: from facet ``j`` to its best neighbour while that one's ratio is larger, at most
  ``max_steps`` moves (`MAX_STEPS` by default);
* **certificate**: at the final facet ``j``, ``0 <= l_j <= 1`` and with ``c = l_j`` the best of
  its cells (the closed form's decomposition) has every weight ``>= -tol``: then ``x`` lies in
  ``c (P + p) + (1 - c)(O + o)``, so ``c* <= c``, and ``c >= c*`` because every facet's ratio is
  a lower bound: ``c = c*`` exactly, and feasible;
* **fallback** (no certificate within the cap, or ``x`` outside the sets' hull): ``c = 1``,
  ``z = x`` when ``x - p`` lies in ``P`` (checked on ``P``'s rows): a feasible decomposition, the
  outer law alone, so every guarantee that rests on ``x`` in the outer set (the invariance of
  ``Omega_v``, the safe and robust variants) still holds; it is flagged ``maxed`` (the
  controller's ``MAX_PIVOTS``) and only the optimality of ``c`` is lost. Outside ``P + p`` the
  step is infeasible, as the closed form says.

Measured (NumPy prototype, ``experiments/facet_walk.py``, the rate model's robust safe IC):
certified on 20,522 of 20,522 samples with ``0 < c* < 1``, ``c`` equal to the full scan, at
most 423 facets evaluated (mean 144 / 135 per axis) against 6.7k.

The walk's data are the closed form's (`InterpolationPair`) plus the graph (``(J, D)`` facet
indices, ``-1`` padding) and the start facets: `discover_walk` records them offline, the online
solve is pure JAX (a ``while_loop``; ``c`` is then recomputed from the final facet outside the
loop, so ``grad`` flows through ``l_j(x)`` as in the closed form). In single precision, where
the final facet's certificate fails and its best neighbour's ratio ties with it within
``1e3 eps``, that neighbour's certificate is tried (near-parallel neighbours whose order float32
rounding decides, seen on the rate model's sets). The walk is capped twice: ``max_steps`` moves and
``max_evaluations`` facet ratios (the start facets, then each expanded facet's neighbours; an
expansion that would pass it is not made): the second bounds the C step.

The C step (icjax/_c/facet_walk.c, `FacetWalkPair.c_data`) is the same walk without a last
facet (the C step keeps no state): CSR neighbours, every pair's real facets in one list (a
centrally symmetric pair's mirror facets sharing one entry), and a cell as its ``n + 1`` vertex
indices (packed, a few bits each) whose weights it solves online (the ``n - 1`` in-plane
coordinates without the normal's largest entry, Gaussian elimination with partial pivoting), so
no per-cell real is stored: on the rate model's two-axis robust safe IC 0.49 MB of flash where
the closed form's cell tables alone are 2.7 MB (``results/crazyflie/rate/embedded.md``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .._linalg import matvec
from .._validate import tolerance
from ._protocol import Method, Pair, PairPlan, PairResult, operations
from ._protocol import pad_leading as _pad
from .closed_form import (
    ClosedFormError,
    InterpolationPair,
    PairStructure,
    _first_argmax,
    _minkowski_normals,
    decompose_on_facet,
    discover_pair,
    minkowski_hull,
)

__all__ = [
    "MAX_STEPS",
    "MAX_EVALUATIONS",
    "WalkStructure",
    "FacetWalkPair",
    "WalkResult",
    "discover_walk",
    "facet_graph",
    "walk_pair",
]

#: the most moves of one walk before the fallback (the prototype's longest walk: 423 facets
#: evaluated at a mean degree of ~4, about 100 moves)
MAX_STEPS = 256
#: the most facet ratios one walk evaluates (the start facets, then each expanded facet's
#: neighbours) before the fallback: the bound that fixes the C step's worst case
MAX_EVALUATIONS = 1024


def facet_graph(normals: np.ndarray, hull: ConvexHull) -> np.ndarray:
    """``(J, D)``: the neighbours of each facet of ``P + O`` (sharing a ridge), ``-1`` padded.

    From the simplicial facets of its `minkowski_hull` and their neighbours, each simplex mapped
    to the facet of ``normals`` it lies on (`discover_pair`'s order)."""
    eq = hull.equations[:, :-1] / np.linalg.norm(hull.equations[:, :-1], axis=1, keepdims=True)
    owner = cKDTree(normals).query(eq)[1]  # the nearest unit normal: the largest dot product
    if np.min(np.sum(eq * normals[owner], axis=1)) < 1 - 1e-9:
        raise ValueError("facet walk: a simplex of the Minkowski sum's hull matches no facet")
    nbrs = np.asarray(hull.neighbors)
    edges = np.stack([np.repeat(owner, nbrs.shape[1]), owner[nbrs].ravel()], axis=1)
    edges = np.unique(edges[edges[:, 0] != edges[:, 1]], axis=0)  # sorted by facet, then neighbour
    degree = np.bincount(edges[:, 0], minlength=len(normals))
    out = np.full((len(normals), max(1, int(degree.max(initial=0)))), -1, dtype=np.int32)
    slot = np.arange(len(edges)) - np.concatenate([[0], np.cumsum(degree)[:-1]])[edges[:, 0]]
    out[edges[:, 0], slot] = edges[:, 1]
    return out


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WalkStructure(PairPlan):
    """The closed form's `PairStructure` and the walk's graph.

    Attributes
    ----------
    closed
        The facets and cells (`icjax.pairs.closed_form.PairStructure`).
    neighbours
        ``(J, D)`` facet indices, ``-1`` padding.
    start
        ``(S,)`` the facets with the inner set's facet normals (repeated as padding).
    """

    closed: PairStructure
    neighbours: np.ndarray
    start: np.ndarray
    #: the most moves of one walk (static: kept by padding, stacking and redesign)
    max_steps: int = dataclasses.field(default=MAX_STEPS, metadata=dict(static=True))
    #: the most facet ratios of one walk (static)
    max_evaluations: int = dataclasses.field(default=MAX_EVALUATIONS, metadata=dict(static=True))

    def sizes(self) -> dict:
        return {**self.closed.sizes(), "degree": int(np.shape(self.neighbours)[1]), "starts": int(np.shape(self.start)[0])}

    def pad(self, sizes: dict, restack) -> "WalkStructure":
        nb = _pad(self.neighbours, (sizes["facets"], sizes["degree"]), -1)
        start = np.asarray(self.start)
        return WalkStructure(
            closed=self.closed.pad(sizes, restack),
            neighbours=nb,
            start=np.concatenate([start, np.full(sizes["starts"] - len(start), start[0], dtype=start.dtype)]),
            max_steps=self.max_steps,
            max_evaluations=self.max_evaluations,
        )

    def key(self, name):
        return ("facet_walk", self.closed.key(name))  # the graph and the start follow from the facets

    def assemble(self, outer, V_outer, V_inner) -> "FacetWalkPair":
        return FacetWalkPair(
            pair=self.closed.assemble(outer, V_outer, V_inner),
            neighbours=jnp.asarray(self.neighbours),
            start=jnp.asarray(self.start),
            vertices=jnp.concatenate([V_outer, V_inner]),
            cell_columns=jnp.asarray(self.closed.cell_columns),
            n_outer=int(np.shape(V_outer)[0]),
            max_steps=self.max_steps,
            max_evaluations=self.max_evaluations,
        )


def discover_walk(
    V_outer: np.ndarray, V_inner: np.ndarray, max_steps: int = MAX_STEPS, max_evaluations: int = MAX_EVALUATIONS
) -> WalkStructure:
    """`discover_pair`, the facet graph and the start facets (those with the normals of the
    inner set's facets, from the hull of its vertices). Raises `ClosedFormError` where Qhull
    fails or the graph does not match the facets (as the closed form's discovery does)."""
    hull = minkowski_hull(V_outer, V_inner)  # one Qhull run for the facets and their graph
    closed = discover_pair(V_outer, V_inner, hull=hull)
    normals = _minkowski_normals(hull)  # discover_pair's facets, in its order
    try:
        eq = ConvexHull(V_inner).equations[:, :-1]
        graph = facet_graph(normals, hull)
    except (QhullError, ValueError) as err:
        raise ClosedFormError(f"facet walk: {str(err).splitlines()[0]}") from None
    eq = eq / np.linalg.norm(eq, axis=1, keepdims=True)
    start = np.unique(np.argmax(eq @ normals.T, axis=1)).astype(np.int32)
    return WalkStructure(
        closed=closed, neighbours=graph, start=start, max_steps=int(max_steps), max_evaluations=int(max_evaluations)
    )


def _ratios(pair: InterpolationPair, js, x, outer_offset, inner_offset, tol):
    """``l_j = num_j / den_j`` for the facets ``js`` (``-inf`` where ``den_j <= tol`` or ``j < 0``)."""
    j = jnp.maximum(js, 0)
    a, h_outer, h_inner = (jnp.asarray(v)[j] for v in (pair.normals, pair.h_outer, pair.h_inner))  # (a pair may hold NumPy)
    num = matvec(a, x - inner_offset) - h_inner
    den = h_outer - h_inner + matvec(a, outer_offset - inner_offset)
    pos = (den > tol) & (js >= 0)
    return jnp.where(pos, num / jnp.where(pos, den, 1.0), -jnp.inf)


def _face(pair: InterpolationPair, j, x, outer_offset, inner_offset, tol, unit):
    """``(c, z, certified)`` at facet ``j``: ``c = l_j`` clipped to ``[0, 1]`` and the best of its
    cells there; certified where that cell's weights are all ``>= -tol`` and ``l_j`` lies in
    ``[0, 1]`` (within ``unit``): then ``x`` is in ``c (P + p) + (1 - c)(O + o)``, so ``c = c*``."""
    l_j = _ratios(pair, jnp.reshape(j, (1,)), x, outer_offset, inner_offset, tol)[0]
    c = jnp.clip(l_j, 0.0, 1.0)
    z, weight = decompose_on_facet(pair, j, c, x, outer_offset, inner_offset, weight=True)
    # The cell's system is consistent only at c = l_j (x on facet j's hyperplane at level c), so a
    # clipped l_j (x beyond P + p, or l_j < 0) certifies nothing whatever the weights. l_j is
    # dimensionless (1e3 eps); the weights are pinv @ rhs, whose rounding grows with |rhs|, up to
    # the sets' size: they get the pair's tolerance (1e3 eps tol_scale). Measured: on the authors'
    # step a float64 weight of -2.27e-13 at the optimum (HiGHS's c and z), beyond 1e3 eps.
    certified = (weight >= -tol) & (l_j >= -unit) & (l_j <= 1.0 + unit)
    return c, jnp.where(c > 0.0, z, jnp.zeros_like(x)), certified


class WalkResult(NamedTuple):
    """One walk (`walk_pair`): ``c`` and ``z`` of the decomposition, ``feasible``, ``certified``
    (``c = c*`` proven), ``fell_back`` (no certificate and ``x - p`` in ``P``: the outer law),
    the final ``facet``, the ``moves`` and the facet ratios evaluated (``evaluations``)."""

    c: jax.Array
    z: jax.Array
    feasible: jax.Array
    certified: jax.Array
    fell_back: jax.Array
    facet: jax.Array
    moves: jax.Array
    evaluations: jax.Array


def walk_pair(walk: "FacetWalkPair", outer, outer_offset, inner, inner_offset, x, last) -> WalkResult:
    """The certified walk (module docstring) at ``x``; ``last`` the previous step's final facet
    (``-1``: none). The ascent stops where no neighbour is better, after ``max_steps`` moves, or
    where expanding the current facet would take the ratios evaluated (the start candidates,
    then each expanded facet's neighbours) past ``max_evaluations``: the C step's bound."""
    pair = walk.pair
    neighbours, start = jnp.asarray(walk.neighbours), jnp.asarray(walk.start)
    tol = tolerance(x.dtype, pair.tol_scale)
    at_zero = jnp.all(matvec(inner.F, x - inner_offset) <= inner.g + tol)  # x - o in O: c = 0

    xs, po, io = (jax.lax.stop_gradient(v) for v in (x, outer_offset, inner_offset))  # the loop finds j only
    ratio = lambda js: _ratios(pair, js, xs, po, io, tol)  # noqa: E731
    degree = lambda j: jnp.sum(neighbours[j] >= 0).astype(jnp.int32)  # noqa: E731
    candidates = jnp.concatenate([start, jnp.reshape(last, (1,)).astype(start.dtype)])
    r0 = ratio(candidates)
    k0, best0 = _first_argmax(r0)
    j0 = jnp.where(candidates[k0] < 0, start[0], candidates[k0])  # (no facet with den > 0: any start)
    # the start facets (and a last facet where there is one) count as evaluated
    e0 = jnp.asarray(start.shape[0], jnp.int32) + (last >= 0).astype(jnp.int32)

    def step(state):
        j, best, moves, _, evals, _, _ = state
        around = neighbours[j]
        r = ratio(around)
        k, top = _first_argmax(r)
        up = top > best
        return (
            jnp.where(up, around[k], j),
            jnp.where(up, top, best),
            moves + up.astype(moves.dtype),
            up,
            evals + degree(j),
            jnp.where(degree(j) > 0, around[k], j),  # the best neighbour (the runner)
            top,
        )

    def going(state):
        j, _, moves, up, evals, _, _ = state
        return up & (moves < walk.max_steps) & (evals + degree(j) <= walk.max_evaluations)

    zero = jnp.zeros((), jnp.int32)
    state = (j0, best0, zero, jnp.ones((), bool), e0, -jnp.ones((), jnp.int32), jnp.asarray(-jnp.inf, x.dtype))
    j, best, moves, _, evals, runner, top = jax.lax.while_loop(going, step, state)
    # The certificate at the final facet, else (in single precision) at its best neighbour where
    # their ratios tie within 1e3 eps: near-parallel neighbours whose order float32 rounding
    # decides (seen on the rate model's sets; the C step, in float, does the same). In double the
    # ties are 1e9 times narrower and the second decomposition would halve the batched rate.
    unit = 1e3 * jnp.finfo(x.dtype).eps
    c_j, z_j, cert_j = _face(pair, j, x, outer_offset, inner_offset, tol, unit)
    if jnp.finfo(x.dtype).bits > 32:
        c_r, z_r, use_r = c_j, z_j, jnp.zeros((), bool)
    else:
        c_r, z_r, cert_r = _face(pair, jnp.maximum(runner, 0), x, outer_offset, inner_offset, tol, unit)
        use_r = ~cert_j & (runner >= 0) & (runner != j) & (top >= best - unit) & cert_r
    c_walk, z_face = jnp.where(use_r, c_r, c_j), jnp.where(use_r, z_r, z_j)
    final = jnp.where(use_r, runner, j)
    certified = at_zero | cert_j | use_r  # (a walk stopped by the cap may still end optimal)
    in_outer = jnp.all(matvec(outer.F, x - outer_offset) <= outer.g + tol)
    fell_back = ~certified & in_outer  # the outer law, feasible; outside P + p the step is infeasible
    c = jnp.where(at_zero, 0.0, jnp.where(certified, c_walk, 1.0))
    z = jnp.where(at_zero, jnp.zeros_like(x), jnp.where(certified, z_face, x))
    feasible = certified | in_outer
    return WalkResult(c, z, feasible, certified, fell_back, final, moves, evals)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FacetWalkPair(Pair):
    """Online data of the walk: the closed form's `InterpolationPair`, the graph and the start.

    The memory between steps is the last final facet (an int, ``-1`` at the first step); the
    ``pivots`` of a solve are its moves; ``maxed`` is a step that took the fallback (no
    certificate, ``x - p`` in ``P``: ``c = 1``, ``z = x``; module docstring); without a
    certificate outside ``P + p`` the step is infeasible (not ``maxed``), as the scan says."""

    pair: InterpolationPair
    neighbours: jax.Array
    start: jax.Array
    #: ``(V, n)`` the outer set's vertices, then the inner's (the C step's cells index them)
    vertices: jax.Array
    #: ``(K, n+1)`` each cell's vertices (`PairStructure.cell_columns`, over ``vertices``)
    cell_columns: jax.Array
    #: how many of ``vertices`` are the outer set's (static)
    n_outer: int = dataclasses.field(metadata=dict(static=True))
    #: the most moves of one walk before the fallback (static)
    max_steps: int = dataclasses.field(default=MAX_STEPS, metadata=dict(static=True))
    #: the most facet ratios of one walk before the fallback (static)
    max_evaluations: int = dataclasses.field(default=MAX_EVALUATIONS, metadata=dict(static=True))

    SOLVER = "facet_walk"
    C_FIXED_COST = False  # the walk's loops are bounded (max_evaluations), not fixed

    def initial_memory(self, outer_rows, inner_rows, n, dtype):
        return -jnp.ones((), jnp.int32)

    def solve(self, outer, outer_offset, inner, inner_offset, x, memory) -> PairResult:
        w = walk_pair(self, outer, outer_offset, inner, inner_offset, x, memory)
        return PairResult(w.c, w.z, w.feasible, w.fell_back, w.facet, w.moves)

    def describe(self) -> dict:
        return {
            **self.pair.describe(),
            "solver": self.SOLVER,
            "degree": int(self.neighbours.shape[-1]),
            "start_facets": int(np.unique(np.asarray(self.start)).size),
        }

    @classmethod
    def c_data(cls, ctrl, precision: str = "double"):
        """The members of ``struct facet_walk`` (icjax/_c/facet_walk.c): every pair's real
        facets in one list (no padding to the largest pair), the graph and the cells as
        compressed rows over it (a cell as its ``n + 1`` vertex indices, no reals: the C solves
        its weights), the start facets, each pair's stacked vertices, and every set's rows
        padded to the largest (``0'y <= 1``). Facet ids are ``unsigned short``, the cells'
        vertex indices packed bytes (`_pack`): a ``ValueError`` where one does not fit."""
        pairs = ctrl.pairs
        n = np.shape(ctrl.A)[0]
        S = max(np.shape(q.start)[0] for q in pairs)
        NV = max(np.shape(q.vertices)[0] for q in pairs)
        NR = max(np.shape(s_.g)[0] for s_ in ctrl.sets)
        sets = [(np.asarray(s_.F), np.asarray(s_.g)) for s_ in ctrl.sets]
        limits = {(q.max_evaluations, q.max_steps) for q in pairs}
        if len(limits) != 1:
            raise ValueError(
                f"export_c: the walks of one controller must share max_evaluations and max_steps, got {sorted(limits)}"
            )
        (evals, steps) = limits.pop()
        # one list of facets, pair after pair (ids offset by the facets before), and likewise
        # of neighbours and cells; where every pair is centrally symmetric, mirror facets are
        # numbered 2h, 2h + 1 and only the even one's reals and neighbours are stored
        layouts = [_layout(q, 1e-7 if precision == "float" else 1e-13) for q in pairs]
        fold = all(lay.mirror is not None for lay in layouts)
        facets, nbr_start, nbr, cell_start, cells, start = [], [], [], [], [], []
        base = used_n = used_c = 0
        for q, lay in zip(pairs, layouts):
            order = _mirror_order(lay.mirror) if fold else np.arange(lay.count)
            new = np.empty_like(order)
            new[order] = np.arange(len(order))
            stored = order[0::2] if fold else order  # the facets whose reals and lists are kept
            nb = lay.neighbours[stored]
            degree = np.sum(nb >= 0, axis=1)
            nbr.append(base + new[nb[nb >= 0]])  # row by row: each facet's real neighbours, in order
            nbr_start.append(used_n + np.concatenate([[0], np.cumsum(degree)])[:-1])
            used_n += int(degree.sum())
            count = lay.cell_count[order]
            take = np.concatenate([np.arange(f, f + k) for f, k in zip(lay.cell_start[order], count)]).astype(int)
            cols = np.asarray(q.cell_columns)[take]
            outer = cols < q.n_outer
            if not np.all(np.any(outer, axis=1) & np.any(~outer, axis=1)):  # the C's bases need both
                raise ValueError("export_c: a facet walk cell lacks a vertex of one of its two sets")
            cells.append(cols)
            cell_start.append(used_c + np.concatenate([[0], np.cumsum(count)])[:-1])
            used_c += take.size
            facets.append(tuple(np.asarray(v)[stored] for v in (q.pair.normals, q.pair.h_outer, q.pair.h_inner)))
            start.append(_pad(base + new[np.asarray(q.start)], (S,), base + new[np.asarray(q.start)[0]]))
            base += lay.count
        cells = np.concatenate(cells)
        members = dict(
            wj=base,
            wstarts=S,
            wrows=NR,
            wverts=NV,
            wevals=int(evals),
            wsteps=int(steps),
            wcells=int(max(np.max(np.asarray(q.pair.cell_count)) for q in pairs)),
            wfold=int(fold),
            wbits=_index_bits(NV),
            normals=np.concatenate([f[0] for f in facets]),
            h_outer=np.concatenate([f[1] for f in facets]),
            h_inner=np.concatenate([f[2] for f in facets]),
            tol_scale=np.asarray([np.asarray(q.pair.tol_scale) for q in pairs]),
            nbr_start=np.concatenate([*nbr_start, [used_n]]),
            nbr=np.concatenate(nbr),
            start=np.stack(start),
            nstart=np.asarray([np.shape(q.start)[0] for q in pairs], np.int32),
            cell_start=np.concatenate([*cell_start, [used_c]]),
            cells=_pack(cells, _index_bits(NV)),
            vertices=np.stack([_pad(q.vertices, (NV,), 0) for q in pairs]),
            nouter=np.asarray([q.n_outer for q in pairs], np.int32),
            setf=np.stack([np.vstack([F, np.zeros((NR - len(g), n))]) for F, g in sets]),
            setg=np.stack([np.concatenate([g, np.ones(NR - len(g))]) for _, g in sets]),
        )
        index = ("nbr_start", "nbr", "start", "cell_start")
        for key in index:
            top = int(np.max(members[key], initial=0))
            if top > 0xFFFF or np.min(members[key], initial=0) < 0:
                raise ValueError(f"export_c: the facet walk's {key} needs indices up to {top}, over the 65535 of unsigned short")
            members[key] = np.asarray(members[key], np.int64)
        return members, {**{key: "unsigned short" for key in index}, "cells": "unsigned char", "nstart": "int", "nouter": "int"}

    @classmethod
    def c_operations(cls, ctrl) -> np.ndarray:
        """A bound on one ``facet_walk_solve`` (icjax/_c/facet_walk.c): the inner set's rows; at
        most ``E`` facet ratios, ``E`` the cap (``max_evaluations``, not below the start
        facets) or, where smaller, the start facets and every facet's neighbours once (the
        ascent expands each facet at most once) or ``max_steps + 1`` expansions of the largest
        degree; the certificates at the final facet and at its best neighbour (their cells at
        most the most of two neighbouring facets); then the costlier of the decomposition and
        the fallback's rows."""
        n = np.shape(ctrl.A)[0]
        d = n - 1
        NR = max(np.shape(s_.g)[0] for s_ in ctrl.sets)
        walks = []
        for q in ctrl.pairs:
            nb = np.asarray(q.neighbours)
            degree = np.sum(nb >= 0, axis=1)
            S = np.shape(q.start)[0]
            walks.append(
                min(max(q.max_evaluations, S), S + int(degree.sum()), S + (q.max_steps + 1) * int(degree.max(initial=0)))
            )
        E = max(walks)
        steps = max(q.max_steps for q in ctrl.pairs)
        # the cells of the two certificates: the final facet's and at most one neighbour's
        C2 = 0
        for q in ctrl.pairs:
            nb, count = np.asarray(q.neighbours), np.asarray(q.pair.cell_count)
            both = np.where(nb >= 0, count[:, None] + count[np.maximum(nb, 0)], count[:, None])
            C2 = max(C2, int(both.max(initial=0)))
        rows = NR * operations(mul=n, add=n + 1, cmp=1)  # one set's rows
        ops = operations(add=2 * n, mul=1) + rows  # x - io, po - io, tol; c = 0?
        ops = ops + E * operations(mul=2 * n, add=2 * n + 3, div=1, cmp=2)  # the ratios and their maxima
        ops = ops + operations(cmp=min(steps, E) + 1)  # is the best neighbour better?
        elim = sum((d - 1 - k) * (operations(div=1) + (d - k) * operations(mul=1, add=1)) for k in range(d))
        back = sum((d - 1 - i) * operations(mul=1, add=1) + operations(div=1) for i in range(d))
        cell = d * operations(mul=2, add=2) + operations(add=d * d) + operations(cmp=d * d) + elim + back
        cell = cell + operations(add=d, cmp=d + 3)  # base weights, their minimum, NaN?, the best cell
        # a facet's certificate: clip, rhs, the dropped coordinate, the test; and its cells
        face = operations(cmp=2, add=1) + n * operations(mul=2, add=2) + operations(cmp=2 * n) + operations(cmp=3, add=1)
        ops = ops + 2 * face + C2 * cell + operations(add=1, cmp=1)  # the final facet's, the tie, the runner's
        decompose = n * (operations(mul=2, add=1) + d * operations(mul=1, add=2)) + operations(cmp=1)
        fallback = operations(add=n) + rows
        return ops + np.maximum(decompose, fallback)


class _Layout(NamedTuple):
    """A pair's real facets for the C export: their count, neighbours (``-1`` padded), cells
    (start and count in the flat list) and mirror map (None unless centrally symmetric)."""

    count: int
    neighbours: np.ndarray
    cell_start: np.ndarray
    cell_count: np.ndarray
    mirror: np.ndarray | None


def _layout(q: "FacetWalkPair", rel: float) -> _Layout:
    """The real facets of ``q`` (padding facets, zero normals, must come last) and, where ``P``
    and ``O`` are centrally symmetric, the mirror of each facet: the facet ``m(j)`` with
    ``a_m = -a_j`` and the same support values to ``rel`` (relative: the C's folded facet
    carries its mirror's reals, so ``rel`` is below the export's rounding), an involution
    without fixed point whose neighbours are the mirrors of ``j``'s (else None: no folding)."""
    normals = np.asarray(q.pair.normals, float)
    real = np.flatnonzero(np.any(normals != 0, axis=1))
    if not np.array_equal(real, np.arange(len(real))):
        raise ValueError("export_c: the facet walk's padding facets must come last")
    J = len(real)
    a, nb = normals[:J], np.asarray(q.neighbours)[:J]
    layout = _Layout(J, nb, np.asarray(q.pair.cell_start)[:J], np.asarray(q.pair.cell_count)[:J], None)
    dist, m = cKDTree(a).query(-a)
    h = [np.asarray(v, float)[:J] for v in (q.pair.h_outer, q.pair.h_inner)]
    same = all(np.all(np.abs(v[m] - v) <= rel * (1 + np.abs(v))) for v in h)
    if not (J % 2 == 0 and np.all(dist <= rel) and same and np.array_equal(m[m], np.arange(J)) and np.all(m != np.arange(J))):
        return layout
    for j in range(J):
        if set(nb[m[j]][nb[m[j]] >= 0].tolist()) != set(m[nb[j][nb[j] >= 0]].tolist()):
            return layout
    return layout._replace(mirror=m)


def _mirror_order(mirror: np.ndarray) -> np.ndarray:
    """Old facet ids in the folded order: each facet (by increasing id) then its mirror."""
    order, seen = [], np.zeros(len(mirror), bool)
    for j in range(len(mirror)):
        if not seen[j]:
            order += [j, int(mirror[j])]
            seen[j] = seen[mirror[j]] = True
    return np.asarray(order)


def _index_bits(count: int) -> int:
    """Bits of a vertex index below ``count`` (at most 16: the C reads an index from three
    bytes)."""
    bits = max(1, int(np.ceil(np.log2(max(count, 2)))))
    if bits > 16:
        raise ValueError(f"export_c: the facet walk's pairs have {count} vertices, over the 65536 its cells can index")
    return bits


def _pack(cells: np.ndarray, bits: int) -> np.ndarray:
    """The cells' vertex indices, ``bits`` each, little-endian in ``ceil((n+1) bits / 8)`` bytes
    per cell (facet_walk.c's ``facet_walk_columns``), and two zero bytes after the last cell
    (a 24-bit read of its last index stays inside the array)."""
    K, width = cells.shape
    stride = (width * bits + 7) // 8
    value = np.zeros(K, dtype=object)
    for k in range(width):
        value = value + (cells[:, k].astype(object) << (k * bits))
    out = np.zeros(K * stride + 2, np.int64)
    for b in range(stride):
        out[np.arange(K) * stride + b] = [int(v >> (8 * b)) & 0xFF for v in value]
    return out


#: discovery of the walk: every vertex of both sets (the closed form's and the graph's)
METHOD = Method(needs_vertices=True, discover=lambda V_outer, V_inner, outer: discover_walk(V_outer, V_inner))
