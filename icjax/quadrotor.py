"""A planar Crazyflie 2.x micro-quadrotor (y-z plane) under a roll-attitude cascade, in pure JAX.

The IC controllers are designed per axis on double integrators (`double_integrator`,
`axis_problems`) and command accelerations ``u = (a_y, a_z)``; `cascade_plant` closes them
around the nonlinear vehicle with the interface of the closed loops' ``plant=``/``output=``:
``plant(x, u, w) -> x_next`` (one outer step of ``dt = 0.01`` s) and ``output(x) -> (y, v_y,
z, v_z)`` (the controllers' state: the lateral axis, then the vertical one).

Vehicle (rigid body in the y-z plane, ``z`` up, roll ``phi`` positive from ``+z`` towards
``-y``)::

    y' = v_y,  z' = v_z,  phi' = omega,
    v_y' = -(F/m) sin(phi) + w_y,   v_z' = (F/m) cos(phi) - g + w_z,   omega' = tau / I_x,

with the published Crazyflie 2.x parameters (`CrazyflieParams`): ``m = 0.03`` kg,
``I_x = 2.3951e-5`` kg m^2, arm ``l = 0.0397`` m, total thrust ``F in [0, 0.6]`` N (4 x
0.15 N), roll torque ``|tau| <= 0.6 l`` N m (both clipped, independently: the motors' shared
thrust budget is not modelled), ``g = 9.81``. ``w = (w_y, w_z)`` are gust accelerations
(`gusts`), held over an outer step.

Cascade, per outer step of 0.01 s: the commanded accelerations are mapped once to a thrust and
a roll reference (``mapping``); then 10 inner steps of 1 ms each run the roll controller
(``attitude``) at 1 kHz and integrate the body by one classical RK4 step with ``F``, ``tau``
held over the millisecond.

Plant state, ``x = (y, z, phi, v_y, v_z, omega, i_phi)`` (7,): positions [m], roll [rad],
velocities [m/s], roll rate [rad/s] and the roll PID's integral of the error [rad s].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._polytope import Polytope
from ._problem import TrackingProblem

__all__ = [
    "CrazyflieParams",
    "AttitudeGains",
    "PUBLISHED_PID",
    "pd_gains",
    "attitude_gains",
    "STATE_NAMES",
    "dynamics",
    "rk4_step",
    "thrust_and_roll",
    "cascade_plant",
    "output",
    "hover_state",
    "gusts",
    "double_integrator",
    "axis_problems",
    "AXIS_WEIGHTS",
]

#: Order of the plant state ``x``.
STATE_NAMES = ("y", "z", "phi", "v_y", "v_z", "omega", "i_phi")


class CrazyflieParams(NamedTuple):
    """Published Crazyflie 2.x parameters and the cascade's timing (SI units).

    ``torque_max = 0.6 l``: the full thrust budget on a lever arm ``l``. ``roll_max`` bounds
    the roll reference (30 deg). ``i_limit`` clamps the roll PID's integral (anti-windup,
    20 deg s as the firmware's roll integration limit).
    """

    mass: float = 0.03
    inertia: float = 2.3951e-5
    arm: float = 0.0397
    thrust_max: float = 0.6
    torque_max: float = 0.6 * 0.0397
    g: float = 9.81
    roll_max: float = float(np.deg2rad(30.0))
    i_limit: float = float(np.deg2rad(20.0))
    dt: float = 0.01
    dt_inner: float = 1e-3


class AttitudeGains(NamedTuple):
    """Roll controller ``tau = kp e + ki i_phi - kd omega`` with ``e = phi_ref - phi`` [N m/rad]."""

    kp: float
    ki: float
    kd: float


#: The authors' roll PID (Kp 0.3, Ki 1e-4, Kd 3e-3 in SI units on the torque).
PUBLISHED_PID = AttitudeGains(kp=0.3, ki=1e-4, kd=0.003)


def pd_gains(params: CrazyflieParams = CrazyflieParams(), bandwidth: float = 100.0, damping: float = 0.8) -> AttitudeGains:
    """A PD on ``(phi, omega)`` placing the roll loop's poles at ``s^2 + 2 zeta w s + w^2``.

    With ``I_x omega' = tau = kp e - kd omega``: ``phi / phi_ref = kp / (I_x s^2 + kd s + kp)``,
    so ``kp = I_x w^2`` and ``kd = 2 zeta w I_x`` (``w = bandwidth`` [rad/s], ``zeta =
    damping``), ``ki = 0``. The default (100 rad/s, 0.8) trades the published PID's 12.7 %
    overshoot for 1.4 % and settles faster (2 % in 37 ms against 51 ms for small steps).
    """
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be > 0 rad/s, got {bandwidth!r}")
    if not damping > 0:
        raise ValueError(f"damping must be > 0, got {damping!r}")
    I = params.inertia
    return AttitudeGains(kp=I * bandwidth**2, ki=0.0, kd=2.0 * damping * bandwidth * I)


def attitude_gains(attitude, params: CrazyflieParams = CrazyflieParams()) -> AttitudeGains:
    """``"pid"`` (`PUBLISHED_PID`), ``"pd"`` (`pd_gains` defaults) or an `AttitudeGains`."""
    if isinstance(attitude, AttitudeGains):
        return attitude
    if attitude == "pid":
        return PUBLISHED_PID
    if attitude == "pd":
        return pd_gains(params)
    raise ValueError(f"attitude must be 'pid', 'pd' or an AttitudeGains, got {attitude!r}")


def dynamics(s, F, tau, w, params: CrazyflieParams = CrazyflieParams()):
    """The rigid body's ``s' = f(s, F, tau, w)`` on ``s = (y, z, phi, v_y, v_z, omega)``."""
    _, _, phi, vy, vz, om = s
    a = F / params.mass
    return jnp.stack([vy, vz, om, -a * jnp.sin(phi) + w[0], a * jnp.cos(phi) - params.g + w[1], tau / params.inertia])


def rk4_step(s, F, tau, w, h, params: CrazyflieParams = CrazyflieParams()):
    """One classical RK4 step of length ``h`` of `dynamics` with ``F``, ``tau``, ``w`` held."""
    f = lambda s_: dynamics(s_, F, tau, w, params)
    k1 = f(s)
    k2 = f(s + 0.5 * h * k1)
    k3 = f(s + 0.5 * h * k2)
    k4 = f(s + h * k3)
    return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


_MAPPINGS = ("exact", "small_angle")


def thrust_and_roll(u, params: CrazyflieParams = CrazyflieParams(), mapping: str = "exact"):
    """Map commanded accelerations ``u = (a_y, a_z)`` to a thrust ``F`` and a roll reference.

    ``"exact"`` inverts the steady state of the body (``phi = phi_ref``): the thrust vector
    ``F (-sin phi, cos phi) = m (a_y, g + a_z)`` gives
    ``F = m sqrt(a_y^2 + (g + a_z)^2)``, ``phi_ref = atan2(-a_y, g + a_z)``.
    ``"small_angle"`` linearises it about hover: ``F = m (g + a_z)``, ``phi_ref = -a_y / g``.
    Both are then clipped, ``F`` to ``[0, thrust_max]`` and ``phi_ref`` to ``+-roll_max``;
    where a clip is active the realised accelerations differ from the command.
    """
    ay, az = u[0], u[1]
    m, g = params.mass, params.g
    if mapping == "exact":
        F = m * jnp.sqrt(ay**2 + (g + az) ** 2)
        phi_ref = jnp.arctan2(-ay, g + az)
    elif mapping == "small_angle":
        F = m * (g + az)
        phi_ref = -ay / g
    else:
        raise ValueError(f"mapping must be one of {_MAPPINGS}, got {mapping!r}")
    return jnp.clip(F, 0.0, params.thrust_max), jnp.clip(phi_ref, -params.roll_max, params.roll_max)


def _substeps(params: CrazyflieParams) -> int:
    ratio = params.dt / params.dt_inner
    if not (params.dt > 0 and params.dt_inner > 0) or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ValueError(f"params: dt ({params.dt}) must be a positive integer multiple of dt_inner ({params.dt_inner})")
    return int(round(ratio))


def cascade_plant(params: CrazyflieParams = CrazyflieParams(), attitude="pid", mapping: str = "exact"):
    """The vehicle under its 1 kHz roll loop, as one outer step ``plant(x, u, w) -> x_next``.

    Per outer step (``params.dt``): ``F, phi_ref = thrust_and_roll(u)`` (held), then
    ``params.dt / params.dt_inner`` inner steps ``k`` of::

        e_k   = phi_ref - phi_k
        tau_k = clip(kp e_k + ki i_k - kd omega_k, +-torque_max)
        i_k+1 = clip(i_k + dt_inner e_k, +-i_limit)
        s_k+1 = RK4(s_k; F, tau_k, w)

    The derivative acts on the measured rate ``-omega`` (not on ``de/dt``) so that a step in
    ``phi_ref`` does not kick the torque; between steps of ``phi_ref`` both are equal.

    Parameters
    ----------
    params : CrazyflieParams
    attitude : {"pid", "pd"} or AttitudeGains
        ``"pid"``: the published gains (`PUBLISHED_PID`). On this ``I_x`` at 1 kHz they give
        a usable loop: discrete poles at ``-63 +- 97j`` rad/s (115 rad/s, damping 0.55) and a
        pure integrator (``ki / kp`` = 1/3000 s: it only trims offsets); a roll step settles
        to 2 % in 51 ms with 12.7 % overshoot while the torque is unclipped (steps up to
        ~5 deg), in 88 ms with 18 % for the full 30 deg (torque clipped).
        ``"pd"``: `pd_gains` (100 rad/s, damping 0.8): 1.4 % overshoot, 37 ms (small
        steps), 1.1 %, 48 ms (30 deg).
    mapping : {"exact", "small_angle"}
        See `thrust_and_roll`.

    Returns
    -------
    callable
        ``plant(x (7,), u (2,), w (2,) = 0) -> x_next (7,)``: pure JAX (``jit``, ``vmap``,
        ``grad``).
    """
    if not isinstance(params, CrazyflieParams):
        raise ValueError(f"params must be a CrazyflieParams, got {type(params).__name__}")
    gains = attitude_gains(attitude, params)
    if mapping not in _MAPPINGS:
        raise ValueError(f"mapping must be one of {_MAPPINGS}, got {mapping!r}")
    n_inner = _substeps(params)
    h = params.dt_inner

    def plant(x, u, w=None):
        x, u = jnp.asarray(x), jnp.asarray(u)
        w = jnp.zeros(2, x.dtype) if w is None else jnp.asarray(w)
        F, phi_ref = thrust_and_roll(u, params, mapping)

        def inner(_, x):
            s, i = x[:6], x[6]
            e = phi_ref - s[2]
            tau = jnp.clip(gains.kp * e + gains.ki * i - gains.kd * s[5], -params.torque_max, params.torque_max)
            i_next = jnp.clip(i + h * e, -params.i_limit, params.i_limit)
            return jnp.concatenate([rk4_step(s, F, tau, w, h, params), i_next[None]])

        return jax.lax.fori_loop(0, n_inner, inner, x)

    return plant


def output(x):
    """The controllers' state ``(y, v_y, z, v_z)`` of a plant state ``x`` (``(..., 7)``)."""
    x = jnp.asarray(x)
    return jnp.stack([x[..., 0], x[..., 3], x[..., 1], x[..., 4]], axis=-1)


def hover_state(y=0.0, z=0.0):
    """The plant state at rest at ``(y, z)``: level, zero rates, empty integrator (7,)."""
    y, z = jnp.asarray(y, dtype=float), jnp.asarray(z, dtype=float)
    zero = jnp.zeros_like(y)
    return jnp.stack([y, z, zero, zero, zero, zero, zero])


def gusts(key, M: int, rms=0.3, tau=0.5, bound=1.0, dt: float = 0.01):
    """Wind gusts as accelerations ``w (M, 2)`` on ``(v_y', v_z')``: a Gauss-Markov process.

    Per axis, independently, a discrete first-order Gauss-Markov (Dryden-like, exponential
    autocorrelation ``E[g_k g_k+j] = rms^2 exp(-j dt / tau)``) process, started in its
    stationary law::

        g_0 ~ N(0, rms^2),   g_k+1 = a g_k + rms sqrt(1 - a^2) xi_k,   a = exp(-dt / tau),

    ``xi_k ~ N(0, 1)``, then clipped, ``w_k = clip(g_k, +-bound)`` (the clip acts on the
    output only, so the process keeps its law; a bound of 3.3 rms clips 0.1 % of the samples).

    Defaults: ``rms = 0.3`` m/s^2 (a 9 mN gust force on 30 g, 3 % of the weight),
    ``tau = 0.5`` s, ``bound = 1.0`` m/s^2 (10 % of ``g``, a fifth of the axes' 5 m/s^2). ``rms``, ``tau`` and
    ``bound`` may be traced (drawn inside ``jit``/``vmap``); ``M`` and ``dt`` are static.
    A scalar applies to both axes, a pair ``(lateral, vertical)`` to each.
    """
    if int(M) != M or M < 1:
        raise ValueError(f"M must be a positive integer, got {M!r}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    for name, value in dict(rms=rms, tau=tau, bound=bound).items():
        if not isinstance(value, jax.core.Tracer) and not np.all(np.asarray(value) > 0):
            raise ValueError(f"{name} must be > 0, got {value!r}")
    rms, tau, bound = (jnp.broadcast_to(jnp.asarray(v, dtype=float), (2,)) for v in (rms, tau, bound))
    a = jnp.exp(-dt / tau)
    xi = jax.random.normal(key, (int(M), 2))
    g0 = rms * xi[0]

    def ar1(g, xi_k):
        g_next = a * g + rms * jnp.sqrt(1.0 - a**2) * xi_k
        return g_next, g_next

    _, rest = jax.lax.scan(ar1, g0, xi[1:])
    g = jnp.concatenate([g0[None], rest])
    return jnp.clip(g, -bound, bound)


def double_integrator(dt: float = 0.01):
    """One axis ``p'' = a`` sampled with a zero-order hold: ``A = [[1, dt], [0, 1]]``,
    ``B = [[dt^2/2], [dt]]`` on the state ``(p, v)`` (NumPy)."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[dt**2 / 2.0], [dt]])


#: The axes' weights: ``Q = diag(1, 0.1)``, ``R = 0.01`` (position [m], speed [m/s], acceleration
#: [m/s^2]). As a continuous LQR of ``p'' = a``: ``K = (sqrt(q1/r), sqrt(q2/r + 2 sqrt(q1/r)))
#: = (10, 5.48)``, poles at ``w = (q1/r)^(1/4) = 3.2`` rad/s with damping ``0.87``: a 1.5 m step
#: asks 15 m/s^2 (IC's case, constraints active), and the outer loop stays 35 times slower than
#: the roll loop (~115 rad/s), so the cascade's double-integrator model holds.
AXIS_WEIGHTS = (np.diag([1.0, 0.1]), np.array([[0.01]]))


def axis_problems(N: int = 800, dt: float = 0.01, Q=None, R=None, lateral=(2.0, 5.0, 5.0), vertical=(1.25, 5.0, 5.0)):
    """The two axes' `TrackingProblem` (lateral, vertical) on `double_integrator`.

    ``lateral``/``vertical`` are ``(position, speed, acceleration)`` bounds (symmetric boxes):
    lateral ``|y| <= 2`` m, vertical ``|z| <= 1.25`` m, both ``|v| <= 5`` m/s and
    ``|a| <= 5`` m/s^2. ``Q``, ``R`` default to `AXIS_WEIGHTS`; ``N`` is the horizon.
    """
    A, B = double_integrator(dt)
    Q0, R0 = AXIS_WEIGHTS
    Q = Q0 if Q is None else np.asarray(Q, dtype=float)
    R = R0 if R is None else np.atleast_2d(np.asarray(R, dtype=float))
    problems = []
    for name, bounds in (("lateral", lateral), ("vertical", vertical)):
        bounds = np.asarray(bounds, dtype=float)
        if bounds.shape != (3,) or not np.all(bounds > 0):
            raise ValueError(f"{name} must be three positive bounds (position, speed, acceleration), got {bounds!r}")
        p, v, a = bounds
        X = Polytope.box([-p, -v], [p, v])
        U = Polytope.box([-a], [a])
        problems.append(TrackingProblem(A, B, X, U, Q, R, horizon=N))
    return tuple(problems)
