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
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope
from ._validate import tolerance

__all__ = ["ActiveSetPair", "ActiveSetMemory", "ActiveSetSolution", "solve_pair_active_set", "independent_rows", "MAX_PIVOTS"]

#: Default pivot limit per step and pair, as a multiple of ``n + 1``.
MAX_PIVOTS = 8
_EPS = 1e-10  # the objective perturbation


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ActiveSetPair:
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
    return ActiveSetMemory(basis=basis, inverse=jnp.zeros((n + 1, n + 1), dtype), column=jnp.zeros(n + 1, dtype),
                           valid=jnp.zeros((), bool))


def _system(outer: Polytope, p, inner: Polytope, o, x):
    """``A (rows, n+1)`` and ``b (rows,)`` of the LP; rows: outer, inner, ``c >= 0``, ``c <= 1``."""
    n = x.shape[0]
    Fp, gp, Fo, go = outer.F, outer.g, inner.F, inner.g
    go_shift = go + Fo @ o
    A = jnp.concatenate([
        jnp.concatenate([Fp, -(gp + Fp @ p)[:, None]], axis=1),
        jnp.concatenate([-Fo, go_shift[:, None]], axis=1),
        jnp.concatenate([jnp.zeros((2, n), x.dtype), jnp.array([[-1.0], [1.0]], x.dtype)], axis=1),
    ])
    b = jnp.concatenate([jnp.zeros_like(gp), go_shift - Fo @ x, jnp.array([0.0, 1.0], x.dtype)])
    return A, b


def solve_pair_active_set(pair: ActiveSetPair, outer: Polytope, p, inner: Polytope, o, x, memory: ActiveSetMemory) -> ActiveSetSolution:
    """Optimum of LP (24)-(27) for the pair by the dual simplex method (module docstring)."""
    n = x.shape[0]
    A, b = _system(outer, p, inner, o, x)
    rows = A.shape[0]
    A_c, b_c = jax.lax.stop_gradient(A), jax.lax.stop_gradient(b)
    tol = tolerance(x.dtype, 1.0 + jnp.max(jnp.abs(b_c)) + jnp.max(jnp.abs(A_c)))
    idx = jnp.arange(rows, dtype=jnp.int32)

    # the perturbed objective e_c + eps w (module docstring): mu_B = -A_B^{-T} (e_c + eps w)
    init = jnp.asarray(pair.init_rows, jnp.int32)
    Fp_init = jax.lax.stop_gradient(outer.F)[init]
    cost = jnp.concatenate([-_EPS * jnp.sum(Fp_init, axis=0), jnp.ones(1, x.dtype)])

    def multipliers(inv):
        return -inv.T @ cost

    # the cold basis and its explicit inverse
    cold = jnp.concatenate([jnp.asarray([rows - 2], jnp.int32), init])
    Finv = jax.lax.stop_gradient(pair.init_inv)
    h = A_c[init, n]  # -(g_I + F_I p)
    inv_cold = jnp.concatenate([
        jnp.concatenate([(Finv @ h)[:, None], Finv], axis=1),  # z = F_I^{-1} (b_I + h b_0), h = -(g_I + F_I p)
        jnp.concatenate([-jnp.ones((1, 1), x.dtype), jnp.zeros((1, n), x.dtype)], axis=1),
    ])
    # the warm basis: the previous inverse updated for the new last column (Sherman-Morrison)
    delta = A_c[memory.basis, n] - memory.column
    u = memory.inverse @ delta
    denom = 1.0 + memory.inverse[n, :] @ delta
    inv_warm = memory.inverse - jnp.outer(u, memory.inverse[n, :]) / jnp.where(jnp.abs(denom) > tol, denom, 1.0)
    warm_ok = memory.valid & (jnp.abs(denom) > 1e-8) & jnp.all(multipliers(inv_warm) >= 0.0) & jnp.all(jnp.isfinite(inv_warm))
    B0 = jnp.where(warm_ok, memory.basis, cold)
    inv0 = jnp.where(warm_ok, inv_warm, inv_cold)

    def vertex(B, inv):
        y = inv @ b_c[B]
        return y, b_c - A_c @ y

    y0, s0 = vertex(B0, inv0)

    def cond(state):
        B, inv, y, s, piv, infeasible = state
        return jnp.any(s < -tol) & ~infeasible & (piv < pair.max_pivots)

    def body(state):
        B, inv, y, s, piv, _ = state
        # the most violated row enters (Dantzig: few pivots); after 2(n+1) pivots the first
        # violated one (Bland's rule, which cannot cycle on degenerate bases)
        dantzig = jnp.argmin(s).astype(jnp.int32)
        bland = jnp.min(jnp.where(s < -tol, idx, rows)).astype(jnp.int32)
        q = jnp.where(piv < 4 * (n + 1), dantzig, bland)
        aq = A_c[q]
        d = inv.T @ aq
        mu = jnp.maximum(multipliers(inv), 0.0)  # dual feasible up to rounding
        pos = d > tol
        ratio = jnp.where(pos, mu / jnp.where(pos, d, 1.0), jnp.inf)
        best = jnp.min(ratio)
        l = jnp.argmin(jnp.where(ratio <= best + tol * (1.0 + jnp.abs(best)), B, rows))  # ties: the smallest row
        infeasible = ~jnp.any(pos)
        dl = jnp.where(infeasible, 1.0, d[l])
        # Sherman-Morrison for row l of A_B replaced by a_q: inv - inv[:, l] (a_q' inv - e_l') / d_l
        new_inv = inv - jnp.outer(inv[:, l], aq @ inv - jax.nn.one_hot(l, n + 1, dtype=inv.dtype)) / dl
        B, inv = jnp.where(infeasible, B, B.at[l].set(q)), jnp.where(infeasible, inv, new_inv)
        y, s = vertex(B, inv)
        return B, inv, y, s, piv + jnp.where(infeasible, 0, 1).astype(jnp.int32), infeasible

    state = (B0, inv0, y0, s0, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    B, inv, y, s, piv, infeasible = jax.lax.while_loop(cond, body, state)
    optimal = jnp.all(s >= -tol) & ~infeasible
    maxed = ~optimal & ~infeasible
    # the value y, and the derivative of A_B^{-1} b_B on this piece (module docstring)
    y = jax.lax.stop_gradient(y)
    y = y + jax.lax.stop_gradient(inv) @ (b[B] - A[B] @ y)
    c = jnp.clip(y[n], 0.0, 1.0)
    z = jnp.where(c > 0.0, y[:n], jnp.zeros_like(x))
    memory = ActiveSetMemory(basis=B, inverse=inv, column=A_c[B, n], valid=optimal)
    return ActiveSetSolution(c=c, z=z, feasible=optimal, memory=memory, pivots=piv, maxed=maxed)
