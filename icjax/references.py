"""The paper's reference trajectories, eqs. (47)-(49), shape ``(N+1, 2)``.

Only the first state is tracked; the reference of the second state is 0. ``N`` is the
length of the simulation (``M = N = 150`` in the paper), so ``r[0..N]`` has ``N+1`` samples.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sine", "step", "triangle", "PAPER_REFERENCES"]


def _with_zero_second_state(r1: np.ndarray) -> np.ndarray:
    return np.stack([r1, np.zeros_like(r1)], axis=1)


def _samples(N: int) -> np.ndarray:
    if int(N) != N or N < 1:
        raise ValueError(f"N must be a positive integer, got {N!r}")
    return np.arange(int(N) + 1, dtype=float)


def sine(N: int = 150, amplitude: float = 10.0, periods: float = 4.5) -> np.ndarray:
    """Eq. (47): ``r_k = [10 sin(9 pi k / N), 0]`` (``periods = 4.5`` full periods)."""
    k = _samples(N)
    return _with_zero_second_state(amplitude * np.sin(2.0 * np.pi * periods * k / N))


def step(N: int = 150, low: float = -5.0, high: float = 5.0) -> np.ndarray:
    """Eq. (48): ``r_k = [-5, 0]`` for ``k < N/2``, ``[5, 0]`` for ``k >= N/2``."""
    k = _samples(N)
    return _with_zero_second_state(np.where(k < N / 2, low, high))


def triangle(N: int = 150, amplitude: float = 10.0) -> np.ndarray:
    """Eq. (49): ``r_k = [10 - 20 |2k/N - 1|, 0]``."""
    k = _samples(N)
    return _with_zero_second_state(amplitude - 2.0 * amplitude * np.abs(2.0 * k / N - 1.0))


PAPER_REFERENCES = {"sine": sine, "step": step, "triangle": triangle}
