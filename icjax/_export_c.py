"""C99 code for the online law of every JAX controller: fixed cost, no allocation, double or float.

`export_c` writes ``NAME.h`` and ``NAME.c``: the controller's arrays as ``static const`` data
and one function

    int NAME_step(const T x[NAME_NX], const T preview[(NAME_NP + 1) * NAME_NX], T u[NAME_NU]);

with ``preview = (r_k, r_{k+1}, ..., r_{k+N})``, zero past the end of the reference, returning
the `Status` bits (1 saturated, 2 LP infeasible and fallback used, 4 filter changed the input,
8 safe set empty). The C code is the same maths as the JAX law (`icjax.step`), read through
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

An `icjax.decoupled` controller exports as one ``NAME_step`` over the concatenated state,
input and reference: each part is the code above with its identifiers prefixed (``p0_``,
``p1_``, ...) and a ``static`` step ``NAME_part<i>_step`` that reads its block in place (the
state and input at their offsets, the preview rows with the stride of the full state, its
first ``N_i + 1`` rows when the horizons differ); ``NAME_step`` calls them in order and ORs
their status bits. Its operation count and data size are the sums of the parts'.
"""

from __future__ import annotations

import datetime
import re
from pathlib import Path

import jax
import numpy as np

from ._controllers import JaxController
from ._decoupled import DecoupledController
from ._lqr import gains_of
from ._trajectory import Status
from .pairs import OPERATION_KINDS, operations

__all__ = ["export_c", "operation_count", "operation_counts", "OPERATION_KINDS"]

#: the C template of the online law (package data), filled in by `_Code`
_TEMPLATE = (Path(__file__).parent / "_c" / "step.c").read_text()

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


def _array(name: str, a, ctype: str, precision: str) -> tuple[str, int]:
    """``static const ctype name[d0][d1]... = {...};`` and its size in bytes."""
    a = np.asarray(a)
    if np.issubdtype(a.dtype, np.floating):
        size = a.size * (8 if precision == "double" else 4)
    else:
        size = a.size * (1 if ctype == "unsigned char" else 4)
    dims = "".join(f"[{d}]" for d in a.shape)
    return f"static const {ctype} {name}{dims} = {_braces(a, precision)};\n", size


def _pair_kind(ctrl):
    """The one `icjax.pairs.Pair` kind of ``ctrl``'s pairs (the C step is generated for one)."""
    kinds = {type(p) for p in ctrl.pairs}
    if len(kinds) != 1:
        raise ValueError(f"export_c: the pairs of one controller must be of one kind, got {sorted(k.__name__ for k in kinds)}")
    return kinds.pop()


def _counts(ctrl) -> np.ndarray:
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
    branch at its costlier side; the integer work (indices, the status bits) is not counted."""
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


class _Code:
    """The C of one designed controller: its ``#define``s, its data, the template, and what
    the header's comment reports."""

    def __init__(self, ctrl, name: str, precision: str):
        n, m = np.shape(ctrl.B)
        N = ctrl.horizon
        lbar = np.stack([np.asarray(gains_of(law))[1:] for law in ctrl.laws])  # (L, N, m, n)
        data = {
            "LBAR": lbar,
            "K": np.stack([np.asarray(law.K) for law in ctrl.laws]),
            "LOWER": np.asarray(ctrl.box.lower),
            "UPPER": np.asarray(ctrl.box.upper),
        }
        NS = max(np.shape(S.g)[0] for S in ctrl.sets)
        ctypes = {"CAND_ROWS": "int"}
        pair_defines = {"NJ": 1, "NC": 1, "ACTIVE_SET": 0}
        if ctrl.pairs:
            pair_data, pair_ctypes, found = _pair_kind(ctrl).c_data(ctrl)
            data.update(pair_data)
            ctypes.update(pair_ctypes)
            pair_defines.update(found)
        Tc = 0
        if ctrl.safety is not None:
            f = ctrl.safety
            Tc = np.shape(f.cand_rows)[0]
            data.update(FG=f.G, FH=f.H, FH0=f.h0)
            if m > 1:  # the candidates of the enumeration (m = 1 is an interval)
                data.update(
                    CAND_ROWS=np.asarray(f.cand_rows, np.int32),
                    CAND_MASK=np.asarray(f.cand_mask, float),
                    CAND_PINV=f.cand_pinv,
                    CAND_PROJ=f.cand_proj,
                )
        arrays, size = [], 0
        for key, value in data.items():
            ctype = ctypes.get(key, "T")
            text, nbytes = _array(key, value, ctype, precision)
            arrays.append(text)
            size += nbytes
        self.n, self.m, self.N, self.size, self.counts = n, m, N, size, operation_counts(ctrl)
        self.ops = sum(self.counts.values())
        self.data_names = tuple(data)
        weights = "; ".join(
            f"{k}: Q = {np.asarray(q).tolist()}, R = {np.asarray(r).tolist()}" for k, (q, r) in ctrl.weights.items()
        )
        facets = ", ".join(f"{s}: {P.n_facets}" for s, P in zip(ctrl.SET_NAMES, ctrl.sets))
        pairs = "; ".join(", ".join(f"{k} {v}" for k, v in p.describe().items()) for p in ctrl.pairs) or "none"
        flt = f"rows {np.shape(ctrl.safety.G)[0]}, candidates {Tc}" if ctrl.safe else "none"
        self.kind = f"{type(ctrl).__name__}{' (safe)' if ctrl.safe else ''}"
        self.details = (
            f"Weights: {weights}.\nInvariant sets (facets): {facets}; interpolation pairs: {pairs};\n  safety filter: {flt}.\n"
        )
        self.defines = (
            f"#define NX {n}\n#define NU {m}\n#define NP {N}\n#define NLAWS {len(ctrl.laws)}\n"
            f"#define NPAIRS {len(ctrl.pairs)}\n#define NJ {pair_defines['NJ']}\n#define NC {pair_defines['NC']}\n"
            f"#define SAFE {int(ctrl.safe)}\n#define ACTIVE_SET {pair_defines['ACTIVE_SET']}\n#define NS {NS}\n"
            + "".join(f"#define {k} {v}\n" for k, v in pair_defines.items() if k not in ("NJ", "NC", "ACTIVE_SET"))
            + (f"#define NF {np.shape(ctrl.safety.G)[0]}\n#define NT {Tc}\n" if ctrl.safe else "")
        )
        eps = "DBL_EPSILON" if precision == "double" else "FLT_EPSILON"
        self.body = (
            "\n".join(arrays)
            + "\n"
            + (
                _TEMPLATE.replace("@NAME@", name)
                .replace("@EPS@", eps)
                .replace("@HUGE@", "HUGE_VAL")
                .replace("@STATUS@", _status_macros("ST_"))
            )
        )


# the template's own macros and functions: prefixed per part of a decoupled controller
_PART_NAMES = (
    "NX",
    "NU",
    "NP",
    "NLAWS",
    "NPAIRS",
    "NJ",
    "NC",
    "SAFE",
    "ACTIVE_SET",
    "NS",
    "MAXPIV",
    "NF",
    "NT",
    "NR",
    "TOLF",
    "BIG",
    *(f"ST_{flag.name}" for flag in _STATUS_FLAGS),
    "feedforward",
    "facet",
    "solve_pair",
    "blend",
    "filter_rhs",
    "project",
)
_COMMENT = re.compile(r"/\*.*?\*/", re.S)


def _prefixed(text: str, names, prefix: str) -> str:
    """``text`` with every identifier of ``names`` prefixed, outside comments."""
    word = re.compile(r"\b(" + "|".join(map(re.escape, names)) + r")\b")
    pieces, last = [], 0
    for c in _COMMENT.finditer(text):
        pieces += [word.sub(prefix + r"\1", text[last : c.start()]), c.group(0)]
        last = c.end()
    return "".join(pieces + [word.sub(prefix + r"\1", text[last:])])


def _in_place(body: str, name: str, stride: str) -> str:
    """A part's template reading its blocks in place: a ``static`` step on pointers (the state
    and input at their offsets), the preview rows with the full state's ``stride``."""
    swaps = (
        (
            f"int {name}_step(const T x[NX], const T preview[(NP + 1) * NX], T u[NU])",
            f"static int {name}_step(const T *x, const T *preview, T *u)",
        ),
        (
            "static void feedforward(const T preview[(NP + 1) * NX], T ff[NLAWS][NU])",
            "static void feedforward(const T *preview, T ff[NLAWS][NU])",
        ),
        ("preview + l * NX;", f"preview + l * {stride};"),
    )
    for old, new in swaps:
        if body.count(old) != 1:  # the template changed: the in-place reading must follow it
            raise AssertionError(f"export_c: the template no longer has {old!r} once")
        body = body.replace(old, new)
    return body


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


def _footer(name: str, size: int, counts: dict, precision: str) -> str:
    return (
        f" * Data: {size} bytes of static const {precision} (and int) arrays.\n"
        f" * Worst-case cost of {name}_step: {sum(counts.values())} floating-point operations ({_describe(counts)}),\n"
        f" *   no allocation, no data-dependent loop bounds, no global mutable state. The feedforward\n"
        f" *   sums are compensated (Kahan): their error does not grow with the preview length.\n"
        " */\n"
    )


def _single(ctrl, name: str, precision: str):
    """``(header, source, size, counts)`` of one designed controller."""
    code = _Code(ctrl, name, precision)
    details = "".join(f" * {line}\n" for line in code.details.splitlines())
    comment = (
        f"/* {name}: {code.kind}, generated by icjax on {datetime.date.today().isoformat()}.\n"
        f" * Plant: n = {code.n} states, m = {code.m} inputs; preview N = {code.N} (the feedforward window).\n"
        + details
        + _footer(name, code.size, code.counts, precision)
    )
    header = _header(name, name.upper(), comment, code.n, code.m, code.N, precision)
    source = (
        comment
        + f'#include <float.h>\n#include <math.h>\n#include "{name}.h"\n\n'
        + f"#define T {name}_real\n"
        + code.defines
        + "\n"
        + code.body
    )
    return header, source, code.size, code.counts


def _decoupled(ctrl: DecoupledController, name: str, precision: str):
    """``(header, source, size, counts)`` of a decoupled controller: the parts' code, prefixed,
    and one ``NAME_step`` over the concatenated blocks."""
    up = name.upper()
    n, m, N = np.shape(ctrl.B)[0], np.shape(ctrl.B)[1], ctrl.horizon
    parts, calls, lines, size = [], [], [], 0
    for i, (part, xs, us) in enumerate(zip(ctrl.parts, ctrl.state_slices, ctrl.input_slices)):
        code = _Code(part, f"{name}_part{i}", precision)
        size += code.size
        text = code.defines + "\n" + _in_place(code.body, f"{name}_part{i}", f"{up}_NX")
        parts.append(
            f"/* ================================================ part {i}: {code.kind} */\n"
            + _prefixed(text, _PART_NAMES + code.data_names, f"p{i}_")
        )
        offset = lambda a, k: a if k == 0 else f"{a} + {k}"
        calls.append(
            f"    status |= {name}_part{i}_step({offset('x', xs.start)}, {offset('preview', xs.start)}, "
            f"{offset('u', us.start)});  /* x[{xs.start}..{xs.stop - 1}], u[{us.start}..{us.stop - 1}] */\n"
        )
        lines.append(
            f"Part {i}: {code.kind}, states {xs.start}..{xs.stop - 1}, inputs {us.start}..{us.stop - 1}, "
            f"preview N = {code.N}, {code.ops} operations, {code.size} bytes.\n"
            + "".join(f"  {line}\n" for line in code.details.splitlines())
        )
    counts = operation_counts(ctrl)
    comment = (
        f"/* {name}: DecoupledController of {len(ctrl.parts)} parts, generated by icjax on "
        f"{datetime.date.today().isoformat()}.\n"
        f" * Plant: n = {n} states, m = {m} inputs; preview N = {N} (the longest part's window). Each part\n"
        f" *   acts on its block of x, of the preview rows and of u; the status is the OR of the parts'.\n"
        + "".join(f" * {line}\n" for line in "".join(lines).splitlines())
        + _footer(name, size, counts, precision)
    )
    header = _header(name, up, comment, n, m, N, precision)
    step = (
        f"int {name}_step(const T x[{up}_NX], const T preview[({up}_NP + 1) * {up}_NX], T u[{up}_NU])\n{{\n"
        "    int status = 0;\n" + "".join(calls) + "    return status;\n}\n"
    )
    source = (
        comment
        + f'#include <float.h>\n#include <math.h>\n#include "{name}.h"\n\n#define T {name}_real\n\n'
        + "\n".join(parts)
        + "\n"
        + step
    )
    return header, source, size, counts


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
    if not name.isidentifier() or not name.isascii():
        raise ValueError(f"name must be a C identifier, got {name!r}")
    if np.ndim(controller.A) != 2:
        raise ValueError("export_c: a stack of controllers cannot be exported; export each design")
    ctrl = jax.device_get(controller)
    n, m = np.shape(ctrl.B)
    emit = _decoupled if isinstance(ctrl, DecoupledController) else _single
    header, source, size, counts = emit(ctrl, name, precision)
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
    if reference is not None:
        r = np.asarray(reference, dtype=float)
        if r.ndim != 2 or r.shape[1] != n or len(r) < 2:
            raise ValueError(f"reference must have shape (M+1, {n}), got {r.shape}")
        x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float)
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
