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
loop, so ``grad`` flows through ``l_j(x)`` as in the closed form). The C export of this kind is
not written yet (`FacetWalkPair.c_data` raises).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .._linalg import matvec
from .._validate import tolerance
from ._protocol import Method, Pair, PairPlan, PairResult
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

__all__ = ["MAX_STEPS", "WalkStructure", "FacetWalkPair", "discover_walk", "facet_graph", "walk_pair"]

#: the most moves of one walk before the fallback (the prototype's longest walk: 423 facets
#: evaluated at a mean degree of ~4, about 100 moves)
MAX_STEPS = 256


def facet_graph(normals: np.ndarray, hull: ConvexHull) -> np.ndarray:
    """``(J, D)``: the neighbours of each facet of ``P + O`` (sharing a ridge), ``-1`` padded.

    From the simplicial facets of its `minkowski_hull` and their neighbours, each simplex mapped
    to the facet of ``normals`` it lies on (`discover_pair`'s order)."""
    eq = hull.equations[:, :-1] / np.linalg.norm(hull.equations[:, :-1], axis=1, keepdims=True)
    owner = np.argmax(eq @ normals.T, axis=1)
    if np.min(np.sum(eq * normals[owner], axis=1)) < 1 - 1e-9:
        raise ValueError("facet walk: a simplex of the Minkowski sum's hull matches no facet")
    around = [set() for _ in range(len(normals))]
    for s, nbrs in enumerate(hull.neighbors):
        for t in nbrs:
            if owner[s] != owner[t]:
                around[owner[s]].add(int(owner[t]))
    D = max(1, max(len(a) for a in around))
    out = np.full((len(normals), D), -1, dtype=np.int32)
    for j, a in enumerate(around):
        out[j, : len(a)] = sorted(a)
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
        )

    def key(self, name):
        return ("facet_walk", self.closed.key(name))  # the graph and the start follow from the facets

    def assemble(self, outer, V_outer, V_inner) -> "FacetWalkPair":
        return FacetWalkPair(
            pair=self.closed.assemble(outer, V_outer, V_inner),
            neighbours=jnp.asarray(self.neighbours),
            start=jnp.asarray(self.start),
            max_steps=self.max_steps,
        )


def discover_walk(V_outer: np.ndarray, V_inner: np.ndarray, max_steps: int = MAX_STEPS) -> WalkStructure:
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
    return WalkStructure(closed=closed, neighbours=graph, start=start, max_steps=int(max_steps))


def _ratios(pair: InterpolationPair, js, x, outer_offset, inner_offset, tol):
    """``l_j = num_j / den_j`` for the facets ``js`` (``-inf`` where ``den_j <= tol`` or ``j < 0``)."""
    j = jnp.maximum(js, 0)
    a, h_outer, h_inner = (jnp.asarray(v)[j] for v in (pair.normals, pair.h_outer, pair.h_inner))  # (a pair may hold NumPy)
    num = matvec(a, x - inner_offset) - h_inner
    den = h_outer - h_inner + matvec(a, outer_offset - inner_offset)
    pos = (den > tol) & (js >= 0)
    return jnp.where(pos, num / jnp.where(pos, den, 1.0), -jnp.inf)


def walk_pair(walk: "FacetWalkPair", outer, outer_offset, inner, inner_offset, x, last):
    """The certified walk (module docstring) at ``x``: ``(c, z, feasible, certified, fell_back,
    final facet, moves)``; ``last`` the previous step's final facet (``-1``: none); ``fell_back``:
    no certificate and ``x - p`` in ``P`` (the outer law was used)."""
    pair = walk.pair
    neighbours, start = jnp.asarray(walk.neighbours), jnp.asarray(walk.start)
    tol = tolerance(x.dtype, pair.tol_scale)
    at_zero = jnp.all(matvec(inner.F, x - inner_offset) <= inner.g + tol)  # x - o in O: c = 0

    xs, po, io = (jax.lax.stop_gradient(v) for v in (x, outer_offset, inner_offset))  # the loop finds j only
    ratio = lambda js: _ratios(pair, js, xs, po, io, tol)  # noqa: E731
    candidates = jnp.concatenate([start, jnp.reshape(last, (1,)).astype(start.dtype)])
    r0 = ratio(candidates)
    k0, best0 = _first_argmax(r0)
    j0 = jnp.where(candidates[k0] < 0, start[0], candidates[k0])  # (no facet with den > 0: any start)

    def step(state):
        j, best, moves, _ = state
        around = neighbours[j]
        r = ratio(around)
        k, top = _first_argmax(r)
        up = top > best
        return jnp.where(up, around[k], j), jnp.where(up, top, best), moves + up.astype(moves.dtype), up

    def going(state):
        return state[3] & (state[2] < walk.max_steps)

    j, _, moves, _ = jax.lax.while_loop(going, step, (j0, best0, jnp.zeros((), jnp.int32), jnp.ones((), bool)))
    l_j = _ratios(pair, jnp.reshape(j, (1,)), x, outer_offset, inner_offset, tol)[0]
    c_walk = jnp.clip(l_j, 0.0, 1.0)
    z_walk, weight = decompose_on_facet(pair, j, c_walk, x, outer_offset, inner_offset, weight=True)
    # The cell's system is consistent only at c = l_j (x on facet j's hyperplane at level c), so a
    # clipped l_j (x beyond P + p, or l_j < 0) certifies nothing whatever the weights. The weights
    # and l_j are dimensionless: their tolerance does not grow with the sets.
    unit = 1e3 * jnp.finfo(x.dtype).eps
    in_range = (l_j >= -unit) & (l_j <= 1.0 + unit)
    certified = at_zero | ((weight >= -unit) & in_range)  # (a walk stopped by the cap may still end optimal)
    in_outer = jnp.all(matvec(outer.F, x - outer_offset) <= outer.g + tol)
    fell_back = ~certified & in_outer  # the outer law, feasible; outside P + p the step is infeasible
    c = jnp.where(at_zero, 0.0, jnp.where(certified, c_walk, 1.0))
    z_face = jnp.where(c_walk > 0.0, z_walk, jnp.zeros_like(x))
    z = jnp.where(at_zero, jnp.zeros_like(x), jnp.where(certified, z_face, x))
    feasible = certified | in_outer
    return c, z, feasible, certified, fell_back, j, moves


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
    #: the most moves of one walk before the fallback (static)
    max_steps: int = dataclasses.field(default=MAX_STEPS, metadata=dict(static=True))

    SOLVER = "facet_walk"

    def initial_memory(self, outer_rows, inner_rows, n, dtype):
        return -jnp.ones((), jnp.int32)

    def solve(self, outer, outer_offset, inner, inner_offset, x, memory) -> PairResult:
        c, z, feasible, _, fell_back, j, moves = walk_pair(self, outer, outer_offset, inner, inner_offset, x, memory)
        return PairResult(c, z, feasible, fell_back, j, moves)

    def describe(self) -> dict:
        return {
            **self.pair.describe(),
            "solver": self.SOLVER,
            "degree": int(self.neighbours.shape[-1]),
            "start_facets": int(np.unique(np.asarray(self.start)).size),
        }

    @classmethod
    def c_data(cls, ctrl):
        raise NotImplementedError("export_c: the facet walk has no C template yet; design with solver='closed_form'")

    @classmethod
    def c_operations(cls, ctrl) -> np.ndarray:
        raise NotImplementedError("the facet walk has no C template yet")


#: discovery of the walk: every vertex of both sets (the closed form's and the graph's)
METHOD = Method(needs_vertices=True, discover=lambda V_outer, V_inner, outer: discover_walk(V_outer, V_inner))
