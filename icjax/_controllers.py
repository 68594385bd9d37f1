"""The controller protocol and the three JAX controller kinds: IC, eIC, saturated LQR.

Every consumer (``simulate``/``step``, ``redesign``/``stack``, the HiGHS reference loop, code
generation) reads a controller through this protocol, never through ``isinstance`` chains:

* `HostController`: runs its own closed loop on the host (``icjax.MPC``, ``icjax.LPController``)
  and returns a `Trajectory`.
* `JaxController`: an immutable pytree with a pure-JAX online law. What the online code,
  the summaries and the Monte Carlo driver read: the model ``A, B`` (the default plant), the
  constraints ``X, U`` and the box of ``U``, the cost ``(Q, R)``, the domain ``Omega_v``, the
  preview ``horizon``, the ``laws`` whose feedforwards are computed once per reference
  (`JaxController.feedforwards`), and one step, `JaxController.control` (the input after
  saturation and the filter, with its `StepInfo`).
* `DesignedController`: the three designed kinds (IC, eIC, LQR) hold these as fields. A kind
  declares ``LAW_NAMES`` (the tracking laws of its online law), ``SET_NAMES`` (the weights
  whose invariant sets it uses, outer to inner; the first is its domain ``Omega_v``), and
  `law_input` (the input before saturation); `control` saturates and filters it. Design
  (discover, then assemble) is generic over these declarations (``_design``).
* `icjax.decoupled` (``_decoupled``) combines controllers that act on separate blocks of the
  state (one per axis) into one `JaxController` by the same protocol.

The interpolating kinds are one law over a chain of nested sets ``S_0 > S_1 > ... > S_L``
(``S_0 = Omega_v`` unshifted, the others shifted by ``r``), with pair ``i`` interpolating
between ``S_i`` and ``S_{i+1}``: the innermost pair whose LP is feasible decides,

    u = c kappa_i(x_i) + (1 - c) kappa_{i+1}(x_{i+1}),   x = c x_i + (1 - c) x_{i+1},

and if none is (``x`` outside ``conv(S_0 U (S_1 + r))``) the low-gain law ``kappa_0(x)`` with
``c = 1`` is the documented fallback. IC (Section IV, LP (24)-(27)) is the chain
``Omega_v > Omega_o``; eIC (LPs (32)-(35), (38)-(41)) is ``Omega_v > Omega_s > Omega_o``, where
``x - r in Omega_s`` selects the s-o pair. In the s-o branch the law is the consistent convex
combination ``c2 kappa_s(x_s) + (1 - c2) kappa_o(x_o)`` with ``x_s`` in absolute coordinates: the
paper's (42)-(43) applied literally differ from it by ``(K_s - K_o) c2 r`` (their ``z^s`` lives
in shifted coordinates).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._linalg import matvec
from ._lqr import TrackingLQR, feedforwards
from ._polytope import Polytope
from ._safety import SafetyFilter, apply_filter
from ._structure import Structure
from ._trajectory import STATUS_DTYPE, Status
from ._validate import tolerance
from .pairs import Pair, PairResult

__all__ = [
    "Controller",
    "HostController",
    "JaxController",
    "DesignedController",
    "StepInfo",
    "InputBox",
    "ICController",
    "EICController",
    "SaturatedLQR",
    "LawOutput",
    "Decomposition",
    "decompose",
]


class Controller(abc.ABC):  # noqa: B024 (a marker: JAX and host controllers share no method)
    """Anything ``icjax.simulate`` can close the loop with."""


class HostController(Controller):
    """A controller that runs its own loop on the host and returns a `Trajectory`.

    ``problem`` (anything with ``Q, R, X, U``) defines its summaries."""

    problem = None

    @abc.abstractmethod
    def simulate(self, x0, reference, w=None):
        """Closed loop from ``x0 (n,)`` along ``reference (M+1, n)``, disturbances ``w (M, n)``.

        ``icjax.simulate(..., plant=, output=)`` passes ``plant`` and ``output`` on as keywords
        (only when given): ``x0`` is then the plant's state (see ``icjax._plant``)."""

    @abc.abstractmethod
    def simulate_batch(self, x0s, references, w=None):
        """Closed loops of a batch ``x0s (B, n)``, ``references (B, M+1, n)``, ``w (B, M, n)``
        (``plant``, ``output`` as in `simulate`)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InputBox:
    """``U`` as a box ``lower <= u <= upper``: the plant saturates by clipping onto it."""

    lower: jax.Array
    upper: jax.Array


def non_finite_bit(*arrays):
    """`Status.NON_FINITE` where any of ``arrays`` (one step's, no batch axis) holds NaN or inf, else 0."""
    bad = jnp.zeros((), bool)
    for a in arrays:
        bad = bad | ~jnp.all(jnp.isfinite(a))
    return jnp.where(bad, int(Status.NON_FINITE), 0)


class StepInfo(NamedTuple):
    """What one step did: ``c`` the interpolation coefficient(s), ``status`` the `Status` bits,
    ``pivots`` of the active-set solves (0 for the closed form), ``pair`` the pair of the chain
    law that decided (``Trajectory.pair``; -1 for the LQR, which has none)."""

    c: jax.Array
    status: jax.Array
    pivots: jax.Array
    pair: Optional[jax.Array] = None


class LawOutput(NamedTuple):
    """A kind's input before saturation: ``u``, its coefficient(s) ``c``, LP infeasibility, an
    active-set solve that hit its pivot limit, and the law's memory for the next step."""

    u: jax.Array
    c: jax.Array
    infeasible: jax.Array
    maxed: jax.Array
    memory: tuple
    pivots: jax.Array
    pair: jax.Array  #: the deciding pair (the innermost feasible; 0 when none is), -1 without pairs


class JaxController(Controller):
    """A controller with a pure-JAX online law: the protocol every consumer reads.

    An immutable pytree (``jit``, ``vmap``, ``grad``, `icjax._linalg.cast`) that provides

    ``A, B``
        the linear model ``x+ = A x + B u``: the closed loops' plant unless one is given.
    ``X, U``, ``box``
        the constraint polytopes, and ``U`` as bounds (`InputBox`, what saturation clips onto).
    ``cost``
        ``(Q, R)`` of the tracking cost (1) (`icjax.summarize`, `icjax.monte_carlo`).
    ``laws``
        the `TrackingLQR` laws whose feedforwards `feedforwards` computes once per reference.
    ``domain``, ``horizon``, ``safe``, ``robust``
        ``Omega_v`` (references outside it are flagged), the preview ``N``, and whether the
        safety filter (robust to ``W``) acts.
    `feedforwards`, `initial_memory`, `control`
        the per-reference precomputation and the step.

    The designed kinds (`DesignedController`) hold these as fields; `icjax.decoupled`
    derives them from its parts.
    """

    @property
    def Q(self):
        """The state weight of the cost (1)."""
        return self.cost[0]

    @property
    def R(self):
        """The input weight of the cost (1)."""
        return self.cost[1]

    def feedforwards(self, reference) -> tuple:
        """The feedforward sequences of ``laws`` for ``reference (M+1, ..., n)`` (batch axes
        after time): one ``(M, ..., m_law)`` per law, in the order `control` reads them."""
        return feedforwards(self.laws, reference)

    @abc.abstractmethod
    def initial_memory(self) -> tuple:
        """The law's memory at ``k = 0`` (warm-start bases of active-set solves)."""

    @abc.abstractmethod
    def control(self, x, r, ff, memory):
        """One step on a controller already cast to ``x.dtype``: ``(u, StepInfo, memory)``.

        ``x (n,)`` the state, ``r = r_k (n,)``, ``ff`` this step's feedforward of every law
        (one row of each `feedforwards` sequence), ``memory`` what the previous step returned
        (`initial_memory` at ``k = 0``). ``u`` is the input applied (after saturation and
        the safety filter)."""


@dataclasses.dataclass(frozen=True)
class DesignedController(JaxController):
    """The fields of the designed kinds (IC, eIC, saturated LQR; see the module docstring).

    Attributes
    ----------
    A, B
        the plant ``x+ = A x + B u``.
    X, U
        the constraint polytopes; ``box`` is ``U`` as bounds (the plant clips onto it).
    weights
        ``{name: (Q, R)}`` of every law the design uses (``LAW_NAMES`` and ``SET_NAMES``).
    cost
        ``(Q, R)`` of the tracking cost (1) of the problem the controller was designed for
        (what `icjax.summarize` and `icjax.monte_carlo` report).
    structure
        the combinatorial `Structure` found offline (int arrays).
    laws
        the `TrackingLQR` laws of ``LAW_NAMES``.
    sets
        the invariant sets of ``SET_NAMES`` (outer to inner), unit rows, maybe padded.
    pairs
        the `icjax.pairs.Pair` between consecutive sets (interpolating kinds).
    safety
        the `SafetyFilter` onto ``S(x)`` (safe variants), else None.
    w_vertices
        the vertices of the disturbance set ``W`` of a robust design, else None.
    scales
        per set, the factor ``lambda`` it was shrunk by to nest into the previous one (1: none).
    """

    A: jax.Array
    B: jax.Array
    X: Polytope
    U: Polytope
    box: InputBox
    cost: tuple
    weights: dict
    structure: Structure
    laws: tuple
    sets: tuple
    pairs: tuple
    safety: Optional[SafetyFilter] = None
    w_vertices: Optional[jax.Array] = None
    scales: tuple = ()

    LAW_NAMES: ClassVar[tuple] = ()
    SET_NAMES: ClassVar[tuple] = ()

    @abc.abstractmethod
    def law_input(self, x, r, ff, memory) -> LawOutput:
        """The input of the kind's law at state ``x``, reference sample ``r = r_k`` and this
        step's feedforward terms ``ff`` (one ``(m,)`` per law of ``laws``), before saturation.
        ``memory`` is what the previous step returned (`initial_memory` at ``k = 0``): the
        warm-start bases of active-set pairs."""

    def control(self, x, r, ff, memory):
        """The kind's law, saturation onto the box ``U`` (`Status.SATURATED`), and for safe
        variants the projection onto ``S(x)`` (`Status.FILTERED`, `Status.EMPTY`); a NaN or inf
        in ``x`` or ``u`` sets `Status.NON_FINITE`."""
        law = self.law_input(x, r, ff, memory)
        lower, upper = self.box.lower, self.box.upper
        u = jnp.clip(law.u, lower, upper)
        tol = tolerance(x.dtype, 1.0 + jnp.max(jnp.abs(upper - lower)))
        status = jnp.where(jnp.any(jnp.abs(u - law.u) > tol), int(Status.SATURATED), 0)
        status = status | jnp.where(law.infeasible, int(Status.INFEASIBLE), 0) | jnp.where(law.maxed, int(Status.MAX_PIVOTS), 0)
        if self.safety is not None:
            res = apply_filter(self.safety, x, u)
            u = res.u
            status = status | jnp.where(res.changed, int(Status.FILTERED), 0) | jnp.where(res.empty, int(Status.EMPTY), 0)
        status = status | non_finite_bit(x, u)
        info = StepInfo(
            c=law.c, status=status.astype(STATUS_DTYPE), pivots=law.pivots.astype(jnp.int16), pair=law.pair.astype(jnp.int8)
        )
        return u, info, law.memory

    def initial_memory(self) -> tuple:
        """The law's memory at ``k = 0``: per pair, the cold basis of an active-set solve (None
        for the closed form)."""
        n = np.shape(self.A)[-1]
        return tuple(
            pair.initial_memory(
                np.shape(self.sets[i].g)[-1], np.shape(self.sets[i + 1].g)[-1], n, jnp.asarray(self.sets[i].g).dtype
            )
            for i, pair in enumerate(self.pairs)
        )

    @property
    def domain(self) -> Polytope:
        """``Omega_v``: the states the controller is designed for (and the safe set)."""
        return self.sets[0]

    @property
    def horizon(self) -> int:
        return self.laws[0].horizon

    @property
    def tail(self) -> str:
        """What the laws assume of the reference past its end: ``"zero"`` or ``"hold"`` (`TrackingProblem`)."""
        return self.laws[0].tail

    @property
    def safe(self) -> bool:
        return self.safety is not None

    @property
    def robust(self) -> bool:
        """Designed for a disturbance set ``W`` (robust sets and filter)."""
        return self.w_vertices is not None

    def _set(self, name: str) -> Polytope:
        return self.sets[self.SET_NAMES.index(name)]

    def _law(self, name: str) -> TrackingLQR:
        return self.laws[self.LAW_NAMES.index(name)]

    @property
    def omega_low(self) -> Polytope:
        return self._set("low")


def _blend(outer: TrackingLQR, l_outer, inner: TrackingLQR, l_inner, x, z, c):
    """``c kappa_a(x_a) + (1-c) kappa_b(x_b)`` with ``z = c x_a``: ``Ka z + c la + Kb (x - z) + (1-c) lb``."""
    return matvec(outer.K, z) + c * l_outer + matvec(inner.K, x - z) + (1.0 - c) * l_inner


def _offsets(i: int, x, r):
    """Pair ``i``: the outer set is unshifted for ``i = 0`` (``Omega_v``), else shifted by ``r``."""
    return (jnp.zeros_like(x) if i == 0 else r), r


def _solve(ctrl, i: int, x, r, memory) -> PairResult:
    """Pair ``i`` by its own solve (`icjax.pairs.Pair.solve`)."""
    po, io = _offsets(i, x, r)
    return ctrl.pairs[i].solve(ctrl.sets[i], po, ctrl.sets[i + 1], io, x, memory)


def _chain(ctrl: "_Interpolating", x, r, memory):
    """Solve every pair; return the index of the deciding pair (innermost feasible, else 0),
    its ``(c, z)`` with the fallback ``(1, x)`` folded into pair 0, whether any is feasible,
    whether a solve hit its pivot limit, and the pairs' memory for the next step."""
    sols = [_solve(ctrl, i, x, r, mem) for i, mem in enumerate(memory)]
    ok0 = sols[0].feasible
    c, z = jnp.where(ok0, sols[0].c, 1.0), jnp.where(ok0, sols[0].z, x)
    chosen, cs, zs = jnp.zeros((), jnp.int32), [c], [z]
    for i, s in enumerate(sols[1:], start=1):
        chosen = jnp.where(s.feasible, i, chosen)
        cs.append(s.c)
        zs.append(s.z)
    feasible = jnp.any(jnp.stack([s.feasible for s in sols]))
    maxed = jnp.any(jnp.stack([s.maxed for s in sols]))
    pivots = sum(s.pivots for s in sols)
    return chosen, cs, zs, feasible, maxed, tuple(s.memory for s in sols), pivots


class _Interpolating(DesignedController):
    """IC and eIC: the chain law of the module docstring over ``SET_NAMES`` (= ``LAW_NAMES``)."""

    def law_input(self, x, r, ff, memory) -> LawOutput:
        chosen, cs, zs, feasible, maxed, memory, pivots = _chain(self, x, r, memory)
        u = None
        for i, (c, z) in enumerate(zip(cs, zs)):
            ui = _blend(self.laws[i], ff[i], self.laws[i + 1], ff[i + 1], x, z, c)
            u = ui if u is None else jnp.where(chosen == i, ui, u)
        c = jnp.stack([jnp.where(chosen == i, ci, 0.0) for i, ci in enumerate(cs)])
        # a solve at its pivot limit is not feasible: the low-gain fallback, flagged MAX_PIVOTS
        return LawOutput(
            u=u,
            c=c[0] if len(cs) == 1 else c,
            infeasible=~feasible & ~maxed,
            maxed=maxed,
            memory=memory,
            pivots=pivots,
            pair=chosen,
        )

    @property
    def omega_high(self) -> Polytope:
        return self._set("high")

    @property
    def high(self) -> TrackingLQR:
        return self._law("high")

    @property
    def low(self) -> TrackingLQR:
        return self._law("low")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ICController(_Interpolating):
    """Interpolating control with two sets (Section IV): ``Omega_v`` (low gain) and ``Omega_o``
    (high gain, shifted by the reference); ``pair`` solves LP (24)-(27) in closed form."""

    LAW_NAMES: ClassVar[tuple] = ("low", "high")
    SET_NAMES: ClassVar[tuple] = ("low", "high")

    @property
    def pair(self):
        """The `icjax.pairs.Pair` of LP (24)-(27) (closed form or active set)."""
        return self.pairs[0]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EICController(_Interpolating):
    """eIC with three sets ``Omega_v > Omega_s > Omega_o`` (eq. (31) corrected): ``pair_low_mid``
    solves LP (32)-(35), ``pair_mid_high`` LP (38)-(41); ``c = (c1, c2)``."""

    LAW_NAMES: ClassVar[tuple] = ("low", "mid", "high")
    SET_NAMES: ClassVar[tuple] = ("low", "mid", "high")

    @property
    def omega_mid(self) -> Polytope:
        return self._set("mid")

    @property
    def mid(self) -> TrackingLQR:
        return self._law("mid")

    @property
    def pair_low_mid(self) -> Pair:
        return self.pairs[0]

    @property
    def pair_mid_high(self) -> Pair:
        return self.pairs[1]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SaturatedLQR(DesignedController):
    """The tracking LQR ``u = clip(K x + l_k)`` (eq. (8)) alone: the baseline without interpolation.

    ``omega_low`` (the invariant set of the low-gain weights) is the safe variant's set and the
    admissible region for references; the law itself does not use it.
    """

    LAW_NAMES: ClassVar[tuple] = ("law",)
    SET_NAMES: ClassVar[tuple] = ("low",)

    def law_input(self, x, r, ff, memory) -> LawOutput:
        false = jnp.zeros((), bool)
        return LawOutput(
            u=matvec(self.laws[0].K, x) + ff[0],
            c=jnp.zeros((), x.dtype),
            infeasible=false,
            maxed=false,
            memory=memory,
            pivots=jnp.zeros((), jnp.int32),
            pair=jnp.full((), -1, jnp.int32),
        )

    @property
    def law(self) -> TrackingLQR:
        return self.laws[0]


class Decomposition(NamedTuple):
    """``x = c outer + (1 - c) inner`` on the deciding pair ``pair`` (IC: always 0; eIC: 1 when
    ``x - r in Omega_s``), with ``outer`` in its set (shifted by ``r`` unless ``pair = 0``) and
    ``inner - r`` in the next set. Where ``c = 0``, ``outer`` is its set's offset; where
    ``c = 1``, ``inner = r``. If not ``feasible``: ``c = 1``, ``outer = x`` (the fallback)."""

    pair: jax.Array
    c: jax.Array
    outer: jax.Array
    inner: jax.Array
    feasible: jax.Array


def decompose(ctrl: _Interpolating, x, r) -> Decomposition:
    """The optimal decomposition of ``x`` for reference sample ``r`` (pure JAX, cold start)."""
    chosen, cs, zs, feasible, _, _, _ = _chain(ctrl, x, r, ctrl.initial_memory())
    c = jnp.stack(cs)[chosen]
    z = jnp.stack(zs)[chosen]
    tiny = jnp.finfo(x.dtype).tiny ** 0.5
    has_outer, has_inner = c > tiny, c < 1.0 - tiny
    outer_default = jnp.where(chosen == 0, jnp.zeros_like(x), r)
    outer = jnp.where(has_outer, z / jnp.where(has_outer, c, 1.0), outer_default)
    inner = jnp.where(has_inner, (x - z) / jnp.where(has_inner, 1.0 - c, 1.0), r)
    return Decomposition(pair=chosen, c=c, outer=outer, inner=inner, feasible=feasible)
