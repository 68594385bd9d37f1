"""Small array helpers of the online code: fused products and one dtype cast."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["matvec", "cast"]

_UNROLL = 8


def matvec(M, v):
    """``M @ v`` for a matrix ``(p, k)`` and a vector ``(k,)``.

    For ``k <= 8`` it is an unrolled sum of columns times scalars: under ``vmap`` that is
    elementwise work that fuses with its neighbours, where a batched dot with an inner size
    of 2 becomes a separate, slow kernel on CPU (measured 2x on the IC closed loop).
    """
    k = M.shape[-1]
    if k > _UNROLL:
        return M @ v
    out = M[..., 0] * v[0]
    for i in range(1, k):
        out = out + M[..., i] * v[i]
    return out


def cast(tree, dtype):
    """Every floating leaf of ``tree`` as ``dtype`` (ints and bools untouched).

    The online functions compute in the dtype of the state they are given: a controller
    designed in float64 runs in float32 when ``x`` is float32, under x64 or not.
    """

    def leaf(a):
        a = jnp.asarray(a)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree_util.tree_map(leaf, tree)
