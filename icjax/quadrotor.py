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

The designs of the vehicle (`designs`, `vehicle_problems`, `mpc`) come in two design models
per axis (``model=``), both at 0.01 s with the workspace ``|y| <= 2``, ``|z| <= 1.25`` m,
``|v| <= 5`` m/s and acceleration boxes that the roll clip can realise on both axes at once
(`ACCELERATION`, `realizable_lateral`):

* ``"rate"`` (the default, what the vehicle flies): `rate_integrator`, the double integrator
  with its acceleration command as a third state ``(p, v, a)``, driven by the command's change
  per step ``d``, ``|d| <= RATE_LIMIT`` (0.3 m/s^2 per step); the vehicle's side of the
  interface integrates ``d`` (`rate_plant`, `rate_output`, `rate_state`, `rate_reference`,
  `rate_family`). Cost `RATE_COST`, weights `RATE_DESIGN_WEIGHTS`, disturbances
  `RATE_HALF_WIDTHS`.
* ``"double_integrator"`` (the plain model, `double_integrator`): the command is the
  acceleration itself, cost `VEHICLE_COST`, weights `DESIGN_WEIGHTS`, disturbances
  `DISTURBANCE_HALF_WIDTHS`; with `cascade_plant` and `output` directly.

Why the rate model: a safety filter on the plain double integrator may switch the command from
one end of its box to the other in one step where it brakes near a wall; the roll loop needs at
least ~56 ms for that swing (torque limit), and the model's one-step error then reaches
~0.07 m/s, beyond the 0.039 m/s per step that the whole acceleration box can reject: no robust
set of that model covers its own filter's loops (``results/crazyflie``: 34 of 10^5 runs left X).
With the command's rate bounded in the model, every input the filter can choose is one the
roll loop follows (measured one-step error at most 0.004 m/s, inside ``W``).

Robust designs take the disturbance sets `disturbance_sets`: the measured one-step mismatch of
the cascade against the model (`mismatch_box`) plus the gusts' bound (`gust_half_widths`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._cache import LRU
from ._polytope import Polytope
from ._problem import TrackingProblem
from ._validate import check_fields, check_number

if TYPE_CHECKING:
    from ._controllers import JaxController
    from ._decoupled import DecoupledController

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
    "rate_integrator",
    "rate_plant",
    "rate_output",
    "rate_state",
    "rate_reference",
    "rate_family",
    "MODELS",
    "DesignModel",
    "design_model",
    "rate_model",
    "double_integrator_model",
    "RATE_MODEL",
    "DOUBLE_INTEGRATOR_MODEL",
    "axis_problems",
    "AXIS_WEIGHTS",
    "VEHICLE_COST",
    "ACCELERATION",
    "DESIGN_WEIGHTS",
    "DISTURBANCE_HALF_WIDTHS",
    "RATE_LIMIT",
    "RATE_COST",
    "RATE_DESIGN_WEIGHTS",
    "RATE_HALF_WIDTHS",
    "realizable_lateral",
    "gust_half_widths",
    "disturbance_sets",
    "vehicle_problems",
    "AxisDesigns",
    "designs",
    "mpc",
    "axis_model",
    "gust_input",
    "loop_of",
    "mismatch",
    "mismatch_box",
    "logged_mismatch",
    "fit_W",
    "W_margin",
    "vehicle_statistics",
    "MismatchFit",
]

#: Order of the plant state ``x``.
STATE_NAMES = ("y", "z", "phi", "v_y", "v_z", "omega", "i_phi")


class _Params(NamedTuple):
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


#: What each parameter must be: (low, high, open_low, open_high) of `check_number` (SI units)
_PARAM_BOUNDS = {
    "mass": (0.0, None, True),
    "inertia": (0.0, None, True),
    "arm": (0.0, None, True),
    "thrust_max": (0.0, None, True),
    "torque_max": (0.0, None, True),
    "g": (0.0, None, True),
    "roll_max": (0.0, float(np.pi / 2), True, True),
    "i_limit": (0.0, None, False),
    "dt": (0.0, None, True),
    "dt_inner": (0.0, None, True),
}


def _inner_steps(params) -> int:
    """``dt / dt_inner``, refused unless a positive integer."""
    ok = params.dt > 0 and params.dt_inner > 0
    ratio = params.dt / params.dt_inner if ok else 0.0
    if not ok or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ValueError(f"CrazyflieParams: dt ({params.dt}) must be a positive integer multiple of dt_inner ({params.dt_inner})")
    return int(round(ratio))


class CrazyflieParams(_Params):
    """Published Crazyflie 2.x parameters and the cascade's timing (SI units).

    ``torque_max = 0.6 l``: the full thrust budget on a lever arm ``l``. ``roll_max`` bounds
    the roll reference (30 deg). ``i_limit`` clamps the roll PID's integral (anti-windup,
    20 deg s as the firmware's roll integration limit).

    Fields: ``mass``, ``inertia``, ``arm``, ``thrust_max``, ``torque_max``, ``g``,
    ``roll_max``, ``i_limit``, ``dt``, ``dt_inner``.

    Raises
    ------
    ValueError
        At construction (and `_replace`), naming the field: a parameter that is NaN or inf, a
        mass, inertia, arm, thrust or torque limit, ``g``, ``dt`` or ``dt_inner`` that is not
        ``> 0``, ``roll_max`` outside ``(0, pi/2)``, ``i_limit < 0``, or ``dt`` not an integer
        multiple of ``dt_inner``. Traced fields (``jit``, ``grad`` over a parameter) are not
        checked.
    TypeError
        A field that is not a number (a string, a bool).
    """

    __slots__ = ()

    def __new__(cls, *args, **kwargs):
        self = super().__new__(cls, *args, **kwargs)
        if check_fields(cls.__name__, self._asdict(), _PARAM_BOUNDS):
            _inner_steps(self)
        return self

    def _replace(self, **changes):
        return type(self)(**{**self._asdict(), **changes})


class _Gains(NamedTuple):
    kp: float
    ki: float
    kd: float


class AttitudeGains(_Gains):
    """Roll controller ``tau = kp e + ki i_phi - kd omega`` with ``e = phi_ref - phi`` [N m/rad].

    Raises
    ------
    ValueError
        At construction, naming the gain: ``kp`` not ``> 0``, ``ki`` or ``kd`` negative, or a
        gain NaN or inf (a negative gain drives the roll away: the vehicle flips). Traced
        gains are not checked.
    TypeError
        A gain that is not a number.
    """

    __slots__ = ()

    def __new__(cls, *args, **kwargs):
        self = super().__new__(cls, *args, **kwargs)
        check_fields(cls.__name__, self._asdict(), {"kp": (0.0, None, True), "ki": (0.0, None, False), "kd": (0.0, None, False)})
        return self

    def _replace(self, **changes):
        return type(self)(**{**self._asdict(), **changes})


#: The authors' roll PID (Kp 0.3, Ki 1e-4, Kd 3e-3 in SI units on the torque).
PUBLISHED_PID = AttitudeGains(kp=0.3, ki=1e-4, kd=0.003)


def pd_gains(params: CrazyflieParams = CrazyflieParams(), bandwidth: float = 100.0, damping: float = 0.8) -> AttitudeGains:
    """A PD on ``(phi, omega)`` placing the roll loop's poles at ``s^2 + 2 zeta w s + w^2``.

    With ``I_x omega' = tau = kp e - kd omega``: ``phi / phi_ref = kp / (I_x s^2 + kd s + kp)``,
    so ``kp = I_x w^2`` and ``kd = 2 zeta w I_x`` (``w = bandwidth`` [rad/s], ``zeta =
    damping``), ``ki = 0``. The default (100 rad/s, 0.8) trades the published PID's 12.7 %
    overshoot for 1.4 % and settles faster (2 % in 37 ms against 51 ms for small steps).
    """
    bandwidth = check_number(bandwidth, "bandwidth (rad/s)", 0.0, open_low=True)
    damping = check_number(damping, "damping", 0.0, open_low=True)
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

    Raises
    ------
    TypeError
        ``params`` not a `CrazyflieParams` (whose construction checks every parameter: a
        mass, thrust limit or ``dt_inner`` that is not ``> 0`` never reaches the plant).
    ValueError
        ``attitude`` or ``mapping`` not one of the choices (`AttitudeGains` checks its gains:
        none negative).
    """
    if not isinstance(params, CrazyflieParams):
        raise TypeError(f"params must be a CrazyflieParams, got {type(params).__name__}")
    gains = attitude_gains(attitude, params)
    if mapping not in _MAPPINGS:
        raise ValueError(f"mapping must be one of {_MAPPINGS}, got {mapping!r}")
    n_inner = _inner_steps(params)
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


def rate_integrator(dt: float = 0.01):
    """One axis with its acceleration command as a state: ``x = (p_k, v_k, a_{k-1})``, input
    the command's change ``d_k`` (the command over step ``k`` is ``a_k = a_{k-1} + d_k``, held)::

        p+ = p + dt v + dt^2/2 (a + d),   v+ = v + dt (a + d),   a+ = a + d,

    ``A = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]``, ``B = [dt^2/2, dt, 1]'`` (NumPy). A box on
    ``d`` is a rate limit on the command; a box on the third state bounds the command itself.
    The double integrator's ``x+ = A2 x + B2 a_k`` is its first two rows."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    A = np.array([[1.0, dt, dt**2 / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    return A, np.array([[dt**2 / 2.0], [dt], [1.0]])


def rate_plant(plant=None):
    """The vehicle with the command integrator of the rate model: ``plant(x (9,), d (2,), w) ->
    x_next (9,)`` on ``x = (vehicle state (7,), a_y, a_z)`` (the commands of the last step):
    ``a = x[7:9] + d`` is sent to ``plant`` (default `cascade_plant`) and kept. Pure JAX."""
    plant = cascade_plant() if plant is None else plant

    def commanded(x, d, w=None):
        x, d = jnp.asarray(x), jnp.asarray(d)
        a = x[7:9] + d
        return jnp.concatenate([plant(x[:7], a, w), a])

    return commanded


def rate_output(x):
    """The rate model's controller state ``(y, v_y, a_y, z, v_z, a_z)`` of a `rate_plant` state
    ``x`` (``(..., 9)``): the vehicle's positions and speeds and the commands of the last step."""
    x = jnp.asarray(x)
    return jnp.stack([x[..., 0], x[..., 3], x[..., 7], x[..., 1], x[..., 4], x[..., 8]], axis=-1)


def rate_state(x, a=None):
    """A vehicle state ``x`` (``(..., 7)``) with last commands ``a`` (``(..., 2)``, default 0:
    hovering) appended: a `rate_plant` state ``(..., 9)``."""
    x = jnp.asarray(x)
    a = jnp.zeros(x.shape[:-1] + (2,), x.dtype) if a is None else jnp.broadcast_to(jnp.asarray(a, x.dtype), x.shape[:-1] + (2,))
    return jnp.concatenate([x, a], axis=-1)


def rate_reference(r, dt: float = 0.01, command: str = "acceleration"):
    """A reference ``(..., M+1, 4)`` in ``(y, v_y, z, v_z)`` as the rate model's ``(y, v_y, a_y, z,
    v_z, a_z)``.

    ``command="acceleration"`` (the default): the commands' reference is the reference's own
    acceleration, as the model's state holds it (the command of the step before):
    ``a_k = (v_k - v_{k-1}) / dt``, ``a_0 = a_1``. A reference sampled from a smooth trajectory
    is then a trajectory of `rate_integrator` with ``d_k = a_{k+1} - a_k``: exactly in ``v`` and
    ``a``, and in ``p`` to the trapezoid rule's ``dt^3 |jerk| / 12`` (``p_{k+1} - p_k = dt (v_k +
    v_{k+1}) / 2``); cost (1) weighs the command's deviation from that feedforward.
    ``command="zero"``: the commands' reference 0 (cost (1) then weighs the command itself).
    That reference is not a trajectory of the model wherever it accelerates: its error in ``a`` is the reference's acceleration (up to
    2 m/s^2 in the study's family), which leaves the high gain's set, so IC interpolates towards
    its slow low gain and its tracking LP is infeasible in about a tenth of the steps (measured on
    16 of the vehicle study's runs on the linear model, nominal designs: mean J 498 against the
    LQR's 0.47; with the default reference IC, eIC and the LQR all 1.6e-4, IC at ``c = 0`` on
    every step)."""
    r = jnp.asarray(r)
    if r.shape[-1] != 4 or r.ndim < 2:
        raise ValueError(f"r must have shape (..., M+1, 4) with columns (y, v_y, z, v_z), got shape {r.shape}")
    if command not in ("acceleration", "zero"):
        raise ValueError(f"command must be 'acceleration' or 'zero', got {command!r}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    v = r[..., [1, 3]]
    if command == "zero" or v.shape[-2] < 2:  # a single sample has no acceleration to read
        a = jnp.zeros_like(v)
    else:
        a = jnp.diff(v, axis=-2) / dt
        a = jnp.concatenate([a[..., :1, :], a], axis=-2)
    return jnp.concatenate([r[..., :2], a[..., :1], r[..., 2:], a[..., 1:]], axis=-1)


def rate_family(family, command: str = "acceleration"):
    """A `icjax.monte_carlo` family of the double integrators' coordinates (e.g.
    `icjax.references.waypoint_family` with ``x0="plant"``) for the rate model: ``x0`` through
    `rate_state` (at rest: no command yet), the reference through `rate_reference` (its
    ``command``), gusts as they are."""

    def drawn(key):
        out = family(key)
        x0, r = out[0], out[1]
        x0 = rate_state(x0) if jnp.shape(x0)[-1] == 7 else rate_reference(x0[None], command="zero")[0]
        return (x0, rate_reference(r, command=command), *out[2:])

    return drawn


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


# ---------------------------------------------------------------------------------------------
# The vehicle's designs: the outer loop of the cascade, one controller per axis
# ---------------------------------------------------------------------------------------------
AXES = ("lateral", "vertical")

#: The cost (1) of each axis, on ``(p, v)`` and the commanded acceleration: ``Q = diag(1, 0.05)``,
#: ``R = 2e-3`` (the high gain's weights too: a continuous LQR of ``p'' = a`` with poles at
#: ``(q1/r)^(1/4) = 4.7`` rad/s, damping 0.71, 24 times slower than the roll loop).
VEHICLE_COST = (np.diag([1.0, 0.05]), np.array([[2e-3]]))

#: The commanded accelerations ``(lower, upper)`` [m/s^2] of the designs. Vertical ``[-3, 5]``;
#: lateral ``+-3.9``, just under ``realizable_lateral(-3) = tan(30 deg) (g - 3) = 3.93``: every
#: command of the product box maps to a roll reference inside the roll clip (and a thrust inside
#: ``[0, 0.6]`` N: at most ``m sqrt(3.9^2 + (g + 5)^2) = 0.46`` N), so the cascade realises it
#: in steady state. The axes' nominal ``+-5`` on both would ask up to 46 deg of roll at
#: ``(a_y, a_z) = (5, -5)``, where the clip realises ``a_y = 2.78``: a mismatch of 2.2 m/s^2,
#: half the input, that no robust set of these axes covers.
ACCELERATION = {"lateral": (-3.9, 3.9), "vertical": (-3.0, 5.0)}

#: Per axis, the weights ``(Q, R)`` of the designs' laws: ``high`` (IC's ``Omega_o``, eIC's inner
#: law, the saturated LQR's law) = `VEHICLE_COST`; ``low`` (``Omega_v``, the domain and the safe
#: set): continuous poles at ``w = (q1/r)^(1/4)``, damping ``sqrt(q2/r + 2 w^2) / (2 w) = 0.71``,
#: ``w = 1.29`` rad/s lateral, ``1.50`` vertical (the slowest gains whose robust sets exist under
#: `DISTURBANCE_HALF_WIDTHS`: a slower gain has a larger nominal set but lets the disturbance
#: accumulate further); ``mid`` (eIC's ``Omega_s``): see `designs`.
DESIGN_WEIGHTS = {
    "lateral": {
        "high": VEHICLE_COST,
        "mid": (np.diag([1.0, 0.05]), np.array([[4e-3]])),
        "low": (np.diag([2.8, 0.03]), np.array([[1.0]])),
    },
    "vertical": {
        "high": VEHICLE_COST,
        "mid": (np.diag([1.0, 0.05]), np.array([[4e-3]])),
        "low": (np.diag([5.0, 0.04]), np.array([[1.0]])),
    },
}

#: Half-widths ``(p [m], v [m/s])`` of the per-axis boxes ``W`` of the robust designs: the
#: one-step mismatch of the cascade against the double integrator measured by `mismatch_box`
#: (``experiments/crazyflie.py``: its largest value over the sizing runs times a margin of 1.5),
#: plus the gusts' bound (`gust_half_widths` of 1 m/s^2: ``(5e-5, 0.01)``).
DISTURBANCE_HALF_WIDTHS = {"lateral": (1.5e-4, 0.024), "vertical": (1.0e-4, 0.015)}


#: The rate model's bound on the command's change per step, ``|d| <= 0.3`` m/s^2 (30 m/s^3):
#: the lateral box's full swing of 7.8 m/s^2 then takes at least 26 steps (0.26 s), against the
#: roll loop's 56 ms at its torque limit, so the roll follows every command the designs can give.
#: The one-step mismatch grows with the rate the designs use (IC's LP takes the bound where it
#: interpolates): measured on 128 vehicle runs (with the commands' reference 0, where IC
#: interpolated far more than it does now: `rate_reference`), IC's largest lateral error was 0.0076, 0.0058 and
#: 0.0036 m/s at 1, 0.5 and 0.3 m/s^2 per step, of which only the last fits a W whose robust
#: Omega_v still reaches the walls (the saturated LQR's: 0.0012 at any of them).
RATE_LIMIT = 0.3

#: The rate model's cost (1) per axis on ``(p, v, a)`` and ``d``: ``Q = diag(1, 0.05, 2e-3)``,
#: ``R = 1e-3``: the first three terms are the double integrator's `VEHICLE_COST` with its
#: ``R = 2e-3`` on the command's deviation from the reference's acceleration (`rate_reference`;
#: one step later), the last weighs the rate.
RATE_COST = (np.diag([1.0, 0.05, 2e-3]), np.array([[1e-3]]))

#: The rate model's weights per axis: ``high`` = `RATE_COST`; ``low`` (``Omega_v``: the domain
#: and the safe set) ``(diag(1, 0.03, 0.1), 100)``, chosen on the linear model for the largest
#: robust sets under `RATE_HALF_WIDTHS` that reach the walls (at rest, ``Omega_v`` holds
#: ``|y| <= 1.99`` and ``|z| <= 1.22`` m) and the lowest J of the safe saturated LQR on 512
#: vehicle runs, with the commands' reference 0 (``experiments/crazyflie.py`` reports the sets);
#: ``mid`` (eIC's ``Omega_s``).
RATE_DESIGN_WEIGHTS = {
    axis: {
        "high": RATE_COST,
        "mid": (np.diag([1.0, 0.05, 2e-3]), np.array([[1e-2]])),
        "low": (np.diag([1.0, 0.03, 0.1]), np.array([[100.0]])),
    }
    for axis in ("lateral", "vertical")
}

#: Half-widths ``(p [m], v [m/s])`` of the rate model's boxes ``W`` per axis (zero on the
#: command, which the controller knows exactly): the one-step mismatch of the cascade against
#: `rate_integrator` (`mismatch_box`, ``experiments/crazyflie.py``: its largest value over the
#: sizing runs times 1.5) plus the gusts' bound (`gust_half_widths` of 1 m/s^2: ``(5e-5, 0.01)``).
RATE_HALF_WIDTHS = {"lateral": (1.2e-4, 0.017), "vertical": (1.0e-4, 0.015)}


def _identity_family(family, command: str = "acceleration"):
    return family


def _identity_reference(r, dt: float = 0.01, command: str = "acceleration"):
    return jnp.asarray(r)


def _identity_loop(plant):
    return plant, output


def _identity_state(x):
    return jnp.asarray(x)


def _rate_loop(plant):
    return rate_plant(plant), rate_output


def _rate_constraints(position: float, speed: float, acceleration: tuple, rate: float) -> tuple:
    """``X`` on ``(p, v, a)`` with the command's box on ``a``; ``U`` the change ``|d| <= rate``."""
    lo, hi = acceleration
    return Polytope.box([-position, -speed, lo], [position, speed, hi]), Polytope.box([-float(rate)], [float(rate)])


def _double_integrator_constraints(position: float, speed: float, acceleration: tuple, rate: float) -> tuple:
    """``X`` on ``(p, v)``; ``U`` the command's box (no rate bound: ``rate`` is not used)."""
    lo, hi = acceleration
    return Polytope.box([-position, -speed], [position, speed]), Polytope.box([lo], [hi])


@dataclasses.dataclass(frozen=True, eq=False)
class DesignModel:
    """A design model of the vehicle's axes: what the designs are computed on, and how their loop
    is closed around the vehicle. One value per model (`RATE_MODEL`, `DOUBLE_INTEGRATOR_MODEL`);
    every function of this module that takes ``model=`` takes such a value, or its ``name``
    (``"rate"``, ``"double_integrator"``) as an alias.

    Attributes
    ----------
    name
        What the model is called (the alias).
    A, B
        One axis ``x+ = A x + B u`` at ``dt``; its first two states are ``(p, v)``.
    gust
        ``(n_axis, 1)``: how a gust acceleration held over a step enters the axis (``G``).
    cost
        ``(Q, R)`` of cost (1) per axis.
    weights
        ``{axis: {"high": (Q, R), "mid": ..., "low": ...}}``: the designs' weights.
    half_widths
        ``{axis: (p, v)}``: the half-widths of the boxes ``W`` of the robust designs.
    solver
        How IC and eIC solve their LP by default (`icjax.design_ic`).
    constraints
        ``constraints(position, speed, (lo, hi), rate) -> (X, U)`` of one axis.
    loop
        ``loop(plant) -> (plant, output)``: the closed loop's plant and output around the
        vehicle ``plant(x (7,), a (2,), w)`` (e.g. `cascade_plant`).
    state
        A vehicle state ``(..., 7)`` as the loop's plant state (at rest: no command yet).
    reference
        ``reference(r, dt, command)``: a reference ``(..., M+1, 4)`` in ``(y, v_y, z, v_z)`` in the
        controllers' coordinates.
    family
        ``family(f, command)``: a `icjax.monte_carlo` family in ``(y, v_y, z, v_z)`` (``x0`` the
        vehicle's state) in the controllers' coordinates.
    dt
        The step [s].
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    gust: np.ndarray
    cost: tuple
    weights: dict
    half_widths: dict
    solver: str
    constraints: object
    loop: object
    state: object
    reference: object
    family: object
    dt: float = 0.01

    @property
    def n(self) -> int:
        """States per axis."""
        return int(np.shape(self.A)[0])

    def pv_index(self) -> list:
        """Where ``(y, v_y, z, v_z)`` sit in the two axes' state ``(lateral, vertical)``."""
        return [0, 1, self.n, self.n + 1]

    def __repr__(self) -> str:
        return f"DesignModel({self.name!r}, n={self.n}, dt={self.dt})"


def rate_model(dt: float = 0.01) -> DesignModel:
    """The rate model (the default, what the vehicle flies): `rate_integrator` on ``(p, v, a)``,
    the command's change per step the input; `RATE_COST`, `RATE_DESIGN_WEIGHTS`,
    `RATE_HALF_WIDTHS`; closed around the vehicle by `rate_plant`, `rate_output`, `rate_state`,
    `rate_reference`, `rate_family`; IC and eIC by the active set (the closed form's facet scan of
    its 3-D sets reads 6,500-6,700 facets a step, and its tables are 2.6-2.7 MB per axis:
    ``experiments/rate_closed_form.py``)."""
    A, B = rate_integrator(dt)
    return DesignModel(
        name="rate",
        A=A,
        B=B,
        gust=np.array([[dt**2 / 2.0], [dt], [0.0]]),
        cost=RATE_COST,
        weights=RATE_DESIGN_WEIGHTS,
        half_widths=RATE_HALF_WIDTHS,
        solver="active_set",
        constraints=_rate_constraints,
        loop=_rate_loop,
        state=rate_state,
        reference=rate_reference,
        family=rate_family,
        dt=dt,
    )


def double_integrator_model(dt: float = 0.01) -> DesignModel:
    """The plain model: `double_integrator` on ``(p, v)``, the acceleration command the input;
    `VEHICLE_COST`, `DESIGN_WEIGHTS`, `DISTURBANCE_HALF_WIDTHS`; `cascade_plant` and `output`
    directly; IC and eIC by ``solver="auto"`` (the closed form)."""
    A, B = double_integrator(dt)
    return DesignModel(
        name="double_integrator",
        A=A,
        B=B,
        gust=np.array([[dt**2 / 2.0], [dt]]),
        cost=VEHICLE_COST,
        weights=DESIGN_WEIGHTS,
        half_widths=DISTURBANCE_HALF_WIDTHS,
        solver="auto",
        constraints=_double_integrator_constraints,
        loop=_identity_loop,
        state=_identity_state,
        reference=_identity_reference,
        family=_identity_family,
        dt=dt,
    )


#: The two design models of the vehicle (see the module's docstring)
RATE_MODEL = rate_model()
DOUBLE_INTEGRATOR_MODEL = double_integrator_model()
_MODEL_FACTORIES = {"rate": rate_model, "double_integrator": double_integrator_model}

#: The names of the design models (aliases of `RATE_MODEL` and `DOUBLE_INTEGRATOR_MODEL`).
MODELS = tuple(_MODEL_FACTORIES)


def design_model(model="rate", dt=None) -> DesignModel:
    """The `DesignModel` of ``model``: a `DesignModel` itself, or a name of `MODELS` (at
    ``dt``, default 0.01 s). A value's own ``dt`` is kept (a different ``dt`` is an error)."""
    if isinstance(model, DesignModel):
        if dt is not None and float(dt) != model.dt:
            raise ValueError(f"dt: the design model {model!r} is at dt = {model.dt}, got dt={dt!r}")
        return model
    if not isinstance(model, str) or model not in _MODEL_FACTORIES:
        raise ValueError(f"model must be one of {MODELS} or a DesignModel, got {model!r}")
    if dt is None or float(dt) == 0.01:
        return RATE_MODEL if model == "rate" else DOUBLE_INTEGRATOR_MODEL
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    return _MODEL_FACTORIES[model](float(dt))


def axis_model(model="rate", dt=None) -> tuple:
    """``(A, B)`` of one axis of ``model`` (a `DesignModel` or its name)."""
    m = design_model(model, dt)
    return m.A, m.B


def gust_input(model="rate", dt=None) -> np.ndarray:
    """How a gust acceleration enters one axis of ``model`` over a step: the column
    ``(dt^2/2, dt)`` (``"double_integrator"``, its ``B``) or ``(dt^2/2, dt, 0)`` (``"rate"``)."""
    return design_model(model, dt).gust


def realizable_lateral(vertical_min: float, params: CrazyflieParams = CrazyflieParams()) -> float:
    """The largest lateral acceleration the roll clip realises for every vertical command
    ``a_z >= vertical_min``: ``tan(roll_max) (g + vertical_min)`` [m/s^2] (`thrust_and_roll`:
    ``tan(phi_ref) = -a_y / (g + a_z)``)."""
    if not params.g + vertical_min > 0:
        raise ValueError(f"vertical_min must be above -g = {-params.g}, got {vertical_min!r}")
    return float(np.tan(params.roll_max) * (params.g + vertical_min))


def gust_half_widths(bound=1.0, dt: float = 0.01) -> np.ndarray:
    """What a gust of at most ``bound`` [m/s^2] (the clip of `gusts`) adds to one outer step of an
    axis ``(p, v)``: ``(dt^2/2, dt) * bound``. Exact: the gust enters ``v'`` additively, held over
    the step, and nothing else of the body depends on ``(p, v)``, so its effect on the step is
    ``B w`` whatever the roll does."""
    return np.array([dt**2 / 2.0, dt]) * float(bound)


def disturbance_sets(half_widths=None, model="rate") -> dict:
    """``{"lateral": W, "vertical": W}``: the boxes ``|w_i| <= h_i`` of ``half_widths``
    ``{axis: (p, v)}`` (default: the model's, `RATE_HALF_WIDTHS` or `DISTURBANCE_HALF_WIDTHS`),
    on the axis's ``(p, v)`` and flat (zero) on its other states (the rate model's command,
    which the controller knows exactly)."""
    model = design_model(model)
    half_widths = model.half_widths if half_widths is None else half_widths
    out = {}
    for axis in AXES:
        h = np.asarray(half_widths[axis], dtype=float)
        if h.shape != (2,) or not np.all(h >= 0):
            raise ValueError(f"half_widths[{axis!r}] must be two half-widths >= 0 (p, v), got {half_widths[axis]!r}")
        h = np.concatenate([h, np.zeros(model.n - 2)])
        out[axis] = Polytope.box(-h, h)
    return out


def vehicle_problems(
    N: int = 800, W=None, acceleration=None, dt=None, tail: str = "hold", model="rate", rate: float = RATE_LIMIT
) -> tuple:
    """The two axes' `TrackingProblem` (lateral, vertical) of the designs, horizon ``N``:
    ``|y| <= 2``, ``|z| <= 1.25`` m, ``|v| <= 5`` m/s and the commands in `ACCELERATION`.

    ``model`` (a `DesignModel` or its name, at ``dt``): ``"rate"``, `rate_integrator` on
    ``(p, v, a)``, the command's box a box on ``a``, the input its change ``|d| <= rate``
    (`RATE_LIMIT`), cost `RATE_COST`; ``"double_integrator"``, `double_integrator` on ``(p, v)``,
    the input the command in its box, cost `VEHICLE_COST`.
    ``W``: None (nominal), ``"fitted"`` (the model's `disturbance_sets`) or ``{axis: Polytope}``.
    ``tail="hold"``: the laws read the reference as held at its last sample (the vehicle hovers
    where the run ends); the paper's ``"zero"`` would pull it towards the origin over the last
    second of every run (`icjax.TrackingProblem`)."""
    model = design_model(model, dt)
    acceleration = ACCELERATION if acceleration is None else acceleration
    if isinstance(W, str):
        if W != "fitted":
            raise ValueError(f"W must be None, 'fitted' or {{axis: Polytope}}, got {W!r}")
        W = disturbance_sets(model=model)
    if not rate > 0:
        raise ValueError(f"rate must be > 0 (m/s^2 per step), got {rate!r}")
    out = []
    for axis, p in zip(AXES, (2.0, 1.25)):
        lo, hi = (float(a) for a in acceleration[axis])
        if not lo < 0 < hi:
            raise ValueError(f"acceleration[{axis!r}] must be (lower < 0 < upper), got {acceleration[axis]!r}")
        X, U = model.constraints(p, 5.0, (lo, hi), rate)
        out.append(TrackingProblem(model.A, model.B, X, U, *model.cost, horizon=N, W=None if W is None else W[axis], tail=tail))
    return tuple(out)


class AxisDesigns(NamedTuple):
    """One kind's design of the vehicle: the per-axis controllers and their `icjax.decoupled`
    combination (state ``(y, v_y, a_y, z, v_z, a_z)``, input the commands' changes, for the rate
    model; ``(y, v_y, z, v_z)`` and the commands for the double integrator), what
    `icjax.export_c` takes."""

    lateral: JaxController
    vertical: JaxController
    controller: DecoupledController


_KINDS = ("ic", "eic", "lqr")
#: (kind, safe, solver, problem, weights) -> a design; other horizons are re-assembled from its structure
_DISCOVERED = LRU(64)


def _key(*arrays) -> bytes:
    return b"|".join(np.ascontiguousarray(np.asarray(a, dtype=float)).tobytes() for a in arrays)


def _axis_design(kind: str, problem: TrackingProblem, weights: dict, safe: bool, solver: str = "auto"):
    """``kind``'s design of one axis; the structure (sets, cells, filter) is discovered once per
    problem, weights and safety and re-assembled for other horizons (the horizon only enters the
    feedforward, so the result equals a fresh design at that horizon)."""
    from . import _design

    names = {"ic": ("high", "low"), "eic": ("high", "mid", "low"), "lqr": ("high", "low")}[kind]
    W = problem.W
    key = (
        kind,
        bool(safe),
        solver if kind != "lqr" else "",
        _key(
            problem.A,
            problem.B,
            problem.X.F,
            problem.X.g,
            problem.U.F,
            problem.U.g,
            problem.Q,
            problem.R,
            *(() if W is None else (W.F, W.g)),
        ),
        _key(*(a for n in names for a in weights[n])),
    )

    def design():
        w = {n: weights[n] for n in names}
        if kind == "ic":
            return _design.design_ic(problem, high=w["high"], low=w["low"], safe=safe, solver=solver)
        if kind == "eic":
            return _design.design_eic(problem, high=w["high"], mid=w["mid"], low=w["low"], safe=safe, solver=solver)
        return _design.design_lqr(problem, law=w["high"], low=w["low"], safe=safe)

    ctrl = _DISCOVERED.get(key, design)
    if ctrl.horizon == problem.horizon and ctrl.tail == problem.tail:
        return ctrl
    # the horizon and the tail are static fields of the laws and enter nothing else (sets, cells, filter)
    return dataclasses.replace(
        ctrl, laws=tuple(dataclasses.replace(law, horizon=int(problem.horizon), tail=problem.tail) for law in ctrl.laws)
    )


def designs(
    N: int = 800,
    kinds=_KINDS,
    safe: bool = True,
    robust: bool = True,
    W=None,
    weights=None,
    tail: str = "hold",
    model="rate",
    solver=None,
) -> dict:
    """The vehicle's controllers of ``experiments/crazyflie.py``: per kind, both axes and their
    decoupled combination.

    Parameters
    ----------
    N : int
        The preview (feedforward window) ``N`` of every law (800: 8 s at 100 Hz).
    kinds : sequence of {"ic", "eic", "lqr"}
        IC (``high``, ``low``), eIC (``high``, ``mid``, ``low``), the saturated LQR (law
        ``high``, safe set of ``low``).
    safe : bool
        The safety filter onto ``S(x)`` (robust: ``S_W(x)``) of each axis's ``Omega_v``.
    robust : bool
        Design on ``problem.with_disturbance(W)``: robust invariant sets and filter.
    W : dict, optional
        ``{"lateral": Polytope, "vertical": Polytope}``; default the model's `disturbance_sets`
        (`RATE_HALF_WIDTHS` or `DISTURBANCE_HALF_WIDTHS`). Ignored unless ``robust``.
    weights : dict, optional
        ``{axis: {"high": (Q, R), "mid": ..., "low": ...}}``; default the model's
        (`RATE_DESIGN_WEIGHTS` or `DESIGN_WEIGHTS`).
    tail : {"hold", "zero"}
        The reference past its end (`vehicle_problems`).
    model : DesignModel or {"rate", "double_integrator"}
        The design model per axis (`vehicle_problems`). Close the loop with ``model.loop(plant)``
        (`loop_of`; for the rate model ``plant=rate_plant(), output=rate_output``) and draw its
        runs with ``model.family``, ``model.reference``, ``model.state``.
    solver : {"closed_form", "active_set", "facet_walk", "auto"}, optional
        How IC and eIC solve their LP (`icjax.design_ic`). Default: the model's ``solver``,
        ``"active_set"`` on the rate model, whose 3-D sets (300-430 facets) give the closed form
        6,500-7,300 facets of the Minkowski sum with up to 580 cells on one facet (ragged tables
        of 2.6-2.7 MB per axis for IC, exact against HiGHS: ``experiments/rate_closed_form.py``;
        every step scans every facet; ``"facet_walk"`` finds the same ``c`` without the scan:
        ``experiments/bench_walk.py``); ``"auto"`` (the closed form) on the double integrator.

    Returns
    -------
    dict
        ``{kind: AxisDesigns(lateral, vertical, controller)}``. The first call per kind, axis,
        safety and ``W`` designs (seconds to tens of seconds: the robust sets have a few hundred
        facets); other horizons reuse that structure.
    """
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    bad = [k for k in kinds if k not in _KINDS]
    if bad or not kinds:
        raise ValueError(f"kinds must be a non-empty sequence of {_KINDS}, got {kinds!r}")
    model = design_model(model)
    weights = model.weights if weights is None else weights
    solver = model.solver if solver is None else solver
    problems = vehicle_problems(
        N, W=(W if W is not None else disturbance_sets(model=model)) if robust else None, tail=tail, model=model
    )
    from ._decoupled import decoupled

    out = {}
    for kind in kinds:
        parts = [_axis_design(kind, p, weights[axis], safe, solver) for axis, p in zip(AXES, problems)]
        out[kind] = AxisDesigns(parts[0], parts[1], decoupled(parts))
    return out


def mpc(N: int = 800, tighten: bool = False, W=None, model="rate", **options):
    """The MPC of the vehicle's axes as one (`icjax.decoupled` of ``icjax.MPC`` per axis, which is
    the MPC of their block-diagonal problem), horizon ``N``, `icjax.MPC`'s defaults unless
    ``options`` say otherwise; ``tighten``: constraint-tightened under ``W`` (default the
    model's `disturbance_sets`); ``model`` as in `vehicle_problems`."""
    from ._decoupled import decoupled
    from .mpc import MPC

    problems = vehicle_problems(N, W=(W if W is not None else disturbance_sets(model=model)) if tighten else None, model=model)
    return decoupled([MPC(p, tighten=tighten, **options) for p in problems])


def _check_size(controller, model: DesignModel, name: str = "controller"):
    n = int(np.shape(controller.B)[0])
    if n != 2 * model.n:
        raise ValueError(
            f"{name}: a controller of the {model.name!r} design model has {2 * model.n} states (two axes), got {n}; "
            "pass the controller's own design model as model="
        )


def loop_of(model="rate", plant=None) -> tuple:
    """``(plant, output)`` that close a ``model`` design's loop around the vehicle (``plant``:
    default `cascade_plant`): ``model.loop(plant)``, for the rate model `rate_plant` and
    `rate_output`, for the double integrator the plant and `output`."""
    plant = cascade_plant() if plant is None else plant
    return design_model(model).loop(plant)


def mismatch(controller, family, runs: int, key=0, plant=None, block: int = 256, model="rate", output=None):
    """One-step errors of the design model along closed loops of ``controller`` around the
    cascade, gusts taken out: per step ``e_k = y_{k+1} - A y_k - B u_k - G w_k`` (controller
    coordinates, ``(runs, M, n)``, NumPy; ``G`` the gusts' columns, `gust_input`).

    ``family`` as for `icjax.monte_carlo` (run ``i`` is ``family(fold_in(key(key), i))``), in the
    controller's coordinates (`rate_family` for a rate-model design), with ``x0`` the plant's
    state and optionally gusts ``w (M, 2)``; ``plant`` is the vehicle (default `cascade_plant`;
    the model's loop is closed by `loop_of`). The gust's own part ``G w_k`` is exact
    (`gust_half_widths`), so what is left is the model's mismatch, whatever the gust did to the
    loop. Runs are simulated in blocks of ``block``. ``model``: the controller's `DesignModel`
    (or its name); a controller of another size is refused.

    A vehicle with its own state layout (not the library's 7 states): pass its closed loop's
    ``plant(x, u, w) -> x+`` on its own state (it takes the controller's input as it is, e.g.
    integrates the rate model's command change itself) with ``output(x)``, its state in the
    controller's coordinates; the family's ``x0`` is then in that plant's state and ``plant`` is
    used as given (no `loop_of`). The family's gusts ``w (M, 2)`` are taken out as the design
    model's gust columns (``G w_k``): the plant must apply them as the library's vehicle does,
    per-axis accelerations held over the step (or the family must draw none).
    """
    from ._online import simulate_batch
    from .disturbances import prediction_errors

    model = design_model(model)
    _check_size(controller, model)
    if output is None:
        plant, out_map = loop_of(model, plant)
    elif plant is None:
        raise ValueError("output is given without plant: pass the vehicle's plant(x, u, w) on its own state")
    else:
        out_map = output
    k = jax.random.key(key) if isinstance(key, int) else key
    draw = jax.jit(jax.vmap(lambda i: family(jax.random.fold_in(k, i))))
    A, B = np.asarray(controller.A), np.asarray(controller.B)
    G = np.kron(np.eye(2), model.gust)
    out = []
    for start in range(0, int(runs), int(block)):
        idx = jnp.arange(start, min(int(runs), start + int(block)), dtype=jnp.int32)
        drawn = draw(idx)
        x0, r = drawn[0], drawn[1]
        w = drawn[2] if len(drawn) == 3 else None
        tr = simulate_batch(controller, x0, r, w=w, plant=plant, output=out_map)
        e = prediction_errors(np.asarray(tr.x), np.asarray(tr.u), A, B)
        if w is not None:
            e = e - np.asarray(w) @ G.T
        out.append(e)
    return np.concatenate(out)


class MismatchFit(NamedTuple):
    """What `mismatch_box` (``errors=True``) or `fit_W` measured and fitted."""

    #: ``{"lateral": Polytope, "vertical": Polytope}``: the fitted boxes (`disturbance_sets`).
    W: dict
    #: ``{axis: (p, v)}``: the fitted half-widths of ``W`` (margin and gust term included).
    half_widths: dict
    #: ``{name: (n,)}``: the largest measured ``|e|`` per controller, before the margin.
    peaks: dict
    #: ``{name: (runs, M, n)}``: the one-step errors they were fitted from (`mismatch`).
    errors: dict


def mismatch_box(
    controllers,
    family,
    runs: int,
    key=0,
    margin: float = 1.5,
    gust_bound=1.0,
    plant=None,
    model="rate",
    errors: bool = False,
    output=None,
):
    """Per axis, the box ``W`` that covers the cascade's one-step mismatch with a margin, plus gusts.

    `mismatch` along ``runs`` closed loops of every controller in ``controllers`` (the same
    runs for each, all of the design model ``model``); per axis ``(p, v)``,
    `icjax.disturbances.fit_box` with ``margin`` over all of them and ``extra =
    gust_half_widths(gust_bound)`` (0 or None: no gust term); the rate model's box is flat on
    the command (`disturbance_sets`). ``plant`` and ``output``: as for `mismatch` (a vehicle
    with its own state layout).

    Returns
    -------
    (W, errors_max)
        ``{"lateral": Polytope, "vertical": Polytope}`` and the largest measured ``|e|`` per
        controller (``{name: (n,)}`` for a dict of controllers, else by position), before the margin.
    MismatchFit
        With ``errors=True``: ``W``, its fitted half-widths, the peaks and the errors themselves
        (``(runs, M, n)`` per controller, NumPy).
    """

    named = controllers if isinstance(controllers, dict) else dict(enumerate(controllers))
    model = design_model(model)
    for name, c in named.items():
        _check_size(c, model, f"controllers[{name!r}]")
    measured = {}
    peaks = {}
    for name, c in named.items():
        e = mismatch(c, family, runs, key, plant, model=model, output=output)
        peaks[name] = np.max(np.abs(e), axis=(0, 1))
        if errors:
            measured[name] = e
        del e
    W, half = _fit_axes(peaks, margin, gust_bound, model)
    return MismatchFit(W, half, peaks, measured) if errors else (W, peaks)


def _fit_axes(peaks: dict, margin: float, gust_bound, model: DesignModel):
    """``(W, half_widths)`` per axis: `icjax.disturbances.fit_box` of the largest of ``peaks``
    on each axis's ``(p, v)`` with ``margin``, plus the gusts' half-widths at ``gust_bound``."""
    from .disturbances import fit_box

    top = np.max(np.stack(list(peaks.values())), axis=0)
    extra = None if not gust_bound else gust_half_widths(gust_bound, model.dt)
    d = model.n  # states per axis; each axis's (p, v) are its first two
    half = {
        axis: fit_box(top[None, d * i : d * i + 2], margin=margin, extra=extra).box_bounds()[1] for i, axis in enumerate(AXES)
    }
    return disturbance_sets(half, model=model), half


def logged_mismatch(x, u, x_next=None, model="rate") -> np.ndarray:
    """The design model's one-step errors on recorded data, ``e_k = x_{k+1} - A x_k - B u_k``
    (``A``, ``B``: both axes of ``model``, block-diagonal), NumPy.

    ``x`` are states in the controllers' coordinates (the rate model: ``(y, v_y, a_y, z, v_z,
    a_z)``, the commanded accelerations as the third state of each axis) and ``u`` the inputs
    applied (the rate model: the commands' changes), from the user's own logs or simulator:

    - runs: ``x (..., M+1, 2n)`` and ``u (..., M, 2)``, consecutive samples;
    - transitions: ``x (K, 2n)``, ``u (K, 2)`` and ``x_next (K, 2n)``, in any order.

    Whatever moved the vehicle beyond the model (gusts, lags, the attitude loop) is in ``e``:
    `fit_W` makes the box ``W`` of it. Raises ``ValueError`` naming the argument on wrong shapes
    or non-finite data.
    """
    from .disturbances import prediction_errors

    model = design_model(model)
    n2 = 2 * model.n
    A = np.kron(np.eye(2), np.asarray(model.A, dtype=float))
    B = np.kron(np.eye(2), np.asarray(model.B, dtype=float))
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    for name, a, width in (("x", x, n2), ("u", u, B.shape[1])):
        if a.ndim < 2 or a.shape[-1] != width:
            raise ValueError(f"{name} must have shape (..., {width}) for the {model.name} model's two axes, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf")
    if x_next is None:
        if x.shape[:-2] != u.shape[:-2] or x.shape[-2] != u.shape[-2] + 1:
            raise ValueError(
                f"runs: x (..., M+1, {n2}) and u (..., M, {B.shape[1]}) with the same runs, got {x.shape} and {u.shape}"
            )
        return prediction_errors(x, u, A, B)
    x_next = np.asarray(x_next, dtype=float)
    if x.ndim != 2 or u.shape != (len(x), B.shape[1]) or x_next.shape != x.shape:
        raise ValueError(
            f"transitions: x (K, {n2}), u (K, {B.shape[1]}) and x_next (K, {n2}), got {x.shape}, {u.shape} and {x_next.shape}"
        )
    if not np.all(np.isfinite(x_next)):
        raise ValueError("x_next contains NaN or inf")
    return x_next - x @ A.T - u @ B.T


def W_margin(W=None, model="rate", rel_tol: float = 1e-2) -> dict:
    """How far ``W`` may grow before the designs' gains lose their robust invariant sets:
    ``{axis: {gain: s*}}`` (`icjax.disturbances.admissible_scale` of each of the model's weights,
    ``low``/``mid``/``high``, on the axis's `vehicle_problems` constraints). The robust designs
    accept ``W`` iff every ``s*`` of the kind's gains exceeds 1; ``min s* W`` is the largest box of
    ``W``'s shape they accept. ``W``: ``{axis: Polytope}`` (default the model's
    `disturbance_sets`), e.g. `fit_W`'s. Measured: the rate model's committed ``W`` has
    ``s* = 1.13`` (high), 1.27 (mid), 1.34 (low) laterally (``rel_tol = 1e-2``). Each value
    is an admitted scale (a lower bound of ``s*`` within ``rel_tol``): ``W`` is accepted where
    every value of the kind's gains is at least 1."""
    from ._lqr import design_gain
    from .disturbances import admissible_scale

    model = design_model(model)
    W = disturbance_sets(model=model) if W is None else W
    if not isinstance(W, dict) or set(W) != set(AXES):
        raise ValueError(f"W must be {{axis: Polytope}} for the axes {AXES} (a MismatchFit's .W), got {type(W).__name__}")
    out = {}
    for axis, problem in zip(AXES, vehicle_problems(1, model=model)):
        out[axis] = {
            name: admissible_scale(
                problem.A, problem.B, design_gain(problem.A, problem.B, Q, R), problem.X, problem.U, W[axis], rel_tol
            )
            for name, (Q, R) in model.weights[axis].items()
        }
    return out


def fit_W(errors, margin: float = 1.5, gust_bound=None, model="rate") -> MismatchFit:
    """Per axis, the box ``W`` over measured one-step errors (`logged_mismatch` of logs, or
    `mismatch` of simulated loops): `icjax.disturbances.fit_box` of each axis's ``(p, v)`` with
    ``margin``, plus the gusts' half-widths at ``gust_bound`` (`gust_half_widths`; None: the
    errors already hold the gusts, as logs do); flat on the rate model's command.

    ``errors``: an array ``(..., 2n)`` or ``{name: array}``. Returns a `MismatchFit` (``peaks``
    and ``errors`` by name; an array is named ``"logs"``); its ``W`` is what the robust designs
    take (``quadrotor.designs(..., robust=True)`` with ``W``, or `vehicle_problems`'s ``W=``).
    """
    model = design_model(model)
    named = errors if isinstance(errors, dict) else {"logs": errors}
    named = {k: np.asarray(v, dtype=float) for k, v in named.items()}
    for name, e in named.items():
        if e.ndim < 1 or e.shape[-1] != 2 * model.n or e.size == 0:
            raise ValueError(f"errors[{name!r}] must have shape (..., {2 * model.n}) with a sample, got {e.shape}")
        if not np.all(np.isfinite(e)):
            raise ValueError(f"errors[{name!r}] contains NaN or inf")
    peaks = {name: np.max(np.abs(e.reshape(-1, e.shape[-1])), axis=0) for name, e in named.items()}
    W, half = _fit_axes(peaks, margin, gust_bound, model)
    return MismatchFit(W, half, peaks, named)


def vehicle_statistics(W=None, model="rate") -> dict:
    """Per-run statistics of a vehicle study, as `icjax.monte_carlo`'s ``summaries=`` (each a
    function of one run's trajectory and reference, computed inside the compiled loop):

    - ``"W"``: ``(largest violation, steps outside)`` of the design model's one-step errors
      (gusts included, as ``W`` includes them) against the ``(p, v)`` part of ``W`` (the rate
      model's ``W`` is flat on the command, which the model predicts exactly):
      `icjax.disturbances.outside` of `icjax.disturbances.prediction_errors`; a run whose
      largest violation is <= 0 kept the robust guarantee's premise all run long;
    - ``"roll"``: the largest ``|phi|`` of the vehicle [deg] (``plant_x[:, 2]``);
    - ``"pivots"``: the most active-set pivots of a step (0 with the closed form).

    ``W``: ``{axis: Polytope}`` (default `disturbance_sets` of ``model``); ``model``: the
    designs' `DesignModel` (or its name).
    """
    from ._polytope import Polytope
    from .disturbances import outside, prediction_errors

    model = design_model(model)
    W = disturbance_sets(model=model) if W is None else W
    if set(W) != set(AXES):
        raise ValueError(f"W must have the axes {AXES}, got {tuple(W)}")
    A2, B2 = np.kron(np.eye(2), model.A), np.kron(np.eye(2), model.B)
    pv = jnp.array(model.pv_index())
    Wp = Polytope.product([Polytope.box(-W[a].box_bounds()[1][:2], W[a].box_bounds()[1][:2]) for a in AXES])

    def w_out(traj, ref):
        v, n = outside(prediction_errors(traj.x, traj.u, A2, B2)[..., pv], Wp)
        return jnp.stack([v, n.astype(v.dtype)])

    def roll(traj, ref):
        return jnp.degrees(jnp.max(jnp.abs(traj.plant_x[:, 2])))

    def pivots(traj, ref):  # every LP of the step together
        return jnp.asarray(0 if traj.pivots is None else jnp.max(traj.pivots), jnp.int32)

    return {"W": w_out, "roll": roll, "pivots": pivots}
