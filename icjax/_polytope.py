"""Polytopes in H-representation, ``{x : F x <= g}``.

`Polytope` is an immutable pytree: its two leaves ``F`` and ``g`` can be NumPy or JAX
arrays, so a polytope can be passed through ``jit``/``vmap``/``grad``. The geometric
operations that need an LP or Qhull (vertices, redundancy removal, Chebyshev centre,
emptiness and boundedness checks) are offline NumPy/SciPy code and need concrete arrays.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import HalfspaceIntersection

from ._support_lp import SupportLP
from ._support_lp import linprog_highs as _linprog

__all__ = ["Polytope"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Polytope:
    """The polytope ``{x in R^n : F x <= g}`` (H-representation, as in MPT3).

    Attributes
    ----------
    F
        ``(p, n)`` facet normals (rows).
    g
        ``(p,)`` offsets.

    Examples
    --------
    >>> P = icjax.Polytope.box([-1.0, -2.0], [1.0, 2.0])
    >>> P.F.shape, P.g
    ((4, 2), array([1., 2., 1., 2.]))
    >>> bool(P.contains(np.array([0.5, 1.5]))), bool(P.contains(np.array([0.5, 2.5])))
    (True, False)
    """

    F: jax.Array | np.ndarray
    g: jax.Array | np.ndarray

    def __post_init__(self):
        F, g = self.F, self.g
        if not (hasattr(F, "ndim") and hasattr(g, "ndim")):
            return  # pytree machinery may rebuild us with placeholder leaves
        # Leading axes are allowed: a stack of designs (``icjax.stack``) holds ``(B, p, n)``.
        if F.ndim < 2:
            raise ValueError(f"Polytope: F must be a 2-D array (p, n), got shape {np.shape(F)}")
        if g.shape != F.shape[:-1]:
            raise ValueError(f"Polytope: g must have shape {F.shape[:-1]} to match F {F.shape}, got {np.shape(g)}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, F, g) -> "Polytope":
        """Build from array-likes, as float64 NumPy arrays (offline design)."""
        F = np.atleast_2d(np.asarray(F, dtype=float))
        g = np.atleast_1d(np.asarray(g, dtype=float)).reshape(-1)
        return cls(F, g)

    @classmethod
    def box(cls, lower, upper) -> "Polytope":
        """The box ``{x : lower <= x <= upper}`` as ``[I; -I] x <= [upper; -lower]``."""
        lower = np.atleast_1d(np.asarray(lower, dtype=float))
        upper = np.atleast_1d(np.asarray(upper, dtype=float))
        if lower.shape != upper.shape or lower.ndim != 1:
            raise ValueError(f"Polytope.box: lower {lower.shape} and upper {upper.shape} must be equal 1-D shapes")
        if not np.all(np.isfinite(lower)) or not np.all(np.isfinite(upper)):
            raise ValueError("Polytope.box: bounds must be finite (an unbounded box is not a polytope)")
        if np.any(lower > upper):
            raise ValueError(f"Polytope.box: empty box, lower > upper at indices {np.flatnonzero(lower > upper)}")
        eye = np.eye(lower.size)
        return cls(np.vstack([eye, -eye]), np.concatenate([upper, -lower]))

    @classmethod
    def product(cls, polytopes) -> "Polytope":
        """``P_1 x ... x P_k`` (offline, NumPy): block-diagonal rows, stacked offsets."""
        import scipy.linalg

        polytopes = [cls.from_arrays(P.F, P.g) for P in polytopes]
        return cls(scipy.linalg.block_diag(*[P.F for P in polytopes]), np.concatenate([P.g for P in polytopes]))

    # ------------------------------------------------------------------ basic queries
    @property
    def dim(self) -> int:
        return self.F.shape[1]

    @property
    def n_facets(self) -> int:
        """Number of real facets (padding rows ``0'x <= 1`` of stacked designs not counted)."""
        return int(np.sum(np.any(np.asarray(self.F) != 0, axis=1)))

    def _xp(self, x):
        """NumPy for NumPy inputs (offline checks, no dispatch cost), JAX otherwise."""
        arrays = (x, self.F, self.g)
        return np if all(isinstance(a, (np.ndarray, float, int, list, tuple)) for a in arrays) else jnp

    def _slack(self, x):
        """``F x - g`` over a batch ``(..., n) -> (..., p)``; JAX inputs: in the dtype of ``x``."""
        xp = self._xp(x)
        x = xp.asarray(x)
        if xp is np:
            return np.einsum("pn,...n->...p", self.F, x) - self.g
        dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.result_type(float)
        x, F, g = x.astype(dtype), jnp.asarray(self.F, dtype), jnp.asarray(self.g, dtype)
        if F.shape[1] > 8:
            return jnp.einsum("pn,...n->...p", F, x) - g
        # Unrolled over the few columns: elementwise work XLA fuses with the reduction that
        # follows (a dot here cost 25% of a batched closed loop, measured).
        out = x[..., 0, None] * F[:, 0]
        for j in range(1, F.shape[1]):
            out = out + x[..., j, None] * F[:, j]
        return out - g

    def contains(self, x, tol: float = 1e-9):
        """``F x <= g + tol`` row-wise; works on a batch ``(..., n)`` and under ``jit``."""
        return self._xp(x).all(self._slack(x) <= tol, axis=-1)

    def violation(self, x):
        """``max_i (F x - g)_i``: positive outside, <= 0 inside (batched, jit-safe)."""
        return self._xp(x).max(self._slack(x), axis=-1)

    def shift(self, r) -> "Polytope":
        """``{x : x - r in self}``."""
        return Polytope(self.F, self.g + self.F @ r)

    def scale(self, c) -> "Polytope":
        """``{c x : x in self}`` for ``c > 0``."""
        return Polytope(self.F, c * self.g)

    # ------------------------------------------------------------------ offline geometry
    def _np(self):
        """``(F, g)`` as float64 NumPy without padding rows ``0'x <= g``, ``g >= 0`` (always true)."""
        F, g = np.asarray(self.F, dtype=float), np.asarray(self.g, dtype=float)
        real = np.any(F != 0, axis=1) | (g < 0)
        return F[real], g[real]

    def chebyshev_center(self) -> tuple[np.ndarray, float]:
        """Centre and radius of the largest ball inside: max ``t`` s.t. ``F x + ||F_i|| t <= g``.

        Raises ``ValueError`` if the polytope is empty or unbounded.
        """
        F, g = self._np()
        norms = np.linalg.norm(F, axis=1)
        n = F.shape[1]
        c = np.zeros(n + 1)
        c[-1] = -1.0
        res = _linprog(c, np.hstack([F, norms[:, None]]), g, bounds=[(None, None)] * n + [(0, None)])
        if res.status == 3:
            raise ValueError("polytope is unbounded (its Chebyshev ball is unbounded)")
        if res.status != 0:
            raise ValueError(f"polytope is empty (Chebyshev LP: {res.message})")
        return res.x[:n], float(res.x[-1])

    def is_bounded(self) -> bool:
        """Bounded iff ``max/min e_i' x`` are finite for every coordinate."""
        F, g = self._np()
        n = F.shape[1]
        lp = SupportLP(F, g)
        for i in range(n):
            for s in (1.0, -1.0):
                c = np.zeros(n)
                c[i] = -s
                res = lp.solve(c)
                if res.status == 3:
                    return False
        return True

    def validate(self, name: str = "polytope", require_interior: bool = True) -> "Polytope":
        """Raise ``ValueError`` naming ``name`` if empty, unbounded, or (optionally) flat."""
        F, g = self._np()
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(g))):
            raise ValueError(f"{name}: F and g must be finite")
        if np.any(np.all(F == 0, axis=1) & (g < 0)):
            raise ValueError(f"{name}: is empty (a row 0 x <= g with g < 0)")
        if not self.is_bounded():
            raise ValueError(f"{name}: is unbounded; a polytope (bounded) is required")
        try:
            _, radius = self.chebyshev_center()
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
        if require_interior and radius <= 1e-12:
            raise ValueError(f"{name}: has an empty interior (Chebyshev radius {radius:.3g})")
        return self

    def redundant_rows(self, tol: float = 1e-9) -> np.ndarray:
        """Boolean mask of rows implied by the others (one LP per row, HiGHS).

        Row ``i`` is redundant if ``max F_i x`` over the other rows (and ``F_i x <= g_i + 1``
        to keep the LP bounded) is ``<= g_i + tol``. Of duplicate rows exactly one is kept.
        """
        F, g = self._np()
        p = F.shape[0]
        keep = np.ones(p, dtype=bool)
        lp = SupportLP(F, g)  # row i relaxed to g_i + 1 in turn; a redundant row is dropped (bound inf)
        for i in range(p):
            lp.set_bound(i, g[i] + 1.0)
            res = lp.solve(-F[i])
            if res.status == 0 and -res.fun <= g[i] + tol:
                keep[i] = False
            lp.set_bound(i, g[i] if keep[i] else np.inf)
        return ~keep

    def minimal(self, tol: float = 1e-9) -> "Polytope":
        """The same set without redundant rows (rows normalised to unit length)."""
        F, g = self._np()
        norms = np.linalg.norm(F, axis=1)
        F, g = F / norms[:, None], g / norms
        keep = ~Polytope(F, g).redundant_rows(tol)
        return Polytope(F[keep], g[keep])

    def box_bounds(self):
        """``(lower, upper)`` if every row is a multiple of some ``+-e_i`` and every bound is finite
        (an axis-aligned box, possibly flat), else None."""
        F, g = self._np()
        nz = [np.flatnonzero(np.abs(row) > 1e-14) for row in F]
        if not all(len(i) == 1 for i in nz):
            return None
        n = F.shape[1]
        lower, upper = np.full(n, -np.inf), np.full(n, np.inf)
        for row, b, (i,) in zip(F, g, nz):
            if row[i] > 0:
                upper[i] = min(upper[i], b / row[i])
            else:
                lower[i] = max(lower[i], b / row[i])
        return (lower, upper) if np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) else None

    def vertices(self) -> np.ndarray:
        """Vertices ``(v, n)`` by half-space intersection around the Chebyshev centre (Qhull)."""
        F, g = self._np()
        n = F.shape[1]
        centre, radius = self.chebyshev_center()
        if radius <= 1e-12:
            raise ValueError("vertices: the polytope has an empty interior")
        if n == 1:
            lo = max((g[i] / F[i, 0] for i in range(len(g)) if F[i, 0] < 0), default=-np.inf)
            hi = min((g[i] / F[i, 0] for i in range(len(g)) if F[i, 0] > 0), default=np.inf)
            return np.array([[lo], [hi]])
        hs = HalfspaceIntersection(np.hstack([F, -g[:, None]]), centre)
        pts = hs.intersections
        # Qhull returns one point per simplicial facet of the dual: merge repeated vertices.
        scale = max(1.0, float(np.max(np.abs(pts))))
        _, idx = np.unique(np.round(pts / (scale * 1e-9)), axis=0, return_index=True)
        return pts[np.sort(idx)]

    def support(self, directions) -> np.ndarray:
        """Support function ``h(a) = max_{x in P} a'x`` for rows ``a`` of ``directions``."""
        return np.max(np.asarray(directions, dtype=float) @ self.vertices().T, axis=1)

    def __repr__(self) -> str:
        return f"Polytope(n={self.F.shape[1]}, facets={self.F.shape[0]})"
