"""Interpolation pairs: the solves of LP (24)-(27) between neighbouring sets of a chain.

Each kind implements the protocol of `icjax.pairs._protocol` (`PairPlan` offline, `Pair`
online, its C data and operation count) and registers its discovery in `METHODS` under its
``solver=`` name:

* ``"closed_form"`` (`closed_form`): the exact closed form over the Minkowski sum's facets,
  fixed cost, branch-free (DESIGN section 4);
* ``"active_set"`` (`active_set`): the warm-started dual simplex with a pivot cap.
"""

from . import active_set, closed_form
from ._protocol import OPERATION_KINDS, Method, Pair, PairPlan, PairResult, operations
from .closed_form import ClosedFormError

#: ``solver=`` name -> how discovery builds that kind's `PairPlan`
METHODS = {"closed_form": closed_form.METHOD, "active_set": active_set.METHOD}

__all__ = ["METHODS", "Method", "Pair", "PairPlan", "PairResult", "ClosedFormError", "OPERATION_KINDS", "operations"]
