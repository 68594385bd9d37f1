"""C99 code for the online law of every JAX controller: fixed cost, no allocation, double or float.

`export_c` writes ``NAME.h`` and ``NAME.c``: the controller's arrays as ``static const`` data
and one function

    int NAME_step(const T x[NAME_NX], const T preview[(NAME_NP + 1) * NAME_NX], T u[NAME_NU]);

with ``preview = (r_k, r_{k+1}, ..., r_{k+N})``, zero past the end of the reference, returning
the `Status` bits (1 saturated, 2 LP infeasible and fallback used, 4 filter changed the input,
8 safe set empty, 32 pivot limit of the active set, 64 a NaN or inf in the state or the input:
its IEEE exponent bits, integer operations, not counted as floating-point ones). The C code is the same maths as the JAX law (`icjax.step`), read through
the controller protocol (laws, chain of sets and pairs, box, filter):

1. feedforward of every law over the preview window, ``l_k = sum_{i=1}^N Lbar_i r_{k+i}``
   (eq. (12) with the truncation of the DESIGN conventions; the JAX code runs the equivalent
   backward recursion over the whole reference), each sample's ``n`` products summed directly
   and the ``N`` samples' partial sums with Kahan's compensation: the sum's rounding error is a
   few units of ``sum |Lbar_i r_{k+i}|`` at any ``N`` (on the Crazyflie's two axes at N = 800
   in float, where neither the clip nor the filter acts, 5e-7 of the input bound from the
   float64 law, the plain running sum 9e-6; ISO C without -ffast-math keeps the compensation:
   no reassociation);
2. IC/eIC: the closed-form coefficient of every pair (LP (24)-(27), (32)-(35), (38)-(41)), its
   cells, the innermost feasible pair's convex combination of tracking laws, the low-gain
   fallback; the saturated LQR: ``K x + l_k``;
3. the clip onto the box ``U``;
4. safe variants: the projection onto ``S(x)`` (an interval for ``m = 1``, the enumeration of
   candidate active sets for ``m = 2, 3``).

Every loop runs over a fixed size of the design (no data-dependent trip count); the header
states the worst-case operation count, by kind (`operation_counts`: multiplications,
additions, divisions, comparisons). The closed form keeps no per-facet array: it passes over
the facets twice (the coefficient, then the feasibility at it), and the one-input filter over
its rows twice (their scale, then the interval), so the stack of a step is a few hundred bytes
whatever the facet and row counts. Only ``<math.h>`` is used (``HUGE_VAL``).

The C is one copy of the law for every *part* of the controller: each part is a ``static const
struct part`` of its sizes (``n``, ``m``, ``N``, the laws, the pairs), its offsets in the state,
preview rows and input, and pointers to its arrays (and to a ``struct`` of its pair kind's
data and one of its filter's), which the functions read through C99 variably modified pointers
of the part's own sizes (``const T (*lbar)[np][nu][nx]``); their local arrays have the largest
part's sizes (``MAX_NX``, ...), so no frame is of variable size. One designed controller is one
part; an `icjax.decoupled` controller is one part per controller, and ``NAME_step`` runs them
in order over the concatenated state, input and reference (each part on its block, the preview
rows with the stride of the full state, the first ``N_i + 1`` rows where the horizons differ)
and ORs their status bits. Its operation count and data size are the sums of the parts'.

The templates are package data (``icjax/_c``): ``step.c`` (the law, the filter, the parts'
loop) and one file per pair kind, ``<SOLVER>.c`` (`icjax.pairs`), with its ``struct <SOLVER>``
and ``<SOLVER>_solve``; only the kinds the parts use are written. ``data_bytes`` counts the
arrays; the parts' descriptions (their ints and pointers) come on top and the header says how
many. The operation count (`operation_counts`) is checked against the generated code by the
tests: compiled as C++ with a real type that counts its operations, on worst-case inputs.
"""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from ._controllers import JaxController
from ._decoupled import DecoupledController
from ._lqr import gains_of
from ._trajectory import Status
from .pairs import OPERATION_KINDS, operations

__all__ = ["export_c", "operation_count", "operation_counts", "OPERATION_KINDS"]

#: the C templates (package data): the online law, filled in by `_Code`, and the pair kinds'
_C = Path(__file__).parent / "_c"
_TEMPLATE = (_C / "step.c").read_text()

#: the status bits of the C step, one macro per `Status` flag (the same values)
_STATUS_FLAGS = tuple(flag for flag in Status if flag)


def _status_macros(prefix: str) -> str:
    """``#define PREFIX_NAME value`` for every `Status` flag."""
    return "".join(f"#define {prefix}{flag.name} {int(flag)}\n" for flag in _STATUS_FLAGS)


def _literal(value, precision: str) -> str:
    if precision == "double":
        return repr(float(value))
    return f"{float(np.float32(value))!r}f"


def _braces(a, precision: str, depth: int = 0) -> str:
    """A nested C initialiser of ``a``; the innermost rows one per line."""
    a = np.asarray(a)
    if a.ndim == 0:
        return _literal(a, precision) if np.issubdtype(a.dtype, np.floating) else str(int(a))
    if a.ndim == 1:
        return "{" + ", ".join(_braces(v, precision) for v in a) + "}"
    pad = "\n" + "    " * (depth + 1)
    return "{" + pad + ("," + pad).join(_braces(v, precision, depth + 1) for v in a) + "\n" + "    " * depth + "}"


def _array(a, ctype: str, precision: str) -> tuple[str, str, int]:
    """``a`` as a C array of ``ctype``: its dimensions ``[d0][d1]...``, its initialiser and its
    size in bytes."""
    a = np.asarray(a)
    if np.issubdtype(a.dtype, np.floating):
        size = a.size * (8 if precision == "double" else 4)
    else:
        size = a.size * {"unsigned char": 1, "unsigned short": 2}.get(ctype, 4)
    return "".join(f"[{d}]" for d in a.shape), _braces(a, precision), size


def _pair_kind(ctrl):
    """The one `icjax.pairs.Pair` kind of ``ctrl``'s pairs (the C step is generated for one)."""
    kinds = {type(p) for p in ctrl.pairs}
    if len(kinds) != 1:
        raise ValueError(f"export_c: the pairs of one controller must be of one kind, got {sorted(k.__name__ for k in kinds)}")
    return kinds.pop()


def _counts(ctrl) -> np.ndarray:
    """Worst-case operations (`operations`) of one part's ``part_step`` (icjax/_c/step.c): the
    feedforward, ``L m N`` samples of ``n`` products and Kahan's four additions; every pair
    solved (its kind's `c_operations`) and blended, or ``K x + l``; the clip; the filter's
    rows ``h = h0 - H x`` and the interval (``m = 1``) or the ``T + 1`` candidates."""
    n, m = np.shape(ctrl.B)
    N, L = ctrl.horizon, len(ctrl.laws)
    ops = L * m * N * operations(mul=n, add=n + 3)  # the feedforward: n products per sample, Kahan's sum
    if ctrl.pairs:
        blend = m * (n * operations(mul=2, add=3) + operations(mul=2, add=4))
        ops = ops + len(ctrl.pairs) * (_pair_kind(ctrl).c_operations(ctrl) + blend)  # every pair is solved, and blended
    else:
        ops = ops + m * operations(mul=n, add=n + 1)  # K x + l
    ops = ops + m * operations(mul=1, add=3, cmp=6)  # the clip onto U and its flag
    if ctrl.safety is not None:
        p = np.shape(ctrl.safety.G)[0]
        T = np.shape(ctrl.safety.cand_rows)[0]
        ops = ops + p * operations(mul=n, add=n + 1, cmp=2) + operations(mul=1, add=1)  # h = h0 - H x, tol
        if m == 1:  # the interval, h recomputed
            ops = ops + p * operations(mul=n, add=n + 1, div=1, cmp=3) + operations(add=1, cmp=4)
        else:  # u itself and every candidate active set
            cand = (
                m * m * operations(mul=3, add=2) + p * operations(mul=m, add=m + 1, cmp=1) + operations(mul=m, add=2 * m, cmp=1)
            )
            ops = ops + (T + 1) * cand
        ops = ops + m * operations(add=1, cmp=2)  # the change flag
    return ops


def operation_counts(ctrl: JaxController) -> dict:
    """Worst-case floating-point operations of one C step, by kind (`OPERATION_KINDS`):
    ``{"mul": .., "add": .., "div": .., "cmp": ..}`` (a decoupled controller: the sums over
    its parts). Counted from the generated code, every loop at its fixed trip count and every
    branch at its costlier side; the integer work (indices, the status bits) is not counted.
    tests/test_export_c.py checks it against that code, compiled as C++ with a number type that
    counts: exact on the designs whose worst case one input reaches, a bound on the others."""
    ctrl = jax.device_get(ctrl)
    if isinstance(ctrl, DecoupledController):
        total = sum(_counts(p) for p in ctrl.parts)
    else:
        total = _counts(ctrl)
    return {k: int(v) for k, v in zip(OPERATION_KINDS, total)}


def operation_count(ctrl: JaxController) -> int:
    """Worst-case floating-point operations (multiplications, additions, divisions,
    comparisons) of one C step: the sum of `operation_counts` (a decoupled controller: the
    sum over its parts)."""
    return sum(operation_counts(ctrl).values())


def _describe(counts: dict) -> str:
    return (
        f"{counts['mul']} multiplications, {counts['add']} additions/subtractions, {counts['div']} divisions, "
        f"{counts['cmp']} comparisons"
    )


_EXAMPLE = r"""/* {name}_example.c: the closed loop x+ = A x + B u of {name}_step along a reference, and J of
 * eq. (1). Generated by icjax; build: cc -std=c99 -O2 {name}_example.c {name}.c -o example */
#include <stdio.h>
#include "{name}.h"

#define M {M}
typedef {name}_real T;
static const T A[{n}][{n}] = {A};
static const T B[{n}][{m}] = {B};
static const T Q[{n}][{n}] = {Q};
static const T R[{m}][{m}] = {R};
static const T REF[M + 1][{n}] = {ref};

int main(void)
{{
    T x[{n}] = {x0}, preview[({up}_NP + 1) * {up}_NX], u[{m}], J = 0;
    int k, i, j, l, flagged = 0;
    for (k = 0; k <= M; ++k) {{
        T e[{n}];
        for (i = 0; i < {n}; ++i) e[i] = x[i] - REF[k][i];
        for (i = 0; i < {n}; ++i)
            for (j = 0; j < {n}; ++j) J += e[i] * Q[i][j] * e[j];
        if (k == M) break;
        for (l = 0; l <= {up}_NP; ++l)  /* r_k .. r_(k+N), zero past the end */
            for (i = 0; i < {n}; ++i) preview[l * {n} + i] = k + l <= M ? REF[k + l][i] : 0;
        flagged += {name}_step(x, preview, u) != 0;
        for (i = 0; i < {m}; ++i)
            for (j = 0; j < {m}; ++j) J += u[i] * R[i][j] * u[j];
        {{
            T next[{n}];
            for (i = 0; i < {n}; ++i) {{
                next[i] = 0;
                for (j = 0; j < {n}; ++j) next[i] += A[i][j] * x[j];
                for (j = 0; j < {m}; ++j) next[i] += B[i][j] * u[j];
            }}
            for (i = 0; i < {n}; ++i) x[i] = next[i];
        }}
    }}
    printf("J = %.6f (%d steps with status bits set)\n", (double)J, flagged);
    return 0;
}}
"""


def _lines(items, indent: str, width: int = 110) -> str:
    """``items`` joined by ", " into lines of at most ``width`` characters, each ending with ","."""
    lines, line = [], ""
    for item in items:
        if line and len(indent) + len(line) + len(item) + 2 > width:
            lines.append(line)
            line = ""
        line = f"{line} {item}," if line else f"{item},"
    return "".join(f"{indent}{text}\n" for text in lines + [line] if text)


def _initializer(values: dict, indent: str = "") -> str:
    """The designated initialiser ``{.member = value, ...}``, in the order of ``values`` (the
    template's declaration order, which C++ requires)."""
    return "{\n" + _lines([f".{k} = {v}" for k, v in values.items()], indent + "    ") + indent + "}"


class _Members(NamedTuple):
    """A struct's members as C values, the arrays they point at (C text) and what they weigh."""

    values: dict
    arrays: str
    bytes: int  # the arrays'
    shared: int  # bytes of them that another member's array holds already (written once)
    sizes: dict  # the int members
    pointers: int


def _members(prefix: str, members: dict, ctypes: dict, precision: str, written: dict) -> _Members:
    """The C of a struct's ``members``: an int is a size, None a null pointer, a str the C text
    of an address (another struct), an array ``static const`` data named ``PREFIX_MEMBER`` (its
    C type from ``ctypes``, default ``T``) whose first element the member points at. An array
    equal to one in ``written`` (``{(ctype, dims, initialiser): name}``, filled in here) is not
    written again: e.g. the identical laws of two axes are stored once."""
    values, arrays, nbytes, shared, sizes = {}, [], 0, 0, {}
    for key, value in members.items():
        if isinstance(value, (int, np.integer)):
            values[key] = str(int(value))
            sizes[key] = int(value)
        elif value is None or isinstance(value, str):
            values[key] = value or "0"
        else:
            ctype = ctypes.get(key, "T")
            dims, init, size = _array(value, ctype, precision)
            name = written.setdefault((ctype, dims, init), f"{prefix}_{key.upper()}")
            if name == f"{prefix}_{key.upper()}":
                arrays.append(f"static const {ctype} {name}{dims} = {init};\n")
            else:
                shared += size
            nbytes += size
            values[key] = f"&{name}" + "[0]" * np.ndim(value)
    return _Members(values, "".join(arrays), nbytes, shared, sizes, len(values) - len(sizes))


def _filter_members(ctrl) -> dict:
    """The members of ``struct filter`` (icjax/_c/step.c) of a safe controller: ``m = 1`` is an
    interval and stores no candidates."""
    f, several = ctrl.safety, np.shape(ctrl.B)[1] > 1
    return dict(
        nf=np.shape(f.G)[0],
        nt=np.shape(f.cand_rows)[0] if several else 0,
        g=f.G,
        h=f.H,
        h0=f.h0,
        cand_rows=np.asarray(f.cand_rows, np.int32) if several else None,
        cand_mask=np.asarray(f.cand_mask, float) if several else None,
        cand_pinv=f.cand_pinv if several else None,
        cand_proj=f.cand_proj if several else None,
    )


class _Part:
    """Part ``index`` of the C step: ``ctrl`` (one designed controller) on the blocks of the
    state and the input that start at ``x0`` and ``u0``; ``written`` the arrays of the parts
    before it (`_members`). ``data``: its arrays and the structs of its pair kind's data and of
    its filter; ``bounds``: the sizes that bound the step's local arrays; ``bytes``: its
    arrays', ``shared`` of them written once for an earlier array; ``sizes`` (the int members),
    ``pointers``: its structs' members, but the pointers to them (`initializer`)."""

    def __init__(self, ctrl, index: int, x0: int, u0: int, precision: str, written: dict):
        n, m = np.shape(ctrl.B)
        self.ctrl, self.index, self.N, self.precision, self.written = ctrl, index, ctrl.horizon, precision, written
        self.kind = _pair_kind(ctrl) if ctrl.pairs else None
        self.filter = None if not ctrl.safe else "enumeration" if m > 1 else "interval"
        self.bounds = {"NX": n, "NU": m, "NLAWS": len(ctrl.laws)}
        self.data, self.bytes, self.shared, self.sizes, self.pointers = "", 0, 0, {}, 0
        own = dict(
            nx=n,
            nu=m,
            np=self.N,
            nlaws=len(ctrl.laws),
            npairs=len(ctrl.pairs),
            x0=x0,
            u0=u0,
            lbar=np.stack([np.asarray(gains_of(law))[1:] for law in ctrl.laws]),  # (L, N, m, n)
            k=np.stack([np.asarray(law.K) for law in ctrl.laws]),
            lower=np.asarray(ctrl.box.lower),
            upper=np.asarray(ctrl.box.upper),
        )
        self.values = self._add(None, f"p{index}", own, {})
        if self.kind is not None:
            members, ctypes = self.kind.c_data(ctrl, precision)
            self.bounds.update({k.upper(): v for k, v in members.items() if isinstance(v, (int, np.integer))})
            self._add(self.kind.SOLVER, f"p{index}", members, ctypes)
        if self.filter is not None:
            members = _filter_members(ctrl)
            if self.filter == "enumeration":  # the interval keeps no per-row array
                self.bounds["NF"] = members["nf"]
            self._add("filter", f"p{index}_FILTER", members, {"cand_rows": "int"})

    def _add(self, tag, prefix: str, members: dict, ctypes: dict) -> dict:
        """The arrays of ``members`` and (``tag`` not None) ``static const struct TAG pI_TAG``
        of them; its members' C values."""
        s = _members(prefix, members, ctypes, self.precision, self.written)
        self.data += s.arrays
        if tag is not None:
            self.data += f"static const struct {tag} p{self.index}_{tag} = {_initializer(s.values)};\n"
        self.bytes, self.shared, self.pointers = self.bytes + s.bytes, self.shared + s.shared, self.pointers + s.pointers
        self.sizes = {**self.sizes, **s.sizes}
        return s.values

    def initializer(self, kinds) -> str:
        """Its ``struct part``'s initialiser: a pointer per pair kind of the export (0 but its
        own), then its filter's."""
        pairs = {k.SOLVER: f"&p{self.index}_{k.SOLVER}" if k is self.kind else "0" for k in kinds}
        return _initializer({**self.values, **pairs, "filter": f"&p{self.index}_filter" if self.filter else "0"}, "    ")

    def title(self) -> str:
        return f"{type(self.ctrl).__name__}{' (safe)' if self.ctrl.safe else ''}"

    def details(self) -> str:
        """What the header's comment says of it: weights, sets, pairs and filter."""
        ctrl = self.ctrl
        weights = "; ".join(
            f"{k}: Q = {np.asarray(q).tolist()}, R = {np.asarray(r).tolist()}" for k, (q, r) in ctrl.weights.items()
        )
        facets = ", ".join(f"{s}: {P.n_facets}" for s, P in zip(ctrl.SET_NAMES, ctrl.sets))
        pairs = "; ".join(", ".join(f"{k} {v}" for k, v in p.describe().items()) for p in ctrl.pairs) or "none"
        flt = f"rows {np.shape(ctrl.safety.G)[0]}, candidates {np.shape(ctrl.safety.cand_rows)[0]}" if ctrl.safe else "none"
        return f"Weights: {weights}.\nInvariant sets (facets): {facets}; interpolation pairs: {pairs};\n  safety filter: {flt}.\n"


def _solve(kinds) -> str:
    """The body of ``solve_pair`` (icjax/_c/step.c): the solve of the kind whose data the part
    has, the last kind's without a test (a part with pairs has one kind's data)."""
    calls = [f"return {k.SOLVER}_solve(part->{k.SOLVER}, NX_OF(part), p, x, po, io, c, z);\n" for k in kinds]
    return "".join(f"    if (part->{k.SOLVER}) {call}" for k, call in zip(kinds[:-1], calls)) + f"    {calls[-1]}"


def _kind_template(kind) -> str:
    """The C of a pair kind: ``icjax/_c/<SOLVER>.c``, its ``struct`` and ``<SOLVER>_solve``."""
    return (_C / f"{kind.SOLVER}.c").read_text() + "\n"


def _tolerance(precision: str) -> str:
    """The literal of ``1e3`` machine epsilons of ``T`` (``(T)1e3 * EPS``, as the compiler folds it)."""
    dtype = np.float64 if precision == "double" else np.float32
    return _literal(dtype(1e3) * np.finfo(dtype).eps, precision)


class _Code:
    """The C of a controller as parts (one unless `icjax.decoupled`): the ``#define``s and the
    templates filled in with the parts' data."""

    def __init__(self, ctrl, name: str, precision: str):
        written = {}  # the arrays written so far, shared by the parts
        if isinstance(ctrl, DecoupledController):
            blocks = zip(ctrl.parts, ctrl.state_slices, ctrl.input_slices)
            self.parts = [_Part(p, i, xs.start, us.start, precision, written) for i, (p, xs, us) in enumerate(blocks)]
        else:
            self.parts = [_Part(ctrl, 0, 0, 0, precision, written)]
        kinds = list(dict.fromkeys(p.kind for p in self.parts if p.kind is not None))  # in order of use
        self.size, self.shared = sum(p.bytes for p in self.parts), sum(p.shared for p in self.parts)
        extra = len(kinds) + 1  # each struct part's pointers to its kind's data and its filter
        self.fields = (sum(len(p.sizes) for p in self.parts), sum(p.pointers + extra for p in self.parts))
        table = "".join(f"    /* part {p.index}: {p.title()} */\n    {p.initializer(kinds)},\n" for p in self.parts)
        data = "\n".join(p.data for p in self.parts) + f"\nstatic const struct part PARTS[NPARTS] = {{\n{table}}};\n"
        self.defines = self._defines(name, kinds)
        self.body = (
            _TEMPLATE.replace("@STATUS@", _status_macros("ST_"))
            .replace("@TOLF@", _tolerance(precision))
            .replace("@PAIRS@", "".join(_kind_template(k) for k in kinds))
            .replace("@PAIR_MEMBERS@", "".join(f"    const struct {k.SOLVER} *{k.SOLVER};\n" for k in kinds))
            .replace("@SOLVE@", _solve(kinds) if kinds else "")
            .replace("@DATA@", data)
            .replace("@CALLS@", "".join(f"    status |= part_step(&PARTS[{p.index}], x, preview, u);\n" for p in self.parts))
            .replace("@NAME@", name)
            .replace("@UP@", name.upper())
        )

    def _defines(self, name: str, kinds) -> str:
        """The parts' count; each size as ``NX_OF(s)``, ...: a constant where every part (with that
        struct) has the same, so that the compiler unrolls its loops, else read from the struct;
        the largest of the sizes that bound local arrays (``MAX_...``); the code the parts need
        (the rest is left out: no unused function)."""
        values, bounds = {}, {}
        for part in self.parts:
            for key, value in part.sizes.items():
                values.setdefault(key, set()).add(value)
            for key, value in part.bounds.items():
                bounds[key] = max(bounds.get(key, 0), int(value))
        filters = {p.filter for p in self.parts}
        flags = dict(
            HAS_PAIRS=bool(kinds),
            HAS_FILTER=filters != {None},
            HAS_INTERVAL="interval" in filters,
            HAS_ENUMERATION="enumeration" in filters,
        )
        return (
            f"#define NPARTS {len(self.parts)}\n#define NXS {name.upper()}_NX  /* the stride of the preview's rows */\n"
            + "".join(f"#define {k.upper()}_OF(s) {v.pop() if len(v) == 1 else f'((s)->{k})'}\n" for k, v in values.items())
            + "".join(f"#define MAX_{k} {v}\n" for k, v in bounds.items())
            + "".join(f"#define {k} {int(v)}\n" for k, v in flags.items())
        )


def _header(name: str, up: str, comment: str, n: int, m: int, N: int, precision: str) -> str:
    return (
        comment + f"#ifndef {up}_H\n#define {up}_H\n\n"
        f"#define {up}_NX {n}\n#define {up}_NU {m}\n#define {up}_NP {N}\n"
        + _status_macros(f"{up}_")
        + f"typedef {precision} {name}_real;\n\n"
        f"/* u = the input at state x; preview = r_k, r_(k+1), ..., r_(k+N), zero past the end of the\n"
        f" * reference. Returns the status bits above. */\n"
        f"int {name}_step(const {name}_real x[{up}_NX], const {name}_real preview[({up}_NP + 1) * {up}_NX], "
        f"{name}_real u[{up}_NU]);\n\n#endif\n"
    )


def _footer(name: str, code: _Code, counts: dict, precision: str) -> str:
    ints, pointers = code.fields
    return (
        f" * Data: {code.size} bytes of static const {precision} (and int) arrays"
        + (f" ({code.shared} B of them equal to other arrays, written once)" if code.shared else "")
        + "; the parts' structs\n"
        f" *   (sizes and pointers to the arrays) add {ints} ints and {pointers} pointers, "
        f"{4 * (ints + pointers)} bytes with 4-byte ints and pointers.\n"
        f" * Worst-case cost of {name}_step: {sum(counts.values())} floating-point operations ({_describe(counts)}),\n"
        + (
            " *   no allocation, no data-dependent loop bounds, no global mutable state."
            if all(p.kind is None or p.kind.C_FIXED_COST for p in code.parts)
            else " *   no allocation, no global mutable state; bounded loops (the facet walk's: its cost varies with\n"
            " *   x up to this bound)."
        )
        + " The feedforward\n"
        " *   sums are compensated (Kahan): their error does not grow with the preview length.\n"
        " */\n"
    )


def _comment(ctrl, code: _Code, name: str, counts: dict, precision: str) -> str:
    """The comment that opens both files: the design, its data and its worst-case cost."""
    today = datetime.date.today().isoformat()
    n, m = np.shape(ctrl.B)
    if not isinstance(ctrl, DecoupledController):
        (part,) = code.parts
        intro = (
            f"/* {name}: {part.title()}, generated by icjax on {today}.\n"
            f" * Plant: n = {n} states, m = {m} inputs; preview N = {part.N} (the feedforward window).\n"
            + "".join(f" * {line}\n" for line in part.details().splitlines())
        )
        return intro + _footer(name, code, counts, precision)
    lines = "".join(
        f"Part {p.index}: {p.title()}, states {xs.start}..{xs.stop - 1}, inputs {us.start}..{us.stop - 1}, "
        f"preview N = {p.N}, {operation_count(p.ctrl)} operations, {p.bytes} bytes.\n"
        + "".join(f"  {line}\n" for line in p.details().splitlines())
        for p, xs, us in zip(code.parts, ctrl.state_slices, ctrl.input_slices)
    )
    intro = (
        f"/* {name}: DecoupledController of {len(code.parts)} parts, generated by icjax on {today}.\n"
        f" * Plant: n = {n} states, m = {m} inputs; preview N = {ctrl.horizon} (the longest part's window). Each part\n"
        f" *   acts on its block of x, of the preview rows and of u; the status is the OR of the parts'.\n"
        + "".join(f" * {line}\n" for line in lines.splitlines())
    )
    return intro + _footer(name, code, counts, precision)


def _emit(ctrl, name: str, precision: str):
    """``(header, source, size, counts)`` of a controller: one part, or one per decoupled part."""
    n, m = np.shape(ctrl.B)
    code, counts = _Code(ctrl, name, precision), operation_counts(ctrl)
    comment = _comment(ctrl, code, name, counts, precision)
    header = _header(name, name.upper(), comment, n, m, ctrl.horizon, precision)
    source = (
        comment
        + f'#include <math.h>\n#include <stdint.h>\n#include <string.h>\n#include "{name}.h"\n\n#define T {name}_real\n'
        + code.defines
        + "\n"
        + code.body
    )
    return header, source, code.size, counts


def _example_inputs(reference, x0, n: int):
    """``(r, x0)`` of the example program, checked: a finite ``(M+1, n)`` reference, ``M >= 1``,
    and a finite start ``(n,)`` (default 0); ``(None, None)`` without a reference (then ``x0``
    must be None: it would be ignored)."""
    if reference is None:
        if x0 is not None:
            raise ValueError("x0 is the example program's start: it needs reference=")
        return None, None
    r = np.asarray(reference, dtype=float)
    if r.ndim != 2 or r.shape[1] != n or len(r) < 2:
        raise ValueError(f"reference must have shape (M+1, {n}) with M >= 1, got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reference contains NaN or inf")
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    if not np.all(np.isfinite(x0)):
        raise ValueError("x0 contains NaN or inf")
    return r, x0


def export_c(
    controller: JaxController, directory, name: str = "icjax_ctrl", precision: str = "double", reference=None, x0=None
) -> dict:
    """Write ``NAME.h`` and ``NAME.c``: the controller's online law as plain C99.

    Parameters
    ----------
    controller : JaxController
        IC, eIC or saturated LQR, safe or not (one design, not a stack), or an
        `icjax.decoupled` controller of them: one ``NAME_step`` over the concatenated state,
        preview rows and input (module docstring).
    directory : str or Path
        Created if missing.
    name : str
        A C identifier: the prefix of the files, the macros and the step function.
    precision : {"double", "float"}
        The type ``T`` of the generated code and data.
    reference : array (M+1, n), optional
        Also write ``NAME_example.c``: a ``main`` that runs the closed loop from ``x0``
        (default 0) along this reference in C and prints J of eq. (1).
    x0 : array (n,), optional
        The example's start (only with ``reference``).

    Every argument is checked before anything is written: a ``TypeError`` for a controller that
    is not a JAX controller, a ``ValueError`` for a name that is not a C identifier, another
    precision, a stack of designs, a reference that is not a finite ``(M+1, n)`` array or an
    ``x0`` that is not a finite ``(n,)`` one (or is given without a reference).

    Returns
    -------
    dict
        ``header``, ``source`` (and ``example``) paths, ``data_bytes``, ``operations`` (the
        worst case per step) and ``operation_counts`` (the same by kind, `operation_counts`).
    """
    if not isinstance(controller, JaxController):
        raise TypeError(f"export_c: expected a JAX controller, got {type(controller).__name__}")
    if precision not in ("double", "float"):
        raise ValueError(f"precision must be 'double' or 'float', got {precision!r}")
    if not isinstance(name, str) or not name.isidentifier() or not name.isascii():
        raise ValueError(f"name must be a C identifier (a str), got {name!r}")
    if np.ndim(controller.A) != 2:
        raise ValueError("export_c: a stack of controllers cannot be exported; export each design")
    ctrl = jax.device_get(controller)
    n, m = np.shape(ctrl.B)
    r, x0 = _example_inputs(reference, x0, n)  # checked before anything is written
    header, source, size, counts = _emit(ctrl, name, precision)
    up = name.upper()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / f"{name}.h").write_text(header)
    (directory / f"{name}.c").write_text(source)
    out = {
        "header": directory / f"{name}.h",
        "source": directory / f"{name}.c",
        "data_bytes": size,
        "operations": sum(counts.values()),
        "operation_counts": counts,
    }
    if r is not None:
        text = _EXAMPLE.format(
            name=name,
            up=up,
            M=len(r) - 1,
            n=n,
            m=m,
            A=_braces(ctrl.A, precision),
            B=_braces(ctrl.B, precision),
            Q=_braces(ctrl.Q, precision),
            R=_braces(ctrl.R, precision),
            ref=_braces(r, precision),
            x0=_braces(x0, precision),
        )
        (directory / f"{name}_example.c").write_text(text)
        out["example"] = directory / f"{name}_example.c"
    return out
