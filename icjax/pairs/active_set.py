"""An exact active-set (dual simplex) solve of the interpolation LP (24)-(27), warm-started.

The LP of a pair (outer set ``P`` with offset ``p``, inner set ``O`` with offset ``o``) in
``y = (z, c)``, ``n + 1`` variables (``solve_pair_lp`` solves the same LP by HiGHS):

    min c  s.t.  F_P z - c (g_P + F_P p) <= 0                          (z in c (P + p))
                -F_O z + c (g_O + F_O o) <= g_O + F_O o - F_O x        (x - z in (1 - c)(O + o))
                -c <= 0,   c <= 1,

written ``A y <= b``. Its dual, ``max -b'mu`` s.t. ``A'mu = -e_c``, ``mu >= 0``, is in standard
form, and the *dual simplex method* moves between bases ``B`` of ``n + 1`` rows of ``A`` that keep
``mu_B = -A_B^{-T} e_c >= 0`` (dual feasible, i.e. the optimality conditions of the primal):

    y = A_B^{-1} b_B (a vertex);  if b - A y >= 0: optimal.  Else a violated row q enters,
    d = A_B^{-T} a_q, and the row l of the smallest mu_l / d_l over d_l > 0 leaves;
    no d_l > 0: the dual is unbounded, the LP infeasible (x outside conv(P + p, O + o)).

The LP is dual degenerate (the cold basis has ``n`` zero multipliers, optima often keep some),
which invites cycling and breaks warm starts (a zero multiplier turns negative when the
reference moves). So the objective is perturbed, ``min c + eps w'y`` with ``w = (-F_I' 1, 0)``
and ``eps = 1e-10``: every multiplier of the cold basis is positive, optimal bases are unique,
the pivots improve strictly (no cycling), and ``c`` stays exact to ``O(eps)`` (a perturbed optimum
is a vertex of the original optimal face; the tie between optimal ``z`` is broken the same way
every time). The most violated row enters (Dantzig's rule); after ``4 (n + 1)`` pivots Bland's
rule (the first violated row enters, ties leave by the smallest row) as a safeguard. ``A_B^{-1}`` is carried, never factorised
online: Sherman-Morrison per pivot, and per step for the last column of ``A``, which is all
that a new reference changes in ``A``.

* **Cold start** ``B_0 = {c >= 0} + n rows I of P`` with independent normals (recorded offline):
  ``mu = e_{c>=0}`` is dual feasible, its vertex is ``(z, c) = (0, 0)`` (optimal exactly when
  ``x - o in O``: the high-gain region, no pivot), and its inverse is explicit,
  ``A_{B_0}^{-1} = [[-F_I^{-1} h, F_I^{-1}], [-1, 0]]`` with ``h = g_I + F_I p`` (the columns:
  the row ``c >= 0``, then ``I``) and ``F_I^{-1}`` assembled with the controller.
* **Warm start** from the previous step's optimal basis and inverse, updated for the new
  reference, when it is still dual feasible; else the cold start.
* **Fixed worst case**: at most ``max_pivots`` pivots; a solve that reaches it is reported
  (`Status.MAX_PIVOTS`) and the step takes the documented low-gain fallback, never a silent
  wrong answer.
* **Gradients**: the optimal basis is piecewise constant, and on each piece ``y = A_B^{-1} b_B``
  is smooth in ``x``, ``r`` and the set data: the solve's output is ``y + A_B^{-1}(b_B - A_B y)``
  with the basis and inverse held constant, whose value is ``y`` (one step of iterative
  refinement) and whose derivative is the exact ``A_B^{-1}(db_B - dA_B y)``.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import matvec
from .._polytope import Polytope
from .._validate import tolerance
from ._protocol import Method, Pair, PairPlan, PairResult, operations

__all__ = ["ActiveSetPair", "ActiveSetMemory", "ActiveSetSolution", "solve_pair_active_set", "independent_rows", "MAX_PIVOTS"]

#: Default pivot limit per step and pair, as a multiple of ``n + 1``.
MAX_PIVOTS = 8
_EPS = 1e-10  # the objective perturbation


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ActiveSetPair(Pair, PairPlan):
    """The active-set solve of the pair between sets ``i`` and ``i + 1`` of a controller's chain.

    Attributes
    ----------
    init_rows
        ``(n,)`` rows ``I`` of the outer set with linearly independent normals: the cold basis.
    init_inv
        ``(n, n)`` ``F_I^{-1}`` (assembled with the controller; None in a `Structure`).
    max_pivots
        The pivot limit of one solve (static).
    """

    init_rows: np.ndarray
    init_inv: np.ndarray = None
    max_pivots: int = dataclasses.field(default=0, metadata=dict(static=True))

    SOLVER = "active_set"

    # ------------------------------------------------------------------ as a plan (`Structure`)
    def sizes(self) -> dict:
        return {}  # nothing to pad: the solve reads the sets' rows

    def pad(self, sizes: dict, restack) -> "ActiveSetPair":
        return self  # its rows index the outer set, whose padding comes last

    def key(self, name):
        return "active set"

    def assemble(self, outer, V_outer, V_inner) -> "ActiveSetPair":
        return dataclasses.replace(self, init_inv=jnp.linalg.inv(outer.F[self.init_rows]))

    # ------------------------------------------------------------------ online
    def initial_memory(self, outer_rows, inner_rows, n, dtype):
        return cold_memory(self, outer_rows, inner_rows, n, dtype)

    def solve(self, outer, outer_offset, inner, inner_offset, x, memory) -> PairResult:
        s = solve_pair_active_set(self, outer, outer_offset, inner, inner_offset, x, memory)
        return PairResult(s.c, s.z, s.feasible, s.maxed, s.memory, s.pivots)

    def describe(self) -> dict:
        return {"solver": self.SOLVER, "max_pivots": int(self.max_pivots)}

    # ------------------------------------------------------------------ C export
    @classmethod
    def c_data(cls, ctrl, precision: str = "double"):
        """The members of ``struct active_set`` (icjax/_c/active_set.c): every set's rows padded
        to the largest (``0'x <= 1``), the cold bases and their inverses."""
        n = np.shape(ctrl.A)[0]
        NS = max(np.shape(S.g)[0] for S in ctrl.sets)

        def pad_rows(S):
            F, g = np.asarray(S.F), np.asarray(S.g)
            return np.vstack([F, np.zeros((NS - len(g), n))]), np.concatenate([g, np.ones(NS - len(g))])

        padded = [pad_rows(S) for S in ctrl.sets]
        members = dict(
            ns=NS,
            maxpiv=ctrl.pairs[0].max_pivots,
            setf=np.stack([F for F, _ in padded]),
            setg=np.stack([g for _, g in padded]),
            init=np.stack([np.asarray(p.init_rows, np.int32) for p in ctrl.pairs]),
            initinv=np.stack([np.asarray(p.init_inv) for p in ctrl.pairs]),
        )
        return members, {"init": "int"}

    @classmethod
    def c_operations(cls, ctrl) -> np.ndarray:
        """One ``active_set_solve`` (icjax/_c/active_set.c): NS rows per set, at most ``max_pivots``
        pivots (every pass counted with its Sherman-Morrison update, the costlier of its two ends)."""
        n = np.shape(ctrl.A)[0]
        NS = max(np.shape(S.g)[0] for S in ctrl.sets)
        n1, NR = n + 1, 2 * NS + 2
        ops = NS * operations(mul=3 * n, add=3 * n + 4)  # the rows of the LP
        ops = ops + operations(cmp=2 * NR) + operations(cmp=2 * NR * n1) + operations(mul=1, add=2)  # scales, tol
        ops = ops + n * operations(mul=1, add=n) + n * n * operations(mul=1, add=1)  # the cost, the cold inverse
        per_pass = (
            n1 * n1 * operations(mul=1, add=1)  # the vertex
            + NR * operations(mul=n1, add=n1 + 1, cmp=2)  # slacks, the most violated row
            + n1 * (n1 * operations(mul=2, add=2) + operations(cmp=1))  # direction, reduced costs
            + n1 * operations(div=1, cmp=2)  # the ratio test
            + n1 * operations(mul=1, add=2, div=1, cmp=3)  # its ties
            + n1 * (n1 * operations(mul=1, add=1) + operations(add=1))  # Sherman-Morrison: w
            + n1 * n1 * operations(mul=1, add=1, div=1)
        )  # and the rank-one update
        ops = ops + (ctrl.pairs[0].max_pivots + 1) * per_pass
        return ops + 2 * n1 * (n1 * operations(mul=1, add=1) + operations(add=1)) + operations(cmp=2 + n)  # refinement, clip


class ActiveSetMemory(NamedTuple):
    """What a solve passes to the next step: the basis, its inverse and the last column of
    ``A_B`` it was computed for; ``valid`` False means start cold."""

    basis: jax.Array
    inverse: jax.Array
    column: jax.Array
    valid: jax.Array


class ActiveSetSolution(NamedTuple):
    c: jax.Array
    z: jax.Array
    feasible: jax.Array
    memory: ActiveSetMemory
    pivots: jax.Array
    maxed: jax.Array  # the pivot limit was reached before optimality or infeasibility


def independent_rows(F: np.ndarray) -> np.ndarray:
    """``n`` rows of ``F`` with linearly independent normals (greedy, the best conditioned first)."""
    F = np.asarray(F, dtype=float)
    n = F.shape[1]
    chosen = []
    for i in np.argsort(-np.linalg.norm(F, axis=1), kind="stable"):
        trial = F[chosen + [int(i)]]
        if np.linalg.svd(trial, compute_uv=False)[-1] > 1e-6 * np.linalg.norm(trial, 2):
            chosen.append(int(i))
        if len(chosen) == n:
            return np.asarray(chosen, dtype=np.int32)
    raise ValueError("active set: the outer set's normals do not span R^n (the set is unbounded)")


def cold_memory(pair: ActiveSetPair, outer_rows: int, inner_rows: int, n: int, dtype) -> ActiveSetMemory:
    """The memory that makes the next solve start cold."""
    basis = jnp.concatenate([jnp.asarray([outer_rows + inner_rows], jnp.int32), jnp.asarray(pair.init_rows, jnp.int32)])
    return ActiveSetMemory(
        basis=basis, inverse=jnp.zeros((n + 1, n + 1), dtype), column=jnp.zeros(n + 1, dtype), valid=jnp.zeros((), bool)
    )


def _system(outer: Polytope, p, inner: Polytope, o, x):
    """``A = (F, col)`` and ``b (rows,)`` of the LP, ``A = [F, col]`` of ``(rows, n+1)``; rows: outer,
    inner, ``c >= 0``, ``c <= 1``. Kept in two parts: ``F`` is the sets' rows, shared by a whole
    batch, only ``col`` and ``b`` depend on the reference and the state."""
    Fp, gp, Fo, go = outer.F, outer.g, inner.F, inner.g
    go_shift = go + matvec(Fo, o)
    F = jnp.concatenate([Fp, -Fo, jnp.zeros((2, Fp.shape[1]), x.dtype)])
    col = jnp.concatenate([-(gp + matvec(Fp, p)), go_shift, jnp.array([-1.0, 1.0], x.dtype)])
    b = jnp.concatenate([jnp.zeros_like(gp), go_shift - matvec(Fo, x), jnp.array([0.0, 1.0], x.dtype)])
    return (F, col), b


def _times(A, y):
    """``A y`` for ``A = (F, col)`` (products as unrolled sums, `matvec`: under vmap a batched dot
    of these tiny matrices is a slow separate kernel on CPU)."""
    F, col = A
    return matvec(F, y[:-1]) + col * y[-1]


def _row(A, i):
    F, col = A
    return jnp.concatenate([F[i], col[i][..., None]], axis=-1)


def _vertex(B, inv, A, b):
    y = matvec(inv, b[B])
    return y, b - _times(A, y)


def _searching(state, tol, max_pivots):
    """A solve still pivots: a row is violated, infeasibility not proven, the limit not reached."""
    B, inv, y, s, piv, infeasible = state
    return jnp.any(s < -tol) & ~infeasible & (piv < max_pivots)


def _pivot(state, A, b, tol, cost, max_pivots):
    """One dual simplex pivot (module docstring); a no-op once the solve stops searching."""
    B, inv, y, s, piv, _ = state
    rows, n1 = b.shape[0], inv.shape[0]
    idx = jnp.arange(rows, dtype=jnp.int32)
    # the most violated row enters (Dantzig: few pivots); after 4(n+1) pivots the first
    # violated one (Bland's rule, which cannot cycle on degenerate bases)
    dantzig = jnp.argmin(s).astype(jnp.int32)
    bland = jnp.min(jnp.where(s < -tol, idx, rows)).astype(jnp.int32)
    q = jnp.where(piv < 4 * n1, dantzig, bland)
    aq = _row(A, q)
    d = matvec(inv.T, aq)  # also a_q' inv, the row that Sherman-Morrison needs
    mu = jnp.maximum(-matvec(inv.T, cost), 0.0)  # dual feasible up to rounding
    pos = d > tol
    ratio = jnp.where(pos, mu / jnp.where(pos, d, 1.0), jnp.inf)
    best = jnp.min(ratio)
    l = jnp.argmin(jnp.where(ratio <= best + tol * (1.0 + jnp.abs(best)), B, rows))  # ties: the smallest row
    infeasible = ~jnp.any(pos)
    dl = jnp.where(infeasible, 1.0, d[l])
    # Sherman-Morrison for row l of A_B replaced by a_q: inv - inv[:, l] (a_q' inv - e_l') / d_l
    new_inv = inv - jnp.outer(inv[:, l], d - jax.nn.one_hot(l, n1, dtype=inv.dtype)) / dl
    B, inv = jnp.where(infeasible, B, B.at[l].set(q)), jnp.where(infeasible, inv, new_inv)
    y, s = _vertex(B, inv, A, b)
    new = (B, inv, y, s, piv + jnp.where(infeasible, 0, 1).astype(jnp.int32), infeasible)
    go = _searching(state, tol, max_pivots)
    return jax.tree_util.tree_map(lambda a, o: jnp.where(go, a, o), new, state)


#: Under ``vmap``, once few solves of the batch still pivot, only those are gathered and
#: pivoted, in the smallest of these batch fractions (1/2 .. 1/512) that holds them (a plain vmapped while loop
#: pivots the whole batch as often as its slowest solve needs: measured 24 pivots against a
#: mean of 0.7 at n = 5; these five levels measured 0.31 M steps/s there, one level 1/4 0.23, none 0.16).
COMPACT_FRACTIONS = (2, 8, 32, 128, 512)


def _pivots(B0, inv0, A, b, tol, cost, max_pivots: int):
    """Pivot from the basis ``B0`` (inverse ``inv0``) until optimal, infeasible or the limit:
    ``(B, inv, y, s, pivots, infeasible)``. Inputs carry no derivative (see `solve_pair_active_set`)."""

    @jax.custom_batching.custom_vmap
    def run(B0, inv0, A, b, tol, cost):
        state = (B0, inv0, *_vertex(B0, inv0, A, b), jnp.zeros((), jnp.int32), jnp.zeros((), bool))
        return jax.lax.while_loop(
            lambda st: _searching(st, tol, max_pivots), lambda st: _pivot(st, A, b, tol, cost, max_pivots), state
        )

    @run.def_vmap
    def run_batch(axis_size, in_batched, B0, inv0, A, b, tol, cost):
        # the batch, compacted: pivot everyone while many search, then gather the few that do
        spread = lambda a, bat: a if bat else jnp.broadcast_to(a, (axis_size,) + a.shape)  # noqa: E731
        B0, inv0, b, tol = (
            spread(a, bat) for a, bat in zip((B0, inv0, b, tol), (in_batched[0], in_batched[1], in_batched[3], in_batched[4]))
        )
        data, data_batched = (A, b, tol, cost), (in_batched[2], True, True, in_batched[5])
        axes = jax.tree_util.tree_map(lambda bat: 0 if bat else None, data_batched)
        y0, s0 = jax.vmap(_vertex, in_axes=(0, 0, axes[0], 0))(B0, inv0, A, b)
        state = (B0, inv0, y0, s0, jnp.zeros(axis_size, jnp.int32), jnp.zeros(axis_size, bool))
        searching = jax.vmap(lambda st, t: _searching(st, t, max_pivots))
        pivot = jax.vmap(lambda st, A, b, t, c: _pivot(st, A, b, t, c, max_pivots), in_axes=(0, *axes))
        chunks = sorted({max(1, axis_size // f) for f in COMPACT_FRACTIONS if axis_size // f < axis_size})

        def everyone(st):
            return pivot(st, *data)

        def gathered(chunk, st):
            idx = jnp.nonzero(searching(st, tol), size=chunk, fill_value=axis_size)[0]  # padding: out of range
            take = lambda a: jnp.take(a, idx, axis=0, mode="clip")  # noqa: E731
            sub_data = jax.tree_util.tree_map(lambda a, bat: take(a) if bat else a, data, data_batched)
            sub = pivot(jax.tree_util.tree_map(take, st), *sub_data)
            return jax.tree_util.tree_map(lambda a, v: a.at[idx].set(v, mode="drop"), st, sub)

        branches = [partial(gathered, c) for c in chunks] + [everyone]

        def body(st):
            count = jnp.sum(searching(st, tol))
            level = jnp.searchsorted(jnp.asarray(chunks), count)  # the smallest chunk that holds them
            return jax.lax.switch(level, branches, st)

        out = jax.lax.while_loop(lambda st: jnp.any(searching(st, tol)), body, state)
        return out, (True,) * 6

    return run(B0, inv0, A, b, tol, cost)


def solve_pair_active_set(
    pair: ActiveSetPair, outer: Polytope, p, inner: Polytope, o, x, memory: ActiveSetMemory
) -> ActiveSetSolution:
    """Optimum of LP (24)-(27) for the pair by the dual simplex method (module docstring)."""
    n = x.shape[0]
    A, b = _system(outer, p, inner, o, x)
    rows = b.shape[0]
    A_c, b_c = jax.lax.stop_gradient(A), jax.lax.stop_gradient(b)
    tol = tolerance(x.dtype, 1.0 + jnp.max(jnp.abs(b_c)) + jnp.maximum(jnp.max(jnp.abs(A_c[0])), jnp.max(jnp.abs(A_c[1]))))

    # the perturbed objective e_c + eps w (module docstring): mu_B = -A_B^{-T} (e_c + eps w)
    init = jnp.asarray(pair.init_rows, jnp.int32)
    Fp_init = jax.lax.stop_gradient(outer.F)[init]
    cost = jnp.concatenate([-_EPS * jnp.sum(Fp_init, axis=0), jnp.ones(1, x.dtype)])

    def multipliers(inv):
        return -matvec(inv.T, cost)

    # the cold basis and its explicit inverse
    cold = jnp.concatenate([jnp.asarray([rows - 2], jnp.int32), init])
    Finv = jax.lax.stop_gradient(pair.init_inv)
    h = A_c[1][init]  # -(g_I + F_I p)
    inv_cold = jnp.concatenate(
        [
            jnp.concatenate([matvec(Finv, h)[:, None], Finv], axis=1),  # z = F_I^{-1} (b_I + h b_0), h = -(g_I + F_I p)
            jnp.concatenate([-jnp.ones((1, 1), x.dtype), jnp.zeros((1, n), x.dtype)], axis=1),
        ]
    )
    # the warm basis: the previous inverse updated for the new last column (Sherman-Morrison)
    delta = A_c[1][memory.basis] - memory.column
    u = matvec(memory.inverse, delta)
    denom = 1.0 + u[n]
    inv_warm = memory.inverse - jnp.outer(u, memory.inverse[n, :]) / jnp.where(jnp.abs(denom) > tol, denom, 1.0)
    warm_ok = memory.valid & (jnp.abs(denom) > 1e-8) & jnp.all(multipliers(inv_warm) >= 0.0) & jnp.all(jnp.isfinite(inv_warm))
    B0 = jnp.where(warm_ok, memory.basis, cold)
    inv0 = jnp.where(warm_ok, inv_warm, inv_cold)

    B, inv, y, s, piv, infeasible = _pivots(B0, inv0, A_c, b_c, tol, cost, pair.max_pivots)
    # A "proof" of infeasibility from a rounding-size violation (x on the boundary of the domain,
    # c = 1 + 5e-12 after many Sherman-Morrison updates) is not one: the vertex is optimal when
    # its violation is within the error of y = A_B^{-1} b_B, about tol (n + 1) max|A_B^{-1}|.
    loose = tol * (1.0 + (n + 1) * jnp.max(jnp.abs(inv)))
    optimal = (jnp.all(s >= -tol) & ~infeasible) | (infeasible & jnp.all(s >= -loose))
    maxed = ~optimal & ~infeasible
    # the value y, and the derivative of A_B^{-1} b_B on this piece (module docstring)
    y = jax.lax.stop_gradient(y)
    y = y + matvec(jax.lax.stop_gradient(inv), b[B] - _times((A[0][B], A[1][B]), y))
    c = jnp.clip(y[n], 0.0, 1.0)
    z = jnp.where(c > 0.0, y[:n], jnp.zeros_like(x))
    memory = ActiveSetMemory(basis=B, inverse=inv, column=A_c[1][B], valid=optimal)
    return ActiveSetSolution(c=c, z=z, feasible=optimal, memory=memory, pivots=piv, maxed=maxed)


def _discover(V_outer, V_inner, outer) -> ActiveSetPair:
    """The cold basis's rows of the (unscaled) outer set; the pivot cap ``MAX_PIVOTS (n + 1)``."""
    F = np.asarray(outer.F)
    return ActiveSetPair(init_rows=independent_rows(F), max_pivots=MAX_PIVOTS * (F.shape[1] + 1))


#: discovery of the active set: no vertex enumeration (the inner set's support vertices only)
METHOD = Method(needs_vertices=False, discover=_discover)
