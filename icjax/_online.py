"""The online law of every JAX controller: a step API, and the closed loop as that step in a scan.

Per step ``k`` (DESIGN conventions), `JaxController.control`:
1. the kind's law gives ``u`` (`DesignedController.law_input`: IC/eIC the convex combination
   of tracking laws at the optimal decomposition, LQR ``K x + l_k``);
2. the plant saturates: ``u`` is clipped onto the box ``U`` (`Status.SATURATED`);
3. safe variants project the input onto ``S(x)`` (`Status.FILTERED`, `Status.EMPTY`);
4. a NaN or inf in the state or the input sets `Status.NON_FINITE` (in the closed loops with a
   plant model, in the plant's state too): the run has failed, and the summaries say so;
then ``x_{k+1} = A x_k + B u_k (+ w_k)``, or a plant model of your own,
``x_{k+1} = plant(x_k, u_k, w_k)`` with the controller at ``output(x_k)`` (``icjax._plant``).
The feedforward sequences ``l_k`` of every law depend on the reference only and are computed
once (``init``; the backward recursion, ``O(M n^2)``), so a step costs the coefficient solve.
Everything computes in the dtype of the state it is given (the controller is cast once).

    state = icjax.init(ctrl, reference)          # for your own loop (hardware, simulators)
    u, state, info = icjax.step(ctrl, state, x)  # pure, jittable
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._controllers import Decomposition, HostController, JaxController, StepInfo, decompose
from ._linalg import cast, matvec
from ._plant import check_plant, identity
from ._summary import summary_end, summary_init, summary_step
from ._trajectory import Status, Trajectory
from ._validate import tolerance

__all__ = ["ControllerState", "StepInfo", "init", "step", "simulate", "simulate_batch", "interpolate"]


class ControllerState(NamedTuple):
    """State of `step`: the step index, the reference, the precomputed feedforwards, and the
    law's memory (the warm-start bases of active-set solves).

    ``feedforward[i]`` is ``(M+1, m_i)`` for law ``i`` of `JaxController.feedforwards` (``m_i =
    m`` for a designed controller, a part's inputs for `icjax.decoupled`): ``l_0 .. l_{M-1}``
    and a zero row, which `step` uses (with ``r_M``) once the reference has ended.
    """

    k: jax.Array
    reference: jax.Array
    feedforward: tuple
    memory: tuple = ()


def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def init(controller: JaxController, reference, dtype=None) -> ControllerState:
    """Start a closed loop of your own: the state of `step` at ``k = 0``.

    The feedforward sequences (9)-(13) of every law depend on the reference only: they are
    computed here, once (backward recursion, ``O(M n^2)``).

    Parameters
    ----------
    controller : JaxController
    reference : array (M+1, n)
        ``r_0 .. r_M``.
    dtype : dtype, optional
        The dtype of the loop. Default: the reference's (floating) dtype.

    Returns
    -------
    ControllerState

    Raises
    ------
    ValueError
        A reference not of shape ``(M+1, n)`` with ``M >= 1`` (static shapes only: it works
        under ``jit`` and ``vmap``).

    Examples
    --------
    >>> ctrl = icjax.design_ic(icjax.paper_problem(), safe=True)
    >>> state = icjax.init(ctrl, icjax.references.sine(150))
    >>> int(state.k), state.reference.shape, state.feedforward[0].shape
    (0, (151, 2), (151, 1))
    """
    _check_inputs(controller, reference=reference, finite=False)
    reference = _float(reference) if dtype is None else jnp.asarray(reference, dtype)
    ctrl = cast(controller, reference.dtype)
    ff = controller.feedforwards(reference)  # the designed law (float32: compensated, `feedforwards`)
    return ControllerState(
        k=jnp.zeros((), jnp.int32),
        reference=reference,
        feedforward=tuple(jnp.concatenate([l, jnp.zeros_like(l[:1])]) for l in ff),
        memory=ctrl.initial_memory(),
    )


def step(controller: JaxController, state: ControllerState, x):
    """One step of the online law at the measured state ``x`` (pure, ``jit``-able).

    The kind's law (IC: LP (24)-(27) in closed form and the convex combination of the two
    tracking laws (8); eIC: the deciding pair's LP; LQR: ``K x + l_k``), saturation onto ``U``,
    and for safe variants the projection onto ``S(x)``. Past the end of the reference ``r_M``
    is held and the feedforward is zero.

    Parameters
    ----------
    controller : JaxController
    state : ControllerState
        From `init` or the previous `step`.
    x : array (n,)
        The measured state; the step computes in its dtype.

    Returns
    -------
    u : array (m,)
        The input to apply.
    state : ControllerState
        The state for the next step (``k + 1``).
    info : StepInfo
        ``c`` and the `Status` bits of this step.

    Raises
    ------
    ValueError
        ``x`` not of shape ``(n,)`` or ``state.reference`` not ``(M+1, n)`` (static shapes
        only: under ``vmap`` these are the per-example shapes).

    Examples
    --------
    >>> problem = icjax.paper_problem()
    >>> ctrl = icjax.design_ic(problem, safe=True)
    >>> state = icjax.init(ctrl, icjax.references.sine(150))
    >>> x = np.zeros(2)
    >>> u, state, info = icjax.step(ctrl, state, x)
    >>> u, int(state.k), icjax.Status(int(info.status))
    (Array([1.], dtype=float64), 1, <Status.SATURATED: 1>)
    >>> x = problem.A @ x + problem.B @ np.asarray(u)  # the plant; then step again at the new x
    """
    _check_inputs(controller, x, state.reference, names=("x", "state.reference"), finite=False)
    x = _float(x)
    ctrl = cast(controller, x.dtype)
    k = jnp.minimum(state.k, state.reference.shape[0] - 1)
    ff = tuple(l[k].astype(x.dtype) for l in state.feedforward)
    u, info, memory = ctrl.control(x, state.reference[k].astype(x.dtype), ff, state.memory)
    return u, state._replace(k=state.k + 1, memory=memory), info


def interpolate(controller: JaxController, x, r) -> Decomposition:
    """The optimal decomposition ``x = c outer + (1 - c) inner`` at reference sample ``r``.

    IC: LP (24)-(27); eIC: the deciding pair's LP (32)-(35) or (38)-(41), solved in closed
    form. Pure JAX (``jit``, ``vmap``, ``grad``).

    Parameters
    ----------
    controller : ICController or EICController
    x, r : array (n,)

    Returns
    -------
    Decomposition

    Examples
    --------
    >>> ic = icjax.design_ic(icjax.paper_problem())
    >>> d = icjax.interpolate(ic, np.array([8.0, 0.0]), np.zeros(2))
    >>> bool(d.feasible), round(float(d.c), 4)
    (True, 0.675)
    >>> bool(np.allclose(d.c * d.outer + (1 - d.c) * d.inner, [8.0, 0.0]))
    True
    """
    if not getattr(controller, "pairs", ()):
        raise TypeError(f"interpolate: a {type(controller).__name__} does not interpolate")
    x = _float(x)
    return decompose(cast(controller, x.dtype), x, jnp.asarray(r, x.dtype))


# ---------------------------------------------------------------------------- the closed loop
def _check_inputs(
    controller, x0=None, reference=None, batched: bool = False, w=None, names=("x0", "reference"), finite: bool = True, plant=None
):
    """Check the arguments of `init`, `step`, `simulate` and `simulate_batch` before tracing.

    Shapes are read with ``np.shape`` only, so the checks hold under ``jit`` and ``vmap`` (where
    they see the per-example shapes); finiteness is checked only for concrete values and only
    with ``finite`` (`init` and `step` skip it: a step in a hardware loop must not wait on the
    device). ``x0`` or ``reference`` None is not checked. ``names`` are the caller's argument
    names, used in the messages. With a ``plant``, ``x0`` is the plant's state (any shape, the
    plant's check is `check_plant`) and ``w`` holds one sample of any shape per step.

    Raises
    ------
    ValueError
        Naming the argument and the shape it must have, or the argument holding NaN or inf.
    """
    n = np.shape(controller.A)[-1]  # the last axes: a stacked controller has leading ones
    x_name, r_name = names
    lead = ()
    if batched:
        if plant is not None:
            if np.ndim(x0) < 1:
                raise ValueError(f"{x_name} must have shape (B, ...) (the plant's states), got {np.shape(x0)}")
        elif np.ndim(x0) != 2 or np.shape(x0)[-1] != n:
            raise ValueError(f"{x_name} must have shape (B, {n}), got {np.shape(x0)}")
        lead = np.shape(x0)[:1]
    elif x0 is not None and plant is None and np.shape(x0) != (n,):
        raise ValueError(f"{x_name} must have shape ({n},), got {np.shape(x0)}")
    if reference is not None:
        shape_r = np.shape(reference)
        if len(shape_r) != len(lead) + 2 or shape_r[-1] != n or shape_r[-2] < 2 or shape_r[: len(lead)] != lead:
            want = "(" + "".join(f"{b}, " for b in lead) + f"M+1, {n})"
            raise ValueError(f"{r_name} must have shape {want} with M >= 1, got {shape_r}")
        if w is not None and plant is None:
            want_w = lead + (shape_r[-2] - 1, n)
            if np.shape(w) != want_w:
                raise ValueError(f"w must have shape {want_w} (one disturbance per step), got {np.shape(w)}")
        elif w is not None:
            want_w = lead + (shape_r[-2] - 1,)
            if np.shape(w)[: len(want_w)] != want_w:
                want = "(" + "".join(f"{a}, " for a in want_w) + "...)"
                raise ValueError(
                    f"w must have shape {want} (one sample per step, of the shape the plant takes), got {np.shape(w)}"
                )
    if not finite:
        return
    for name, value in ((r_name, reference), (x_name, x0), ("w", w)):
        if value is not None and not isinstance(value, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(value))):
            raise ValueError(f"{name} contains NaN or inf")


_CHUNK = 256  # closed loops advanced together: their per-step working set stays in cache


@partial(jax.jit, static_argnames=("plant", "output"))
def _closed_loop(controller, x0, reference, w=None, plant=None, output=None):
    """Batched closed loop in chunks of ``_CHUNK`` runs, one chunk after the other.

    A chunk's per-step arrays (``(256, J)`` for the coefficient solve) stay in the CPU
    caches; one batch of 8192 did not, and ran 3x slower (measured, paper example).
    ``plant`` and ``output`` are static (compiled in; the same function objects reuse the
    compiled loop).
    """
    B = x0.shape[0]  # (rollout casts the controller to x0's dtype)
    if B <= _CHUNK:
        return rollout(controller, x0, reference, w, plant=plant, output=output)[0]
    n_chunks = -(-B // _CHUNK)
    pad = n_chunks * _CHUNK - B
    runs = (x0, reference) if w is None else (x0, reference, w)
    if pad:  # repeat the last run; the copies are dropped below
        runs = tuple(jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) for a in runs)
    chunks = tuple(a.reshape((n_chunks, _CHUNK) + a.shape[1:]) for a in runs)
    out = jax.lax.map(lambda a: rollout(controller, *a, plant=plant, output=output)[0], chunks)
    return jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * _CHUNK,) + a.shape[2:])[:B], out)


def rollout(controller, x0, reference, w=None, trajectory: bool = True, summary: bool = False, plant=None, output=None):
    """`JaxController.control` in a ``lax.scan`` over time, batched: ``x0 (B, n)``, ``reference
    (B, M+1, n)``, disturbances ``w (B, M, n)`` (None: nominal), ``x_{k+1} = A x_k + B u_k + w_k``.

    With ``plant`` (``icjax._plant``): ``x0 (B, ...)`` the plant's states, ``w (B, M, ...)``
    (None: zeros ``(n,)`` per step), and per step ``y_k = output(x_k)``, the control at ``y_k``,
    ``x_{k+1} = plant(x_k, u_k, w_k)``, both functions ``vmap``-ed over the batch inside the
    same scan.

    Returns ``(Trajectory or None, RunSummary or None)``: the stored closed loop, and/or its
    summary folded in as it runs (`summary_step`; the cost of the controller's problem on
    ``y``), which stores nothing of size ``B x M``. Time-major inside (``(M+1, B, n)``): one
    transposition in, one out, and the feedforward scan feeds the closed-loop scan without
    re-layout (``vmap`` of a per-sample scan spent 40% of its time in such transposes,
    measured). The scan's inputs ``r_k``, ``l_k`` are what `step` reads from its state at
    index ``k``.
    """
    R = jnp.swapaxes(reference, 0, 1)  # (M+1, B, n)
    ffs = controller.feedforwards(R)  # each (M, B, m_law), from the designed law (float32: compensated)
    controller = cast(controller, x0.dtype)
    A, B = controller.A, controller.B

    W = None if w is None else jnp.swapaxes(w, 0, 1)  # (M, B, ...)
    if plant is not None:
        # The user's functions run between optimisation barriers: XLA on CPU contracts
        # multiply-adds into FMAs within a fusion, and without the barriers how their
        # arithmetic fuses with the controller's depends on whether the program is partitioned
        # (one device or several), which changed the last bits of a monte_carlo study
        # between 1 and 2 devices (measured on the Crazyflie cascade; with them: bitwise equal).
        barrier = jax.lax.optimization_barrier
        observe = lambda x: barrier(jax.vmap(identity if output is None else output)(barrier(x)))
        move = lambda *args: barrier(jax.vmap(plant)(*barrier(args)))
        w_zero = jnp.zeros(x0.shape[:1] + R.shape[-1:], x0.dtype) if W is None else None

    def step_one(x, r, ff, memory):
        u, info, memory = controller.control(x, r, ff, memory)
        return matvec(A, x) + matvec(B, u), (u, info), memory

    def advance(carry, inputs):
        x, acc, memory = carry
        r, ff, wk = inputs
        if plant is None:  # the controller's own model: the step and the update fuse
            y = x
            x_next, (u, info), memory = jax.vmap(step_one)(x, r, ff, memory)
            if wk is not None:
                x_next = x_next + wk
        else:
            y = observe(x)
            u, info, memory = jax.vmap(controller.control)(y, r, ff, memory)
            # the plant's own state too: a NaN the output does not show still fails the run
            flag = jnp.where(_finite_runs(x), 0, int(Status.NON_FINITE)).astype(info.status.dtype)
            info = info._replace(status=info.status | flag)
            x_next = move(x, u, w_zero if wk is None else wk)
        if summary:
            acc = summary_step(acc, y, u, r, info.status, controller)
        stored = (x_next, u, info) if plant is None else (x_next, u, info, y)
        return (x_next, acc, memory), (stored if trajectory else None)

    acc0 = summary_init(x0.shape[:1], x0.dtype) if summary else None
    memory0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, x0.shape[:1] + a.shape), controller.initial_memory())
    (x_M, acc, _), out = jax.lax.scan(advance, (x0, acc0, memory0), (R[:-1], ffs, W))
    y_M = x_M if plant is None else observe(x_M)
    traj = None
    if trajectory:
        states, (u, info) = out[0], out[1:3]
        path = jnp.concatenate([x0[:, None], jnp.swapaxes(states, 0, 1)], axis=1)
        # with a plant, x holds the outputs the controller saw (and y_M): its coordinates
        x = path if plant is None else jnp.concatenate([jnp.swapaxes(out[3], 0, 1), y_M[:, None]], axis=1)
        u, c, status, pivots, pair = (jnp.swapaxes(a, 0, 1) for a in (u, info.c, info.status, info.pivots, info.pair))
        outside = ~controller.domain.contains(reference[:, :-1], tol=tolerance(x0.dtype, 10.0))
        traj = Trajectory(
            x=x,
            u=u,
            c=c,
            status=status,
            reference_outside=outside,
            pivots=pivots,
            plant_x=None if plant is None else path,
            pair=pair,
        )
    summary_M = summary_end(acc, y_M, R[-1], controller, None if plant is None else _finite_runs(x_M)) if summary else None
    return traj, summary_M


def _finite_runs(x):
    """Per run of a batch ``x (B, ...)``: every entry finite."""
    return jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1)


def _as_float(x0, reference):
    x0 = _float(x0)
    return x0, jnp.asarray(reference, x0.dtype)


def _host_options(plant, output) -> dict:
    """``plant``/``output`` for a host controller's own loop, passed only when given."""
    return {} if plant is None and output is None else dict(plant=plant, output=output)


def _check_plant_of(controller, plant, output, x0, w, batched: bool, x_name: str):
    """`check_plant` for the per-run shapes of ``x0`` and ``w`` (dtype: ``x0``'s, as the loop)."""
    if plant is None and output is None:
        return
    skip = 1 if batched else 0
    w_shape = None if w is None else np.shape(w)[skip + 1 :]
    check_plant(
        plant, output, np.shape(x0)[skip:], x0.dtype, np.shape(controller.A)[-1], np.shape(controller.B)[-1], w_shape, x_name
    )


def simulate(controller, x0, reference, w=None, plant=None, output=None) -> Trajectory:
    """Closed loop ``x_{k+1} = A x_k + B u_k``, ``k = 0, ..., M-1``, of any controller, or around
    a plant model of your own, ``x_{k+1} = plant(x_k, u_k, w_k)``.

    JAX controllers (IC, eIC, saturated LQR, safe or not, `icjax.decoupled`) run `step`'s law
    in one ``lax.scan`` (per step: the feedforwards (9)-(13), computed once, the interpolation
    LP (24)-(27) (eIC: (32)-(35), (38)-(41)) and the convex combination of the tracking laws
    (8), saturation onto ``U``, the safety filter) and work under ``jit``, ``vmap`` (over
    stacked controllers, ``x0`` and references) and ``grad``, in the dtype of ``x0``. The cost
    of the result is eq. (1) (`tracking_cost`, `summarize`). Host controllers (`MPC`,
    `LPController`) run their own loop and return the same `Trajectory`.

    Parameters
    ----------
    controller : Controller
    x0 : array (n,), or the plant's state (any shape) with ``plant``
    reference : array (M+1, n)
        In the controller's coordinates.
    w : array (M, n), optional
        Additive disturbances, ``x_{k+1} = A x_k + B u_k + w_k`` (e.g. `icjax.disturbances`).
        With ``plant``: one sample per step of the shape the plant takes, ``(M, ...)``
        (default: zeros ``(n,)`` per step).
    plant : callable, optional
        ``plant(x, u, w) -> x_next``, pure JAX, of one run: the plant's state, the applied
        input ``(m,)`` (after saturation and the safety filter) and that step's ``w``; it
        must return ``x``'s shape and dtype. Compiled into the loop: pass the same function
        object to reuse it.
    output : callable, optional
        ``output(x) -> (n,)``, the controller's state of a plant state (default: the
        identity). Needs ``plant``.

    Returns
    -------
    Trajectory
        ``x`` in the controller's coordinates (with a plant: ``output(x_k)``, ``x_0 .. x_M``),
        and with a plant ``plant_x`` the plant's states ``(M+1, ...)``.

    Raises
    ------
    ValueError
        Wrong shapes, NaN/inf in ``x0``, the reference or ``w`` (checked unless traced), or a
        ``plant``/``output`` that does not return the shapes above (`jax.eval_shape`).

    Examples
    --------
    >>> problem = icjax.paper_problem()
    >>> ic = icjax.design_ic(problem)
    >>> r = icjax.references.sine(150)
    >>> tr = icjax.simulate(ic, np.zeros(2), r)
    >>> tr.x.shape, tr.u.shape, tr.c.shape
    ((151, 2), (150, 1), (150,))

    Around a plant model of your own (here: the model behind a one-step actuator lag; the plant's
    state is ``(x1, x2, u_previous)``):

    >>> import jax.numpy as jnp
    >>> def lagged(x, u, w):
    ...     return jnp.concatenate([problem.A @ x[:2] + problem.B[:, 0] * x[2] + w, u])
    >>> tr = icjax.simulate(ic, np.zeros(3), r, plant=lagged, output=lambda x: x[:2])
    >>> tr.x.shape, tr.plant_x.shape
    ((151, 2), (151, 3))
    """
    if isinstance(controller, HostController):
        return controller.simulate(x0, reference, w=w, **_host_options(plant, output))
    _check_inputs(controller, x0, reference, batched=False, w=w, plant=plant)
    x0, reference = _as_float(x0, reference)
    _check_plant_of(controller, plant, output, x0, w, False, "x0")
    w = None if w is None else jnp.asarray(w, x0.dtype)[None]
    batch = _closed_loop(controller, x0[None], reference[None], w, plant=plant, output=output)
    return jax.tree_util.tree_map(lambda a: a[0], batch)


def simulate_batch(controller, x0s, references, w=None, plant=None, output=None) -> Trajectory:
    """Closed loops of a batch; equal to ``vmap(simulate)``, laid out time-major inside (faster).

    The same law as `simulate` (`step`: LP (24)-(27) and the tracking laws (8) with their
    feedforwards (9)-(13)), advanced in chunks of 256 runs.

    Parameters
    ----------
    controller : Controller
    x0s : array (B, n), or the plant's states (B, ...) with ``plant``
    references : array (B, M+1, n)
    w : array (B, M, n), optional
        Additive disturbances of every run; with ``plant``, ``(B, M, ...)``.
    plant, output : callable, optional
        As in `simulate` (one run's functions; the loop ``vmap``-s them).

    Returns
    -------
    Trajectory
        Every field with a leading batch axis.

    Raises
    ------
    ValueError
        Wrong shapes, NaN/inf in ``x0s``, the references or ``w`` (checked unless traced), or
        a ``plant``/``output`` of the wrong shapes.

    Examples
    --------
    >>> ic = icjax.design_ic(icjax.paper_problem())
    >>> refs = np.stack([icjax.references.sine(150), icjax.references.step(150)])
    >>> batch = icjax.simulate_batch(ic, np.zeros((2, 2)), refs)
    >>> batch.x.shape
    (2, 151, 2)
    >>> np.round(np.asarray(icjax.tracking_cost(batch.x, batch.u, refs, ic.Q, ic.R)), 1)
    array([301.8, 138.8])
    """
    if isinstance(controller, HostController):
        return controller.simulate_batch(x0s, references, w=w, **_host_options(plant, output))
    _check_inputs(controller, x0s, references, batched=True, w=w, names=("x0s", "references"), plant=plant)
    x0s, references = _as_float(x0s, references)
    _check_plant_of(controller, plant, output, x0s, w, True, "x0s")
    return _closed_loop(controller, x0s, references, None if w is None else jnp.asarray(w, x0s.dtype), plant=plant, output=output)
