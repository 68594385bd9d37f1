"""Batched closed loops sharded over every JAX device.

``sweep`` pads the batch to a multiple of the device count, places it on a 1-D device mesh
(``jax.sharding``), and runs the same jitted closed loop as ``simulate_batch``: every
operation of the loop is independent across the batch, so XLA partitions it without any
communication. The result equals ``simulate_batch`` (and ``vmap(simulate)``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._online import simulate_batch
from ._trajectory import Trajectory

__all__ = ["sweep", "shard_batch"]


def shard_batch(x0s, references, devices=None):
    """Pad the batch to a multiple of the device count and place it on a 1-D device mesh.

    Returns ``(x0s, references, B)`` with ``B`` the original batch size.
    """
    devices = list(jax.devices() if devices is None else devices)
    x0s, references = np.asarray(x0s), np.asarray(references)
    if x0s.ndim != 2 or references.ndim != 3 or len(x0s) != len(references):
        raise ValueError(f"x0s must be (B, n) and references (B, M+1, n) with the same B, got {x0s.shape} and {references.shape}")
    B = len(x0s)
    pad = (-B) % len(devices)
    if pad:  # repeat the last sample: padding runs are real closed loops, dropped afterwards
        x0s = np.concatenate([x0s, np.repeat(x0s[-1:], pad, axis=0)])
        references = np.concatenate([references, np.repeat(references[-1:], pad, axis=0)])
    batch = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    dtype = jnp.result_type(x0s.dtype if np.issubdtype(x0s.dtype, np.floating) else float)
    return jax.device_put(jnp.asarray(x0s, dtype), batch), jax.device_put(jnp.asarray(references, dtype), batch), B


def sweep(controller, x0s, references, devices=None) -> Trajectory:
    """`simulate_batch` with the batch sharded over several JAX devices.

    The same closed loops (the law of `step`: LP (24)-(27), the tracking laws (8)), one shard of
    the batch per device.

    Parameters
    ----------
    controller : JaxController
    x0s : array (B, n)
    references : array (B, M+1, n)
    devices : list of jax.Device, optional
        Default ``jax.devices()``. On CPU, several host devices are made with
        ``XLA_FLAGS=--xla_force_host_platform_device_count=K`` (set before JAX starts).

    Returns
    -------
    Trajectory
        Equal to ``simulate_batch(controller, x0s, references)``.

    Examples
    --------
    >>> ic = icjax.design_ic(icjax.paper_problem())
    >>> refs = np.stack([icjax.references.sine(150), icjax.references.step(150)] * 2)
    >>> tr = icjax.sweep(ic, np.zeros((4, 2)), refs)   # sharded over jax.devices()
    >>> tr.x.shape
    (4, 151, 2)
    """
    x0s, references, B = shard_batch(x0s, references, devices)
    out = simulate_batch(controller, x0s, references)
    return jax.tree_util.tree_map(lambda a: a[:B], out) if len(x0s) != B else out
