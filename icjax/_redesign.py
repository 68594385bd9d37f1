"""Re-evaluate a designed controller for new LQR weights, its combinatorial structure frozen.

The offline design (``design_ic`` / ``design_eic`` / ``design_lqr``) makes discrete choices
with LPs and Qhull: which rows the invariant sets keep, which rows meet at each vertex,
which vertex pairs span each facet of the Minkowski sum, how each facet is cut into cells.
Given those choices, every array of the controller is a smooth function of the weights:

    (Q, R) -> P (DARE (5), implicit JVP) -> K, Ac, S^{-1}B'        (``tracking_lqr``)
    K -> rows  F0(K)[i_j] Ac^{t_j} / |.|,  g0[i_j] / |.|            (as ``invariant_facets``)
    (F, g) -> vertices  v = F[rows_v]^{-1} g[rows_v]                 (n x n solve per vertex)
    vertices -> normal of facet j:  a_j = +-cof(D_j) / |cof(D_j)|,   D_j = [v_t - v_s]_{(s,t) in edges_j}
               (the generalised cross product of the n-1 recorded in-face differences; the
               sign is the design's, sign(a_design' cof))
    h_P(a_j) = a_j' v at a recorded vertex v of the face F_P(a_j) (likewise h_O)
    cells -> columns from recorded vertex indices, ``pinv([V; 1_P'; 1_O'])`` (full column
             rank: JAX's pinv, whose JVP holds at constant rank),
             ``cell_map = V diag(1_P) pinv``, ``tol_scale = 1 + max|h_P| + max|h_O|``
    safety filter:  G = [F B; Fu],  H = [F A; 0],  h0 = [g; gu],
             candidate pseudo-inverses  G_T^+ = G_T' (G_T G_T')^{-1}  (independent rows).

``redesign`` evaluates this chain in pure JAX (``jit``/``grad``/``vmap``). The structure is
read from the static fields recorded at design time (``InvariantSet.base_rows/powers``,
``InterpolationPair.outer_vertex_rows .. cell_columns``), or from a ``Structure`` of int
arrays (``dynamic``): a controller padded to fixed sizes plus its structure as *data*, so that
one compiled loss serves every structure that fits the sizes (a tuner re-designs often; a
recompile of the closed-loop gradient costs ~10 s, a step ~20 ms). Padding is inert: zero
rows ``0'x <= 1`` in the sets and filter, zero facets (``den = 0``, ``num = 0``), invalid cells.

At the design weights ``redesign`` returns the designed controller: every leaf to < 1e-10 on
the paper's plant (worst: ``cell_pinv``, where NumPy's and JAX's pseudo-inverses of a cell
differ by ~eps * cond), ~1e-11 relative to the leaf's size on other plants. It is exact as
long as the structure is the one a fresh design at the new weights finds: ``structure_of``
gives a canonical, order-free key of it and ``structure_changed(old, new)`` compares two
designs. Call it under ``jit``: eagerly it dispatches hundreds of small ops (seconds).

Where the tuning loss ``J(theta) = tracking_cost(simulate(redesign(ctrl, w(theta)), x0, r))``
is not smooth (it is piecewise smooth; ``jax.grad`` returns the gradient of the piece that
contains ``theta``):

* **saturation**: ``u = clip(u_raw, U)``, a kink whenever some step's input reaches a bound;
* **the active facet / cell**: ``c = max_j num_j / den_j`` and the cell of largest smallest
  weight (first argmax): kinks where the maximiser switches at some step of the run;
* **the coefficient clip** ``c in [0, 1]``, the ``c > 0`` switch into the high-gain region,
  the infeasible fallback and, in safe variants, the filter's active bound;
* **the set structure**: when a weight change adds or drops a row of an invariant set, a
  vertex or facet of the Minkowski sum, or re-triangulates a face, the frozen structure is
  no longer the design's; ``redesign`` still returns a smooth function, but not the
  controller ``design_*`` builds (a row that is now needed is missing, a vertex formula
  gives a point that is no longer a vertex). On the paper's plant a 1% change of ``Qv`` can
  already drop two nearly redundant rows of ``Omega_low``.

The first four are switches at one step of one trajectory, each on a hypersurface in weight
space: the loss is continuous with kinks (jumps only where a step turns infeasible), and
almost every ``theta`` has a neighbourhood free of them, where the gradient is exact and a
central finite difference with a smaller step agrees. The tuner
(``experiments/tune_weights.py``) copes with the fifth by running the offline design at every
new iterate and continuing from the fresh design whenever ``structure_changed`` says so, and
with the kinks as a first-order stochastic optimiser does (Adam's moment averaging, no line
search; a step whose design fails is shortened).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._controllers import EICController, ICController, SaturatedLQR
from ._interpolation import InterpolationPair
from ._invariant import InvariantSet
from ._lqr import TrackingLQR, tracking_lqr
from ._polytope import Polytope
from ._safety import SafetyFilter

__all__ = [
    "redesign",
    "structure_of",
    "structure_changed",
    "Structure",
    "SetStructure",
    "PairStructure",
    "static_structure",
    "dynamic",
    "sizes_of",
    "grow_sizes",
]


# ---------------------------------------------------------------------------- structure as data
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SetStructure:
    """Rows of an invariant set: row ``j`` is ``F0[base[j]] Ac^power[j]`` (unit), if ``valid[j]``.

    ``t_max`` (static) bounds ``power``: the table ``Ac^0 .. Ac^t_max`` is built once."""

    base: np.ndarray
    power: np.ndarray
    valid: np.ndarray
    t_max: int = dataclasses.field(metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairStructure:
    """Vertices, facets and cells of an interpolation pair, as (padded) int arrays.

    Vertices are stacked: ``0..n_outer-1`` of the outer set, then the inner set's.
    ``facet_edges (J, n-1, 2)``: in-face vertex pairs spanning facet ``j``;
    ``facet_outer/inner (J,)``: one vertex of each face; ``cell_columns (J, C, n+1)``."""

    outer_rows: np.ndarray
    outer_valid: np.ndarray
    inner_rows: np.ndarray
    inner_valid: np.ndarray
    facet_edges: np.ndarray
    facet_outer: np.ndarray
    facet_inner: np.ndarray
    facet_valid: np.ndarray
    cell_columns: np.ndarray
    cell_valid: np.ndarray
    n_outer: int = dataclasses.field(metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Structure:
    """The structure of a controller: its sets and pairs by field name (``omega_low``, ``pair``...)."""

    sets: dict
    pairs: dict


def _set_names(controller) -> tuple:
    if isinstance(controller, ICController):
        return ("omega_high", "omega_low")
    if isinstance(controller, EICController):
        return ("omega_high", "omega_mid", "omega_low")
    if isinstance(controller, SaturatedLQR):
        return ("omega_low",)
    raise TypeError(f"expected an IC, eIC or saturated-LQR controller, got {type(controller).__name__}")


def _pair_names(controller) -> dict:
    """Pair field -> (outer set field, inner set field)."""
    if isinstance(controller, ICController):
        return {"pair": ("omega_low", "omega_high")}
    if isinstance(controller, EICController):
        return {"pair_low_mid": ("omega_low", "omega_mid"), "pair_mid_high": ("omega_mid", "omega_high")}
    return {}


def _static_set(S: InvariantSet) -> SetStructure:
    if not isinstance(S, InvariantSet) or not S.base_rows:
        raise ValueError("redesign: an invariant set records no row structure (padded? pass structure=)")
    power = np.asarray(S.powers, dtype=np.int32)
    return SetStructure(
        base=np.asarray(S.base_rows, dtype=np.int32),
        power=power,
        valid=np.ones(len(power), dtype=bool),
        t_max=int(power.max(initial=0)),
    )


def _static_pair(pair: InterpolationPair) -> PairStructure:
    if not pair.outer_vertex_rows or not pair.cell_columns:
        raise ValueError(
            "redesign: the interpolation pair records no vertex/facet/cell structure "
            "(padded, or designed by an older version?); pass structure= or design again"
        )
    J, C = pair.n_facets, pair.n_cells
    n = np.shape(pair.normals)[1]
    cols = np.zeros((J, C, n + 1), dtype=np.int32)
    valid = np.zeros((J, C), dtype=bool)
    for j, cells in enumerate(pair.cell_columns):
        for c, col in enumerate(cells):
            cols[j, c], valid[j, c] = col, True
    n_outer, n_inner = len(pair.outer_vertex_rows), len(pair.inner_vertex_rows)
    return PairStructure(
        outer_rows=np.asarray(pair.outer_vertex_rows, dtype=np.int32).reshape(n_outer, n),
        outer_valid=np.ones(n_outer, dtype=bool),
        inner_rows=np.asarray(pair.inner_vertex_rows, dtype=np.int32).reshape(n_inner, n),
        inner_valid=np.ones(n_inner, dtype=bool),
        facet_edges=np.asarray(pair.facet_edges, dtype=np.int32).reshape(J, n - 1, 2),
        facet_outer=np.asarray([f[0] for f in pair.facet_outer_vertices], dtype=np.int32),
        facet_inner=np.asarray([f[0] for f in pair.facet_inner_vertices], dtype=np.int32),
        facet_valid=np.ones(J, dtype=bool),
        cell_columns=cols,
        cell_valid=valid,
        n_outer=n_outer,
    )


def static_structure(controller) -> Structure:
    """The structure recorded in ``controller``'s static fields, as arrays (nothing padded)."""
    return Structure(
        sets={name: _static_set(getattr(controller, name)) for name in _set_names(controller)},
        pairs={name: _static_pair(getattr(controller, name)) for name in _pair_names(controller)},
    )


# ---------------------------------------------------------------------------- padding
def sizes_of(controller) -> dict:
    """The array sizes ``dynamic`` must pad to, to hold ``controller``'s structure."""
    s = static_structure(controller)
    sizes = {}
    for name, st in s.sets.items():
        sizes[f"{name}.rows"] = len(st.base)
        sizes[f"{name}.t_max"] = st.t_max
    for name, ps in s.pairs.items():
        sizes[f"{name}.outer_vertices"] = ps.outer_rows.shape[0]
        sizes[f"{name}.inner_vertices"] = ps.inner_rows.shape[0]
        sizes[f"{name}.facets"] = ps.facet_edges.shape[0]
        sizes[f"{name}.cells"] = ps.cell_columns.shape[1]
    if controller.safety is not None:
        sizes["safety.candidates"] = int(np.shape(controller.safety.cand_rows)[0])
    return sizes


def _round_up(value: int, quantum: int) -> int:
    return -(-value // quantum) * quantum


def grow_sizes(needed: dict, current: Optional[dict] = None, quantum: int = 8) -> dict:
    """Sizes that hold ``needed``: ``current`` where it suffices, else rounded up to ``quantum``.

    Sizes only grow, so a tuner's compiled loss is rebuilt a few times at most. One cell per
    facet stays 1 while it suffices (``solve_pair`` then skips the cell selection); beyond,
    cells are rounded up to even counts (few facets have several). ``t_max`` is not rounded."""
    out = dict(current or {})
    for key, value in needed.items():
        if out.get(key, -1) >= value:
            continue
        if key.endswith(".t_max") or (key.endswith(".cells") and value == 1):
            out[key] = value
        elif key.endswith(".cells"):
            out[key] = _round_up(value, 2)
        else:
            out[key] = _round_up(value, quantum)
    return out


def _pad_rows(a, size: int, fill):
    a = np.asarray(a)
    return np.concatenate([a, np.full((size - a.shape[0],) + a.shape[1:], fill, dtype=a.dtype)])


def _pad_set(S: InvariantSet, st: SetStructure, rows: int, t_max: int):
    p = len(st.base)
    padded = dataclasses.replace(
        S, F=_pad_rows(S.F, rows, 0.0), g=_pad_rows(S.g, rows, 1.0), base_rows=(), powers=(), iterations=0
    )
    return padded, SetStructure(
        base=_pad_rows(st.base, rows, 0), power=_pad_rows(st.power, rows, 0), valid=np.arange(rows) < p, t_max=t_max
    )


def _pad_pair(pair: InterpolationPair, ps: PairStructure, vo: int, vi: int, J: int, C: int):
    n = np.shape(pair.normals)[1]
    shift = vo - ps.n_outer  # stacked indices of inner vertices move up

    def restack(idx):
        idx = np.asarray(idx)
        return np.where(idx >= ps.n_outer, idx + shift, idx).astype(np.int32)

    def pad_jc(a, fill=0.0):
        a = np.asarray(a)
        out = np.full((J, C) + a.shape[2:], fill, dtype=a.dtype)
        out[: a.shape[0], : a.shape[1]] = a
        return out

    padded = dataclasses.replace(
        pair,
        normals=_pad_rows(pair.normals, J, 0.0),
        h_outer=_pad_rows(pair.h_outer, J, 0.0),
        h_inner=_pad_rows(pair.h_inner, J, 0.0),
        cell_points=pad_jc(pair.cell_points),
        cell_is_outer=pad_jc(pair.cell_is_outer),
        cell_pinv=pad_jc(pair.cell_pinv),
        cell_map=pad_jc(pair.cell_map),
        cell_valid=pad_jc(pair.cell_valid, False),
        outer_vertex_rows=(),
        inner_vertex_rows=(),
        facet_outer_vertices=(),
        facet_inner_vertices=(),
        facet_edges=(),
        cell_columns=(),
    )
    structure = PairStructure(
        outer_rows=_pad_rows(ps.outer_rows, vo, 0),
        outer_valid=np.arange(vo) < ps.outer_rows.shape[0],
        inner_rows=_pad_rows(ps.inner_rows, vi, 0),
        inner_valid=np.arange(vi) < ps.inner_rows.shape[0],
        facet_edges=_pad_rows(restack(ps.facet_edges), J, 0),
        facet_outer=_pad_rows(restack(ps.facet_outer), J, 0),
        facet_inner=_pad_rows(restack(ps.facet_inner), J, 0),
        facet_valid=np.arange(J) < ps.facet_edges.shape[0],
        cell_columns=pad_jc(restack(ps.cell_columns), 0).reshape(J, C, n + 1),
        cell_valid=pad_jc(ps.cell_valid, False),
        n_outer=vo,
    )
    return padded, structure


def _pad_safety(f: Optional[SafetyFilter], p: int, rows: int, T: int):
    """Zero rows ``0'u <= 1`` after the set's ``p`` rows; candidates re-indexed, padded empty."""
    if f is None:
        return None
    G, H, h0 = np.asarray(f.G), np.asarray(f.H), np.asarray(f.h0)
    extra = rows - p

    def insert(a, fill):
        return np.concatenate([a[:p], np.full((extra,) + a.shape[1:], fill, a.dtype), a[p:]])

    cand = np.asarray(f.cand_rows)
    cand = np.where(cand >= p, cand + extra, cand).astype(cand.dtype)
    mask = np.asarray(f.cand_mask)
    cand = np.where(mask > 0, cand, 0).astype(cand.dtype)
    return dataclasses.replace(
        f,
        G=insert(G, 0.0),
        H=insert(H, 0.0),
        h0=insert(h0, 1.0),
        cand_rows=_pad_rows(cand, T, 0),
        cand_mask=_pad_rows(mask, T, 0.0),
        cand_pinv=_pad_rows(f.cand_pinv, T, 0.0),
        cand_proj=_pad_rows(f.cand_proj, T, 0.0),
    )


def dynamic(controller, sizes: Optional[dict] = None):
    """``(padded, structure)``: ``controller`` padded to ``sizes`` (default ``grow_sizes(sizes_of)``),
    with its static structure moved into ``structure`` (int arrays).

    ``padded`` runs the same closed loop as ``controller`` (padding is inert) and its treedef
    depends on the sizes only, so ``jit(f)(padded, structure)`` compiles once per size set.
    Use ``redesign(padded, ..., structure=structure)``. The safety filter's candidate count
    for ``m >= 2`` is padded too."""
    sizes = grow_sizes(sizes_of(controller)) if sizes is None else sizes
    for key, value in sizes_of(controller).items():
        if sizes.get(key, -1) < value:
            raise ValueError(f"dynamic: size {key} = {sizes.get(key)} cannot hold {value}")
    st = static_structure(controller)
    fields, sets = {}, {}
    for name in _set_names(controller):
        fields[name], sets[name] = _pad_set(
            getattr(controller, name), st.sets[name], sizes[f"{name}.rows"], sizes[f"{name}.t_max"]
        )
    pairs = {}
    for name in _pair_names(controller):
        fields[name], pairs[name] = _pad_pair(
            getattr(controller, name),
            st.pairs[name],
            sizes[f"{name}.outer_vertices"],
            sizes[f"{name}.inner_vertices"],
            sizes[f"{name}.facets"],
            sizes[f"{name}.cells"],
        )
    if controller.safety is not None:
        fields["safety"] = _pad_safety(
            controller.safety,
            np.shape(controller.omega_low.F)[0],
            sizes["omega_low.rows"],
            sizes.get("safety.candidates", 0),
        )
    return dataclasses.replace(controller, **fields), Structure(sets=sets, pairs=pairs)


# ---------------------------------------------------------------------------- laws and sets
def _constraints(omega: InvariantSet, problem) -> tuple[Polytope, Polytope]:
    if problem is not None:
        return problem.X, problem.U
    if getattr(omega, "X", None) is None or getattr(omega, "U", None) is None:
        raise ValueError(
            "redesign: the invariant set does not record its constraints X, U (designed by an older "
            "version?); pass problem="
        )
    return omega.X, omega.U


def _set_rows(st: SetStructure, A, B, K, X: Polytope, U: Polytope):
    """``(F, g)`` of the invariant set with rows ``st`` for gain ``K`` (padding: ``0'x <= 1``).

    Valid row ``j``: ``F0(K)[base_j] Ac^{power_j}`` over its norm, ``g0[base_j]`` alike, with
    ``F0 = [Fx; Fu K]``: ``invariant_facets`` with the structure as data."""
    A, B = jnp.asarray(A), jnp.asarray(B)
    Ac = A + B @ K
    F0 = jnp.concatenate([jnp.asarray(X.F), jnp.asarray(U.F) @ K], axis=0)
    g0 = jnp.concatenate([jnp.asarray(X.g), jnp.asarray(U.g)])

    def next_power(Pw, _):
        return Pw @ Ac, Pw

    _, table = jax.lax.scan(next_power, jnp.eye(A.shape[0], dtype=Ac.dtype), None, length=st.t_max + 1)
    rows = jnp.einsum("jn,jnk->jk", F0[st.base], table[st.power])
    norms = jnp.where(st.valid, jnp.linalg.norm(rows, axis=1), 1.0)
    F = jnp.where(st.valid[:, None], rows / norms[:, None], 0.0)
    g = jnp.where(st.valid, g0[st.base] / norms, 1.0)
    return F, g


def _law_and_set(A, B, law: TrackingLQR, omega, st, weights, problem, name: str):
    """The tracking law of ``weights`` and (if given) its invariant set on the frozen rows ``st``."""
    if len(weights) != 2:
        raise ValueError(f"redesign: {name} must be a pair (Q, R)")
    Q, R = weights
    new_law = tracking_lqr(A, B, Q, R, law.horizon)
    if omega is None:
        return new_law, None
    X, U = _constraints(omega, problem)
    F, g = _set_rows(st, A, B, new_law.K, X, U)
    return new_law, dataclasses.replace(omega, F=F, g=g)


# ---------------------------------------------------------------------------- the coefficient solve
def _vertices(F, g, rows, valid):
    """Vertex ``i`` solves ``F[rows_i] v = g[rows_i]`` (padding: the origin)."""
    n = F.shape[1]
    M = jnp.where(valid[:, None, None], F[rows], jnp.eye(n, dtype=F.dtype))
    b = jnp.where(valid[:, None], g[rows], 0.0)
    return jnp.linalg.solve(M, b[..., None])[..., 0]


def _cofactor_normal(D):
    """A normal of the hyperplane spanned by the rows of ``D (..., n-1, n)``: the generalised
    cross product ``a_i = (-1)^i det(D without column i)`` (smooth, no SVD)."""
    n = D.shape[-1]
    if n == 2:
        return jnp.stack([D[..., 0, 1], -D[..., 0, 0]], axis=-1)
    cols = [np.delete(np.arange(n), i) for i in range(n)]
    return jnp.stack([(-1.0) ** i * jnp.linalg.det(D[..., :, cols[i]]) for i in range(n)], axis=-1)


def redesign_pair(pair: InterpolationPair, ps: PairStructure, outer: Polytope, inner: Polytope) -> InterpolationPair:
    """Every array of ``pair`` from the H-representations of ``outer`` and ``inner`` (pure JAX).

    The structure ``ps`` is ``pair``'s (vertex rows, face vertices, spanning edges, cell
    columns); the result equals ``interpolation_pair(outer, inner)`` while that structure is
    still the one Qhull finds (see the module docstring)."""
    F_o, g_o = jnp.asarray(outer.F), jnp.asarray(outer.g)
    F_i, g_i = jnp.asarray(inner.F), jnp.asarray(inner.g)
    V = jnp.concatenate(
        [_vertices(F_o, g_o, ps.outer_rows, ps.outer_valid), _vertices(F_i, g_i, ps.inner_rows, ps.inner_valid)]
    )
    n = V.shape[1]
    fvalid = ps.facet_valid

    D = V[ps.facet_edges[..., 1]] - V[ps.facet_edges[..., 0]]  # (J, n-1, n)
    D = jnp.where(fvalid[:, None, None], D, jnp.eye(n - 1, n, dtype=V.dtype))  # padding: no 0/0
    cof = _cofactor_normal(D)
    # Orientation is not a smooth choice: keep the design's (outward) one; zero gradient.
    sign = jnp.where(jnp.sum(cof * jnp.asarray(pair.normals, V.dtype), axis=1) >= 0.0, 1.0, -1.0)
    normals = jnp.where(fvalid[:, None], sign[:, None] * cof / jnp.linalg.norm(cof, axis=1, keepdims=True), 0.0)
    h_outer = jnp.where(fvalid, jnp.sum(normals * V[ps.facet_outer], axis=1), 0.0)
    h_inner = jnp.where(fvalid, jnp.sum(normals * V[ps.facet_inner], axis=1), 0.0)

    cvalid = ps.cell_valid  # (J, C)
    is_outer = ((ps.cell_columns < ps.n_outer) & cvalid[..., None]).astype(V.dtype)  # (J, C, n+1)
    points = jnp.where(cvalid[..., None, None], jnp.swapaxes(V[ps.cell_columns], -1, -2), 0.0)  # (J, C, n, n+1)
    system = jnp.concatenate([points, is_outer[..., None, :], 1.0 - is_outer[..., None, :]], axis=-2)
    # Padding cells get a harmless full-rank system (then zeroed), so no NaN reaches grad.
    system = jnp.where(cvalid[..., None, None], system, jnp.eye(n + 2, n + 1, dtype=V.dtype))
    pinv = jnp.where(cvalid[..., None, None], jnp.linalg.pinv(system), 0.0)
    cell_map = jnp.einsum("jcnk,jck,jckl->jcnl", points, is_outer, pinv)
    tol_scale = 1.0 + jnp.max(jnp.abs(h_outer)) + jnp.max(jnp.abs(h_inner))
    return dataclasses.replace(
        pair,
        normals=normals,
        h_outer=h_outer,
        h_inner=h_inner,
        cell_points=points,
        cell_is_outer=is_outer,
        cell_pinv=pinv,
        cell_map=cell_map,
        tol_scale=tol_scale,
    )


# ---------------------------------------------------------------------------- the safety filter
def redesign_safety(f: Optional[SafetyFilter], A, B, omega: Polytope) -> Optional[SafetyFilter]:
    """The filter onto ``{u in U : A x + B u in omega}`` for new rows of ``omega`` (pure JAX).

    ``U``'s rows are read from ``f`` (its last rows); the candidate active sets of ``m >= 2``
    are ``f``'s, their pseudo-inverses recomputed as ``G_T' (G_T G_T')^{-1}``."""
    if f is None:
        return None
    F, g = jnp.asarray(omega.F), jnp.asarray(omega.g)
    p = F.shape[0]
    if np.shape(f.G)[0] <= p:
        raise ValueError("redesign: the safety filter's rows do not match its set")
    A, B = jnp.asarray(A, F.dtype), jnp.asarray(B, F.dtype)
    G_u, h_u = jnp.asarray(f.G)[p:], jnp.asarray(f.h0)[p:]
    G = jnp.concatenate([F @ B, G_u])
    H = jnp.concatenate([F @ A, jnp.zeros((G_u.shape[0], A.shape[0]), F.dtype)])
    h0 = jnp.concatenate([g, h_u])
    pinv, proj = f.cand_pinv, f.cand_proj
    if np.shape(f.cand_rows)[0] > 0:
        mask = jnp.asarray(f.cand_mask, F.dtype)
        GT = G[jnp.asarray(f.cand_rows)] * mask[..., None]  # (T, m, m), zero rows for padding
        # G_T G_T' + diag(1 - mask) is invertible and leaves the padded columns of G_T^+ zero.
        eye = jnp.eye(GT.shape[-1], dtype=F.dtype)
        gram = jnp.einsum("tim,tjm->tij", GT, GT) + eye * (1.0 - mask)[:, None, :]
        pinv = jnp.swapaxes(jnp.linalg.solve(gram, GT), -1, -2)  # G_T' gram^{-1} (gram symmetric)
        proj = pinv @ GT
    return dataclasses.replace(f, G=G, H=H, h0=h0, cand_pinv=pinv, cand_proj=proj)


# ---------------------------------------------------------------------------- the controllers
_WEIGHT_ARGS = {ICController: ("high", "low"), EICController: ("high", "mid", "low"), SaturatedLQR: ("weights", "low")}


def redesign(
    controller, high=None, low=None, mid=None, weights=None, problem=None, structure: Optional[Structure] = None
):
    """``controller`` re-evaluated for new weights, its combinatorial structure frozen (pure JAX).

    Args:
        controller: an ``ICController``, ``EICController`` or ``SaturatedLQR`` from
            ``design_*`` (safe or not), or the padded controller of ``dynamic``.
        high: ``(Q, R)`` of the high-gain law (IC, eIC).
        low: ``(Qv, Rv)`` of the low-gain law and ``Omega_low`` (IC, eIC; saturated LQR: the
            set of the safety filter and of the admissible region).
        mid: ``(Qs, Rs)`` of eIC's middle law.
        weights: ``(Q, R)`` of the saturated LQR's law.
        problem: only for sets that do not record their ``X``, ``U``.
        structure: a ``Structure`` (from ``dynamic``); default: the controller's own,
            recorded in static fields at design time.

    A weight pair left ``None`` keeps that law (and its set) as designed: constants, no
    gradient. Weights may be traced (``jit``/``grad``/``vmap``), and so may the controller
    and ``structure``. Exact while ``structure_changed`` says False for a fresh design at
    the new weights; see the module docstring.
    """
    kind = next((k for k in _WEIGHT_ARGS if isinstance(controller, k)), None)
    if kind is None:
        raise TypeError(f"redesign: expected an IC, eIC or saturated-LQR controller, got {type(controller).__name__}")
    given = dict(high=high, low=low, mid=mid, weights=weights)
    extra = [k for k, v in given.items() if v is not None and k not in _WEIGHT_ARGS[kind]]
    if extra:
        allowed = ", ".join(k + "=" for k in _WEIGHT_ARGS[kind])
        raise ValueError(f"redesign: a {kind.__name__} takes {allowed} only, got {extra}")

    A, B = controller.A, controller.B
    law_of = {"omega_high": "high", "omega_mid": "mid", "omega_low": "low"}
    changed = [name for name in _set_names(controller) if given[law_of[name]] is not None]
    fields = {}
    for name in changed:
        st = structure.sets[name] if structure is not None else _static_set(getattr(controller, name))
        omega, w = getattr(controller, name), given[law_of[name]]
        if kind is SaturatedLQR:  # the low law itself is not kept, only its set (law: horizon only)
            _, fields[name] = _law_and_set(A, B, controller.law, omega, st, w, problem, "low")
        else:
            field = law_of[name]
            fields[field], fields[name] = _law_and_set(A, B, getattr(controller, field), omega, st, w, problem, field)
    if kind is SaturatedLQR and weights is not None:
        fields["law"], _ = _law_and_set(A, B, controller.law, None, None, weights, problem, "weights")
    for name, (outer, inner) in _pair_names(controller).items():
        if outer in changed or inner in changed:
            pair = getattr(controller, name)
            ps = structure.pairs[name] if structure is not None else _static_pair(pair)
            sets = (fields.get(s, getattr(controller, s)) for s in (outer, inner))
            fields[name] = redesign_pair(pair, ps, *sets)
    if "omega_low" in changed and controller.safety is not None:
        fields["safety"] = redesign_safety(controller.safety, A, B, fields["omega_low"])
    return dataclasses.replace(controller, **fields)


# ---------------------------------------------------------------------------- structure keys
def _row_labels(S: Polytope) -> tuple:
    """A name for each row that does not depend on the row order: ``(base row, power)``."""
    if isinstance(S, InvariantSet) and S.base_rows:
        return tuple(zip(S.base_rows, S.powers))
    return tuple(range(np.shape(S.F)[0]))


def _set_key(S: Polytope):
    return (np.shape(S.F)[0], frozenset(_row_labels(S)))


def _pair_key(pair: InterpolationPair, outer: Polytope, inner: Polytope):
    _static_pair(pair)  # raises if nothing is recorded
    lo, li = _row_labels(outer), _row_labels(inner)
    vkey = [("P", frozenset(lo[r] for r in rows)) for rows in pair.outer_vertex_rows]
    vkey += [("O", frozenset(li[r] for r in rows)) for rows in pair.inner_vertex_rows]
    facets = frozenset(
        (frozenset(vkey[i] for i in fo + fi), frozenset(frozenset(vkey[i] for i in col) for col in cells))
        for fo, fi, cells in zip(pair.facet_outer_vertices, pair.facet_inner_vertices, pair.cell_columns)
    )
    return (pair.n_facets, len(vkey), facets)


def _safety_key(f: Optional[SafetyFilter], omega: Polytope):
    if f is None:
        return None
    labels = list(_row_labels(omega)) + [("U", i) for i in range(np.shape(f.G)[0] - np.shape(omega.F)[0])]
    rows, mask = np.asarray(f.cand_rows), np.asarray(f.cand_mask)
    return frozenset(frozenset(labels[r] for r, w in zip(rr, mm) if w > 0) for rr, mm in zip(rows, mask))


def structure_of(controller):
    """A hashable, row-order-free key of the controller's combinatorial structure.

    Rows are named by ``(base row, power)``, vertices by the names of their defining rows,
    facets by their face vertices and cells by their columns, so two designs have equal
    keys exactly when ``redesign`` of one at the other's weights gives the other (up to the
    order of rows, vertices, facets and cells, which the law does not depend on, ties
    aside). Needs a controller from ``design_*`` (the static fields), not a padded one."""
    sets = tuple(_set_key(getattr(controller, name)) for name in _set_names(controller))
    pairs = tuple(
        _pair_key(getattr(controller, name), getattr(controller, o), getattr(controller, i))
        for name, (o, i) in _pair_names(controller).items()
    )
    horizon = (controller.law if isinstance(controller, SaturatedLQR) else controller.high).horizon
    return (type(controller).__name__, horizon, sets, pairs, _safety_key(controller.safety, controller.omega_low))


def structure_changed(old, new) -> bool:
    """True if ``new`` (typically a fresh ``design_*`` at new weights) has a different
    combinatorial structure than ``old``, so that ``redesign(old, ...)`` at ``new``'s weights
    would not reproduce it: the tuner must then continue from ``new``. Cheap (no LP, no Qhull)."""
    return structure_of(old) != structure_of(new)
