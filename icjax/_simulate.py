"""Online control laws and the closed loop (``lax.scan``) for every JAX controller.

Per step ``k`` (DESIGN conventions):
1. the controller's law gives ``u`` (IC: the convex combination of the two tracking laws at
   the optimal decomposition; eIC: the active branch; LQR: ``K x + l_k``);
2. the plant saturates: ``u`` is clipped onto the box ``U`` (flag ``saturated``);
3. safe variants project the input onto ``S(x)`` (flag ``filtered``);
4. ``x_{k+1} = A x_k + B u_k``.
The feedforward sequences ``l_k`` of every law are computed once per reference, before the
loop (backward recursion, ``O(M n^2)``), so a step costs the coefficient solve only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._controllers import EICController, ICController, SaturatedLQR
from ._interpolation import solve_pair
from ._linalg import matvec
from ._lqr import feedforwards
from ._safety import apply_filter
from ._trajectory import Trajectory
from ._validate import tolerance

__all__ = ["simulate", "simulate_batch", "control", "Decomposition", "EICDecomposition", "interpolate", "laws_of"]


class Decomposition(NamedTuple):
    """IC decomposition ``x = c xv + (1-c) xo`` with ``xv in Omega_v``, ``xo - r in Omega_o``.

    ``zv = c xv`` is what the law uses (well defined at ``c = 0``). Where ``c = 0`` the
    returned ``xv`` is the origin; where ``c = 1``, ``xo = r``. If ``feasible`` is False
    (``x`` outside ``conv(Omega_v U (Omega_o + r))``), ``c = 1`` and ``zv = xv = x``: the
    low-gain fallback.
    """

    c: jax.Array
    xv: jax.Array
    xo: jax.Array
    zv: jax.Array
    feasible: jax.Array


class EICDecomposition(NamedTuple):
    """eIC: ``x - r in Omega_s`` gives ``x = c2 xs + (1-c2) xo`` (``c1 = 0``), else
    ``x = c1 xv + (1-c1) xs`` (``c2 = 0``). ``in_mid`` says which branch is active."""

    c1: jax.Array
    c2: jax.Array
    xv: jax.Array
    xs: jax.Array
    xo: jax.Array
    in_mid: jax.Array
    feasible: jax.Array


def _parts(c, z, x, outer_default, inner_default):
    """``x_outer = z / c`` and ``x_inner = (x - z) / (1 - c)``, with defaults where undefined."""
    tiny = jnp.finfo(x.dtype).tiny ** 0.5
    has_outer, has_inner = c > tiny, c < 1.0 - tiny
    x_outer = jnp.where(has_outer, z / jnp.where(has_outer, c, 1.0), outer_default)
    x_inner = jnp.where(has_inner, (x - z) / jnp.where(has_inner, 1.0 - c, 1.0), inner_default)
    return x_outer, x_inner


def _ic_solve(ctrl: ICController, x, r):
    sol = solve_pair(ctrl.pair, x, jnp.zeros_like(x), r)
    c = jnp.where(sol.feasible, sol.c, 1.0)
    zv = jnp.where(sol.feasible, sol.z, x)
    return c, zv, sol.feasible


def _eic_solve(ctrl: EICController, x, r):
    zero = jnp.zeros_like(x)
    mid_high = solve_pair(ctrl.pair_mid_high, x, r, r)
    low_mid = solve_pair(ctrl.pair_low_mid, x, zero, r)
    in_mid = mid_high.feasible
    c1 = jnp.where(in_mid, 0.0, jnp.where(low_mid.feasible, low_mid.c, 1.0))
    zv = jnp.where(in_mid, zero, jnp.where(low_mid.feasible, low_mid.z, x))
    c2 = jnp.where(in_mid, mid_high.c, 0.0)
    zs_mid = jnp.where(in_mid, mid_high.z, zero)  # c2 xs in the mid-high branch
    return c1, c2, zv, zs_mid, in_mid, in_mid | low_mid.feasible


def interpolate(controller, x, r):
    """The optimal decomposition of ``x`` for reference sample ``r`` (LP (24)-(27); eIC: the
    active branch's LP (32)-(35) or (38)-(41)). Pure JAX: ``jit``/``vmap``/``grad``."""
    x, r = jnp.asarray(x), jnp.asarray(r, dtype=jnp.asarray(x).dtype)
    if isinstance(controller, ICController):
        c, zv, feasible = _ic_solve(controller, x, r)
        xv, xo = _parts(c, zv, x, jnp.zeros_like(x), r)
        return Decomposition(c=c, xv=xv, xo=xo, zv=zv, feasible=feasible)
    if isinstance(controller, EICController):
        c1, c2, zv, zs, in_mid, feasible = _eic_solve(controller, x, r)
        xv, xs_low = _parts(c1, zv, x, jnp.zeros_like(x), r)
        xs_mid, xo = _parts(c2, zs, x, r, r)
        xs = jnp.where(in_mid, xs_mid, xs_low)
        xo = jnp.where(in_mid, xo, r)
        return EICDecomposition(c1=c1, c2=c2, xv=xv, xs=xs, xo=xo, in_mid=in_mid, feasible=feasible)
    raise TypeError(f"interpolate: controller must be an IC or eIC controller, got {type(controller).__name__}")


def _blend(outer, l_outer, inner, l_inner, x, z, c):
    """``c kappa_a(x_a) + (1-c) kappa_b(x_b)`` with ``z = c x_a``: ``Ka z + c la + Kb (x - z) + (1-c) lb``."""
    return matvec(outer.K, z) + c * l_outer + matvec(inner.K, x - z) + (1.0 - c) * l_inner


def laws_of(controller):
    """The tracking laws whose feedforward the controller needs, in a fixed order."""
    if isinstance(controller, ICController):
        return (controller.high, controller.low)
    if isinstance(controller, EICController):
        return (controller.high, controller.mid, controller.low)
    if isinstance(controller, SaturatedLQR):
        return (controller.law,)
    raise TypeError(f"controller: expected an IC, eIC or saturated-LQR controller, got {type(controller).__name__}")


def _raw_input(controller, x, r, ff):
    """The law's input before saturation, the coefficient(s) and the infeasible flag."""
    if isinstance(controller, ICController):
        l_high, l_low = ff
        c, zv, feasible = _ic_solve(controller, x, r)
        u = _blend(controller.low, l_low, controller.high, l_high, x, zv, c)
        return u, c, ~feasible
    if isinstance(controller, EICController):
        l_high, l_mid, l_low = ff
        c1, c2, zv, zs, in_mid, feasible = _eic_solve(controller, x, r)
        u_mid_high = _blend(controller.mid, l_mid, controller.high, l_high, x, zs, c2)
        u_low_mid = _blend(controller.low, l_low, controller.mid, l_mid, x, zv, c1)
        return jnp.where(in_mid, u_mid_high, u_low_mid), jnp.stack([c1, c2]), ~feasible
    (l,) = ff
    return matvec(controller.law.K, x) + l, jnp.zeros((), x.dtype), jnp.zeros((), bool)


class StepResult(NamedTuple):
    u: jax.Array
    c: jax.Array
    saturated: jax.Array
    infeasible: jax.Array
    filtered: jax.Array


def control(controller, x, r, ff) -> StepResult:
    """One step of the online law: raw input, saturation onto ``U``, optional safety filter.

    ``ff`` is the tuple of this step's feedforward terms, one per law of ``laws_of``.
    """
    u_raw, c, infeasible = _raw_input(controller, x, r, ff)
    lower = jnp.asarray(controller.box.lower, x.dtype)
    upper = jnp.asarray(controller.box.upper, x.dtype)
    u = jnp.clip(u_raw, lower, upper)
    tol = tolerance(x.dtype, 1.0 + jnp.max(jnp.abs(upper - lower)))
    saturated = jnp.any(jnp.abs(u - u_raw) > tol)
    filtered = jnp.zeros((), bool)
    if controller.safety is not None:
        res = apply_filter(controller.safety, x, u)
        u, filtered, infeasible = res.u, res.changed, infeasible | res.empty
    return StepResult(u=u, c=c, saturated=saturated, infeasible=infeasible, filtered=filtered)


def _check_inputs(controller, x0, reference, batched: bool):
    """Shape and finiteness checks before tracing (skipped for traced arguments)."""
    n = np.shape(controller.A)[0]
    lead = np.shape(x0)[:1] if batched else ()
    want_r = "(batch, M+1, n)" if batched else "(M+1, n)"
    shape_r = np.shape(reference)
    if len(shape_r) != len(lead) + 2 or shape_r[-1] != n or shape_r[-2] < 2 or shape_r[: len(lead)] != lead:
        raise ValueError(f"reference must have shape {want_r} with n = {n}, M >= 1, got {shape_r}")
    if np.shape(x0) != lead + (n,):
        raise ValueError(f"x0 must have shape {lead + (n,)}, got {np.shape(x0)}")
    for name, value in (("reference", reference), ("x0", x0)):
        if not isinstance(value, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(value))):
            raise ValueError(f"{name} contains NaN or inf")


_CHUNK = 256  # closed loops advanced together: their per-step working set stays in cache


@jax.jit
def _closed_loop(controller, x0, reference):
    """Batched closed loop in chunks of ``_CHUNK`` runs, one chunk after the other.

    A chunk's per-step arrays (``(256, J)`` for the coefficient solve) stay in the CPU
    caches; one batch of 8192 did not, and ran 3x slower (measured, paper example).
    """
    B = x0.shape[0]
    if B <= _CHUNK:
        return _closed_loop_chunk(controller, x0, reference)
    n_chunks = -(-B // _CHUNK)
    pad = n_chunks * _CHUNK - B
    if pad:  # repeat the last run; the copies are dropped below
        x0 = jnp.concatenate([x0, jnp.repeat(x0[-1:], pad, axis=0)])
        reference = jnp.concatenate([reference, jnp.repeat(reference[-1:], pad, axis=0)])
    chunks = (x0.reshape((n_chunks, _CHUNK) + x0.shape[1:]), reference.reshape((n_chunks, _CHUNK) + reference.shape[1:]))
    out = jax.lax.map(lambda a: _closed_loop_chunk(controller, *a), chunks)
    return jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * _CHUNK,) + a.shape[2:])[:B], out)


def _closed_loop_chunk(controller, x0, reference):
    """Batched closed loop: ``x0 (B, n)``, ``reference (B, M+1, n)``.

    Time-major inside (``(M+1, B, n)``): one transposition in, one out, and the feedforward
    scan feeds the closed-loop scan without re-layout (``vmap`` of a per-sample scan spent
    40% of its time in such transposes, measured).
    """
    dtype = x0.dtype
    A = jnp.asarray(controller.A, dtype)
    B = jnp.asarray(controller.B, dtype)
    R = jnp.swapaxes(reference, 0, 1)  # (M+1, B, n)
    ffs = feedforwards(laws_of(controller), R)  # each (M, B, m)

    def step_one(x, r, ff):
        out = control(controller, x, r, ff)
        return matvec(A, x) + matvec(B, out.u), out

    def step(x, inputs):
        r, ff = inputs
        x_next, out = jax.vmap(step_one)(x, r, ff)
        return x_next, (x_next, out)

    _, (states, out) = jax.lax.scan(step, x0, (R[:-1], ffs))
    x = jnp.concatenate([x0[:, None], jnp.swapaxes(states, 0, 1)], axis=1)
    out = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), out)
    outside = ~controller.domain.contains(reference[:, :-1], tol=tolerance(dtype, 10.0))
    return Trajectory(
        x=x,
        u=out.u,
        c=out.c,
        saturated=out.saturated,
        infeasible=out.infeasible,
        filtered=out.filtered,
        reference_outside=outside,
    )


def _as_float(x0, reference):
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(jnp.result_type(float))
    return x0, jnp.asarray(reference, x0.dtype)


def simulate(controller, x0, reference) -> Trajectory:
    """Closed loop of ``controller`` from ``x0 (n,)`` along ``reference (M+1, n)``.

    JAX controllers (IC, eIC, saturated LQR, safe or not) run in one ``lax.scan`` and work
    under ``jit``, ``vmap`` (over ``x0`` and references) and ``grad``; for large batches
    ``simulate_batch`` is faster than ``vmap``. Host controllers (``icjax.MPC``) run their
    own loop and return the same ``Trajectory``.
    """
    if hasattr(controller, "simulate") and not hasattr(controller, "box"):
        return controller.simulate(x0, reference)
    _check_inputs(controller, x0, reference, batched=False)
    x0, reference = _as_float(x0, reference)
    batch = _closed_loop(controller, x0[None], reference[None])
    return jax.tree_util.tree_map(lambda a: a[0], batch)


def simulate_batch(controller, x0s, references) -> Trajectory:
    """Closed loops of a batch: ``x0s (B, n)``, ``references (B, M+1, n)``; fields get a
    leading batch axis. Equal to ``vmap(simulate)``, but laid out time-major inside."""
    if hasattr(controller, "simulate_batch") and not hasattr(controller, "box"):
        return controller.simulate_batch(x0s, references)
    _check_inputs(controller, x0s, references, batched=True)
    x0s, references = _as_float(x0s, references)
    return _closed_loop(controller, x0s, references)
