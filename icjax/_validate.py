"""Input checks of the public entry points: a ``ValueError`` (``TypeError`` for a wrong kind of
object) that names the argument, what it must be and what it got.

The number checks (`check_number`, `check_range`, `check_vector`) let JAX tracers through
unchecked: a traced value cannot be tested, and functions that take one (under ``jit``,
``vmap``, ``grad``) flag what goes wrong in the loop instead (`icjax.Status.NON_FINITE`).
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope

__all__ = [
    "as_matrix",
    "check_psd",
    "check_pd",
    "check_finite",
    "check_stabilizable",
    "tolerance",
    "traced",
    "check_number",
    "check_fields",
    "check_range",
    "check_vector",
    "check_polytope",
    "check_callable",
    "check_weights",
]


def as_matrix(value, name: str, shape=None) -> np.ndarray:
    """``value`` as a finite float64 2-D array, optionally of an exact ``shape``."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {arr.shape}")
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    check_finite(arr, name)
    return arr


def check_finite(arr, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")


def _check_symmetric(M: np.ndarray, name: str) -> None:
    if M.shape[0] != M.shape[1]:
        raise ValueError(f"{name} must be square, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise ValueError(f"{name} must be symmetric")


def check_psd(M: np.ndarray, name: str) -> None:
    """Symmetric positive semidefinite (eigenvalues >= -1e-12 * scale)."""
    _check_symmetric(M, name)
    lam = np.linalg.eigvalsh(M)
    if lam.min() < -1e-12 * max(1.0, abs(lam).max()):
        raise ValueError(f"{name} must be positive semidefinite (smallest eigenvalue {lam.min():.3g})")


def check_pd(M: np.ndarray, name: str) -> None:
    """Symmetric positive definite."""
    _check_symmetric(M, name)
    lam = np.linalg.eigvalsh(M)
    if lam.min() <= 1e-12 * max(1.0, abs(lam).max()):
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue {lam.min():.3g})")


def check_stabilizable(A: np.ndarray, B: np.ndarray, name: str = "(A, B)") -> None:
    """PBH test: ``rank [A - lambda I, B] = n`` for every eigenvalue with ``|lambda| >= 1``."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if abs(lam) >= 1.0 - 1e-12:
            M = np.hstack([A - lam * np.eye(n), B])
            if np.linalg.matrix_rank(M, tol=1e-9 * max(1.0, np.abs(M).max())) < n:
                raise ValueError(f"{name} is not stabilisable: the mode at eigenvalue {lam:.6g} cannot be moved by B")


def tolerance(dtype, scale):
    """The comparison slack of the online code: ``1e3 eps`` of ``dtype`` times a size ``scale``
    (about 2e-13 relative in float64, 1e-4 in float32)."""
    return 1e3 * jnp.finfo(dtype).eps * scale


# ---------------------------------------------------------------------------- user-chosen numbers
def traced(*values) -> bool:
    """Whether any of ``values`` (pytrees) holds a JAX tracer (then nothing can be checked)."""
    return any(isinstance(leaf, jax.core.Tracer) for v in values for leaf in jax.tree_util.tree_leaves(v))


def _bounds(low, high, open_low: bool, open_high: bool) -> str:
    if low is not None and high is not None:
        return f"in {'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
    if low is not None:
        return f"{'>' if open_low else '>='} {low:g}"
    if high is not None:
        return f"{'<' if open_high else '<='} {high:g}"
    return ""


def check_number(value, name: str, low=None, high=None, open_low: bool = False, open_high: bool = False, integer: bool = False):
    """``value`` as a finite Python ``float`` (``int`` with ``integer``) within the bounds.

    ``open_low``/``open_high`` exclude the bound itself. A 0-d array counts as a number; a bool,
    a string or an array of several entries does not (``TypeError``). A JAX tracer is returned
    unchanged (unchecked).

    Raises
    ------
    TypeError
        Not a real number (or, with ``integer``, not integral).
    ValueError
        NaN, inf, or outside the bounds.
    """
    if isinstance(value, jax.core.Tracer):
        return value
    kind = "an integer" if integer else "a finite number"
    want = f"{kind} {_bounds(low, high, open_low, open_high)}".rstrip()
    scalar = value
    if isinstance(value, (np.ndarray, jax.Array)) and np.ndim(value) == 0:
        scalar = np.asarray(value).item()
    if isinstance(scalar, (bool, np.bool_)) or not isinstance(scalar, numbers.Real):
        raise TypeError(f"{name} must be {want}, got {value!r} ({type(value).__name__})")
    if not np.isfinite(float(scalar)):
        raise ValueError(f"{name} must be {want}, got {value!r}")
    if integer:
        if not float(scalar).is_integer():
            raise ValueError(f"{name} must be {want}, got {value!r}")
        scalar = int(scalar)
    else:
        scalar = float(scalar)
    below = low is not None and (scalar <= low if open_low else scalar < low)
    above = high is not None and (scalar >= high if open_high else scalar > high)
    if below or above:
        raise ValueError(f"{name} must be {want}, got {value!r}")
    return scalar


def check_fields(owner: str, fields: dict, bounds: dict) -> bool:
    """Every number of ``fields`` by `check_number` with ``bounds[name] = (low, high, open_low,
    open_high)`` (a prefix of them), named ``owner.name``; an array field entry by entry (a
    batch of parameters for ``vmap``). Returns whether every field was a number. What JAX puts
    in a pytree's place (tracers, None, sentinel objects: ``tree_map``, ``jit``, ``grad`` over
    a field) passes unchecked; strings and bools do not (``TypeError``)."""
    scalars = True
    for name, value in fields.items():
        if isinstance(value, jax.core.Tracer) or not isinstance(value, (numbers.Number, np.ndarray, np.generic, str, bytes)):
            scalars = False
            continue
        if np.ndim(value) > 0 and np.asarray(value).dtype.kind in "biuf":
            scalars = False
            for entry in np.unique(np.asarray(value)):
                check_number(entry, f"{owner}.{name} (an entry)", *bounds[name])
            continue
        check_number(value, f"{owner}.{name}", *bounds[name])
    return scalars


def check_range(value, name: str, low=None, high=None, open_low: bool = False, strict: bool = False) -> tuple:
    """A pair ``(lo, hi)`` of finite numbers with ``lo <= hi`` (``lo < hi`` with ``strict``),
    both within ``[low, high]`` (``(low, high]`` with ``open_low``), as floats."""
    order = "lo < hi" if strict else "lo <= hi"
    want = f"a pair (lo, hi) of finite numbers with {order}"
    where = _bounds(low, high, open_low, False)
    want = f"{want}, both {where}" if where else want
    if isinstance(value, (str, bytes)) or np.shape(value) != (2,):
        raise ValueError(f"{name} must be {want}, got {value!r}")
    lo, hi = (check_number(v, f"{name}[{i}]", low, high, open_low) for i, v in enumerate(value))
    if traced(lo, hi):
        return lo, hi
    if hi < lo or (strict and hi == lo):
        raise ValueError(f"{name} must be {want}, got {value!r}")
    return lo, hi


def check_vector(value, name: str, size=None, nonzero: bool = False) -> np.ndarray:
    """A finite float64 vector ``(size,)``; with ``nonzero``, not all zeros."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a vector of numbers, got {value!r}") from None
    want = f"({size},)" if size is not None else "(n,)"
    if arr.ndim != 1 or (size is not None and arr.shape != (size,)):
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if nonzero and not np.any(arr != 0):
        raise ValueError(f"{name} must be a nonzero vector, got {value!r}")
    return arr


def check_polytope(value, name: str, dim=None) -> Polytope:
    """``value`` an `icjax.Polytope` (``TypeError`` otherwise), of dimension ``dim`` if given."""
    if not isinstance(value, Polytope):
        hint = " (build one with icjax.Polytope(F, g) or icjax.Polytope.box(lower, upper))"
        raise TypeError(f"{name} must be an icjax.Polytope, got {type(value).__name__}{hint}")
    if dim is not None and value.dim != dim:
        raise ValueError(f"{name} must be a polytope in R^{dim}, got one in R^{value.dim}")
    return value


def check_callable(value, name: str, signature: str):
    """``value`` callable (``TypeError`` naming the expected ``signature`` otherwise)."""
    if not callable(value):
        raise TypeError(f"{name} must be a function {signature}, got {value!r} ({type(value).__name__})")
    return value


def check_weights(weights, name: str, A, B) -> tuple:
    """``weights`` a pair ``(Q, R)`` that designs a stabilising LQR for ``(A, B)``: the checks of
    every design (`icjax._lqr.check_lqr_design`: shapes ``(n, n)`` and ``(m, m)``, finite, ``Q``
    symmetric PSD, ``R`` symmetric PD, a stabilising DARE solution), errors prefixed with
    ``name``. Returned unchanged; traced weights or plants (or stacks of them) are not checked."""
    if not isinstance(weights, (tuple, list)) or len(weights) != 2:
        raise ValueError(f"{name} must be a pair (Q, R), got {type(weights).__name__}")
    if traced(weights, A, B) or np.ndim(A) != 2:
        return tuple(weights)
    from ._lqr import check_lqr_design  # here: _lqr imports this module

    try:
        check_lqr_design(A, B, *weights)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
    return tuple(weights)
