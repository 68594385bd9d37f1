"""The interpolation-pair protocol: what every solve of LP (24)-(27) provides.

A controller's chain of sets ``S_0 > S_1 > ... > S_L`` has one *pair* between neighbours: the
LP ``min c  s.t.  x in c (S_i + p) + (1 - c)(S_{i+1} + o)`` (IC: LP (24)-(27); eIC: (32)-(35)
and (38)-(41)). A pair kind is two objects:

* a `PairPlan`, what discovery records in a `Structure` (offline, NumPy: plain int arrays, or
  nothing but static sizes): its sizes, how to pad them to a common size (so that designs stack
  for ``vmap``), a canonical key (order and padding aside), and its assembly from the two sets;
* a `Pair`, the assembled online data (a pytree of arrays): the pure-JAX solve, its memory
  between steps (warm starts), and what the C exporter needs: the members of its C data
  (`Pair.c_data`) and the worst-case operation count of one solve (`Pair.c_operations`, which
  the tests check against the compiled C). Its C is the template ``icjax/_c/SOLVER.c``
  (package data; ``SOLVER`` the kind's ``solver=`` name): a ``struct SOLVER`` of that data and

      static int SOLVER_solve(const struct SOLVER *d, int nx, int p, const T x[],
                              const T po[], const T io[], T *c, T z[]);

  which solves pair ``p`` of a part's chain at ``x`` with the offsets ``po``, ``io`` (1 feasible,
  0 infeasible, -1 the pivot limit). Its int members (named apart from the other structs') are
  read as ``NAME_OF(d)`` (``NJ_OF(d)``: a constant where every part has the same) and bound its
  local arrays as ``MAX_NAME``.

Everything outside this package (``_structure``, ``_design``, ``_controllers``, the C exporter)
reads pairs through these methods only, so a new kind is a new module here, an entry of
`METHODS` and its C template, with no change elsewhere. Kinds do not mix within one
controller (a part of the C step has one kind's data); the parts of an `icjax.decoupled`
controller may be of different kinds.
"""

from __future__ import annotations

import abc
from typing import Any, Callable, ClassVar, NamedTuple

import jax
import numpy as np

__all__ = ["Pair", "PairPlan", "PairResult", "Method", "operations", "OPERATION_KINDS", "pad_leading"]

OPERATION_KINDS = ("mul", "add", "div", "cmp")
"""The kinds of `icjax.operation_counts`: multiplications, additions and subtractions,
divisions, comparisons (of reals: ``<``, ``>``, the tests of ``|a|``, min and max)."""


def pad_leading(a, shape, fill):
    """``a`` padded with ``fill`` at the end of its leading axes up to ``shape`` (offline padding
    of structures and pairs: the padding is inert by its ``valid`` flags)."""
    a = np.asarray(a)
    if any(s < t for s, t in zip(shape, a.shape)):
        raise ValueError(f"cannot pad an array of shape {a.shape} down to {shape}")
    out = np.full(tuple(shape) + a.shape[len(shape) :], fill, dtype=a.dtype)
    out[tuple(slice(0, t) for t in a.shape[: len(shape)])] = a
    return out


def operations(mul: int = 0, add: int = 0, div: int = 0, cmp: int = 0) -> np.ndarray:
    """An operation count by kind (`OPERATION_KINDS`) as an int array (counts add)."""
    return np.array([mul, add, div, cmp], dtype=np.int64)


class PairResult(NamedTuple):
    """One solve: ``x = z + (x - z)`` with ``z = c x_outer`` (``x_outer`` in ``S_i + p``) and
    ``x - z = (1 - c) x_inner`` (``x_inner`` in ``S_{i+1} + o``), ``c`` the smallest feasible
    coefficient; ``feasible`` False when ``x`` is outside ``conv(S_i + p, S_{i+1} + o)`` (``c``
    and ``z`` still finite), ``maxed`` when a capped solve stopped before deciding, the memory
    for the next step and the pivots taken (0 for a non-iterative solve)."""

    c: jax.Array
    z: jax.Array
    feasible: jax.Array
    maxed: jax.Array
    memory: Any
    pivots: jax.Array


class Pair(abc.ABC):
    """The assembled online data of one pair (a pytree; the solve is pure JAX)."""

    #: The ``solver=`` name of the kind (`METHODS`).
    SOLVER: ClassVar[str] = ""
    #: Whether the kind's C solve runs every loop over a fixed size of the design (else its
    #: loops are bounded, its cost varies with ``x`` up to `c_operations`)
    C_FIXED_COST: ClassVar[bool] = True

    @abc.abstractmethod
    def initial_memory(self, outer_rows: int, inner_rows: int, n: int, dtype):
        """The memory of the first step (None for a solve without memory)."""

    @abc.abstractmethod
    def solve(self, outer, outer_offset, inner, inner_offset, x, memory) -> PairResult:
        """The LP at ``x`` with the sets ``outer``, ``inner`` (`Polytope`, unit rows) shifted by
        their offsets; the pair's arrays have the dtype of ``x``."""

    @abc.abstractmethod
    def describe(self) -> dict:
        """Sizes a reader wants (offline): ``{"solver": ..., ...}``, e.g. the facet count."""

    # ------------------------------------------------------------------ C export
    @classmethod
    @abc.abstractmethod
    def c_data(cls, ctrl, precision: str = "double") -> tuple[dict, dict]:
        """For the C step of ``ctrl`` (whose pairs are all of this kind): the members of the kind's
        ``struct SOLVER`` (``icjax/_c/SOLVER.c``) in its declaration order, ``{member: value}``
        with a size (int), an array the member points at, or None (a null pointer), and the
        arrays' C types ``{member: "int" | "unsigned short" | "unsigned char"}`` (default ``T``);
        ``precision`` is the export's (``"double"`` or ``"float"``: what the data must resolve)."""

    @classmethod
    @abc.abstractmethod
    def c_operations(cls, ctrl) -> np.ndarray:
        """Worst-case operations (`operations`) of one ``SOLVER_solve`` in the C step of ``ctrl``."""


class PairPlan(abc.ABC):
    """What discovery records for one pair in a `Structure` (offline data: int arrays)."""

    @abc.abstractmethod
    def sizes(self) -> dict:
        """``{name: size}`` of the arrays that `pad` can grow (may be empty)."""

    @abc.abstractmethod
    def pad(self, sizes: dict, restack: Callable) -> "PairPlan":
        """The plan padded (inert entries) to ``sizes``; ``restack(idx)`` maps stacked vertex
        indices (outer set's, then the inner's) to those of the padded sets."""

    @abc.abstractmethod
    def key(self, name: Callable):
        """A hashable key that ignores order and padding; ``name(v)`` names stacked vertex ``v``."""

    @abc.abstractmethod
    def assemble(self, outer, V_outer, V_inner) -> Pair:
        """The `Pair` from the assembled outer set and the vertices of both (pure JAX)."""


class Method(NamedTuple):
    """A pair kind as discovery sees it: whether it needs every vertex of the sets (else only
    the inner set's support vertices along the outer rows, for nesting), and
    ``discover(V_outer, V_inner, outer) -> PairPlan``."""

    needs_vertices: bool
    discover: Callable
