"""Closed loops around a plant model of your own: the contract of ``plant=`` and ``output=``.

Every closed loop (`icjax.simulate`, `icjax.simulate_batch`, `icjax.monte_carlo`) runs, per
step ``k = 0 .. M-1``,

    y_k     = output(x_k)                 (the controller's state, (n,))
    u_k     = the controller's step at y_k, r_k   (after saturation and the safety filter)
    x_{k+1} = plant(x_k, u_k, w_k)

with ``x`` the plant's state (any shape: ``(7,)`` for `icjax.quadrotor.cascade_plant`) and
``w_k`` that step's disturbance sample, of whatever shape the plant expects (``(2,)`` gusts
there); when no ``w`` is given, ``w_k`` is zeros of the controller's state size ``(n,)``.
``plant`` and ``output`` are pure JAX functions of one run (the loops ``vmap`` them), so the
closed loop stays under ``jit``, ``vmap`` and ``grad``. ``output`` defaults to the identity
(the plant's state is then the controller's). Without ``plant`` the loops use the
controller's own model, ``x_{k+1} = A x_k + B u_k + w_k`` (and ``x = y``).

`check_plant` validates both functions by ``jax.eval_shape`` before anything is traced.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["identity", "check_plant"]


def identity(x):
    """The default ``output``: the plant's state is the controller's."""
    return x


def _shape_of(out):
    return getattr(out, "shape", None), getattr(out, "dtype", None)


def check_plant(plant, output, x_shape, dtype, n: int, m: int, w_shape=None, x_name: str = "x0") -> None:
    """Check ``plant`` and ``output`` against one run's shapes, without running them.

    Parameters
    ----------
    plant, output : callable or None
        ``output`` without ``plant`` is an error; both None is the linear default (nothing to check).
    x_shape, dtype
        The plant state's per-run shape and the loop's dtype.
    n, m : int
        The controller's state and input sizes.
    w_shape : tuple, optional
        One step's disturbance sample (None: the loop passes zeros ``(n,)``).
    x_name : str
        How the caller names the start, for the messages.

    Raises
    ------
    ValueError
        ``plant(x, u, w)`` failing or not returning an array of ``x``'s shape and dtype, or
        ``output(x)`` failing or not returning the controller's state ``(n,)`` in that dtype.
    """
    if plant is None:
        if output is not None:
            raise ValueError("output= needs plant=: without a plant model the loop runs on the controller's own state")
        return
    if not callable(plant):
        raise ValueError(f"plant must be a function plant(x, u, w) -> x_next, got {type(plant).__name__}")
    if output is not None and not callable(output):
        raise ValueError(f"output must be a function output(x) -> the controller's state ({n},), got {type(output).__name__}")
    x_shape, dtype = tuple(x_shape), np.dtype(dtype)
    w_shape = (n,) if w_shape is None else tuple(w_shape)
    x = jax.ShapeDtypeStruct(x_shape, dtype)
    u = jax.ShapeDtypeStruct((m,), dtype)
    w = jax.ShapeDtypeStruct(w_shape, dtype)
    try:
        nxt = jax.eval_shape(plant, x, u, w)
    except Exception as err:  # noqa: BLE001  (report any failure of the user's function)
        raise ValueError(f"plant(x, u, w) failed for x of shape {x_shape} ({x_name}), u ({m},) and w {w_shape}: {err}") from err
    if _shape_of(nxt) != (x_shape, dtype):
        got = f"shape {_shape_of(nxt)[0]} and dtype {_shape_of(nxt)[1]}" if hasattr(nxt, "shape") else type(nxt).__name__
        raise ValueError(
            f"plant(x, u, w) must return the next plant state, of {x_name}'s shape {x_shape} and dtype {dtype}; got {got}"
        )
    try:
        y = jax.eval_shape(identity if output is None else output, x)
    except Exception as err:  # noqa: BLE001
        raise ValueError(f"output(x) failed for x of shape {x_shape} ({x_name}): {err}") from err
    if _shape_of(y) != ((n,), dtype):
        got = f"shape {_shape_of(y)[0]} and dtype {_shape_of(y)[1]}" if hasattr(y, "shape") else type(y).__name__
        hint = "" if output is not None else f" (without output=, {x_name} must be the controller's state; pass output=)"
        raise ValueError(f"output(x) must return the controller's state, shape ({n},) and dtype {dtype}; got {got}{hint}")
