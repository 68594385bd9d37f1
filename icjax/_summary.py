"""Per-run summaries of closed loops: cost (1), constraint violations, status counts.

One definition used by every experiment, test and the Monte Carlo driver, so that "J",
"violating" and "infeasible" mean the same thing everywhere. Pure JAX: it runs batched and
inside ``jit`` (the Monte Carlo loop keeps summaries only, never trajectories).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._trajectory import Status, Trajectory, has, tracking_cost

__all__ = ["RunSummary", "summarize"]


class RunSummary(NamedTuple):
    """Summary of one closed loop (batched runs: every field gets the batch axes).

    Attributes
    ----------
    cost : array
        J of eq. (1).
    violation_x : array
        Largest violation ``max_k max_i (F_x x_k - g_x)_i`` of ``X``; 0 if none.
    violation_u : array
        The same for ``U`` over the applied inputs.
    saturated, infeasible, filtered, empty, qp_failed : int array
        The number of steps with that `Status` bit.
    final_error : array
        ``||x_M - r_M||``.
    """

    cost: jax.Array
    violation_x: jax.Array
    violation_u: jax.Array
    saturated: jax.Array
    infeasible: jax.Array
    filtered: jax.Array
    empty: jax.Array
    qp_failed: jax.Array
    final_error: jax.Array

    def violating(self, tol: float = 1e-7):
        """Runs whose states left ``X`` or inputs left ``U`` by more than ``tol``."""
        return (np.asarray(self.violation_x) > tol) | (np.asarray(self.violation_u) > tol)


def _largest_violation(P, z):
    """``max(0, max_k P.violation(z_k))`` over the time axis (the second to last)."""
    return jnp.maximum(jnp.max(P.violation(jnp.asarray(z)), axis=-1), 0.0)


def summarize(trajectory: Trajectory, reference, problem) -> RunSummary:
    """Summarise closed loops: cost (1), constraint violations, status counts, final error.

    Parameters
    ----------
    trajectory : Trajectory
        One run or a batch (leading axes).
    reference : array (..., M+1, n)
    problem : TrackingProblem
        Its ``Q, R`` define J, its ``X, U`` the violations.

    Returns
    -------
    RunSummary
        Every field with the batch axes of ``trajectory``.
    """
    x, u, r = jnp.asarray(trajectory.x), jnp.asarray(trajectory.u), jnp.asarray(reference)
    status = jnp.asarray(trajectory.status)

    def count(flag):
        return jnp.sum(has(status, flag), axis=-1, dtype=jnp.int32)

    return RunSummary(
        cost=tracking_cost(x, u, r.astype(x.dtype), problem.Q, problem.R),
        violation_x=_largest_violation(problem.X, x),
        violation_u=_largest_violation(problem.U, u),
        saturated=count(Status.SATURATED),
        infeasible=count(Status.INFEASIBLE),
        filtered=count(Status.FILTERED),
        empty=count(Status.EMPTY),
        qp_failed=count(Status.QP_FAILED),
        final_error=jnp.linalg.norm(x[..., -1, :] - r[..., -1, :].astype(x.dtype), axis=-1),
    )
