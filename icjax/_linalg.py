"""Small array helpers of the online code: fused products and one dtype cast."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["matvec", "cast", "split_float32", "two_sum", "two_prod"]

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


# ---------------------------------------------------------------------------- double-float arithmetic
# A float32 value carried as an unevaluated sum hi + lo (about 48 bits): used where a long float32
# recursion would otherwise lose digits (the feedforward over an 800-step preview).


def split_float32(a):
    """``(hi, lo)`` float32 with ``hi + lo`` = ``a`` to about 48 bits (``lo = 0`` when ``a`` is float32)."""
    a = jnp.asarray(a)
    hi = a.astype(jnp.float32)
    return hi, (a - hi.astype(a.dtype)).astype(jnp.float32)


def two_sum(a, b):
    """``s + e = a + b`` exactly, ``s = fl(a + b)`` (Knuth)."""
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def two_prod(a, b):
    """``p + e = a b`` exactly for float32, ``p = fl(a b)`` (Dekker's split, no FMA needed)."""
    p = a * b

    def split(v):
        c = 4097.0 * v  # 2^12 + 1: halves of 12 bits
        hi = c - (c - v)
        return hi, v - hi

    ah, al = split(a)
    bh, bl = split(b)
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl
