"""The paper's reference trajectories, eqs. (47)-(49), and random families of them.

Only the first state is tracked; the reference of the second state is 0. ``N`` is the
length of the simulation (``M = N = 150`` in the paper), so ``r[0..N]`` has ``N+1`` samples.
`random_references` draws a NumPy batch; `paper_family` is the same family as a pure JAX
function of a PRNG key, for `icjax.monte_carlo` (references drawn on the device).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope

__all__ = ["sine", "step", "triangle", "PAPER_REFERENCES", "random_references", "fit_inside", "paper_family"]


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
    "sine": lambda t, f, ph, xp=np: xp.sin(2.0 * np.pi * (f * t + ph)),
    "step": lambda t, f, ph, xp=np: xp.where(t < (0.25 + 0.5 * ph), -1.0, 1.0),
    "triangle": lambda t, f, ph, xp=np: 1.0 - 4.0 * xp.abs(xp.mod(f * t + ph, 1.0) - 0.5),
}


def fit_inside(reference, domain, margin: float = 0.98, xp=np):
    """Scale ``reference`` towards the origin until every sample is in ``margin * domain``.

    ``domain`` is a polytope containing the origin (e.g. a controller's ``Omega_v``): the
    largest admissible scale of a sample ``r`` is ``min_i g_i / (F_i r)`` over ``F_i r > 0``.
    ``xp`` is the array module (``numpy``, or ``jax.numpy`` inside a family).
    """
    F, g = xp.asarray(domain.F), xp.asarray(domain.g)
    Fr = reference @ F.T
    room = xp.where(Fr > 0, margin * g / xp.where(Fr > 0, Fr, 1.0), xp.inf)
    return reference * xp.minimum(1.0, xp.min(room))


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


# ---------------------------------------------------------------------------- JAX families
_STARTS = ("zero", "inside", "vertex", "mixed")


def paper_family(
    domain,
    N: int = 150,
    starts: str = "mixed",
    shapes=("sine", "step", "triangle"),
    amplitude=(2.0, 9.0),
    frequency=(0.5, 5.0),
    level=(-3.0, 3.0),
    direction=None,
    margin: float = 0.98,
    disturbance=None,
):
    """A random family of the paper's references and starts, as a pure JAX function.

    ``family(key) -> (x0 (n,), r (N+1, n))`` draws a shape (uniformly among ``shapes``), its
    amplitude, frequency, phase and level as `random_references` does, scales the reference
    into ``margin * domain`` (the paper requires ``r in Omega_v``), and a start:

    * ``"zero"``: ``x0 = 0``;
    * ``"inside"``: a random point of ``margin * domain`` (Dirichlet(1/2) weights over its
      vertices times a radius uniform in ``[0, margin]``, as `random_references`' starts);
    * ``"vertex"``: ``margin *`` a random vertex (the hard case);
    * ``"mixed"``: a vertex start with probability 1/3, else inside (the first round's study).

    Parameters
    ----------
    domain : Polytope
        A polytope containing the origin, e.g. a controller's ``domain`` (``Omega_v``).
    N : int
        Length of the reference (``N + 1`` samples).
    direction : array (n,), optional
        The tracked direction; default ``e_1`` (the paper tracks the first state).
    disturbance : callable, optional
        ``draw(key, M)`` of `icjax.disturbances`: the family then also returns the run's
        disturbances ``w (N, n)``.

    Returns
    -------
    callable
        ``family(key)``, for `icjax.monte_carlo` (run ``i`` uses ``family(fold_in(key, i))``).
    """
    if starts not in _STARTS:
        raise ValueError(f"starts must be one of {_STARTS}, got {starts!r}")
    unknown = [s for s in shapes if s not in _SHAPES]
    if unknown or not shapes:
        raise ValueError(f"shapes must be a non-empty subset of {tuple(_SHAPES)}, got {shapes!r}")
    real = Polytope(*domain._np())  # without padding rows
    n = real.dim
    direction = np.eye(n)[0] if direction is None else np.asarray(direction, dtype=float)
    if direction.shape != (n,):
        raise ValueError(f"direction must have shape ({n},), got {direction.shape}")
    V = domain.vertices() if starts != "zero" else np.zeros((1, n))
    Fd = real.F @ direction  # the rows that bound s > 0 (Fd > 0) and s < 0 (Fd < 0)
    with np.errstate(divide="ignore"):
        room_up = np.min(np.where(Fd > 0, real.g / np.where(Fd > 0, Fd, 1.0), np.inf))
        room_down = np.min(np.where(Fd < 0, real.g / np.where(Fd < 0, -Fd, 1.0), np.inf))
    t = _samples(N) / N

    def family(key):
        k = jax.random.split(key, 8)
        which = jax.random.randint(k[0], (), 0, len(shapes))
        a = jax.random.uniform(k[1], (), minval=amplitude[0], maxval=amplitude[1])
        f = jax.random.uniform(k[2], (), minval=frequency[0], maxval=frequency[1])
        ph = jax.random.uniform(k[3])
        lv = jax.random.uniform(k[4], (), minval=level[0], maxval=level[1])
        profile = jnp.stack([_SHAPES[s](t, f, ph, jnp) for s in shapes])[which]
        # r_k = s_k d, so fit_inside's min over samples and rows separates: F r_k = s_k (F d)
        s = lv + a * profile
        scale = jnp.minimum(jnp.min(room_up / jnp.maximum(s, 0.0)), jnp.min(room_down / jnp.maximum(-s, 0.0)))
        r = jnp.minimum(1.0, margin * scale) * s[:, None] * jnp.asarray(direction)[None, :]
        Vj = jnp.asarray(V)
        # Dirichlet(1/2) weights over the vertices, as z_i^2 / |z|^2 with z ~ N(0, I) (Gamma(1/2) is
        # chi^2_1 / 2): exact, and far cheaper to compile than jax.random.dirichlet's rejection sampler
        z = jax.random.normal(k[5], (len(V),)) ** 2
        inside = (z / jnp.sum(z)) @ Vj * jax.random.uniform(k[6], (), maxval=margin)
        vertex = margin * Vj[jax.random.randint(k[7], (), 0, len(V))]
        x0 = {
            "zero": jnp.zeros(n),
            "inside": inside,
            "vertex": vertex,
            "mixed": jnp.where(jax.random.uniform(jax.random.fold_in(k[7], 1)) < 1.0 / 3.0, vertex, inside),
        }[starts]
        if disturbance is None:
            return x0, r
        return x0, r, disturbance(jax.random.fold_in(key, 0xD157), N)

    return family
