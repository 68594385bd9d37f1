"""icjax: Interpolating Control for constrained trajectory tracking, in JAX."""

from . import references
from ._polytope import Polytope
from ._problem import PAPER_WEIGHTS, TrackingProblem, paper_problem
from ._trajectory import Trajectory, tracking_cost

__all__ = [
    "Polytope",
    "TrackingProblem",
    "paper_problem",
    "PAPER_WEIGHTS",
    "Trajectory",
    "tracking_cost",
    "references",
]
