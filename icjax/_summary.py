"""Per-run summaries of closed loops: cost (1), constraint violations, status counts.

One definition used by every experiment, test and the Monte Carlo driver, so that "J",
"violating" and "infeasible" mean the same thing everywhere. It is a fold over time
(`SummaryState`, `summary_step`, `summary_end`): ``summarize`` folds a stored `Trajectory`,
and the Monte Carlo loop folds the closed loop as it runs, without storing trajectories,
with the same arithmetic. Pure JAX: batched and inside ``jit``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._trajectory import Status, Trajectory

__all__ = ["RunSummary", "summarize", "SummaryState", "summary_init", "summary_step", "summary_end"]

#: the `RunSummary` field that counts each `Status` bit's steps (every bit has one; NON_FINITE
#: also counts steps whose x or u is non-finite without the bit, and a non-finite x_M)
_COUNTED = {
    "saturated": Status.SATURATED,
    "infeasible": Status.INFEASIBLE,
    "filtered": Status.FILTERED,
    "empty": Status.EMPTY,
    "qp_failed": Status.QP_FAILED,
    "max_pivots": Status.MAX_PIVOTS,
    "non_finite": Status.NON_FINITE,
}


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
    saturated, infeasible, filtered, empty, qp_failed, max_pivots : int array
        The number of steps with that `Status` bit.
    final_error : array
        ``||x_M - r_M||``.
    non_finite : int array
        The number of steps ``k < M`` whose state or input held NaN or inf (`Status.NON_FINITE`,
        or found so in ``x_k``, ``u_k`` where the loop did not set the bit), plus one if the final
        state ``x_M`` (with a plant model: or the plant's) does. Such a run has failed: its
        cost and violations are not numbers to trust, and `violating` counts it.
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
    max_pivots: jax.Array = 0
    non_finite: jax.Array = 0

    def violating(self, tol: float = 1e-7):
        """Runs whose states left ``X`` or inputs left ``U`` by more than ``tol``, or that failed
        with a NaN or inf (`failed`): a failed run is never counted as clean."""
        vx, vu = np.asarray(self.violation_x), np.asarray(self.violation_u)
        return (vx > tol) | (vu > tol) | self.failed()

    def failed(self):
        """Runs whose states or inputs held NaN or inf (``non_finite > 0``, or a summary whose
        cost or violations are not finite)."""
        numbers = (self.cost, self.violation_x, self.violation_u)
        bad = np.asarray(self.non_finite) > 0
        for a in numbers:
            bad = bad | ~np.isfinite(np.asarray(a))
        return bad


class SummaryState(NamedTuple):
    """The running fold of a summary: cost so far, largest violations, one count per status bit."""

    cost: jax.Array
    violation_x: jax.Array
    violation_u: jax.Array
    counts: tuple


def _quad(e, W):
    """``e' W e`` over a batch ``e (..., k)``, unrolled: elementwise work that fuses into the
    closed loop (a batched dot with an inner size of 2 ran 30% slower, measured). Known zero
    weights are skipped (adding an exact zero changes nothing)."""
    k = e.shape[-1]
    if isinstance(W, jax.core.Tracer):
        pairs = [(i, j, W[i, j]) for i in range(k) for j in range(k)]
    else:
        W = np.asarray(W, dtype=float)
        pairs = [(i, j, float(W[i, j])) for i in range(k) for j in range(k) if W[i, j] != 0.0]
    return sum((w * e[..., i] * e[..., j] for i, j, w in pairs), jnp.zeros(e.shape[:-1], e.dtype))


def summary_init(batch_shape, dtype) -> SummaryState:
    zero = jnp.zeros(batch_shape, dtype)
    counts = tuple(jnp.zeros(batch_shape, jnp.int32) for _ in _COUNTED)
    return SummaryState(cost=zero, violation_x=zero, violation_u=zero, counts=counts)


def _all_finite(a):
    return jnp.all(jnp.isfinite(a), axis=-1)


def summary_step(acc: SummaryState, x, u, r, status, problem) -> SummaryState:
    """Fold in step ``k``: ``(x_k - r_k)'Q(x_k - r_k) + u_k'R u_k``, violations of ``x_k``, ``u_k``,
    one count per `Status` bit (NON_FINITE also where ``x_k`` or ``u_k`` is non-finite without it)."""
    hits = {name: (status & int(f)) != 0 for name, f in _COUNTED.items()}
    hits["non_finite"] = hits["non_finite"] | ~_all_finite(x) | ~_all_finite(u)  # a trajectory of any loop
    return SummaryState(
        cost=acc.cost + _quad(x - r, problem.Q) + _quad(u, problem.R),
        violation_x=jnp.maximum(acc.violation_x, problem.X.violation(x)),
        violation_u=jnp.maximum(acc.violation_u, problem.U.violation(u)),
        counts=tuple(n + hits[name].astype(jnp.int32) for n, name in zip(acc.counts, _COUNTED)),
    )


def summary_end(acc: SummaryState, x_M, r_M, problem, plant_finite=None) -> RunSummary:
    """The terminal term ``(x_M - r_M)'Q(x_M - r_M)``, the violation of ``x_M``, and the summary
    (``plant_finite``: whether the plant's final state is finite, with a plant model)."""
    e = x_M - r_M
    counts = dict(zip(_COUNTED, acc.counts))
    finite_M = _all_finite(x_M) if plant_finite is None else _all_finite(x_M) & plant_finite
    counts["non_finite"] = counts["non_finite"] + (~finite_M).astype(jnp.int32)
    return RunSummary(
        cost=acc.cost + _quad(e, problem.Q),
        violation_x=jnp.maximum(jnp.maximum(acc.violation_x, problem.X.violation(x_M)), 0.0),
        violation_u=jnp.maximum(acc.violation_u, 0.0),
        final_error=jnp.linalg.norm(e, axis=-1),
        **counts,
    )


def summarize(trajectory: Trajectory, reference, problem) -> RunSummary:
    """Summarise closed loops: cost (1), constraint violations, status counts, final error.

    Parameters
    ----------
    trajectory : Trajectory
        One run or a batch (leading axes).
    reference : array (..., M+1, n)
    problem : TrackingProblem or JaxController
        Anything with ``Q, R`` (the cost (1)) and ``X, U`` (the constraints).

    Returns
    -------
    RunSummary
        Every field with the batch axes of ``trajectory``. A run whose states or inputs hold
        NaN or inf (`Status.NON_FINITE`, or found so here) has ``non_finite > 0`` and is
        counted by `RunSummary.violating`: it has failed, whatever its violations read.

    Examples
    --------
    >>> problem = icjax.paper_problem()
    >>> r = icjax.references.sine(150)
    >>> s = icjax.summarize(icjax.simulate(icjax.design_ic(problem), np.zeros(2), r), r, problem)
    >>> round(float(s.cost), 1), int(s.infeasible), int(s.saturated), float(s.violation_x)
    (301.8, 9, 8, 0.0)
    """
    x = jnp.asarray(trajectory.x)
    u, r = jnp.asarray(trajectory.u, x.dtype), jnp.asarray(reference, x.dtype)
    status = jnp.asarray(trajectory.status)
    time_major = [jnp.moveaxis(a, -2 if a.ndim == x.ndim else -1, 0) for a in (x[..., :-1, :], u, r[..., :-1, :], status)]

    def fold(acc, step):
        return summary_step(acc, *step, problem), None

    acc, _ = jax.lax.scan(fold, summary_init(x.shape[:-2], x.dtype), tuple(time_major))
    plant_finite = None
    if trajectory.plant_x is not None:  # the plant's final state, as the loops' own summaries check it
        batch = x.shape[:-2]
        last = jnp.asarray(trajectory.plant_x)[(slice(None),) * len(batch) + (-1,)]
        plant_finite = _all_finite(last.reshape(batch + (-1,)))
    return summary_end(acc, x[..., -1, :], r[..., -1, :], problem, plant_finite)
