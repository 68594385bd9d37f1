"""The MPC stack: trajectory-tracking MPC of eq. (14), solved as a QP at every step on the host.

One idea per module, from the data to the loop:

- `icjax.mpc.qp`: the standard form ``min 1/2 z'Hz + g'z`` s.t. ``A z = b``, ``lo <= C z <= hi``,
  ``lb <= z <= ub`` shared by both formulations and every backend; constraint tightening.
- `icjax.mpc.condensed`, `icjax.mpc.sparse`: the two formulations, one fixed QP per horizon
  length (the inputs only, dense; or inputs and states, banded), and their step vectors.
- `icjax.mpc.backends`: ProxSuite, DAQP, PIQP and qpsolvers adapters, one `QPSolution` type.
- `icjax.mpc.settings`: `MPCSettings`, the options as one validated value.
- `icjax.mpc.store`: `QPStore`, the QPs and workspaces by horizon length under one memory budget.
- `icjax.mpc.warm_start`: the shifted previous solution and the modes that use it.
- `icjax.mpc.loop`: the batched closed loop (vectors, warm start, solve, saturation, fallback).
- `icjax.mpc.controller`: `MPC` (the formulation rule, validation, inspection) and `decoupled_mpc`.
"""

from .controller import MPC, MPCSolveError, QPData, decoupled_mpc
from .settings import MPCSettings

__all__ = ["MPC", "MPCSolveError", "MPCSettings", "QPData", "decoupled_mpc"]
