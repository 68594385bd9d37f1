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

Sizing ``W`` for a plant that is not the design model (a nonlinear simulator, a cascade): the
design model ``x+ = A x + B u`` is wrong by ``e_k = y_{k+1} - A y_k - B u_k`` along the closed
loops of the real plant (`prediction_errors`); `fit_box` returns the symmetric box that covers
measured errors with a margin (plus any known bounded part, such as a clipped gust), and
`outside` measures, run by run, how far errors leave a given ``W`` (the premise of every robust
guarantee: it holds for the runs whose errors stay in ``W``), and `admissible_scale` how far
``W`` may grow before a gain has no robust invariant set (the margin of a fitted ``W``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import Delaunay

from ._polytope import Polytope
from ._problem import disturbance_vertices
from ._validate import check_number, check_polytope

__all__ = ["uniform", "vertex", "gaussian", "prediction_errors", "fit_box", "outside", "admissible_scale"]


def uniform(W: Polytope):
    """``draw(key, M)``: ``M`` independent samples, uniform in ``W``.

    Examples
    --------
    >>> W = icjax.Polytope.box([-0.05, -0.05], [0.05, 0.05])
    >>> w = icjax.disturbances.uniform(W)(jax.random.key(0), 150)
    >>> w.shape, bool(np.all(np.abs(w) <= 0.05))
    ((150, 2), True)

    Raises
    ------
    TypeError
        ``W`` not an `icjax.Polytope` (`vertex` and `gaussian` too).
    """
    check_polytope(W, "W")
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
    """``draw(key, M)``: a vertex of ``W`` drawn uniformly at every step.

    Examples
    --------
    >>> W = icjax.Polytope.box([-0.05, -0.05], [0.05, 0.05])
    >>> w = icjax.disturbances.vertex(W)(jax.random.key(0), 150)
    >>> bool(np.all(np.isclose(np.abs(w), 0.05)))     # a corner of W at every step
    True
    """
    V = jnp.asarray(disturbance_vertices(check_polytope(W, "W")))
    return lambda key, M: V[jax.random.randint(key, (M,), 0, V.shape[0])]


def gaussian(W: Polytope, sigma: float = 0.5):
    """``draw(key, M)``: Gaussian around the centre of ``W`` (std ``sigma`` times the half-width
    of ``W`` per coordinate), scaled back towards the centre onto ``W`` where it leaves it.

    Examples
    --------
    >>> W = icjax.Polytope.box([-0.05, -0.05], [0.05, 0.05])
    >>> w = icjax.disturbances.gaussian(W, sigma=0.5)(jax.random.key(0), 1000)
    >>> bool(np.all(np.abs(w) <= 0.05 + 1e-12))
    True

    Raises
    ------
    ValueError
        ``sigma`` not a finite number ``> 0`` (NaN would draw NaN disturbances).
    TypeError
        ``W`` not an `icjax.Polytope`, ``sigma`` not a number.
    """
    sigma = check_number(sigma, "sigma", 0.0, open_low=True)
    V = disturbance_vertices(check_polytope(W, "W"))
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


def prediction_errors(x, u, A, B):
    """One-step errors of the model ``x+ = A x + B u`` along closed loops.

    ``x (..., M+1, n)`` the states the controller saw (`Trajectory.x`), ``u (..., M, m)`` the
    inputs applied; returns ``e (..., M, n)``, ``e_k = x_{k+1} - A x_k - B u_k``: exactly the
    disturbance sequence under which the model reproduces those states. NumPy in, NumPy out;
    JAX arrays in (inside ``jit``, a `icjax.monte_carlo` summary), JAX out.
    """
    xp = np if isinstance(x, np.ndarray) and isinstance(u, np.ndarray) else jnp
    x, u, A, B = xp.asarray(x), xp.asarray(u), xp.asarray(A), xp.asarray(B)
    if x.ndim < 2 or u.ndim != x.ndim or x.shape[-2] != u.shape[-2] + 1:
        raise ValueError(f"x (..., M+1, n) and u (..., M, m) must be one run or batch of runs, got {x.shape} and {u.shape}")
    return x[..., 1:, :] - x[..., :-1, :] @ A.T - u @ B.T


def fit_box(errors, margin: float = 1.5, extra=None) -> Polytope:
    """The symmetric box ``W = {w : |w_i| <= h_i}`` that covers measured errors with a margin.

    ``h = margin * max |e|`` per coordinate over every leading axis of ``errors (..., n)``, plus
    ``extra`` (half-widths ``(n,)`` of a known bounded part that the errors did not sample, e.g.
    a clipped gust's ``B * bound``: the box of the Minkowski sum of the two boxes). Symmetric
    about 0 so that the robust sets stay centred; a coordinate with no error and no ``extra``
    gets a flat bound of 0.

    Raises
    ------
    ValueError
        ``margin < 1`` (the box would not cover the errors), non-finite errors, or ``extra`` of
        the wrong shape or negative.
    """
    e = np.asarray(errors, dtype=float)
    if e.ndim < 1 or e.size == 0:
        raise ValueError(f"errors must be an array (..., n) with at least one sample, got shape {e.shape}")
    if not np.all(np.isfinite(e)):
        raise ValueError("errors contain NaN or inf")
    if not margin >= 1.0:
        raise ValueError(f"margin must be >= 1 (a box that covers the errors), got {margin!r}")
    h = margin * np.max(np.abs(e.reshape(-1, e.shape[-1])), axis=0)
    if extra is not None:
        extra = np.asarray(extra, dtype=float)
        if extra.shape not in ((), h.shape) or not np.all(np.isfinite(extra)) or np.any(extra < 0):
            raise ValueError(f"extra must be finite half-widths >= 0 of shape {h.shape}, got {extra!r}")
        h = h + extra
    return Polytope.box(-h, h)


def outside(errors, W: Polytope):
    """How far errors ``(..., M, n)`` leave ``W``, per run: ``(largest violation (...), steps
    outside (...))`` with the violation ``max_i (F e - g)_i`` (``<= 0``: inside). Pure JAX
    (usable as a `icjax.monte_carlo` summary).

    Raises
    ------
    ValueError
        ``errors`` not ``(..., M, n)`` with ``n`` the dimension of ``W`` (shapes only: it works
        under ``jit``).
    TypeError
        ``W`` not an `icjax.Polytope`.
    """
    check_polytope(W, "W")
    if np.ndim(errors) < 2 or np.shape(errors)[-1] != W.dim:
        raise ValueError(f"errors must have shape (..., M, {W.dim}) (W is in R^{W.dim}), got {np.shape(errors)}")
    F, g = (jnp.asarray(a) for a in W._np())
    errors = jnp.asarray(errors)
    v = jnp.max(errors @ F.T.astype(errors.dtype) - g.astype(errors.dtype), axis=-1)
    return jnp.max(v, axis=-1), jnp.sum(v > 0, axis=-1)


def admissible_scale(A, B, K, X: Polytope, U: Polytope, W: Polytope, rel_tol: float = 1e-3, max_scale: float = 1e3) -> float:
    """The largest ``s`` for which ``u = K x`` has a robust invariant set under ``s W``.

    ``s W = {s w : w in W}`` (``W`` contains 0). `icjax.max_invariant_set` of ``A + BK`` in
    ``X`` with ``Kx in U`` under ``s W`` exists (non-empty with an interior) for ``s`` in
    ``[0, s*)``: the robust designs on this gain accept ``W`` iff ``s* > 1``, and ``s* W`` is
    the largest disturbance box of ``W``'s shape they accept. Found by doubling from 1, then
    bisection to ``rel_tol``; the result ``s`` is admitted (a set exists at ``s``: a lower bound
    of ``s*``, so ``W`` itself is accepted iff the result is at least 1) and ``s (1 + rel_tol)``
    is not (down to an absolute resolution of 1e-12); ``inf`` once a doubling at or beyond
    ``max_scale`` is still admitted. A scale where Algorithm 1 fails (no convergence within its
    iterations: near ``s*`` the set needs ever more rows) counts as not admitted.

    Raises
    ------
    ValueError
        No invariant set even without disturbances (``s = 0``), or bad arguments.
    """
    from ._sets import max_invariant_set

    rel_tol = check_number(rel_tol, "rel_tol", low=0.0, open_low=True)
    max_scale = check_number(max_scale, "max_scale", low=1.0)
    W = check_polytope(W, "W")
    F, g = np.asarray(W.F, dtype=float), np.asarray(W.g, dtype=float)
    if not np.all(g >= 0):
        raise ValueError("W must contain 0 (every offset g >= 0) to be scaled about it")

    def admitted(s: float) -> bool:
        try:
            max_invariant_set(A, B, K, X, U, W=None if s == 0 else Polytope(F, s * g))
        except ValueError as err:
            if s == 0:
                raise ValueError(f"no invariant set without disturbances: {err}") from None
            return False
        return True

    admitted(0.0)
    lo, hi = 0.0, 1.0
    while admitted(hi):
        lo, hi = hi, 2.0 * hi
        if lo >= max_scale:
            return float("inf")
    while hi - lo > rel_tol * max(lo, 1e-300) and hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if admitted(mid) else (lo, mid)
    return float(lo)
