"""icjax: Interpolating Control for constrained trajectory tracking, in JAX.

Offline design (NumPy/SciPy): ``design_ic``, ``design_eic``, ``design_lqr``,
``max_invariant_set``. Online (pure JAX, ``jit``/``vmap``/``grad``): ``simulate``,
``interpolate``, ``control``, ``dlqr``, ``feedforward``.
"""

from . import references
from ._controllers import EICController, ICController, InputBox, SaturatedLQR, design_eic, design_ic, design_lqr
from ._interpolation import InterpolationPair, interpolation_pair, solve_pair
from ._invariant import InvariantSet, invariant_facets, max_invariant_set
from ._lp_loop import simulate_lp, solve_pair_lp
from ._mpc import MPC, MPCSolveError
from ._lqr import TrackingLQR, dlqr, feedforward, feedforwards, tracking_gains, tracking_lqr
from ._polytope import Polytope
from ._problem import PAPER_WEIGHTS, TrackingProblem, paper_problem
from ._redesign import redesign, structure_changed, structure_of
from ._safety import SafetyFilter, apply_filter, safety_filter
from ._simulate import Decomposition, EICDecomposition, control, interpolate, laws_of, simulate, simulate_batch
from ._sweep import shard_batch, sweep
from ._trajectory import Trajectory, tracking_cost

__all__ = [
    "Polytope",
    "TrackingProblem",
    "paper_problem",
    "PAPER_WEIGHTS",
    "dlqr",
    "tracking_gains",
    "tracking_lqr",
    "feedforward",
    "feedforwards",
    "laws_of",
    "TrackingLQR",
    "max_invariant_set",
    "invariant_facets",
    "InvariantSet",
    "interpolation_pair",
    "solve_pair",
    "InterpolationPair",
    "design_ic",
    "design_eic",
    "design_lqr",
    "ICController",
    "EICController",
    "SaturatedLQR",
    "InputBox",
    "redesign",
    "structure_of",
    "structure_changed",
    "safety_filter",
    "apply_filter",
    "SafetyFilter",
    "interpolate",
    "control",
    "simulate",
    "simulate_batch",
    "sweep",
    "shard_batch",
    "simulate_lp",
    "MPC",
    "MPCSolveError",
    "solve_pair_lp",
    "Decomposition",
    "EICDecomposition",
    "Trajectory",
    "tracking_cost",
    "references",
]
