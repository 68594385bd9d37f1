"""Maximal positively invariant sets: discovery (Algorithm 1) and assembly (pure JAX).

Algorithm 1 of the paper (Gilbert and Tan, 1991): with ``Ac = A + BK`` and the base rows
``F0 = [Fx; Fu K]``, ``g0 = [gx; gu]``,

    O_t = {x : F0 Ac^s x <= g0, s = 0..t},   O_inf = O_t at the first t with O_{t+1} = O_t,

checked by one LP (HiGHS) per candidate row ``F0[i] Ac^{t+1}``: a row that does not cut the
current set is implied by it and is never added, so the H-representation stays small.

With additive disturbances ``x+ = Ac x + w``, ``w in W`` (Kolmanovsky and Gilbert, 1998), the
maximal *robust* positively invariant set has the same rows with tightened offsets,

    O_inf^W = {x : F0[i] Ac^t x <= g0[i] - sum_{s=0}^{t-1} h_W(Ac^s' F0[i]')  for all i, t},

``h_W(a) = max_{w in W} a'w`` (the support function, a maximum over the vertices of ``W``):
``Ac^t x + sum_{s<t} Ac^s w_s`` must satisfy row ``i`` for every disturbance sequence. It is
finitely determined when ``Ac`` is Schur stable and the set is non-empty; Algorithm 1 runs
unchanged on the tightened rows.

*Discovery* (NumPy/SciPy, `max_invariant_set`) records the result's *structure*: which base
row ``i_j`` and power ``t_j`` each facet came from, and for each vertex the ``n`` rows whose
intersection it is. *Assembly* (`assemble_set`, pure JAX, ``jit``/``grad``/``vmap``) rebuilds
the arrays from that structure for any gain:

    F_j = F0(K)[i_j] Ac^{t_j} / |.|,   g_j = (g0[i_j] - tight_{i_j, t_j}) / |.|,   v = F[rows_v]^{-1} g[rows_v],

with ``tight_{i,t} = sum_{s<t} h_W(Ac^s' F0[i]')`` (zero without disturbances).

Padding (for stacking designs of different sizes) is inert: rows ``0'x <= 1``, vertices at
the origin, both marked invalid.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope, _linprog
from ._problem import disturbance_vertices as _disturbance_vertices
from ._support_lp import SupportLP

__all__ = ["InvariantSet", "SetStructure", "max_invariant_set", "assemble_set", "POWER_BITS"]

#: Powers ``Ac^t`` are assembled by repeated squaring over this many bits (``t < 2^10``), a
#: fixed cost that does not depend on the structure, so that designs stack and share a trace.
POWER_BITS = 10


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InvariantSet(Polytope):
    """A maximal positively invariant set from `max_invariant_set`, with its row structure.

    Row ``j`` is ``F0[base[j]] Ac^power[j] / norm`` with ``F0 = [Fx; Fu K]``; ``iterations`` is
    the ``t`` at which Algorithm 1 stopped.
    """

    base: np.ndarray = None
    power: np.ndarray = None
    iterations: int = dataclasses.field(default=0, metadata=dict(static=True))

    def __repr__(self) -> str:
        return f"InvariantSet(n={self.dim}, facets={self.n_facets}, iterations={self.iterations})"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SetStructure:
    """The combinatorial structure of one invariant set (int arrays, padded with ``valid``).

    Attributes
    ----------
    base
        ``(p,)`` base row of each facet in ``[Fx; Fu K]``.
    power
        ``(p,)`` the power ``t`` of ``Ac`` of each facet.
    valid
        ``(p,)`` False for padding rows.
    vertex_rows
        ``(V, n)`` per vertex, ``n`` linearly independent rows active at it
        (``(0, n)`` when the set's vertices are not needed).
    vertex_valid
        ``(V,)`` False for padding vertices.
    iterations
        ``()`` the iterations of Algorithm 1 (reported, not used online).
    shrink
        ``()`` bool: the set is scaled by the largest ``lambda <= 1`` that fits it into the
        previous set of its chain (``nest="shrink"``; assembled in closed form, ``_design``).
    """

    base: np.ndarray
    power: np.ndarray
    valid: np.ndarray
    vertex_rows: np.ndarray
    vertex_valid: np.ndarray
    iterations: np.ndarray
    shrink: np.ndarray = dataclasses.field(default_factory=lambda: np.asarray(False))


def _base_rows(K, X: Polytope, U: Polytope, xp=np):
    F0 = xp.concatenate([xp.asarray(X.F), xp.asarray(U.F) @ K], axis=0)
    g0 = xp.concatenate([xp.asarray(X.g), xp.asarray(U.g)])
    return F0, g0


# ---------------------------------------------------------------------------- discovery
def _support(directions, W_vertices):
    """``h_W(a) = max_{w in W} a'w`` for the rows ``a`` of ``directions`` (NumPy)."""
    return np.max(np.asarray(directions) @ np.asarray(W_vertices).T, axis=-1)


def _empty_by(F, g) -> float:
    """How far ``{x : F x <= g}`` is from non-empty: ``min_x max_i (F x - g)_i > 0`` (an LP)."""
    n = F.shape[1]
    res = _linprog(np.r_[np.zeros(n), 1.0], np.hstack([F, -np.ones((len(g), 1))]), g)
    return float(res.x[-1]) if res.status == 0 else float("inf")


def max_invariant_set(
    A, B, K, X: Polytope, U: Polytope, W: Polytope | None = None, max_iter: int = 500, tol: float = 1e-9
) -> InvariantSet:
    """Algorithm 1: the maximal (robust) positively invariant set of ``A + BK`` in ``X`` with ``Kx in U``.

    Parameters
    ----------
    A, B, K : array
        The plant and the gain (``u = K x``).
    X, U : Polytope
        State and input constraints.
    W : Polytope, optional
        Additive disturbances ``x+ = (A + BK) x + w``, ``w in W``: the robust set (module
        docstring). None: the nominal set.
    max_iter : int
        Bound on the iterations ``t`` (below ``2**POWER_BITS``).
    tol : float
        A candidate row is added when it cuts the current set by more than ``tol``.

    Returns
    -------
    InvariantSet
        Minimal H-representation with unit rows, and its structure (base rows, powers).

    Raises
    ------
    ValueError
        ``A + BK`` not Schur stable, an empty set (with ``W``: ``W`` too large for the gain; the
        message says by how much), or no convergence within ``max_iter``.

    Examples
    --------
    The low-gain set ``Omega_v`` of the paper's example:

    >>> p = icjax.paper_problem()
    >>> K, _ = icjax.dlqr(p.A, p.B, *icjax.PAPER_WEIGHTS["low"])
    >>> omega_v = icjax.max_invariant_set(p.A, p.B, np.asarray(K), p.X, p.U)
    >>> bool(omega_v.contains(np.zeros(2))), bool(omega_v.contains(np.array([10.0, 5.0])))
    (True, False)
    """
    if max_iter >= 2**POWER_BITS:
        raise ValueError(f"max_iter must be below {2**POWER_BITS} (powers are assembled over {POWER_BITS} bits)")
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
    WV = None if W is None else _disturbance_vertices(W)

    def empty(F, g, t):
        by = _empty_by(F, g)
        if W is None:
            return ValueError("X/U: the invariant set is empty")
        return ValueError(
            f"K: the robust invariant set is empty, W is too large for this gain (at t = {t} the tightened "
            f"constraints cannot all hold: the best point violates them by {by:.3g}); shrink W or choose other weights"
        )

    rows = [(i, 0) for i in range(len(g0))]
    F_cur, g_cur = F0 / norms0[:, None], g0 / norms0
    lp = SupportLP(F_cur, g_cur)  # the set built so far, one HiGHS model warm-started across the candidates
    power = np.eye(A.shape[0])
    tight = np.zeros(len(g0))  # sum_{s<t} h_W(F0[i] Ac^s)
    for t in range(1, max_iter + 1):
        if WV is not None:
            tight = tight + _support(F0 @ power, WV)
        power = power @ Ac
        cand = F0 @ power
        added = False
        for i in range(len(g0)):
            norm = np.linalg.norm(cand[i])
            if norm <= 1e-14 * norms0[i]:
                if g0[i] - tight[i] < 0:
                    raise empty(F_cur, g_cur, t)
                continue  # Ac^t has killed this direction: the row reads 0 <= g
            a, b = cand[i] / norm, (g0[i] - tight[i]) / norm
            res = lp.solve(-a)
            if res.status == 2:
                raise empty(F_cur, g_cur, t)
            if res.status != 0:
                raise ValueError(f"X/U: invariant-set LP failed at t={t} ({res.message})")
            if -res.fun > b + tol * max(1.0, abs(b)):
                F_cur, g_cur = np.vstack([F_cur, a]), np.append(g_cur, b)
                lp.add_rows(a, b)
                rows.append((i, t))
                added = True
        if not added:
            break
    else:
        raise ValueError(
            f"max_invariant_set did not converge within max_iter={max_iter} steps "
            f"(spectral radius of A+BK = {rho:.6g}); raise max_iter or check the design"
        )
    if WV is not None and _empty_by(F_cur, g_cur) > -1e-12:
        raise empty(F_cur, g_cur, t)  # non-empty, but without interior: no use as a domain
    keep = ~Polytope(F_cur, g_cur).redundant_rows(tol)
    kept = np.asarray(rows, dtype=np.int32)[keep]
    return InvariantSet(F=F_cur[keep], g=g_cur[keep], base=kept[:, 0], power=kept[:, 1], iterations=t)


def vertex_rows(P: Polytope, V: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Per vertex, ``n`` linearly independent rows of ``P`` active at it (the most active first).

    A simple vertex has exactly ``n`` active rows; at a degenerate one any independent ``n``
    of them define it, chosen greedily by increasing residual. Raises ``ValueError`` if a
    vertex has no such rows (numerically degenerate sets).
    """
    F, g = np.asarray(P.F, dtype=float), np.asarray(P.g, dtype=float)
    norms = np.linalg.norm(F, axis=1)
    F, g = F / norms[:, None], g / norms
    n = F.shape[1]
    scale = max(1.0, float(np.abs(V).max()))
    out = []
    for v in V:
        resid = np.abs(F @ v - g)
        chosen = []
        for i in np.argsort(resid, kind="stable"):
            if resid[i] > 1e3 * tol * scale:
                break
            if np.linalg.matrix_rank(F[chosen + [int(i)]], tol=1e-9) == len(chosen) + 1:
                chosen.append(int(i))
            if len(chosen) == n:
                break
        if len(chosen) < n:
            raise ValueError(f"vertex {v} of a set is numerically degenerate: fewer than {n} independent active rows")
        out.append(chosen)
    return np.asarray(out, dtype=np.int32).reshape(len(V), n)


def set_structure(S: InvariantSet, vertices: bool) -> tuple[SetStructure, np.ndarray]:
    """The structure of ``S`` (with the rows of its vertices if ``vertices``) and the vertices."""
    n = S.dim
    V = S.vertices() if vertices else np.zeros((0, n))
    rows = vertex_rows(S, V) if vertices else np.zeros((0, n), dtype=np.int32)
    st = SetStructure(
        base=np.asarray(S.base, np.int32),
        power=np.asarray(S.power, np.int32),
        valid=np.ones(len(S.g), dtype=bool),
        vertex_rows=rows,
        vertex_valid=np.ones(len(rows), dtype=bool),
        iterations=np.asarray(S.iterations, np.int32),
    )
    return st, V


# ---------------------------------------------------------------------------- assembly (JAX)
def _matrix_power_rows(rows, Ac, power):
    """``rows[j] @ Ac^power[j]`` for every ``j`` by repeated squaring over `POWER_BITS` bits."""
    square = Ac
    for bit in range(POWER_BITS):
        take = ((power >> bit) & 1).astype(bool)[:, None]
        rows = jnp.where(take, rows @ square, rows)
        square = square @ square
    return rows


def _tightening(F0, Ac, W_vertices, power):
    """``sum_{s<t} h_W(F0[i] Ac^s)`` at ``(i, t) = (base, power)``: a scan over every power the
    structure can hold (``2^POWER_BITS``: the same trace for every design)."""

    def step(carry, _):
        rows, total = carry
        return (rows @ Ac, total + jnp.max(rows @ W_vertices.T, axis=-1)), total

    _, table = jax.lax.scan(step, (F0, jnp.zeros(F0.shape[0], F0.dtype)), None, length=2**POWER_BITS)
    return table  # (2^POWER_BITS, rows of F0): row t holds the sum over s < t


def assemble_set(st: SetStructure, A, B, K, X: Polytope, U: Polytope, W_vertices=None) -> Polytope:
    """``(F, g)`` of the set with structure ``st`` for the gain ``K`` (unit rows; padding ``0'x <= 1``);
    with ``W_vertices`` the offsets are tightened (the robust set)."""
    A, B, K = jnp.asarray(A), jnp.asarray(B), jnp.asarray(K)
    F0, g0 = _base_rows(K, X, U, xp=jnp)
    Ac = A + B @ K
    rows = _matrix_power_rows(F0[st.base], Ac, st.power)
    offsets = g0[st.base]
    if W_vertices is not None:
        offsets = offsets - _tightening(F0, Ac, jnp.asarray(W_vertices, F0.dtype), st.power)[st.power, st.base]
    norms = jnp.where(st.valid, jnp.linalg.norm(rows, axis=1), 1.0)
    F = jnp.where(st.valid[:, None], rows / norms[:, None], 0.0)
    g = jnp.where(st.valid, offsets / norms, 1.0)
    return Polytope(F, g)


def assemble_vertices(st: SetStructure, P: Polytope):
    """Vertex ``i`` solves ``F[rows_i] v = g[rows_i]`` (padding: the origin)."""
    F, g = P.F, P.g
    n = F.shape[1]
    valid = st.vertex_valid
    M = jnp.where(valid[:, None, None], F[st.vertex_rows], jnp.eye(n, dtype=F.dtype))
    b = jnp.where(valid[:, None], g[st.vertex_rows], 0.0)
    return jnp.linalg.solve(M, b[..., None])[..., 0]
