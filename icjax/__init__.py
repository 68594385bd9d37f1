"""icjax: Interpolating Control for constrained trajectory tracking, in JAX.

Design (offline, NumPy/SciPy discovery + JAX assembly): `design_ic`, `design_eic`,
`design_lqr`, `redesign`, `stack`. Online (pure JAX, ``jit``/``vmap``/``grad``): `init`,
`step`, `simulate`, `simulate_batch`, `sweep`, `interpolate`. Host controllers with the same
`Trajectory`: `MPC` (ProxSuite, qpsolvers), `LPController` (HiGHS per step). Summaries:
`tracking_cost` (eq. (1)), `summarize`. Tuning by gradient: `icjax.tuning`. Plant models of
your own in every closed loop (``plant=``, ``output=``), one controller per axis
(`decoupled`), the Crazyflie cascade (`icjax.quadrotor`), C code (`export_c`) and its
footprint on a Cortex-M (`icjax.embedded`). Example plants beyond the paper's: `icjax.examples`;
what studies report (machine, tables, figures, timings): `icjax.reporting`.
"""

# quadrotor and embedded cost ~4 ms and ~3 ms of import (measured; `import icjax` ~2 s, JAX)
from . import disturbances, embedded, examples, quadrotor, references, reporting
from ._controllers import Controller, EICController, HostController, ICController, JaxController, SaturatedLQR
from ._decoupled import DecoupledController, decoupled
from ._design import design_eic, design_ic, design_lqr, redesign, stack
from ._export_c import export_c
from ._lp_loop import LPController
from ._lqr import TrackingLQR, dlqr, feedforward, tracking_lqr
from ._monte_carlo import CheckpointWarning, MonteCarloResult, monte_carlo
from ._online import ControllerState, StepInfo, init, interpolate, simulate, simulate_batch, step
from ._polytope import Polytope
from ._problem import PAPER_WEIGHTS, TrackingProblem, paper_problem
from ._sets import InvariantSet, max_invariant_set
from ._structure import Structure, structure_changed
from ._summary import RunSummary, summarize
from ._sweep import sweep
from ._trajectory import Status, Trajectory, tracking_cost
from ._version import __version__ as __version__
from .mpc import MPC, MPCSettings, MPCSolveError
from .pairs import ClosedFormError

__all__ = [
    # problem
    "Polytope",
    "TrackingProblem",
    "paper_problem",
    "PAPER_WEIGHTS",
    # design
    "design_ic",
    "design_eic",
    "design_lqr",
    "redesign",
    "stack",
    "structure_changed",
    "Structure",
    "max_invariant_set",
    "InvariantSet",
    "ClosedFormError",
    "dlqr",
    "tracking_lqr",
    "TrackingLQR",
    "feedforward",
    # controllers
    "Controller",
    "JaxController",
    "HostController",
    "ICController",
    "EICController",
    "SaturatedLQR",
    "decoupled",
    "DecoupledController",
    "MPC",
    "MPCSettings",
    "MPCSolveError",
    "LPController",
    # online
    "init",
    "step",
    "ControllerState",
    "StepInfo",
    "simulate",
    "simulate_batch",
    "sweep",
    "monte_carlo",
    "MonteCarloResult",
    "CheckpointWarning",
    "interpolate",
    # deployment
    "export_c",
    # results
    "Trajectory",
    "Status",
    "tracking_cost",
    "summarize",
    "RunSummary",
    "references",
    "disturbances",
    "quadrotor",
    "embedded",
    "examples",
    "reporting",
]
