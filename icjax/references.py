"""The paper's reference trajectories, eqs. (47)-(49), and random families of them.

Only the first state is tracked; the reference of the second state is 0. ``N`` is the
length of the simulation (``M = N = 150`` in the paper), so ``r[0..N]`` has ``N+1`` samples.
`random_references` draws a NumPy batch; `paper_family` is the same family as a pure JAX
function of a PRNG key, for `icjax.monte_carlo` (references drawn on the device).

The Crazyflie scenarios (`icjax.quadrotor`) are in the controllers' coordinates ``(y, v_y, z,
v_z)`` (lateral axis, then vertical), sampled every ``dt``: the authors' step
(`crazyflie_step`), a lemniscate (`figure_eight`), minimum-jerk segments through waypoints
(`min_jerk`) and a random family of them (`waypoint_family`, optionally with gusts).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope
from ._validate import check_callable, check_number, check_polytope, check_range, check_vector, traced

__all__ = [
    "sine",
    "step",
    "triangle",
    "PAPER_REFERENCES",
    "random_references",
    "fit_inside",
    "paper_family",
    "crazyflie_step",
    "figure_eight",
    "min_jerk",
    "waypoint_family",
    "QUINTIC_PEAK_SPEED",
    "QUINTIC_PEAK_ACCELERATION",
]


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


def _check_shapes(shapes, name: str) -> None:
    unknown = [s for s in shapes if s not in _SHAPES] if not isinstance(shapes, str) else [shapes]
    if unknown or not shapes:
        raise ValueError(f"{name} must be a non-empty subset of {tuple(_SHAPES)}, got {shapes!r}")


_SHAPES = {
    # unit-amplitude shapes on t in [0, 1]; frequency in periods per horizon, phase in [0, 1)
    "sine": lambda t, f, ph, xp=np: xp.sin(2.0 * np.pi * (f * t + ph)),
    "step": lambda t, f, ph, xp=np: xp.where(t < (0.25 + 0.5 * ph), -1.0, 1.0),
    "triangle": lambda t, f, ph, xp=np: 1.0 - 4.0 * xp.abs(xp.mod(f * t + ph, 1.0) - 0.5),
}


def _margin(margin):
    return check_number(margin, "margin", 0.0, 1.0, open_low=True)


def _check_shape_options(amplitude, frequency, level, direction, margin, n=None):
    """The options shared by `random_references` and `paper_family`, checked; returns the
    direction (``e_1`` by default) and the margin."""
    check_range(amplitude, "amplitude", 0.0)
    check_range(frequency, "frequency", 0.0)
    check_range(level, "level")
    if direction is None:
        return np.eye(2 if n is None else n)[0], _margin(margin)
    return check_vector(direction, "direction", n, nonzero=True), _margin(margin)


def fit_inside(reference, domain, margin: float = 0.98, xp=np):
    """Scale ``reference`` towards the origin until every sample is in ``margin * domain``.

    ``domain`` is a polytope containing the origin (e.g. a controller's ``Omega_v``): the
    largest admissible scale of a sample ``r`` is ``min_i g_i / (F_i r)`` over ``F_i r > 0``.
    ``xp`` is the array module (``numpy``, or ``jax.numpy`` inside a family).

    Raises
    ------
    ValueError
        ``margin`` not in ``(0, 1]`` (a negative one flips and blows up the samples; above 1
        they leave the domain).
    TypeError
        ``domain`` not an `icjax.Polytope`.
    """
    margin = _margin(margin)
    check_polytope(domain, "domain")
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

    Raises
    ------
    ValueError
        ``count`` not an integer ``>= 1``, ``N`` not a positive integer, ``families`` not a
        non-empty subset of ``("sine", "step", "triangle")``, a range ``(lo, hi)`` with ``lo >
        hi`` or NaN (``amplitude`` and ``frequency`` ``>= 0``), a ``direction`` of zeros or of
        the wrong size, or ``margin`` not in ``(0, 1]``.
    TypeError
        ``rng`` not a ``numpy.random.Generator``, or ``domain`` not an `icjax.Polytope`.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    count = check_number(count, "count", 1, integer=True)
    _check_shapes(families, "families")
    if domain is not None:
        check_polytope(domain, "domain")
    direction, margin = _check_shape_options(
        amplitude, frequency, level, direction, margin, None if domain is None else domain.dim
    )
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

    Raises
    ------
    ValueError
        ``starts`` or ``shapes`` not of the choices, ``N`` not a positive integer, a range
        ``(lo, hi)`` with ``lo > hi`` or NaN (``amplitude``, ``frequency`` ``>= 0``), a
        ``direction`` of zeros (all-zero references) or not ``(n,)``, ``margin`` not in
        ``(0, 1]``.
    TypeError
        ``domain`` not an `icjax.Polytope`, ``disturbance`` not callable.
    """
    if starts not in _STARTS:
        raise ValueError(f"starts must be one of {_STARTS}, got {starts!r}")
    _check_shapes(shapes, "shapes")
    check_polytope(domain, "domain")
    if disturbance is not None:
        check_callable(disturbance, "disturbance", "draw(key, M) -> (M, n) (icjax.disturbances)")
    real = Polytope(*domain._np())  # without padding rows
    n = real.dim
    _samples(N)
    direction, margin = _check_shape_options(amplitude, frequency, level, direction, margin, n)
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


# ---------------------------------------------------------------------------- Crazyflie
# The quintic rest-to-rest profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on tau in [0, 1]: its
# peak slope is s'(1/2) = 15/8 and its peak curvature s''((3 - sqrt 3)/6) = 10/sqrt(3).
#: Peak speed of a minimum-jerk segment of length ``d`` and duration ``T``, over ``d / T``.
QUINTIC_PEAK_SPEED = 15.0 / 8.0
#: Peak acceleration of a minimum-jerk segment, over ``d / T^2`` (``10 / sqrt(3) = 5.774``).
QUINTIC_PEAK_ACCELERATION = 10.0 / np.sqrt(3.0)


def _check_M_dt(M, dt):
    if isinstance(M, bool) or int(M) != M or M < 1:
        raise ValueError(f"M must be a positive integer, got {M!r}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    return int(M), float(dt)


def _controller_coordinates(p, v, xp=np):
    """``(y, v_y, z, v_z)`` from positions and velocities ``(S, 2)`` in ``(y, z)``."""
    return xp.stack([p[:, 0], v[:, 0], p[:, 1], v[:, 1]], axis=1)


def crazyflie_step(M: int = 800, dt: float = 0.01, lateral=(1.0, 1.5), vertical=(2.0, -0.5)) -> np.ndarray:
    """The authors' step scenario, ``(M+1, 4)`` in ``(y, v_y, z, v_z)``.

    ``y_ref`` steps from 0 to ``lateral[1]`` (1.5 m) at ``t = lateral[0]`` (1 s) and ``z_ref``
    from 0 to ``vertical[1]`` (-0.5 m) at ``t = vertical[0]`` (2 s), with zero velocity
    references (sample ``k`` is at ``t = k dt``; a step at ``t`` is on from the first sample
    at or after ``t``).
    """
    M, dt = _check_M_dt(M, dt)
    k = np.arange(M + 1)
    # compare sample indices, not k * dt, so that a step at t = 1 s is on at k = 100 exactly
    y = np.where(k >= np.ceil(lateral[0] / dt - 1e-9), lateral[1], 0.0)
    z = np.where(k >= np.ceil(vertical[0] / dt - 1e-9), vertical[1], 0.0)
    zero = np.zeros(M + 1)
    return np.stack([y, zero, z, zero], axis=1)


def figure_eight(
    M: int = 800,
    dt: float = 0.01,
    amplitude=(1.5, 0.75),
    periods: float = 1.0,
    workspace=(2.0, 1.25),
    limits=(5.0, 5.0),
) -> np.ndarray:
    """A lemniscate of Gerono in ``(y, z)``, ``(M+1, 4)`` in ``(y, v_y, z, v_z)``.

    With ``theta = 2 pi periods t / (M dt)`` (``periods`` loops over the run, at a constant
    rate ``omega``)::

        y = A_y sin(theta),            z = A_z sin(2 theta),
        v_y = A_y omega cos(theta),    v_z = 2 A_z omega cos(2 theta),

    the velocity references being the exact derivatives of the positions. It starts at the
    origin, moving (``v = (A_y omega, 2 A_z omega)``). Per axis, ``|y| <= A_y``, ``|z| <= A_z``,
    ``|v_y| <= A_y omega``, ``|v_z| <= 2 A_z omega``, ``|a_y| <= A_y omega^2``,
    ``|a_z| <= 4 A_z omega^2`` (all reached); the defaults (1.5 m, 0.75 m, one loop in 8 s)
    give at most 1.18 m/s and 1.85 m/s^2.

    Raises
    ------
    ValueError
        If the amplitudes leave ``workspace`` (``|y| <= 2``, ``|z| <= 1.25``) or the speeds or
        accelerations exceed ``limits = (speed, acceleration)`` on an axis.
    """
    M, dt = _check_M_dt(M, dt)
    Ay, Az = (float(a) for a in amplitude)
    if not (Ay > 0 and Az > 0):
        raise ValueError(f"amplitude must be two positive numbers (A_y, A_z), got {amplitude!r}")
    if not periods > 0:
        raise ValueError(f"periods must be > 0, got {periods!r}")
    if Ay >= workspace[0] or Az >= workspace[1]:
        raise ValueError(f"amplitude {amplitude!r} leaves the workspace |y| < {workspace[0]}, |z| < {workspace[1]}")
    omega = 2.0 * np.pi * periods / (M * dt)
    speed, accel = max(Ay, 2.0 * Az) * omega, max(Ay, 4.0 * Az) * omega**2
    if speed > limits[0] or accel > limits[1]:
        raise ValueError(
            f"periods={periods!r}: peak speed {speed:.3g} m/s and acceleration {accel:.3g} m/s^2 exceed limits {limits!r}"
        )
    th = omega * dt * np.arange(M + 1)
    p = np.stack([Ay * np.sin(th), Az * np.sin(2.0 * th)], axis=1)
    v = np.stack([Ay * omega * np.cos(th), 2.0 * Az * omega * np.cos(2.0 * th)], axis=1)
    return _controller_coordinates(p, v)


def _min_jerk_at(waypoints, times, t, xp=np):
    """Positions and velocities ``(S, d)`` at the sample times ``t`` (``S``,): quintic
    rest-to-rest segments between consecutive waypoints, held before the first and after the
    last time."""
    # the segment of each sample: how many interior times it has passed (a broadcast compare,
    # cheaper to compile than a searchsorted loop for a few waypoints)
    i = xp.sum(t[:, None] >= times[None, 1:-1], axis=1)
    T = times[i + 1] - times[i]
    tau = xp.clip((t - times[i]) / T, 0.0, 1.0)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / T
    step = waypoints[i + 1] - waypoints[i]
    return waypoints[i] + s[:, None] * step, ds[:, None] * step


def min_jerk(waypoints, times, dt: float, M=None):
    """A minimum-jerk trajectory through ``waypoints``, at rest at each of them.

    Between consecutive waypoints ``p_j -> p_j+1`` over ``[t_j, t_j+1]`` (``T_j = t_j+1 - t_j``)
    the path is the straight segment with the quintic profile that minimises the integral of
    the squared jerk from rest to rest (zero velocity and acceleration at both ends)::

        p(t) = p_j + s(tau) (p_j+1 - p_j),   s = 10 tau^3 - 15 tau^4 + 6 tau^5,
        tau = (t - t_j) / T_j,

    so the trajectory is C^2 and stops at every waypoint (not a spline through them). Each
    segment's peak speed is ``1.875 d_j / T_j`` and peak acceleration ``5.774 d_j / T_j^2``
    (``d_j = |p_j+1 - p_j|``).

    Parameters
    ----------
    waypoints : array (K, d)
        ``K >= 2`` waypoints (a column per axis).
    times : array (K,)
        Strictly increasing arrival times; the samples start at ``times[0]``.
    dt : float
        Sample period.
    M : int, optional
        Number of steps: ``M + 1`` samples at ``times[0] + k dt``, the last waypoint held after
        ``times[-1]`` (then JAX arrays in, traced times allowed: ``jit``/``vmap``-able).
        Default: up to the last time, ``floor((times[-1] - times[0]) / dt) + 1`` samples.

    Returns
    -------
    positions, velocities : arrays (S, d)

    Raises
    ------
    ValueError
        ``dt`` not ``> 0``, waypoints not ``(K >= 2, d)``, ``times`` not ``(K,)`` or not
        strictly increasing (equal times would divide by a zero duration; checked unless
        traced, where such a segment gives NaN and `icjax.monte_carlo` names the run).
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    xp = np if M is None else jnp
    W, t_way = xp.asarray(waypoints, dtype=float), xp.asarray(times, dtype=float)
    if W.ndim != 2 or W.shape[0] < 2:
        raise ValueError(f"waypoints must have shape (K >= 2, d), got {W.shape}")
    if t_way.shape != (W.shape[0],):
        raise ValueError(f"times must have shape ({W.shape[0]},), got {t_way.shape}")
    if not traced(times) and not np.all(np.diff(np.asarray(times, dtype=float)) > 0):  # equal times: 0/0
        raise ValueError(f"times must be strictly increasing, got {times!r}")
    if M is None:
        S = int(np.floor((t_way[-1] - t_way[0]) / dt + 1e-9)) + 1
    else:
        S = _check_M_dt(M, dt)[0] + 1
    t = t_way[0] + dt * xp.arange(S)
    return _min_jerk_at(W, t_way, t, xp)


def _segment_duration(d, speed, accel):
    """The shortest quintic segment of length ``d`` within ``speed`` and ``accel``:
    ``T = max(1.875 d / speed, sqrt(5.774 d / accel))``."""
    return jnp.maximum(QUINTIC_PEAK_SPEED * d / speed, jnp.sqrt(QUINTIC_PEAK_ACCELERATION * d / accel))


def waypoint_family(
    M: int = 800,
    dt: float = 0.01,
    n_waypoints: int = 5,
    limits=(4.0, 3.0),
    workspace=(2.0, 1.25),
    margin: float = 0.25,
    slowdown=(1.0, 2.0),
    min_duration: float = 0.5,
    start: str = "random",
    x0: str = "output",
    gusts=None,
    hold=None,
    axis_limits=(5.0, 5.0),
):
    """Random minimum-jerk trajectories through random waypoints, as a pure JAX family.

    ``family(key) -> (x0, reference (M+1, 4))`` in ``(y, v_y, z, v_z)``, or ``(x0, reference,
    w (M, 2))`` with ``gusts``. Each draw takes ``n_waypoints`` points uniform in the
    workspace less ``margin`` (``|y| <= 2 - 0.25``, ``|z| <= 1.25 - 0.25``; the first at the
    origin with ``start="origin"``) and joins them by `min_jerk` segments (straight, so they
    stay in that box). Segment ``j`` of length ``d_j`` lasts ``T_j = c_j T_min(d_j)`` with
    ``c_j`` uniform in ``slowdown`` and ``T_min(d) = max(1.875 d / speed, sqrt(5.774 d /
    accel))``, so that the speed and the acceleration (as vectors, hence on each axis) stay
    within ``limits = (speed, acceleration)``; no segment is shorter than ``min_duration``
    (0.5 s, 50 samples: short hops then have a jerk of at most ``60 d / T^3 <= 10.4 accel /
    min_duration``, 62 m/s^3 by default, so that the samples resolve them). The last
    waypoint is held after the last segment; segments beyond ``M dt`` are cut.

    The default limits, 4 m/s and 3 m/s^2 against the axes' 5 m/s and 5 m/s^2, leave the
    controllers acceleration for feedback and for gusts (up to 1 m/s^2 by default).

    Parameters
    ----------
    x0 : {"output", "plant"}
        The run's start, at rest at the reference's first position: ``"output"``, the
        controllers' state (4,) (``= reference[0]``); ``"plant"``, the vehicle's
        `icjax.quadrotor.hover_state` (7,), for closed loops around the plant.
    gusts : None, True, dict or callable
        ``True``: `icjax.quadrotor.gusts` with its defaults; a dict: its keyword arguments
        (``rms``, ``tau``, ``bound``); a callable: ``draw(key, M) -> (M, 2)``. The family then
        also returns ``w``, drawn from its own key.
    hold : None or (before, after)
        Seconds at rest at both ends. ``before``: the reference hovers at the first waypoint for
        ``before`` s before the first segment starts. ``after``: the segments that would end
        later than ``M dt - after`` are dropped (the waypoints from the first one that does not
        fit on are replaced by the last one reached), so every run ends at rest, holding its
        last waypoint for at least ``after`` s; a run whose first segment does not fit hovers
        throughout. Runs at rest at both ends do not depend on what the preview of a
        controller would see past ``r_M``. None (default): neither (the last segment may be
        cut at ``M dt``).
    axis_limits : (speed, acceleration)
        What the axes allow (`icjax.quadrotor.axis_problems`: ``|v| <= 5`` m/s and ``|a| <= 5``
        m/s^2); ``limits`` must stay within them.

    Returns
    -------
    callable
        ``family(key)``, for `icjax.monte_carlo`.

    Raises
    ------
    ValueError
        Naming the option: ``M``, ``dt``, ``n_waypoints`` not positive (``n_waypoints >= 2``);
        ``limits`` not two numbers ``> 0`` within ``axis_limits`` (faster references than the
        axes allow); a ``workspace`` less ``margin`` without interior or a negative ``margin``;
        ``slowdown``, ``min_duration``, ``start``, ``x0``, ``gusts`` or ``hold`` out of range.
    """
    from . import quadrotor  # here: quadrotor is a leaf module, references is imported by icjax

    M, dt = _check_M_dt(M, dt)
    if isinstance(n_waypoints, bool) or int(n_waypoints) != n_waypoints or n_waypoints < 2:
        raise ValueError(f"n_waypoints must be an integer >= 2, got {n_waypoints!r}")
    n_waypoints = int(n_waypoints)
    axis_speed, axis_accel = (check_number(a, f"axis_limits[{i}]", 0.0, open_low=True) for i, a in enumerate(axis_limits))
    if np.shape(limits) != (2,):
        raise ValueError(f"limits must be (speed, acceleration), got {limits!r}")
    speed = check_number(limits[0], f"limits[0] (the speed, within the axes' |v| <= {axis_speed:g})", 0.0, axis_speed, True)
    accel = check_number(
        limits[1], f"limits[1] (the acceleration, within the axes' |a| <= {axis_accel:g})", 0.0, axis_accel, True
    )
    margin = check_number(margin, "margin", 0.0)
    half = np.asarray(workspace, dtype=float) - margin
    if half.shape != (2,) or not np.all(half > 0):
        raise ValueError(f"workspace {workspace!r} less margin {margin!r} must leave a box with interior")
    if not (0 < slowdown[0] <= slowdown[1]) or slowdown[0] < 1.0:
        raise ValueError(f"slowdown must be (low, high) with 1 <= low <= high, got {slowdown!r}")
    if not min_duration >= dt:
        raise ValueError(f"min_duration must be >= dt ({dt}), got {min_duration!r}")
    if start not in ("random", "origin"):
        raise ValueError(f"start must be 'random' or 'origin', got {start!r}")
    if x0 not in ("output", "plant"):
        raise ValueError(f"x0 must be 'output' or 'plant', got {x0!r}")
    if gusts is None or callable(gusts):
        draw_w = gusts
    elif gusts is True or isinstance(gusts, dict):
        options = {} if gusts is True else dict(gusts)
        if "dt" in options:
            raise ValueError("gusts: dt is the family's dt")
        draw_w = lambda key, M_: quadrotor.gusts(key, M_, dt=dt, **options)
    else:
        raise ValueError(f"gusts must be None, True, a dict of gust options or draw(key, M), got {gusts!r}")
    if hold is not None:
        before, after = (float(h) for h in hold)
        if not (before >= 0 and after >= 0 and before + after < M * dt):
            raise ValueError(f"hold must be (before, after) >= 0 s with before + after < M dt = {M * dt:g} s, got {hold!r}")
    t = dt * np.arange(M + 1)
    h = jnp.asarray(half)

    def family(key):
        k_way, k_time, k_w = jax.random.split(key, 3)
        W = jax.random.uniform(k_way, (n_waypoints, 2), minval=-h, maxval=h)
        if start == "origin":
            W = W.at[0].set(0.0)
        d = jnp.linalg.norm(jnp.diff(W, axis=0), axis=1)
        c = jax.random.uniform(k_time, (n_waypoints - 1,), minval=slowdown[0], maxval=slowdown[1])
        # the floor also keeps the times strictly increasing where two waypoints coincide (d = 0)
        T = jnp.maximum(c * _segment_duration(d, speed, accel), min_duration)
        if hold is not None:
            # segments ending after M dt - after are dropped: their waypoints become the last one
            # reached (a prefix fits, the ends increase), then a hover segment of `before` s first
            fits = before + jnp.cumsum(T) <= M * dt - after
            W = W[jnp.minimum(jnp.arange(n_waypoints), jnp.sum(fits))]
            if before > 0:
                W, T = jnp.concatenate([W[:1], W]), jnp.concatenate([jnp.full(1, before), T])
        times = jnp.concatenate([jnp.zeros(1), jnp.cumsum(T)])
        p, v = _min_jerk_at(W, times, jnp.asarray(t), jnp)
        r = _controller_coordinates(p, v, jnp)
        start_state = r[0] if x0 == "output" else quadrotor.hover_state(W[0, 0], W[0, 1])
        if draw_w is None:
            return start_state, r
        return start_state, r, draw_w(k_w, M)

    return family
