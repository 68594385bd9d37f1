"""Interpolation pairs: the solves of LP (24)-(27) between neighbouring sets of a chain.

Each kind implements the protocol of `icjax.pairs._protocol` (`PairPlan` offline, `Pair`
online, its C data and operation count) and registers its discovery in `METHODS` under its
``solver=`` name:

* ``"closed_form"`` (`closed_form`): the exact closed form over the Minkowski sum's facets,
  fixed cost, branch-free (DESIGN section 4);
* ``"active_set"`` (`active_set`): the warm-started dual simplex with a pivot cap;
* ``"facet_walk"`` (`facet_walk`): the closed form's data, ``c*`` by a certified ascent on the
  facet graph instead of the full scan, a capped fallback that keeps the guarantees; its C step
  (icjax/_c/facet_walk.c) stores a cell as its vertex indices and solves the weights online.
"""

from . import active_set, closed_form, facet_walk
from ._protocol import OPERATION_KINDS, Method, Pair, PairPlan, PairResult, operations
from .closed_form import ClosedFormError

#: ``solver=`` name -> how discovery builds that kind's `PairPlan`
METHODS = {"closed_form": closed_form.METHOD, "active_set": active_set.METHOD, "facet_walk": facet_walk.METHOD}

__all__ = ["METHODS", "Method", "Pair", "PairPlan", "PairResult", "ClosedFormError", "OPERATION_KINDS", "operations"]
