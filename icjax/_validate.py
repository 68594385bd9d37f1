"""Design-time input checks that raise ``ValueError`` naming the offending argument."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["as_matrix", "check_psd", "check_pd", "check_finite", "check_stabilizable", "tolerance"]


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
