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

from ._controllers import DesignedController
from ._design import design, pad, redesign
from ._online import simulate_batch
from ._problem import TrackingProblem
from ._progress import progress_bar as tqdm
from ._structure import structure_changed
from ._summary import RunSummary, summarize
from ._trajectory import tracking_cost
from ._validate import check_callable, check_number, check_weights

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
    """Runs that left ``X`` (by more than ``tol``), had an infeasible or empty-filter step, or
    failed with a NaN or inf (`RunSummary.failed`)."""
    left = (np.asarray(summary.violation_x) > tol) | summary.failed()
    return int(np.sum(left) + np.sum((summary.infeasible + summary.empty) > 0))


def grow_sizes(needed: dict, current: dict | None = None, quantum: int = 8) -> dict:
    """Sizes that hold ``needed``: ``current`` where it suffices, else rounded up to ``quantum``.

    Sizes only grow, so a tuner's compiled loss is rebuilt a few times at most. A closed form's
    window of one cell per facet stays 1 while it suffices (the solve then skips the cell
    selection); beyond, windows are rounded up to even counts (few facets have several)."""
    out = dict(current or {})
    for key, value in needed.items():
        if out.get(key, -1) >= value:
            continue
        if key.endswith(".window"):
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


def _check_tune_arguments(problem, controller, weights_of, theta) -> None:
    """`tune`'s objects, and its initial weights ``weights_of(theta)`` by a design's checks."""
    if not isinstance(problem, TrackingProblem):
        raise TypeError(f"problem must be an icjax.TrackingProblem, got {type(problem).__name__}")
    if not isinstance(controller, DesignedController):
        raise TypeError(f"controller must be a designed JAX controller (IC, eIC, saturated LQR), got {type(controller).__name__}")
    check_callable(weights_of, "weights_of", "weights_of(theta) -> {name: (Q, R)}")
    if not isinstance(theta, dict):
        raise TypeError(f"theta must be a dict of arrays (the parameters), got {type(theta).__name__}")
    for name, value in theta.items():
        if not np.all(np.isfinite(np.asarray(value, dtype=float))):
            raise ValueError(f"theta[{name!r}] must be finite, got {value!r}")
    weights = weights_of(theta)
    if not isinstance(weights, dict):
        raise ValueError(f"weights_of(theta) must return a dict {{name: (Q, R)}}, got {type(weights).__name__}")
    unknown = [k for k in weights if k not in controller.weights]
    if unknown:
        allowed = ", ".join(controller.weights)
        raise ValueError(f"weights_of(theta): a {type(controller).__name__} has the weights {allowed} only, got {unknown}")
    for name, pair in weights.items():
        check_weights(pair, f"weights_of(theta)[{name!r}]", controller.A, controller.B)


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
    steps : int
        Adam steps, ``>= 0``.
    lr : float
        The initial (and largest) step size, a finite number ``> 0``.
    penalty : float
        The weight of the admissibility penalties, a finite number ``>= 0``.

    Raises
    ------
    ValueError
        Before any step: ``steps``, ``lr`` or ``penalty`` out of range (a negative ``lr``
        climbs the cost, a NaN one rejects every step), ``theta`` with NaN or inf, or initial
        weights ``weights_of(theta)`` that a design refuses (unknown names, not pairs, ``Q``
        not PSD, ``R`` not PD, no stabilising DARE solution); wrong shapes of the runs.
    TypeError
        ``problem`` not a `TrackingProblem`, ``controller`` not a designed JAX controller
        (IC, eIC, saturated LQR), ``weights_of`` not callable, ``theta`` not a dict, or
        ``lr``, ``steps``, ``penalty`` not numbers.
    """
    _check_tune_arguments(problem, controller, weights_of, theta)
    steps = check_number(steps, "steps", 0, integer=True)
    lr = check_number(lr, "lr", 0.0, open_low=True)
    penalty = check_number(penalty, "penalty", 0.0)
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
