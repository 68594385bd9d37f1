"""Controller pytrees and their offline design: IC (two sets), eIC (three sets), saturated LQR.

Every controller is an immutable pytree of arrays (static sizes as static fields) whose
online law ``controller_step`` is pure JAX. The design functions are offline NumPy/SciPy:
DARE, invariant sets (Algorithm 1), Minkowski facets and cells of the coefficient solve.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import numpy as np

from ._interpolation import InterpolationPair, interpolation_pair
from ._invariant import InvariantSet, max_invariant_set
from ._lqr import TrackingLQR, design_tracking_lqr
from ._polytope import Polytope
from ._problem import PAPER_WEIGHTS, TrackingProblem, paper_problem
from ._safety import SafetyFilter, safety_filter

__all__ = [
    "InputBox",
    "ICController",
    "EICController",
    "SaturatedLQR",
    "design_ic",
    "design_eic",
    "design_lqr",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InputBox:
    """``U`` as a box ``lower <= u <= upper``: the plant saturates by clipping onto it."""

    lower: np.ndarray
    upper: np.ndarray


def input_box(U: Polytope) -> InputBox:
    """Bounds of ``U`` if it is an axis-aligned box (every row ``+-e_i``); else ``ValueError``."""
    F, g = np.asarray(U.F), np.asarray(U.g)
    m = F.shape[1]
    lower, upper = np.full(m, -np.inf), np.full(m, np.inf)
    for row, b in zip(F, g):
        nz = np.flatnonzero(np.abs(row) > 1e-14)
        if len(nz) != 1:
            raise ValueError(
                "U must be a box (rows +-e_i) so that saturation is a clip; "
                "projection onto a general input polytope is not implemented"
            )
        i, a = nz[0], row[nz[0]]
        if a > 0:
            upper[i] = min(upper[i], b / a)
        else:
            lower[i] = max(lower[i], b / a)
    return InputBox(lower, upper)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ICController:
    """Interpolating control with two sets (paper Section IV, LP (24)-(27)).

    ``omega_high`` (the paper's Omega^o) is used shifted by the current reference,
    ``omega_low`` (Omega^v) is not. ``pair`` holds the closed-form coefficient solve for
    ``x in c Omega_low + (1-c)(Omega_high + r)``. ``safety`` is None for the published law,
    or the input filter that keeps ``x`` in ``omega_low`` (see ``_safety``).
    """

    A: np.ndarray
    B: np.ndarray
    box: InputBox
    high: TrackingLQR
    low: TrackingLQR
    omega_high: InvariantSet
    omega_low: InvariantSet
    pair: InterpolationPair
    safety: Optional[SafetyFilter] = None

    @property
    def domain(self) -> InvariantSet:
        return self.omega_low


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EICController:
    """eIC with three sets ``Omega_low > Omega_mid > Omega_high`` (LPs (32)-(35), (38)-(41)).

    ``pair_low_mid`` interpolates ``x in c1 Omega_low + (1-c1)(Omega_mid + r)``;
    ``pair_mid_high`` interpolates ``x in c2 (Omega_mid + r) + (1-c2)(Omega_high + r)``.
    """

    A: np.ndarray
    B: np.ndarray
    box: InputBox
    high: TrackingLQR
    mid: TrackingLQR
    low: TrackingLQR
    omega_high: InvariantSet
    omega_mid: InvariantSet
    omega_low: InvariantSet
    pair_low_mid: InterpolationPair
    pair_mid_high: InterpolationPair
    safety: Optional[SafetyFilter] = None

    @property
    def domain(self) -> InvariantSet:
        return self.omega_low


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SaturatedLQR:
    """The tracking LQR ``u = clip(K x + l_k)`` alone: the baseline without interpolation.

    ``omega_low`` is the low-gain set used by the safe variant's filter and to flag
    references outside the admissible region (the LQR law itself does not use it).
    """

    A: np.ndarray
    B: np.ndarray
    box: InputBox
    law: TrackingLQR
    omega_low: InvariantSet
    safety: Optional[SafetyFilter] = None

    @property
    def domain(self) -> InvariantSet:
        return self.omega_low


def _check_inside(inner: Polytope, outer: Polytope, inner_name: str, outer_name: str) -> None:
    worst = float(np.max(outer.violation(inner.vertices())))
    if worst > 1e-8:
        raise ValueError(
            f"{inner_name} is not contained in {outer_name} (a vertex is outside by {worst:.3g}); "
            f"choose weights so that the sets are nested"
        )


def _weights(weights, name: str):
    if weights is None or len(weights) != 2:
        raise ValueError(f"{name} must be a pair (Q, R)")
    return weights


def _law_and_set(problem: TrackingProblem, weights, name: str):
    Q, R = _weights(weights, name)
    try:
        law = design_tracking_lqr(problem.A, problem.B, Q, R, problem.horizon)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
    return law, max_invariant_set(problem.A, problem.B, law.K, problem.X, problem.U)


def _safety(problem, omega_low, safe: bool):
    return safety_filter(problem.A, problem.B, omega_low, problem.U) if safe else None


def design_ic(problem: TrackingProblem, high=None, low=None, safe: bool = False) -> ICController:
    """Design IC for ``problem``: high-gain ``(Q, R)`` and low-gain ``(Qv, Rv)`` weights.

    Defaults: ``high = (Q, R)`` of the problem; ``low`` the paper's eq. (46) for the paper's
    plant (44), and required for any other plant. ``safe=True`` adds the input filter onto
    ``S(x) = {u in U : A x + B u in Omega_low}``.
    """
    high = high if high is not None else (problem.Q, problem.R)
    low = low if low is not None else _default_low(problem)
    box = input_box(problem.U)
    lo_law, omega_low = _law_and_set(problem, low, "low")
    hi_law, omega_high = _law_and_set(problem, high, "high")
    _check_inside(omega_high, omega_low, "Omega_high", "Omega_low")
    return ICController(
        A=problem.A,
        B=problem.B,
        box=box,
        high=hi_law,
        low=lo_law,
        omega_high=omega_high,
        omega_low=omega_low,
        pair=interpolation_pair(omega_low, omega_high),
        safety=_safety(problem, omega_low, safe),
    )


def design_eic(problem: TrackingProblem, high=None, mid=None, low=None, safe: bool = False) -> EICController:
    """Design eIC: three laws and ``Omega_high < Omega_mid < Omega_low`` (eq. (31) corrected)."""
    high = high if high is not None else (problem.Q, problem.R)
    mid = mid if mid is not None else (problem.Q, 10.0 * problem.R)
    low = low if low is not None else _default_low(problem)
    box = input_box(problem.U)
    lo_law, omega_low = _law_and_set(problem, low, "low")
    mid_law, omega_mid = _law_and_set(problem, mid, "mid")
    hi_law, omega_high = _law_and_set(problem, high, "high")
    _check_inside(omega_high, omega_mid, "Omega_high", "Omega_mid")
    _check_inside(omega_mid, omega_low, "Omega_mid", "Omega_low")
    return EICController(
        A=problem.A,
        B=problem.B,
        box=box,
        high=hi_law,
        mid=mid_law,
        low=lo_law,
        omega_high=omega_high,
        omega_mid=omega_mid,
        omega_low=omega_low,
        pair_low_mid=interpolation_pair(omega_low, omega_mid),
        pair_mid_high=interpolation_pair(omega_mid, omega_high),
        safety=_safety(problem, omega_low, safe),
    )


def design_lqr(problem: TrackingProblem, weights=None, low=None, safe: bool = False) -> SaturatedLQR:
    """The saturated tracking LQR of ``weights`` (default the problem's ``(Q, R)``).

    ``low`` gives the low-gain weights whose invariant set is the safe region of the safe
    variant (default: as ``design_ic``).
    """
    weights = weights if weights is not None else (problem.Q, problem.R)
    low = low if low is not None else _default_low(problem)
    box = input_box(problem.U)
    Q, R = _weights(weights, "weights")
    law = design_tracking_lqr(problem.A, problem.B, Q, R, problem.horizon)
    _, omega_low = _law_and_set(problem, low, "low")
    return SaturatedLQR(
        A=problem.A, B=problem.B, box=box, law=law, omega_low=omega_low, safety=_safety(problem, omega_low, safe)
    )


def _default_low(problem: TrackingProblem):
    """The paper's low-gain weights (46) for its example plant; other problems must say."""
    paper = paper_problem()
    if problem.A.shape == paper.A.shape and problem.B.shape == paper.B.shape and np.allclose(
        problem.A, paper.A
    ) and np.allclose(problem.B, paper.B):
        return PAPER_WEIGHTS["low"]
    raise ValueError("low: give the low-gain weights (Qv, Rv) for problems other than the paper's 2-D example")
