"""The result of a closed loop, shared by every controller (IC, eIC, LQR, MPC): states, inputs,
coefficients and one status word per step; and the tracking cost, eq. (1)."""

from __future__ import annotations

import dataclasses
import enum
from typing import Optional

import jax
import jax.numpy as jnp

__all__ = ["Status", "Trajectory", "tracking_cost"]


class Status(enum.IntFlag):
    """What happened at one step, as bits (a step can be saturated and filtered at once).

    The same bits are returned by ``icjax.step``, stored per step in ``Trajectory.status``
    (``int8``: 64 is the last bit it holds) and returned by the generated C code.

    ``NON_FINITE`` is set on every step whose state or input is NaN or inf, so on the step where
    one first appears (a plant that returns NaN at step ``k`` gives a NaN ``x_{k+1}``: step
    ``k + 1`` is the first flagged; a NaN ``x_M`` shows in the summaries, `icjax.RunSummary`).
    A run with such a step failed: `icjax.summarize` and `icjax.monte_carlo` count it as
    violating, never as clean.
    """

    OK = 0
    SATURATED = 1  #: the law's input was outside ``U`` and was clipped onto it
    INFEASIBLE = 2  #: the interpolation LP had no solution (``x`` outside the domain): low-gain fallback
    FILTERED = 4  #: the safety filter moved the input onto ``S(x)``
    EMPTY = 8  #: ``S(x)`` was empty (``x`` outside ``Omega_v``): nothing could be guaranteed
    QP_FAILED = 16  #: MPC: the QP failed; the shifted previous plan was applied
    MAX_PIVOTS = 32  #: the active-set LP solve hit its pivot limit: the low-gain fallback was used
    NON_FINITE = 64  #: the state ``x_k`` (with a plant model: the plant's state too) or the input ``u_k`` holds NaN or inf


STATUS_DTYPE = jnp.int8


def has(status, flag: Status):
    """Boolean view ``status & flag != 0`` (NumPy or JAX, any shape)."""
    return (status & int(flag)) != 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Closed loop over ``M`` steps (batched runs add leading axes to every field).

    Attributes
    ----------
    x : array (M+1, n)
        States ``x_0 .. x_M`` in the controller's coordinates (with a plant model: the
        outputs ``output(x_k)`` the controller saw, see ``plant_x``).
    u : array (M, m)
        Inputs actually applied (after saturation and the safety filter).
    c : array (M,) or (M, 2)
        Interpolation coefficient (IC), ``(c1, c2)`` for eIC, zeros for controllers that do
        not interpolate; for `icjax.decoupled` the parts' concatenated, ``(M, sum_i size(c_i))``
        (`DecoupledController.split_c`).
    status : int8 array (M,)
        `Status` bits per step; ``saturated``, ``infeasible``, ``filtered``, ``empty``,
        ``qp_failed``, ``max_pivots`` and ``non_finite`` are boolean views of them.
    solve_time : array (M,) or None
        Seconds per step (host controllers such as `MPC`).
    reference_outside : bool array (M,) or None
        ``r_k`` is outside the controller's domain ``Omega_v`` (the paper requires
        ``r in Omega_v``; the law still runs, but the published IC may then violate X).
    pivots : int16 array (M,) or None
        Pivots of the active-set LP solves per step (0 with the closed form); None for host
        controllers.
    plant_x : array (M+1, ...) or None
        With a plant model (``plant=``): the plant's states ``x_0 .. x_M`` (``x_0`` the given
        start, ``x_{k+1} = plant(x_k, u_k, w_k)``); ``x`` then holds their outputs
        ``output(x_k)``, the controller's coordinates, so that costs and violations keep their
        meaning. None without a plant (``x`` is then the state itself).
    pair : int8 array (M,) or None
        The pair of the chain law that decided step ``k`` (the innermost with a feasible LP; 0
        when none is, the low-gain fallback): IC's is always 0; eIC's 0 (``Omega_v``-``Omega_s``)
        or 1 (``Omega_s``-``Omega_o``); with ``c = 0`` on it the step applied the pair's inner
        law alone. -1 for the saturated LQR (no pairs); for `icjax.decoupled`, one column per
        part ``(M, parts)``. None for host controllers (`MPC`, `LPController`).
    """

    x: jax.Array
    u: jax.Array
    c: jax.Array
    status: jax.Array
    solve_time: Optional[jax.Array] = None
    reference_outside: Optional[jax.Array] = None
    pivots: Optional[jax.Array] = None
    plant_x: Optional[jax.Array] = None
    pair: Optional[jax.Array] = None

    @property
    def saturated(self):
        """Steps whose input was clipped onto ``U``."""
        return has(self.status, Status.SATURATED)

    @property
    def infeasible(self):
        """Steps where the interpolation LP was infeasible and the low-gain fallback was used."""
        return has(self.status, Status.INFEASIBLE)

    @property
    def filtered(self):
        """Steps where the safety filter changed the input."""
        return has(self.status, Status.FILTERED)

    @property
    def empty(self):
        """Steps where ``S(x)`` was empty (the safe variant could not act)."""
        return has(self.status, Status.EMPTY)

    @property
    def qp_failed(self):
        """MPC steps whose QP failed (the fallback input was applied)."""
        return has(self.status, Status.QP_FAILED)

    @property
    def max_pivots(self):
        """Steps whose active-set LP solve reached its pivot limit (the fallback was applied)."""
        return has(self.status, Status.MAX_PIVOTS)

    @property
    def non_finite(self):
        """Steps whose state or input held NaN or inf (the run failed from the first of them)."""
        return has(self.status, Status.NON_FINITE)


def tracking_cost(x, u, r, Q, R):
    """The tracking cost, eq. (1).

    ``J = sum_{k<M} (x_k-r_k)'Q(x_k-r_k) + u_k'R u_k + (x_M-r_M)'Q(x_M-r_M)``.

    Parameters
    ----------
    x : array (..., M+1, n)
    u : array (..., M, m)
    r : array (..., M+1, n)
    Q, R : array
        The cost weights of the problem.

    Returns
    -------
    array (...)
        Batched over leading axes.

    Examples
    --------
    >>> x = np.array([[1.0, 0.0], [0.0, 0.5]])        # x_0, x_1 (M = 1)
    >>> u = np.array([[0.5]])
    >>> float(icjax.tracking_cost(x, u, np.zeros((2, 2)), np.eye(2), np.eye(1)))   # 1 + 0.25 + 0.25
    1.5
    """
    e = jnp.asarray(x) - jnp.asarray(r)
    u = jnp.asarray(u)
    state = jnp.einsum("...kn,nm,...km->...", e, jnp.asarray(Q, e.dtype), e)
    inputs = jnp.einsum("...kn,nm,...km->...", u, jnp.asarray(R, u.dtype), u)
    return state + inputs
