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

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import QhullError

from ._controllers import DesignedController, EICController, ICController, InputBox, JaxController, SaturatedLQR
from ._decoupled import DecoupledController
from ._lqr import design_gain, tracking_lqr
from ._polytope import Polytope, _linprog
from ._problem import PAPER_WEIGHTS, TrackingProblem, disturbance_vertices, paper_problem
from ._safety import assemble_filter, discover_filter
from ._sets import assemble_set, assemble_vertices, max_invariant_set, set_structure, vertex_rows
from ._structure import Structure
from ._validate import check_weights
from .pairs import METHODS, ClosedFormError
from .pairs.closed_form import step_flops

__all__ = [
    "discover",
    "assemble",
    "design",
    "design_ic",
    "design_eic",
    "design_lqr",
    "redesign",
    "pad",
    "stack",
    "auto_low",
    "fit_scale",
]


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


def fit_scale(F, g, V, xp=np):
    """The largest ``lambda <= 1`` with ``lambda conv(V) subset {x : F x <= g}`` (``0`` inside):
    ``min(1, min_{v, i : F_i v > 0} g_i / (F_i v))`` over the vertices ``V`` (padding rows and
    vertices at the origin give ``F_i v = 0`` and do not count)."""
    FV = V @ F.T  # (vertices, rows)
    ratio = xp.where(FV > 1e-12, g / xp.where(FV > 1e-12, FV, 1.0), xp.inf)
    return xp.minimum(1.0, xp.min(ratio))


NESTS = ("shrink", "check")
SOLVERS = ("auto", *METHODS)  # "closed_form", "active_set" (icjax.pairs)


def _purify(F: np.ndarray, g: np.ndarray, x: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """A vertex of ``{F x <= g}`` on the smallest face containing ``x`` (an optimum of an LP stays
    optimal): move in the null space of the active rows until another row is active, until
    ``n`` independent rows are."""
    n = F.shape[1]
    scale = 1.0 + np.abs(g).max()
    for _ in range(n + 1):
        active = np.abs(F @ x - g) <= tol * scale
        null = np.linalg.svd(F[active] if active.any() else np.zeros((1, n)))[2][
            np.linalg.matrix_rank(F[active], tol=1e-9) if active.any() else 0 :
        ]
        if len(null) == 0:
            return x
        d = null[0]
        Fd = F @ d
        if not np.any(np.abs(Fd[~active]) > 1e-12):
            raise ValueError("active set: a face of a set is unbounded")
        # the first row met along +d (or -d if none ahead)
        d = d if np.any(Fd[~active] > 1e-12) else -d
        Fd = F @ d
        slack = g - F @ x
        step = np.min(np.where((Fd > 1e-12) & ~active, slack / np.where(Fd > 1e-12, Fd, 1.0), np.inf))
        x = x + step * d
    return x


def _support_vertices(inner: Polytope, directions: np.ndarray) -> np.ndarray:
    """The vertices of ``inner`` that attain its support in each direction (one HiGHS LP each,
    purified to a vertex): all a nesting test or the shrink factor needs, without enumerating
    every vertex."""
    F, g = inner._np()
    out = []
    for a in directions:
        # cold, one LP each: where the support is a face, the vertex returned depends on the
        # solver's path, and a warm start would pick other (equally valid) vertices
        res = _linprog(-a, F, g)
        if res.status != 0:
            raise ValueError(f"active set: support LP failed ({res.message})")
        out.append(_purify(F, g, res.x))
    return np.unique(np.round(np.array(out), 12), axis=0)


# ``"auto"``: the closed form up to n = 3 (always the faster there, measured); at n = 4 it tries
# the closed form and keeps it while one step of each pair costs at most AUTO_MAX_FLOPS
# (`step_flops`). Measured (experiments/bench_ic.py, closed loop, batch 8192, 2 cores): the
# triple integrator's closed form (~900 flops) runs 1.04 M steps/s against the active set's 0.83;
# the 4-chain's (~8700 flops: one facet of 107 cells pads every step) 0.21 against 0.38.
AUTO_MAX_N = 4
AUTO_MAX_FLOPS = 4000


def _check_solver(solver: str) -> None:
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


def _nest(outer: Polytope, V_in, inner_name: str, outer_name: str, nest: str) -> float:
    """The scale of the inner set: 1 if nested; else ``nest="shrink"``: the largest that fits."""
    worst = float(np.max(outer.violation(V_in)))
    if worst <= 1e-8:
        return 1.0
    if nest == "check":
        raise ValueError(
            f"Omega_{inner_name} is not contained in Omega_{outer_name} (a vertex is outside by {worst:.3g}); "
            f'choose weights so that the sets are nested, or nest="shrink"'
        )
    lam = float(fit_scale(np.asarray(outer.F), np.asarray(outer.g), V_in))
    if lam < 1e-3:
        raise ValueError(f"Omega_{inner_name} would have to shrink by lambda = {lam:.3g} to fit into Omega_{outer_name}")
    return lam


# ---------------------------------------------------------------------------- discover (NumPy)
def discover(kind, problem: TrackingProblem, weights: dict, safe: bool, nest: str = "shrink", solver: str = "auto") -> Structure:
    """The combinatorial `Structure` of a ``kind`` controller for ``problem`` and ``weights``
    (robust sets when ``problem.W`` is set; the pairs for the closed form or the active set).

    ``solver="auto"``: the closed form if ``n <= 3``; at ``n = AUTO_MAX_N = 4`` if its discovery
    succeeds and each pair costs at most ``AUTO_MAX_FLOPS`` per step; the active set otherwise."""
    if nest not in NESTS:
        raise ValueError(f"nest must be one of {NESTS}, got {nest!r}")
    _check_solver(solver)
    sets = _invariant_sets(kind, problem, weights)  # once, whichever solver is tried
    flt = discover_filter(problem.A, problem.B, sets[0], problem.U) if safe else None
    if solver != "auto":
        return _discover(kind, problem, sets, flt, nest, solver)
    if problem.n <= 3:
        return _discover(kind, problem, sets, flt, nest, "closed_form")
    if problem.n <= AUTO_MAX_N:
        try:
            s = _discover(kind, problem, sets, flt, nest, "closed_form")
        except ClosedFormError:
            s = None
        if s is not None and all(step_flops(p) <= AUTO_MAX_FLOPS for p in s.pairs):
            return s
    return _discover(kind, problem, sets, flt, nest, "active_set")


def _invariant_sets(kind, problem: TrackingProblem, weights: dict) -> list:
    """The maximal (robust) invariant sets of ``kind.SET_NAMES``' gains, errors naming the gain."""
    A, B, X, U = problem.A, problem.B, problem.X, problem.U
    gains = {}
    for name in dict.fromkeys(kind.LAW_NAMES + kind.SET_NAMES):
        Q, R = _weight_pair(weights.get(name), name)
        try:
            gains[name] = design_gain(A, B, Q, R)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
    sets = []
    for name in kind.SET_NAMES:
        try:
            sets.append(max_invariant_set(A, B, gains[name], X, U, W=problem.W))
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
    return sets


def _discover(kind, problem: TrackingProblem, sets: list, flt, nest: str, solver: str) -> Structure:
    """`discover` on the sets found, for ``solver`` a name of `icjax.pairs.METHODS`."""
    method = METHODS[solver]
    every_vertex = len(sets) > 1 and method.needs_vertices
    try:
        found = [set_structure(S, vertices=every_vertex) for S in sets]
    except QhullError as err:  # the vertex enumeration (halfspace intersection) of a set
        raise ClosedFormError(
            f"closed form: Qhull failed enumerating the vertices of an invariant set "
            f"({str(err).splitlines()[0]}); use solver='active_set'"
        ) from None
    structures, vertices, scales, pairs = [found[0][0]], [found[0][1]], [1.0], []
    for i in range(1, len(sets)):  # each set nested into the previous one (itself maybe shrunk)
        st, V = found[i]
        outer = Polytope(sets[i - 1].F, scales[-1] * sets[i - 1].g)
        if not every_vertex:  # the inner set's vertices that attain its support along the outer rows
            V = _support_vertices(sets[i], np.asarray(sets[i - 1].F))
            st = dataclasses.replace(st, vertex_rows=vertex_rows(sets[i], V), vertex_valid=np.ones(len(V), bool))
        scales.append(_nest(outer, V, kind.SET_NAMES[i], kind.SET_NAMES[i - 1], nest))
        structures.append(dataclasses.replace(st, shrink=np.asarray(scales[-1] < 1.0)))
        vertices.append(scales[-1] * V)
        pairs.append(method.discover(vertices[i - 1], vertices[i], outer))
    return Structure(
        sets=tuple(structures),
        pairs=tuple(pairs),
        filter=flt,
    )


# ---------------------------------------------------------------------------- assemble (JAX)
@partial(jax.jit, static_argnames=("kind", "horizon", "tail"))
def assemble(kind, structure: Structure, plant: dict, weights: dict, horizon: int, tail: str = "zero") -> JaxController:
    """Every array of a ``kind`` controller from ``structure``, ``plant`` (``A, B, X, U, box``)
    and ``weights`` ``{name: (Q, R)}`` (pure JAX; see the module docstring)."""
    A, B, X, U, WV = plant["A"], plant["B"], plant["X"], plant["U"], plant["w_vertices"]
    laws = {name: tracking_lqr(A, B, *weights[name], horizon, tail) for name in dict.fromkeys(kind.LAW_NAMES + kind.SET_NAMES)}
    sets = [assemble_set(st, A, B, laws[name].K, X, U, WV) for st, name in zip(structure.sets, kind.SET_NAMES)]
    scales, V = [jnp.ones((), sets[0].g.dtype)], []
    if structure.pairs:
        V = [assemble_vertices(st, S) for st, S in zip(structure.sets, sets)]
        for i in range(1, len(sets)):  # nest="shrink": lambda S_i into S_{i-1}, in closed form
            lam = jnp.where(structure.sets[i].shrink, fit_scale(sets[i - 1].F, sets[i - 1].g, V[i], jnp), 1.0)
            sets[i], V[i] = Polytope(sets[i].F, lam * sets[i].g), lam * V[i]
            scales.append(lam)
    pairs = [ps.assemble(sets[i], V[i], V[i + 1]) for i, ps in enumerate(structure.pairs)]
    safety = None if structure.filter is None else assemble_filter(structure.filter, A, B, sets[0], U, WV)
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
        w_vertices=WV,
        scales=tuple(scales),
    )


def _plant(A, B, X: Polytope, U: Polytope, box: InputBox, cost, w_vertices=None) -> dict:
    return dict(A=A, B=B, X=X, U=U, box=box, cost=tuple(cost), w_vertices=w_vertices)


def _plant_of(ctrl: JaxController) -> dict:
    return _plant(ctrl.A, ctrl.B, ctrl.X, ctrl.U, ctrl.box, ctrl.cost, ctrl.w_vertices)


def _assemble_float64(kind, structure, plant, weights, horizon, tail="zero"):
    """Offline assembly: float64 whatever the user's setting (a scoped flag, restored on exit),
    returned as NumPy arrays like every other offline result."""
    with jax.enable_x64(True):
        weights = {k: tuple(np.asarray(w, dtype=float) for w in v) for k, v in weights.items()}
        structure, plant, weights = _fresh_arrays((structure, plant, weights))
        return jax.device_get(assemble(kind, structure, plant, weights, horizon, tail))


def _fresh_arrays(tree):
    """``tree`` with every NumPy leaf copied into a new array.

    JAX (0.10) caches the dtype-canonicalised value of a NumPy array by the array object, not
    by the x64 setting: once a float32 trace has used ``problem.A`` (a plant closing over it, a
    loop without x64), the cache holds its float32 copy, and the scoped-x64 assembly that is
    given the same object receives that float32 buffer where it compiled for float64
    (``RuntimeProgramInputMismatch``). New objects have no cache entry."""
    return jax.tree_util.tree_map(lambda a: np.array(a) if isinstance(a, np.ndarray) else a, tree)


# ---------------------------------------------------------------------------- design
def _at_least(structure: Structure, sizes) -> Structure:
    """``structure`` padded to ``sizes`` where they exceed its own sizes."""
    if not sizes:
        return structure
    own = structure.sizes()
    return structure.pad({k: max(v, sizes.get(k, 0)) for k, v in own.items()})


def design(
    kind, problem: TrackingProblem, weights: dict, safe: bool = False, sizes=None, nest: str = "shrink", solver: str = "auto"
) -> JaxController:
    """``assemble(discover(...))`` for any kind; ``sizes`` pads the structure to at least these
    array sizes (``Structure.sizes()`` keys)."""
    if not isinstance(problem, TrackingProblem):
        raise ValueError(f"problem must be an icjax.TrackingProblem, got {type(problem).__name__}")
    if not isinstance(safe, (bool, np.bool_)):
        raise TypeError(f"safe must be True or False, got {safe!r}")
    box = _input_box(problem.U)
    structure = _at_least(discover(kind, problem, weights, safe, nest, solver), sizes)
    WV = None if problem.W is None else disturbance_vertices(problem.W)
    plant = _plant(problem.A, problem.B, problem.X, problem.U, box, (problem.Q, problem.R), WV)
    return _assemble_float64(kind, structure, plant, weights, problem.horizon, problem.tail)


def _size(S, n_exact: int = 4) -> float:
    """The size ``auto_low`` compares: the volume of ``S`` up to ``n = n_exact`` (Qhull over its
    vertices), beyond it (vertex enumeration fragile: ~10^4 vertices at n = 5) or if Qhull fails,
    the volume of its bounding box, ``prod_i (h_S(e_i) + h_S(-e_i))`` by ``2 n`` support LPs."""
    from scipy.spatial import ConvexHull

    F, g = S._np()
    n = F.shape[1]
    if n <= n_exact:
        try:
            return float(ConvexHull(S.vertices()).volume)
        except QhullError:
            pass
    widths = []
    for i in range(n):
        e = np.eye(n)[i]
        hi, lo = _linprog(-e, F, g), _linprog(e, F, g)
        if hi.status != 0 or lo.status != 0:
            raise ValueError(f"low='auto': a support LP of a candidate Omega failed ({hi.message}; {lo.message})")
        widths.append(-hi.fun - lo.fun)
    return float(np.prod(widths))


def auto_low(
    kind, problem: TrackingProblem, weights: dict, scales_q=(1.0, 0.1, 0.01, 0.001), scales_r=(1.0, 10.0, 100.0, 1000.0)
):
    """``low="auto"``: the low-gain weights ``(sigma Q_hi, rho R_hi)`` of the grid with the largest
    ``Omega_v`` (its volume; beyond ``n = 4`` the volume of its bounding box, `_size`) among those
    whose next inner set nests without shrinking (tested by support LPs, no vertex enumeration).

    ``Q_hi, R_hi`` are the weights of the next law (IC: ``high``, eIC: ``mid``; the saturated
    LQR: its law, no nesting needed). Raises ``ValueError`` listing what was tried if none nests.
    """
    inner = "law" if kind is SaturatedLQR else kind.SET_NAMES[1]
    Qh, Rh = (np.asarray(a, dtype=float) for a in _weight_pair(weights[inner], inner))
    A, B, X, U = problem.A, problem.B, problem.X, problem.U
    inner_set = None
    if kind is not SaturatedLQR:
        inner_set = max_invariant_set(A, B, design_gain(A, B, Qh, Rh), X, U, W=problem.W)
    tried, best = [], None
    for sq in scales_q:
        for sr in scales_r:
            low = (sq * Qh, sr * Rh)
            try:
                S = max_invariant_set(A, B, design_gain(A, B, *low), X, U, W=problem.W)
            except ValueError as err:
                tried.append(f"({sq:g} Q, {sr:g} R): {err}")
                continue
            # lambda from the inner set's vertices that attain its support along S's rows: the
            # same number as over all its vertices
            lam = 1.0 if inner_set is None else float(fit_scale(*S._np(), _support_vertices(inner_set, S._np()[0])))
            size = _size(S)
            tried.append(f"({sq:g} Q, {sr:g} R): lambda {lam:.3g}, size {size:.3g}")
            if lam >= 1.0 - 1e-9 and (best is None or size > best[0]):
                best = (size, low)
    if best is None:
        raise ValueError(
            f"low='auto': no low-gain weights of the grid nest Omega_{inner} (lambda < 1 is how much it "
            f"would have to shrink); tried " + "; ".join(tried)
        )
    return best[1]


def _default_low(problem: TrackingProblem):
    """The paper's low-gain weights (46) for its example plant; other problems must say."""
    paper = paper_problem()
    if (
        problem.A.shape == paper.A.shape
        and problem.B.shape == paper.B.shape
        and np.allclose(problem.A, paper.A)
        and np.allclose(problem.B, paper.B)
    ):
        return PAPER_WEIGHTS["low"]
    raise ValueError("low: give the low-gain weights (Qv, Rv) for problems other than the paper's 2-D example")


def design_ic(
    problem: TrackingProblem, high=None, low=None, safe: bool = False, sizes=None, nest: str = "shrink", solver: str = "auto"
) -> ICController:
    """Design IC (Section IV): interpolation between a low- and a high-gain tracking LQR.

    Parameters
    ----------
    problem : TrackingProblem
        Plant, constraints, cost weights and horizon ``N``.
    high : tuple (Q, R), optional
        High-gain weights (the paper's ``Omega^o`` law). Default: the problem's ``(Q, R)``.
    low : tuple (Qv, Rv) or "auto", optional
        Low-gain weights (``Omega^v``, the domain). Default: eq. (46) for the paper's plant
        (44); required for any other plant. ``"auto"``: `auto_low`, the largest ``Omega_v``
        over a grid of scalings of the high-gain weights that nests ``Omega_o``.
    safe : bool
        Add the input filter onto ``S(x) = {u in U : A x + B u in Omega_v}``, which keeps the
        state in ``Omega_v`` (proof: the user guide's "Safe and robust variants"). With
        ``problem.W`` every set is robust and the filter keeps ``X`` and ``U`` for every
        disturbance sequence in ``W``.
    sizes : dict, optional
        Pad the structure to at least these array sizes (`Structure.sizes` keys), so that
        designs with different structures share compiled code.
    nest : {"shrink", "check"}
        If ``Omega_o`` is not inside ``Omega_v``: use ``lambda Omega_o`` with the largest
        ``lambda <= 1`` that fits (``"shrink"``, reported in ``ctrl.scales``; without
        disturbances ``lambda Omega_o`` is still invariant and admissible for the high gain, a
        scaled invariant set of a linear loop with constraints containing 0; with ``W`` it is
        not robustly invariant, which IC does not need: the safe filter's guarantee rests on
        the robust ``Omega_v`` alone), or raise (``"check"``).
    solver : {"auto", "closed_form", "active_set", "facet_walk"}
        How the online law solves LP (24)-(27): the closed form over the precomputed facets of
        the Minkowski sum and their cells (`icjax.pairs.closed_form`), or the warm-started dual
        simplex (`icjax.pairs.active_set`), which needs no vertex enumeration at design time (nesting
        by support LPs), or the closed form's data searched by a certified ascent on the facet graph
        instead of a scan of every facet (`icjax.pairs.facet_walk`: exact where certified, else the
        outer law ``c = 1`` flagged ``MAX_PIVOTS``; no C export yet). ``"auto"``: the closed form up to ``n = 3``, at ``n = 4`` while it is cheap
        per step (at most ``AUTO_MAX_FLOPS``, `step_flops`), the active set otherwise.
        The closed form raises `ClosedFormError` (a ``ValueError``) when Qhull fails on
        the sets (typically ``n >= 5``).

    Returns
    -------
    ICController
        NumPy float64 arrays, assembled by the same code as `redesign`.

    Raises
    ------
    ValueError
        Bad weights, named (``high: R must be positive definite ...``): not a pair ``(Q, R)``,
        wrong shapes, NaN/inf, ``Q`` not symmetric PSD, ``R`` not symmetric PD (``R = 0``
        too), no stabilising DARE solution; ``U`` not a box, ``Omega_o`` not inside
        ``Omega_v``, or sets too degenerate for the closed form. `design_eic`, `design_lqr`
        and `redesign` refuse the same weights.
    TypeError
        ``safe`` not a bool.

    Examples
    --------
    The paper's example: the sine row of Table I, and the safe variant that never leaves its domain.

    >>> problem = icjax.paper_problem()               # eqs. (44)-(45)
    >>> ic = icjax.design_ic(problem)                 # the weights of eq. (46)
    >>> r = icjax.references.sine(150)                # eq. (47)
    >>> tr = icjax.simulate(ic, np.zeros(2), r)
    >>> round(float(icjax.tracking_cost(tr.x, tr.u, r, problem.Q, problem.R)), 1)
    301.8
    >>> safe = icjax.design_ic(problem, safe=True)
    >>> int(tr.infeasible.sum()), int(icjax.simulate(safe, np.zeros(2), r).infeasible.sum())
    (9, 0)
    """
    high = high if high is not None else (problem.Q, problem.R)
    return _design_with(ICController, problem, {"low": low, "high": high}, safe, sizes, nest, solver)


def _design_with(kind, problem, weights, safe, sizes, nest, solver="auto"):
    """`design` after resolving the defaults of ``low`` (None: the paper's, "auto": `auto_low`)."""
    if weights["low"] is None:
        weights = dict(weights, low=_default_low(problem))
    elif isinstance(weights["low"], str):
        if weights["low"] != "auto":
            raise ValueError(f"low must be a pair (Q, R), None or 'auto', got {weights['low']!r}")
        weights = dict(weights, low=auto_low(kind, problem, weights))
    return design(kind, problem, weights, safe, sizes, nest, solver)


def design_eic(
    problem: TrackingProblem,
    high=None,
    mid=None,
    low=None,
    safe: bool = False,
    sizes=None,
    nest: str = "shrink",
    solver: str = "auto",
) -> EICController:
    """Design eIC (Section IV-B): three laws and nested sets ``Omega_o < Omega_s < Omega_v``.

    Parameters
    ----------
    problem : TrackingProblem
    high, mid, low : tuple (Q, R), optional
        Weights of the three laws. Defaults: ``(Q, R)``, ``(Q, 10 R)`` (eq. (46)) and ``low``
        as in `design_ic`.
    safe, sizes, nest, solver
        As in `design_ic` (``low="auto"`` nests ``Omega_s``; ``nest`` and ``solver`` apply to both pairs).

    Returns
    -------
    EICController
        ``c = (c1, c2)`` per step: LP (32)-(35) and LP (38)-(41).

    Examples
    --------
    >>> problem = icjax.paper_problem()
    >>> eic = icjax.design_eic(problem)
    >>> r = icjax.references.sine(150)
    >>> tr = icjax.simulate(eic, np.zeros(2), r)
    >>> tr.c.shape                                    # (c1, c2) per step
    (150, 2)
    >>> round(float(icjax.tracking_cost(tr.x, tr.u, r, problem.Q, problem.R)), 1)
    285.3
    """
    high = high if high is not None else (problem.Q, problem.R)
    mid = mid if mid is not None else (problem.Q, 10.0 * problem.R)
    return _design_with(EICController, problem, {"low": low, "mid": mid, "high": high}, safe, sizes, nest, solver)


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

    Examples
    --------
    >>> problem = icjax.paper_problem()
    >>> lqr = icjax.design_lqr(problem)
    >>> r = icjax.references.sine(150)
    >>> tr = icjax.simulate(lqr, np.zeros(2), r)
    >>> round(float(icjax.tracking_cost(tr.x, tr.u, r, problem.Q, problem.R)), 1)
    281.1
    """
    law = law if law is not None else (problem.Q, problem.R)
    return _design_with(SaturatedLQR, problem, {"law": law, "low": low}, safe, sizes, "check")


# ---------------------------------------------------------------------------- redesign, stack
def redesign(controller: JaxController, parts=None, **weights) -> JaxController:
    """Re-assemble ``controller`` for new weights with its combinatorial structure kept.

    Pure JAX: the DARE (5) with its implicit derivative, the tracking laws and feedforward gains
    (8)-(13), the rows of the invariant sets of Algorithm 1, the facets and cells of LP
    (24)-(27) and the safety filter, all from the kept structure. Weights, controller and
    structure may be traced (``jit``, ``grad``, ``vmap``), and two redesigns of one controller
    share one trace. At the controller's own weights the
    result is the controller (the same assembly code). It equals a fresh design while
    `structure_changed` says False for that design.

    Parameters
    ----------
    controller : JaxController
    parts : sequence of (dict or None), optional
        `icjax.decoupled` controllers only, which take no ``**weights``: one entry per part,
        in order, the keyword weights of that part's redesign (e.g. ``[dict(high=(Q, R)),
        None]``); None keeps the part as it is.
    **weights : tuple (Q, R)
        By the controller's weight names (IC: ``high``, ``low``; eIC: also ``mid``; saturated
        LQR: ``law``, ``low``). A name left out or None keeps its weights, as constants.

    Returns
    -------
    JaxController
        Of the same kind, arrays in the dtype of the weights.

    Raises
    ------
    ValueError
        A weight name the kind does not have, or concrete weights that a fresh design refuses
        (not a pair, wrong shapes, NaN/inf, ``Q`` not symmetric PSD, ``R`` not symmetric PD
        (``R = 0`` too), no stabilising DARE solution). Traced weights are not checked.
    TypeError
        Not a JAX controller.

    Examples
    --------
    New low-gain weights for a designed controller, in pure JAX (``jax.grad`` flows through it):

    >>> problem = icjax.paper_problem()
    >>> ic = icjax.design_ic(problem)
    >>> Qv, Rv = icjax.PAPER_WEIGHTS["low"]
    >>> new = icjax.redesign(ic, low=(Qv, 1.05 * Rv))
    >>> fresh = icjax.design_ic(problem, low=(Qv, 1.05 * Rv))
    >>> icjax.structure_changed(ic, fresh)            # so the redesign is the fresh design
    False
    >>> bool(np.allclose(new.domain.g, fresh.domain.g))
    True

    The closed-loop cost as a function of the low gain's ``log R`` (``jax.grad(J)`` is its
    derivative, exact on the current structure):

    >>> r = icjax.references.sine(150)
    >>> def J(log_r):
    ...     ctrl = icjax.redesign(ic, low=(Qv, jax.numpy.exp(log_r) * Rv))
    ...     tr = icjax.simulate(ctrl, np.zeros(2), r)
    ...     return icjax.tracking_cost(tr.x, tr.u, r, problem.Q, problem.R)
    >>> round(float(J(0.0)), 1), round(float(J(0.05)), 1)
    (301.8, 300.8)
    """
    if isinstance(controller, DecoupledController):
        return _redesign_parts(controller, parts, weights)
    if parts is not None:
        raise ValueError(
            f"redesign: parts= is for icjax.decoupled controllers; a {type(controller).__name__} takes "
            f"its weights by name ({', '.join(f'{k}=' for k in getattr(controller, 'weights', {}))})"
        )
    if not isinstance(controller, DesignedController):
        raise TypeError(f"redesign: expected a JAX controller (IC, eIC, saturated LQR), got {type(controller).__name__}")
    unknown = [k for k, v in weights.items() if v is not None and k not in controller.weights]
    if unknown:
        allowed = ", ".join(f"{k}=" for k in controller.weights)
        raise ValueError(f"redesign: {type(controller).__name__} takes {allowed} only, got {unknown}")
    new = dict(controller.weights)
    # the checks of a fresh design where the weights are concrete (traced ones cannot be tested)
    new.update({k: check_weights(v, f"redesign: {k}", controller.A, controller.B) for k, v in weights.items() if v is not None})
    return assemble(type(controller), controller.structure, _plant_of(controller), new, controller.horizon, controller.tail)


def _redesign_parts(controller: DecoupledController, parts, weights: dict) -> DecoupledController:
    """`redesign` of a decoupled controller: part by part, as ``parts`` says."""
    count = len(controller.parts)
    if weights:
        raise ValueError(
            f"redesign: a DecoupledController takes parts=[...] (one dict of weights or None per part, "
            f"{count} here), got {', '.join(f'{k}=' for k in weights)}"
        )
    if parts is None:
        return controller
    if isinstance(parts, dict) or not hasattr(parts, "__len__") or len(parts) != count:
        got = f"{len(parts)} entries" if hasattr(parts, "__len__") and not isinstance(parts, dict) else type(parts).__name__
        raise ValueError(f"redesign: parts must be a sequence of {count} entries (a dict of weights or None per part), got {got}")
    new = []
    for i, (part, w) in enumerate(zip(controller.parts, parts)):
        if w is not None and not isinstance(w, dict):
            raise ValueError(
                f"redesign: parts[{i}] must be a dict of weights (e.g. dict(high=(Q, R))) or None, got {type(w).__name__}"
            )
        new.append(part if w is None else redesign(part, **w))
    return DecoupledController(parts=tuple(new))


def stack(controllers) -> JaxController:
    """Stack controllers of one kind along a new leading axis, padded to common sizes.

    ``jax.vmap(icjax.simulate, in_axes=(0, None, None))(stacked, x0, r)`` (or ``in_axes=(0, 0,
    0)``) then runs all of them in one compiled call, equal to the separate runs: a sweep over
    weights. Padding is inert (rows ``0'x <= 1``, zero facets, invalid cells).

    Parameters
    ----------
    controllers : sequence of JaxController
        One kind, one plant size, one horizon, all safe or none. `icjax.decoupled`
        controllers stack part by part (the same number of parts, each part as above).

    Returns
    -------
    JaxController
        Every leaf with a leading axis of ``len(controllers)``; use it under ``vmap``.

    Examples
    --------
    A sweep over the low-gain weights in one compiled call:

    >>> problem = icjax.paper_problem()
    >>> Qv, Rv = icjax.PAPER_WEIGHTS["low"]
    >>> designs = icjax.stack([icjax.design_ic(problem, low=(s * Qv, Rv)) for s in (0.5, 1.0, 2.0)])
    >>> r = icjax.references.sine(150)
    >>> trs = jax.vmap(icjax.simulate, in_axes=(0, None, None))(designs, np.zeros(2), r)
    >>> trs.x.shape
    (3, 151, 2)
    >>> np.round(np.asarray(icjax.tracking_cost(trs.x, trs.u, r, problem.Q, problem.R)), 1)
    array([293.2, 301.8, 310.2])
    """
    controllers = list(controllers)
    if not controllers:
        raise ValueError("stack: no controllers given")
    kind = type(controllers[0])
    first = controllers[0]
    if kind is DecoupledController:
        for i, c in enumerate(controllers):
            if type(c) is not kind or len(c.parts) != len(first.parts):
                raise ValueError(
                    f"stack: controllers[{i}] is not a DecoupledController of {len(first.parts)} parts like controllers[0]"
                )
        return DecoupledController(parts=tuple(stack([c.parts[j] for c in controllers]) for j in range(len(first.parts))))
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
    return _assemble_float64(
        type(controller), structure, _plant_of(controller), controller.weights, controller.horizon, controller.tail
    )
