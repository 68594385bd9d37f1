"""Disturbance sequences ``w_0 .. w_{M-1}`` in a polytope ``W``, drawn from a PRNG key (pure JAX).

Each function takes ``W`` (offline: its vertices, a triangulation) and returns a pure JAX
``draw(key, M) -> (M, n)`` for `icjax.simulate(..., w=)`, `icjax.simulate_batch` (``vmap`` it
over keys) and the families of `icjax.monte_carlo` (`icjax.references.paper_family`'s
``disturbance=``):

* `uniform`: independent, uniform in ``W`` (exact: a simplex of a triangulation of ``W`` drawn
  with probability proportional to its volume, then uniform in it; a box per coordinate);
* `vertex`: a random vertex of ``W`` at every step (switching between extreme disturbances,
  the worst-case-like sequence for robust sets);
* `gaussian`: ``N(centre, (sigma * half-width)^2)`` per coordinate, pulled back radially onto
  ``W`` when it falls outside (a clipped Gaussian).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import Delaunay

from ._polytope import Polytope
from ._problem import disturbance_vertices

__all__ = ["uniform", "vertex", "gaussian"]


def uniform(W: Polytope):
    """``draw(key, M)``: ``M`` independent samples, uniform in ``W``."""
    box = W.box_bounds()
    if box is not None:
        lo, hi = (jnp.asarray(a) for a in box)
        return lambda key, M: lo + (hi - lo) * jax.random.uniform(key, (M, lo.shape[0]))
    V = disturbance_vertices(W)
    tri = Delaunay(V)
    simplices = V[tri.simplices]  # (S, n+1, n)
    volume = np.abs(np.linalg.det(simplices[:, 1:] - simplices[:, :1]))
    logits, S = jnp.log(jnp.asarray(volume / volume.sum())), jnp.asarray(simplices)

    def draw(key, M):
        k1, k2 = jax.random.split(key)
        which = jax.random.categorical(k1, logits, shape=(M,))
        weights = jax.random.exponential(k2, (M, S.shape[1]))  # Dirichlet(1): uniform in a simplex
        weights = weights / jnp.sum(weights, axis=1, keepdims=True)
        return jnp.einsum("mk,mkn->mn", weights, S[which])

    return draw


def vertex(W: Polytope):
    """``draw(key, M)``: a vertex of ``W`` drawn uniformly at every step."""
    V = jnp.asarray(disturbance_vertices(W))
    return lambda key, M: V[jax.random.randint(key, (M,), 0, V.shape[0])]


def gaussian(W: Polytope, sigma: float = 0.5):
    """``draw(key, M)``: Gaussian around the centre of ``W`` (std ``sigma`` times the half-width
    of ``W`` per coordinate), scaled back towards the centre onto ``W`` where it leaves it."""
    V = disturbance_vertices(W)
    F, g = (jnp.asarray(a) for a in W._np())
    centre = (V.max(axis=0) + V.min(axis=0)) / 2
    std, c = jnp.asarray(sigma * (V.max(axis=0) - V.min(axis=0)) / 2), jnp.asarray(centre)
    room = g - F @ c

    def draw(key, M):
        d = std * jax.random.normal(key, (M, c.shape[0]))
        Fd = d @ F.T
        t = jnp.min(jnp.where(Fd > 0, room / jnp.where(Fd > 0, Fd, 1.0), jnp.inf), axis=1)
        return c + jnp.minimum(1.0, t)[:, None] * d

    return draw
