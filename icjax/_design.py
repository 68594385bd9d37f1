"""One design pipeline for every JAX controller kind: discover, then assemble.

* `discover` (NumPy/SciPy, offline): DARE gains of the weights, Algorithm 1 for each set, the
  nesting checks, vertices, facets and cells of each interpolation pair (Qhull), the filter's
  candidate active sets. It returns a `Structure` of int arrays and makes no float array of
  the controller.
* `assemble` (pure JAX, ``jit``/``grad``/``vmap``): every float array of the controller from the
  structure, the plant and the weights: DARE (5) with its implicit derivative, the tracking
  laws (8)-(13), the set rows, vertices, pair normals and cells, the filter.

``design_* = assemble(discover(...))`` (assembled in float64 whatever the user's x64 setting,
returned as NumPy), ``redesign = assemble`` with the structure kept, ``stack`` = assemble of
structures padded to common sizes. There is no second implementation of any formula, so
``redesign(ctrl, <its own weights>)`` is ``ctrl`` by construction.

Where the tuning loss ``J(theta) = tracking_cost(simulate(redesign(ctrl, w(theta)), x0, r))`` is
not smooth (it is piecewise smooth; ``jax.grad`` returns the gradient of the piece that
contains ``theta``): saturation ``clip(u_raw, U)``; the active facet and cell (first argmax);
the coefficient clip ``c in [0, 1]``, the ``c > 0`` switch, the infeasible fallback and the
filter's active bound; and the structure itself, when a weight change adds or drops a row,
vertex or facet: ``redesign`` then still returns a smooth function, but not the controller a
fresh design builds (``structure_changed`` tells). The first kinds are switches at one step
of one trajectory (kinks on hypersurfaces in weight space); ``icjax.tuning`` handles the last
by designing afresh at every accepted step.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._controllers import EICController, ICController, InputBox, JaxController, SaturatedLQR
from ._interpolation import assemble_pair, discover_pair
from ._lqr import design_gain, tracking_lqr
from ._polytope import Polytope
from ._problem import PAPER_WEIGHTS, TrackingProblem, paper_problem
from ._safety import assemble_filter, discover_filter
from ._sets import assemble_set, assemble_vertices, max_invariant_set, set_structure
from ._structure import Structure

__all__ = ["discover", "assemble", "design", "design_ic", "design_eic", "design_lqr", "redesign", "pad", "stack"]


def _input_box(U: Polytope) -> InputBox:
    """Bounds of ``U`` if it is an axis-aligned box (every row ``+-e_i``); else ``ValueError``."""
    F, g = np.asarray(U.F), np.asarray(U.g)
    lower, upper = np.full(F.shape[1], -np.inf), np.full(F.shape[1], np.inf)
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


def _weight_pair(weights, name: str):
    if not isinstance(weights, (tuple, list)) or len(weights) != 2:
        raise ValueError(f"{name} must be a pair (Q, R), got {type(weights).__name__}")
    return weights


def _check_inside(inner: Polytope, V_inner, outer: Polytope, inner_name: str, outer_name: str) -> None:
    worst = float(np.max(outer.violation(V_inner)))
    if worst > 1e-8:
        raise ValueError(
            f"Omega_{inner_name} is not contained in Omega_{outer_name} (a vertex is outside by {worst:.3g}); "
            f"choose weights so that the sets are nested"
        )


# ---------------------------------------------------------------------------- discover (NumPy)
def discover(kind, problem: TrackingProblem, weights: dict, safe: bool) -> Structure:
    """The combinatorial `Structure` of a ``kind`` controller for ``problem`` and ``weights``."""
    A, B, X, U = problem.A, problem.B, problem.X, problem.U
    gains = {}
    for name in dict.fromkeys(kind.LAW_NAMES + kind.SET_NAMES):
        Q, R = _weight_pair(weights.get(name), name)
        try:
            gains[name] = design_gain(A, B, Q, R)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
    sets = [max_invariant_set(A, B, gains[name], X, U) for name in kind.SET_NAMES]
    interpolating = len(kind.SET_NAMES) > 1
    found = [set_structure(S, vertices=interpolating) for S in sets]
    pairs = []
    for i in range(len(sets) - 1):
        (_, V_out), (_, V_in) = found[i], found[i + 1]
        _check_inside(sets[i + 1], V_in, sets[i], kind.SET_NAMES[i + 1], kind.SET_NAMES[i])
        pairs.append(discover_pair(V_out, V_in))
    return Structure(
        sets=tuple(st for st, _ in found),
        pairs=tuple(pairs),
        filter=discover_filter(A, B, sets[0], U) if safe else None,
    )


# ---------------------------------------------------------------------------- assemble (JAX)
@partial(jax.jit, static_argnames=("kind", "horizon"))
def assemble(kind, structure: Structure, plant: dict, weights: dict, horizon: int) -> JaxController:
    """Every array of a ``kind`` controller from ``structure``, ``plant`` (``A, B, X, U, box``)
    and ``weights`` ``{name: (Q, R)}`` (pure JAX; see the module docstring)."""
    A, B, X, U = plant["A"], plant["B"], plant["X"], plant["U"]
    laws = {name: tracking_lqr(A, B, *weights[name], horizon) for name in dict.fromkeys(kind.LAW_NAMES + kind.SET_NAMES)}
    sets = [assemble_set(st, A, B, laws[name].K, X, U) for st, name in zip(structure.sets, kind.SET_NAMES)]
    pairs = []
    if structure.pairs:
        V = [assemble_vertices(st, S) for st, S in zip(structure.sets, sets)]
        pairs = [assemble_pair(ps, V[i], V[i + 1]) for i, ps in enumerate(structure.pairs)]
    safety = None if structure.filter is None else assemble_filter(structure.filter, A, B, sets[0], U)
    return kind(
        A=jnp.asarray(A),
        B=jnp.asarray(B),
        X=X,
        U=U,
        box=plant["box"],
        cost=plant["cost"],
        weights=weights,
        structure=structure,
        laws=tuple(laws[name] for name in kind.LAW_NAMES),
        sets=tuple(sets),
        pairs=tuple(pairs),
        safety=safety,
    )


def _plant(A, B, X: Polytope, U: Polytope, box: InputBox, cost) -> dict:
    return dict(A=A, B=B, X=X, U=U, box=box, cost=tuple(cost))


def _plant_of(ctrl: JaxController) -> dict:
    return _plant(ctrl.A, ctrl.B, ctrl.X, ctrl.U, ctrl.box, ctrl.cost)


def _assemble_float64(kind, structure, plant, weights, horizon):
    """Offline assembly: float64 whatever the user's setting (a scoped flag, restored on exit),
    returned as NumPy arrays like every other offline result."""
    with jax.enable_x64(True):
        weights = {k: tuple(np.asarray(w, dtype=float) for w in v) for k, v in weights.items()}
        return jax.device_get(assemble(kind, structure, plant, weights, horizon))


# ---------------------------------------------------------------------------- design
def _at_least(structure: Structure, sizes) -> Structure:
    """``structure`` padded to ``sizes`` where they exceed its own sizes."""
    if not sizes:
        return structure
    own = structure.sizes()
    return structure.pad({k: max(v, sizes.get(k, 0)) for k, v in own.items()})


def design(kind, problem: TrackingProblem, weights: dict, safe: bool = False, sizes=None) -> JaxController:
    """``assemble(discover(...))`` for any kind; ``sizes`` pads the structure to at least these
    array sizes (``Structure.sizes()`` keys)."""
    if not isinstance(problem, TrackingProblem):
        raise ValueError(f"problem must be an icjax.TrackingProblem, got {type(problem).__name__}")
    box = _input_box(problem.U)
    structure = _at_least(discover(kind, problem, weights, safe), sizes)
    plant = _plant(problem.A, problem.B, problem.X, problem.U, box, (problem.Q, problem.R))
    return _assemble_float64(kind, structure, plant, weights, problem.horizon)


def _default_low(problem: TrackingProblem):
    """The paper's low-gain weights (46) for its example plant; other problems must say."""
    paper = paper_problem()
    if problem.A.shape == paper.A.shape and problem.B.shape == paper.B.shape and np.allclose(
        problem.A, paper.A
    ) and np.allclose(problem.B, paper.B):
        return PAPER_WEIGHTS["low"]
    raise ValueError("low: give the low-gain weights (Qv, Rv) for problems other than the paper's 2-D example")


def design_ic(problem: TrackingProblem, high=None, low=None, safe: bool = False, sizes=None) -> ICController:
    """Design IC (Section IV): interpolation between a low- and a high-gain tracking LQR.

    Parameters
    ----------
    problem : TrackingProblem
        Plant, constraints, cost weights and horizon ``N``.
    high : tuple (Q, R), optional
        High-gain weights (the paper's ``Omega^o`` law). Default: the problem's ``(Q, R)``.
    low : tuple (Qv, Rv), optional
        Low-gain weights (``Omega^v``, the domain). Default: eq. (46) for the paper's plant
        (44); required for any other plant.
    safe : bool
        Add the input filter onto ``S(x) = {u in U : A x + B u in Omega_v}``, which keeps the
        state in ``Omega_v`` (proof in the README).
    sizes : dict, optional
        Pad the structure to at least these array sizes (`Structure.sizes` keys), so that
        designs with different structures share compiled code.

    Returns
    -------
    ICController
        NumPy float64 arrays, assembled by the same code as `redesign`.

    Raises
    ------
    ValueError
        Bad weights (shapes, ``R`` not PD, no stabilising DARE solution), ``U`` not a box,
        ``Omega_o`` not inside ``Omega_v``, or sets too degenerate for the closed form.
    """
    high = high if high is not None else (problem.Q, problem.R)
    low = low if low is not None else _default_low(problem)
    return design(ICController, problem, {"low": low, "high": high}, safe, sizes)


def design_eic(problem: TrackingProblem, high=None, mid=None, low=None, safe: bool = False, sizes=None) -> EICController:
    """Design eIC (Section IV-B): three laws and nested sets ``Omega_o < Omega_s < Omega_v``.

    Parameters
    ----------
    problem : TrackingProblem
    high, mid, low : tuple (Q, R), optional
        Weights of the three laws. Defaults: ``(Q, R)``, ``(Q, 10 R)`` (eq. (46)) and ``low``
        as in `design_ic`.
    safe, sizes
        As in `design_ic`.

    Returns
    -------
    EICController
        ``c = (c1, c2)`` per step: LP (32)-(35) and LP (38)-(41).
    """
    high = high if high is not None else (problem.Q, problem.R)
    mid = mid if mid is not None else (problem.Q, 10.0 * problem.R)
    low = low if low is not None else _default_low(problem)
    return design(EICController, problem, {"low": low, "mid": mid, "high": high}, safe, sizes)


def design_lqr(problem: TrackingProblem, law=None, low=None, safe: bool = False, sizes=None) -> SaturatedLQR:
    """Design the saturated tracking LQR ``u = clip(K x + l_k)`` (eq. (8)), the baseline.

    Parameters
    ----------
    problem : TrackingProblem
    law : tuple (Q, R), optional
        Weights of the law. Default: the problem's ``(Q, R)``.
    low : tuple (Qv, Rv), optional
        Weights whose invariant set ``Omega_v`` is the safe variant's set and the admissible
        region of references. Default: as in `design_ic`.
    safe, sizes
        As in `design_ic`.

    Returns
    -------
    SaturatedLQR
    """
    law = law if law is not None else (problem.Q, problem.R)
    low = low if low is not None else _default_low(problem)
    return design(SaturatedLQR, problem, {"law": law, "low": low}, safe, sizes)


# ---------------------------------------------------------------------------- redesign, stack
def redesign(controller: JaxController, **weights) -> JaxController:
    """Re-assemble ``controller`` for new weights with its combinatorial structure kept.

    Pure JAX: weights, controller and structure may be traced (``jit``, ``grad``, ``vmap``),
    and two redesigns of one controller share one trace. At the controller's own weights the
    result is the controller (the same assembly code). It equals a fresh design while
    `structure_changed` says False for that design.

    Parameters
    ----------
    controller : JaxController
    **weights : tuple (Q, R)
        By the controller's weight names (IC: ``high``, ``low``; eIC: also ``mid``; saturated
        LQR: ``law``, ``low``). A name left out or None keeps its weights, as constants.

    Returns
    -------
    JaxController
        Of the same kind, arrays in the dtype of the weights.
    """
    if not isinstance(controller, JaxController):
        raise TypeError(f"redesign: expected a JAX controller (IC, eIC, saturated LQR), got {type(controller).__name__}")
    unknown = [k for k, v in weights.items() if v is not None and k not in controller.weights]
    if unknown:
        allowed = ", ".join(f"{k}=" for k in controller.weights)
        raise ValueError(f"redesign: {type(controller).__name__} takes {allowed} only, got {unknown}")
    new = dict(controller.weights)
    new.update({k: _weight_pair(v, k) for k, v in weights.items() if v is not None})
    return assemble(type(controller), controller.structure, _plant_of(controller), new, controller.horizon)


def stack(controllers) -> JaxController:
    """Stack controllers of one kind along a new leading axis, padded to common sizes.

    ``jax.vmap(icjax.simulate, in_axes=(0, None, None))(stacked, x0, r)`` (or ``in_axes=(0, 0,
    0)``) then runs all of them in one compiled call, equal to the separate runs: a sweep over
    weights. Padding is inert (rows ``0'x <= 1``, zero facets, invalid cells).

    Parameters
    ----------
    controllers : sequence of JaxController
        One kind, one plant size, one horizon, all safe or none.

    Returns
    -------
    JaxController
        Every leaf with a leading axis of ``len(controllers)``; use it under ``vmap``.
    """
    controllers = list(controllers)
    if not controllers:
        raise ValueError("stack: no controllers given")
    kind = type(controllers[0])
    first = controllers[0]
    for i, c in enumerate(controllers):
        if type(c) is not kind:
            raise ValueError(f"stack: controllers[{i}] is a {type(c).__name__}, controllers[0] a {kind.__name__}")
        same = (np.shape(c.A), np.shape(c.B), np.shape(c.X.F), np.shape(c.U.F), c.horizon, c.safe)
        if same != (np.shape(first.A), np.shape(first.B), np.shape(first.X.F), np.shape(first.U.F), first.horizon, first.safe):
            raise ValueError(f"stack: controllers[{i}] differs from controllers[0] in plant size, horizon or safety")
    sizes = {}
    for c in controllers:
        for key, value in c.structure.sizes().items():
            sizes[key] = max(sizes.get(key, 0), value)
    return jax.tree_util.tree_map(lambda *leaves: np.stack(leaves), *(pad(c, sizes) for c in controllers))


def pad(controller: JaxController, sizes: dict) -> JaxController:
    """``controller`` with its structure padded to at least ``sizes`` and re-assembled (float64):
    the same closed loop (padding is inert), in arrays of the given sizes."""
    structure = _at_least(controller.structure, sizes)
    return _assemble_float64(type(controller), structure, _plant_of(controller), controller.weights, controller.horizon)
