"""Tune a controller's LQR weights by gradient through the whole closed loop.

The parameters ``theta`` (a dict of arrays) map to weights by a user function ``weights_of``
(``theta -> {name: (Q, R)}``, written with ``jax.numpy``; e.g. log-diagonals). The loss is the
mean tracking cost (1) over training runs, divided by its initial value, plus two smooth
penalties that keep the tuned controller admissible: the squared excess ``relu(F z - g)^2``
of the references over ``Omega_v(theta)`` (the paper requires ``r in Omega_v``) and of the
states over ``X``. Its gradient is exact on the current structure: `icjax.redesign`
re-assembles the whole controller in JAX and one ``jax.value_and_grad`` runs the batched
closed loop.

Between Adam steps the controller is designed afresh at the candidate weights (discovery in
NumPy). If that fails (sets not nested) or its closed loop on the training runs has more
violating or infeasible runs than the initial design, the step is rejected and the step size
halved (it grows back by 25% per accepted step); otherwise tuning continues from the fresh
design, so the gradient is always that of the structure the weights really have. Designs are
padded to sizes that only grow (`grow_sizes`), so a new structure costs no recompilation.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._design import design, pad, redesign
from ._online import simulate_batch
from ._progress import progress_bar as tqdm
from ._structure import structure_changed
from ._summary import RunSummary, summarize
from ._trajectory import tracking_cost

__all__ = ["TuneResult", "tune", "evaluate", "bad_runs", "grow_sizes"]


class TuneResult(NamedTuple):
    """``theta`` at the end, the fresh ``controller`` designed for it, and the ``history``."""

    theta: dict
    controller: object
    history: dict


def evaluate(problem, controller, x0s, references) -> RunSummary:
    """`RunSummary` of ``controller``'s closed loops from ``x0s`` along ``references``."""
    return jax.device_get(summarize(simulate_batch(controller, x0s, references), references, problem))


def bad_runs(summary: RunSummary, tol: float = 1e-9) -> int:
    """Runs that left ``X`` (by more than ``tol``) or had an infeasible or empty-filter step."""
    return int(np.sum(np.asarray(summary.violation_x) > tol) + np.sum((summary.infeasible + summary.empty) > 0))


def grow_sizes(needed: dict, current: dict | None = None, quantum: int = 8) -> dict:
    """Sizes that hold ``needed``: ``current`` where it suffices, else rounded up to ``quantum``.

    Sizes only grow, so a tuner's compiled loss is rebuilt a few times at most. One cell per
    facet stays 1 while it suffices (the solve then skips the cell selection); beyond, cells
    are rounded up to even counts (few facets have several)."""
    out = dict(current or {})
    for key, value in needed.items():
        if out.get(key, -1) >= value:
            continue
        if key.endswith(".cells"):
            out[key] = value if value == 1 else -(-value // 2) * 2
        else:
            out[key] = -(-value // quantum) * quantum
    return out


def _numpy_weights(weights_of, theta) -> dict:
    return {k: tuple(np.asarray(a, dtype=float) for a in v) for k, v in weights_of(theta).items()}


def _loss(problem, weights_of, penalty):
    Q, R = problem.Q, problem.R
    Fx, gx = jnp.asarray(problem.X.F), jnp.asarray(problem.X.g)

    def loss(theta, ctrl, x0s, refs, scale):
        c = redesign(ctrl, **weights_of(theta))
        tr = simulate_batch(c, x0s, refs)
        J = tracking_cost(tr.x, tr.u, refs, Q, R)
        # Smooth admissibility penalties (zero when admissible): references in Omega_v(theta)
        # (padding rows read 0'x <= 1), states in X.
        out_ref = jax.nn.relu(jnp.einsum("pn,bkn->bkp", c.domain.F, refs) - c.domain.g)
        out_x = jax.nn.relu(jnp.einsum("pn,bkn->bkp", Fx, tr.x) - gx)
        pen = jnp.mean(jnp.sum(out_ref**2, axis=(1, 2)) + jnp.sum(out_x**2, axis=(1, 2)))
        return jnp.mean(J) / scale + penalty * pen, (J, pen)

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


def tune(
    problem,
    controller,
    weights_of: Callable,
    theta: dict,
    x0s,
    references,
    steps: int = 100,
    lr: float = 0.1,
    penalty: float = 100.0,
    progress: bool = True,
) -> TuneResult:
    """Adam on the normalised training loss, designing afresh between steps (module docstring).

    Parameters
    ----------
    problem
        the `TrackingProblem` (its ``Q, R`` define the cost (1), its ``X`` the penalty).
    controller
        the initial design (any JAX kind, safe or not), made at ``weights_of(theta)``.
    weights_of
        ``theta -> {name: (Q, R)}`` for some of the controller's weight names.
    theta
        the initial parameters (a dict of arrays).
    x0s, references
        the training runs ``(B, n)``, ``(B, M+1, n)``.
    """
    kind, safe = type(controller), controller.safe
    theta = {k: jnp.asarray(v) for k, v in theta.items()}
    x0s, refs = jnp.asarray(x0s), jnp.asarray(references)
    sizes = grow_sizes(controller.structure.sizes())
    current = pad(controller, sizes)
    start = evaluate(problem, current, x0s, refs)
    scale, limit = float(np.mean(start.cost)), bad_runs(start)
    value_and_grad = _loss(problem, weights_of, penalty)
    opt = optax.inject_hyperparams(optax.adam)(learning_rate=lr)
    state = opt.init(theta)
    history = dict(
        step=[],
        mean_J=[],
        penalty=[],
        lr=[],
        structure_changes=0,
        rejected=0,
        design_failures=0,
        sizes=[dict(sizes)],
        time_grad_s=0.0,
        time_design_s=0.0,
    )
    bar = tqdm(range(steps + 1), desc="tune", leave=False, disable=not progress)
    for step in bar:
        t0 = time.perf_counter()
        (_, (J, pen)), grad = value_and_grad(theta, current, x0s, refs, scale)
        J = np.asarray(J)
        history["time_grad_s"] += time.perf_counter() - t0
        step_lr = float(state.hyperparams["learning_rate"])
        for key, value in (("step", step), ("mean_J", float(J.mean())), ("penalty", float(pen)), ("lr", step_lr)):
            history[key].append(value)
        bar.set_postfix(J=f"{J.mean():.2f}", lr=f"{step_lr:.3f}", changes=history["structure_changes"])
        if step == steps:
            break
        updates, new_state = opt.update(grad, state, theta)
        cand = optax.apply_updates(theta, updates)
        t0 = time.perf_counter()
        fresh = None
        try:
            fresh = design(kind, problem, {**controller.weights, **_numpy_weights(weights_of, cand)}, safe, sizes)
            if bad_runs(evaluate(problem, fresh, x0s, refs)) > limit:
                fresh = None
        except ValueError:
            history["design_failures"] += 1  # e.g. Omega_high no longer inside Omega_low
        history["time_design_s"] += time.perf_counter() - t0
        if fresh is None:
            history["rejected"] += 1
            state.hyperparams["learning_rate"] = jnp.asarray(0.5 * step_lr)
            continue
        theta, state = cand, new_state
        state.hyperparams["learning_rate"] = jnp.asarray(min(lr, 1.25 * step_lr))
        history["structure_changes"] += structure_changed(current, fresh)
        grown = grow_sizes(fresh.structure.sizes(), sizes)
        if grown != sizes:  # the fresh structure outgrew the sizes: one recompilation
            sizes = grown
            history["sizes"].append(dict(sizes))
            fresh = pad(fresh, sizes)
        current = fresh
    bar.close()
    final = design(kind, problem, {**controller.weights, **_numpy_weights(weights_of, theta)}, safe)
    return TuneResult(theta=theta, controller=final, history=history)
