"""Small dense products written so that XLA fuses them under ``vmap``."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["matvec"]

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
