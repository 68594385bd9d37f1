"""The paper's reference trajectories, eqs. (47)-(49), shape ``(N+1, 2)``.

Only the first state is tracked; the reference of the second state is 0. ``N`` is the
length of the simulation (``M = N = 150`` in the paper), so ``r[0..N]`` has ``N+1`` samples.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sine", "step", "triangle", "PAPER_REFERENCES", "random_references", "fit_inside"]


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


_SHAPES = {
    # unit-amplitude shapes on t in [0, 1]; frequency in periods per horizon, phase in [0, 1)
    "sine": lambda t, f, ph: np.sin(2.0 * np.pi * (f * t + ph)),
    "step": lambda t, f, ph: np.where(t < (0.25 + 0.5 * ph), -1.0, 1.0),
    "triangle": lambda t, f, ph: 1.0 - 4.0 * np.abs(((f * t + ph) % 1.0) - 0.5),
}


def fit_inside(reference: np.ndarray, domain, margin: float = 0.98) -> np.ndarray:
    """Scale ``reference`` towards the origin until every sample is in ``margin * domain``.

    ``domain`` is a polytope containing the origin (e.g. a controller's ``Omega_v``): the
    largest admissible scale of a sample ``r`` is ``min_i g_i / (F_i r)`` over ``F_i r > 0``.
    """
    F, g = np.asarray(domain.F), np.asarray(domain.g)
    Fr = reference @ F.T
    with np.errstate(divide="ignore"):
        t = np.where(Fr > 0, margin * g / np.where(Fr > 0, Fr, 1.0), np.inf)
    return reference * min(1.0, float(t.min()))


def random_references(
    rng: np.random.Generator,
    count: int,
    N: int = 150,
    domain=None,
    families=("sine", "step", "triangle"),
    amplitude=(2.0, 9.0),
    frequency=(0.5, 5.0),
    level=(-3.0, 3.0),
    direction=None,
    margin: float = 0.98,
):
    """Random references of the paper's families, shape ``(count, N+1, n)``, and their family.

    ``r_k = (level + amplitude * shape(k / N)) * direction`` with a random frequency and
    phase (the paper's references track the first state: ``direction = e_1``). With
    ``domain`` given, each reference is scaled into ``margin * domain`` (``fit_inside``), so
    that it is admissible (the paper requires ``r in Omega_v``).
    Returns ``(references, family_names)``.
    """
    direction = np.array([1.0, 0.0]) if direction is None else np.asarray(direction, dtype=float)
    t = _samples(N) / N
    refs, names = [], []
    for i in range(count):
        fam = families[i % len(families)]
        a = rng.uniform(*amplitude)
        f = rng.uniform(*frequency)
        ph = rng.uniform()
        lv = rng.uniform(*level)
        r = (lv + a * _SHAPES[fam](t, f, ph))[:, None] * direction[None, :]
        refs.append(fit_inside(r, domain, margin) if domain is not None else r)
        names.append(fam)
    return np.stack(refs), names
