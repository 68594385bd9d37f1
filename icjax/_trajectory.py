"""The result of a closed-loop run, shared by every controller (IC, eIC, LQR, MPC), and eq. (1)."""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

__all__ = ["Trajectory", "tracking_cost"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Closed loop over ``M`` steps (batched runs add leading axes to every field).

    Attributes:
        x: ``(M+1, n)`` states ``x_0 .. x_M``.
        u: ``(M, m)`` inputs actually applied (after saturation / safety filter).
        c: ``(M,)`` interpolation coefficient (IC), ``(M, 2)`` = ``(c1, c2)`` for eIC,
            zeros for controllers that do not interpolate.
        saturated: ``(M,)`` bool, the controller's input was outside ``U`` and was projected.
        infeasible: ``(M,)`` bool, the interpolation LP was infeasible (state outside the
            controller's domain); the step used the documented fallback. For MPC: the QP failed.
        filtered: ``(M,)`` bool, the safety filter changed the input (safe variants only).
        solve_time: ``(M,)`` seconds per step (host-side controllers such as MPC), else None.
        reference_outside: ``(M,)`` bool, ``r_k`` is outside the controller's domain
            ``Omega_v`` (the paper requires ``r in Omega_v``; the law still runs, but the
            published IC may then violate X: use a safe variant). None where not applicable.
    """

    x: jax.Array
    u: jax.Array
    c: jax.Array
    saturated: jax.Array
    infeasible: jax.Array
    filtered: jax.Array
    solve_time: Optional[jax.Array] = None
    reference_outside: Optional[jax.Array] = None


def tracking_cost(x, u, r, Q, R):
    """Eq. (1): ``sum_{k<M} (x_k-r_k)'Q(x_k-r_k) + u_k'R u_k + (x_M-r_M)'Q(x_M-r_M)``.

    ``x (..., M+1, n)``, ``u (..., M, m)``, ``r (..., M+1, n)``; batched over leading axes.
    """
    e = jnp.asarray(x) - jnp.asarray(r)
    u = jnp.asarray(u)
    state = jnp.einsum("...kn,nm,...km->...", e, jnp.asarray(Q), e)
    inputs = jnp.einsum("...kn,nm,...km->...", u, jnp.asarray(R), u)
    return state + inputs
