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
from .pairs import OPERATION_KINDS, operations

__all__ = ["export_c", "operation_count", "operation_counts", "OPERATION_KINDS"]

_TEMPLATE = r"""
/* ---------------------------------------------------------------- the online law (fixed cost) */
#define TOLF ((T)1e3 * @EPS@)
#define BIG ((T)@HUGE@)

/* l_k of every law: sum_{i=1}^{NP} Lbar_i r_{k+i} (zero samples past the end of the reference).
 * Each sample's NX products are summed directly; the NP partial sums are accumulated with
 * Kahan's compensation (fixed cost, no branch): the error of the sum is a few roundings of
 * sum |Lbar_i r_{k+i}|, independent of NP, where the plain running sum loses up to NP of them.
 * ISO C99 without -ffast-math keeps the order of these operations (no reassociation). */
static void feedforward(const T preview[(NP + 1) * NX], T ff[NLAWS][NU])
{
    int a, i, j, l;
    for (a = 0; a < NLAWS; ++a)
        for (i = 0; i < NU; ++i) {
            T s = 0, comp = 0;  /* the sum and the low part it has lost */
            for (l = 1; l <= NP; ++l) {
                const T *r = preview + l * NX;  /* r_{k+l} */
                T p = LBAR[a][l - 1][i][0] * r[0], y, t;
                for (j = 1; j < NX; ++j) p += LBAR[a][l - 1][i][j] * r[j];
                y = p - comp;
                t = s + y;
                comp = (t - s) - y;
                s = t;
            }
            ff[a][i] = s;
        }
}

#if NPAIRS > 0 && !ACTIVE_SET
/* Facet j of pair p's Minkowski sum at x: c den_j >= num_j is its half of the LP. */
static void facet(int p, int j, const T x[NX], const T po[NX], const T io[NX], T *num, T *den)
{
    T an = 0, ad = 0;
    int i;
    for (i = 0; i < NX; ++i) {
        an += NORMALS[p][j][i] * (x[i] - io[i]);
        ad += NORMALS[p][j][i] * (po[i] - io[i]);
    }
    *num = an - H_INNER[p][j];
    *den = H_OUTER[p][j] - H_INNER[p][j] + ad;
}

/* The closed-form optimum of min c s.t. x in c (P + po) + (1 - c)(O + io) for pair p: the
 * coefficient from the facets, then their feasibility at it (a second pass over the facets,
 * recomputing num_j and den_j rather than keeping 2 NJ reals on the stack). */
static int solve_pair(int p, const T x[NX], const T po[NX], const T io[NX], T *c_out, T z[NX])
{
    T rhs[NX + 2], best = 0, c, num, den, tol = TOLF * TOL_SCALE[p];
    int j, i, k, jstar = 0, cell = 0, feasible = 1;
    for (j = 0; j < NJ; ++j) {
        T ratio;
        facet(p, j, x, po, io, &num, &den);
        ratio = den > tol ? num / den : -BIG;
        if (j == 0 || ratio > best) { best = ratio; jstar = j; }  /* the first maximum */
    }
    c = best < 0 ? 0 : (best > 1 ? 1 : best);
    for (j = 0; j < NJ; ++j) {  /* the same num_j, den_j again: no per-facet array on the stack */
        facet(p, j, x, po, io, &num, &den);
        if (!(num <= c * den + tol)) feasible = 0;
    }
    for (i = 0; i < NX; ++i) rhs[i] = x[i] - c * po[i] - (1 - c) * io[i];
    rhs[NX] = c;
    rhs[NX + 1] = 1 - c;
#if NC > 1
    {   /* the cell of the active facet with the largest smallest weight */
        T top = 0;
        for (k = 0; k < NC; ++k) {
            T low = BIG, score;
            for (i = 0; i < NX + 1; ++i) {
                T w = 0;
                int l;
                for (l = 0; l < NX + 2; ++l) w += CELL_PINV[p][jstar][k][i][l] * rhs[l];
                if (w < low) low = w;
            }
            score = CELL_VALID[p][jstar][k] ? low : -BIG;
            if (k == 0 || score > top) { top = score; cell = k; }
        }
    }
#endif
    for (i = 0; i < NX; ++i) {
        T s = 0;
        for (k = 0; k < NX + 2; ++k) s += CELL_MAP[p][jstar][cell][i][k] * rhs[k];
        z[i] = c > 0 ? s + c * po[i] : 0;  /* c = 0: nothing on the outer side */
    }
    *c_out = c;
    return feasible;
}
#endif

#if NPAIRS > 0 && ACTIVE_SET
/* The same optimum by the dual simplex method from the cold basis {c >= 0} + INIT rows, at
 * most MAXPIV pivots (icjax/pairs/active_set.py): rows of A y <= b are the outer set's, the inner
 * set's (both padded to NS rows with 0'x <= 1), c >= 0 and c <= 1. Returns 1 optimal, 0
 * infeasible, -1 the pivot limit. The state of the loop: 0 running, 1 optimal, 2 infeasible,
 * 3 the pivot limit. */
#define NR (2 * NS + 2)
static int solve_pair(int p, const T x[NX], const T po[NX], const T io[NX], T *c_out, T z[NX])
{
    T A[NR][NX + 1], b[NR], inv[NX + 1][NX + 1], y[NX + 1], s[NR], cost[NX + 1], tol, big = 0, c;
    int B[NX + 1], i, j, k, it, state = 0, q = 0;
    for (i = 0; i < NS; ++i) {
        T fpp = 0, foo = 0, fox = 0;
        for (j = 0; j < NX; ++j) {
            fpp += SETF[p][i][j] * po[j];
            foo += SETF[p + 1][i][j] * io[j];
            fox += SETF[p + 1][i][j] * x[j];
            A[i][j] = SETF[p][i][j];
            A[NS + i][j] = -SETF[p + 1][i][j];
        }
        A[i][NX] = -(SETG[p][i] + fpp);
        b[i] = 0;
        A[NS + i][NX] = SETG[p + 1][i] + foo;
        b[NS + i] = SETG[p + 1][i] + foo - fox;
    }
    for (j = 0; j < NX; ++j) A[2 * NS][j] = A[2 * NS + 1][j] = 0;
    A[2 * NS][NX] = -1; b[2 * NS] = 0;
    A[2 * NS + 1][NX] = 1; b[2 * NS + 1] = 1;
    for (i = 0; i < NR; ++i) {
        T m = b[i] < 0 ? -b[i] : b[i];
        if (m > big) big = m;
    }
    {
        T amax = 0;
        for (i = 0; i < NR; ++i)
            for (j = 0; j <= NX; ++j) if ((A[i][j] < 0 ? -A[i][j] : A[i][j]) > amax) amax = A[i][j] < 0 ? -A[i][j] : A[i][j];
        tol = TOLF * (1 + big + amax);
    }
    /* the perturbed objective e_c + eps w, w = (-sum_{i in I} F_i, 0) */
    for (j = 0; j < NX; ++j) {
        T sum = 0;
        for (i = 0; i < NX; ++i) sum += SETF[p][INIT[p][i]][j];
        cost[j] = -(T)1e-10 * sum;
    }
    cost[NX] = 1;
    /* the cold basis and its inverse [[F_I^{-1} h, F_I^{-1}], [-1, 0]], h = A[I][NX] */
    B[0] = 2 * NS;
    for (i = 0; i < NX; ++i) B[i + 1] = INIT[p][i];
    for (i = 0; i < NX; ++i) {
        T t = 0;
        for (j = 0; j < NX; ++j) { t += INITINV[p][i][j] * A[INIT[p][j]][NX]; inv[i][j + 1] = INITINV[p][i][j]; }
        inv[i][0] = t;
    }
    inv[NX][0] = -1;
    for (j = 1; j <= NX; ++j) inv[NX][j] = 0;
    for (it = 0; it <= MAXPIV; ++it) {  /* a fixed number of passes; a finished solve idles */
        T d[NX + 1], mu[NX + 1], best = BIG;
        int first = -1, l = -1;
        if (state) break;
        for (i = 0; i <= NX; ++i) {
            y[i] = 0;
            for (j = 0; j <= NX; ++j) y[i] += inv[i][j] * b[B[j]];
        }
        q = 0;
        for (k = 0; k < NR; ++k) {
            T a = 0;
            for (j = 0; j <= NX; ++j) a += A[k][j] * y[j];
            s[k] = b[k] - a;
            if (s[k] < s[q]) q = k;  /* the most violated row: the first minimum */
            if (first < 0 && s[k] < -tol) first = k;
        }
        if (first < 0) { state = 1; break; }  /* optimal */
        if (it == MAXPIV) { state = 3; break; }  /* the pivot limit */
        if (it >= 4 * (NX + 1)) q = first;  /* Bland's rule as a safeguard */
        for (i = 0; i <= NX; ++i) {
            d[i] = 0;
            mu[i] = 0;
            for (j = 0; j <= NX; ++j) { d[i] += inv[j][i] * A[q][j]; mu[i] -= inv[j][i] * cost[j]; }
            if (mu[i] < 0) mu[i] = 0;
        }
        for (i = 0; i <= NX; ++i)
            if (d[i] > tol && mu[i] / d[i] < best) best = mu[i] / d[i];
        for (i = 0; i <= NX; ++i)  /* ties leave by the smallest row */
            if (d[i] > tol && mu[i] / d[i] <= best + tol * (1 + (best < 0 ? -best : best)) && (l < 0 || B[i] < B[l])) l = i;
        if (l < 0) {  /* no d > 0: infeasible, unless the violation is rounding (as the JAX solve) */
            T imax = 0, smin = 0;
            for (i = 0; i <= NX; ++i)
                for (j = 0; j <= NX; ++j) if ((inv[i][j] < 0 ? -inv[i][j] : inv[i][j]) > imax) imax = inv[i][j] < 0 ? -inv[i][j] : inv[i][j];
            for (k = 0; k < NR; ++k) if (s[k] < smin) smin = s[k];
            state = smin >= -tol * (1 + (NX + 1) * imax) ? 1 : 2;
            break;
        }
        {   /* Sherman-Morrison for row l of A_B replaced by a_q */
            T w[NX + 1], col[NX + 1], dl = d[l];
            for (j = 0; j <= NX; ++j) {
                T t = 0;
                for (k = 0; k <= NX; ++k) t += A[q][k] * inv[k][j];
                w[j] = t - (j == l ? 1 : 0);
            }
            for (i = 0; i <= NX; ++i) col[i] = inv[i][l];
            for (i = 0; i <= NX; ++i)
                for (j = 0; j <= NX; ++j) inv[i][j] -= col[i] * w[j] / dl;
            B[l] = q;
        }
    }
    if (state != 1) {  /* infeasible (0) or the pivot limit (-1): the caller's fallback */
        *c_out = 1;
        for (i = 0; i < NX; ++i) z[i] = x[i];
        return state == 3 ? -1 : 0;
    }
    {   /* one step of iterative refinement, as the JAX solve */
        T res[NX + 1], y2[NX + 1];
        for (i = 0; i <= NX; ++i) {
            T a = 0;
            for (j = 0; j <= NX; ++j) a += A[B[i]][j] * y[j];
            res[i] = b[B[i]] - a;
        }
        for (i = 0; i <= NX; ++i) {
            T t = 0;
            for (j = 0; j <= NX; ++j) t += inv[i][j] * res[j];
            y2[i] = y[i] + t;
        }
        c = y2[NX] < 0 ? 0 : (y2[NX] > 1 ? 1 : y2[NX]);
        for (i = 0; i < NX; ++i) z[i] = c > 0 ? y2[i] : 0;
    }
    *c_out = c;
    return 1;
}
#endif

#if NPAIRS > 0
/* c kappa_a(x_a) + (1 - c) kappa_b(x_b) with z = c x_a: Ka z + c la + Kb (x - z) + (1 - c) lb */
static void blend(int a, int b, const T la[NU], const T lb[NU], const T x[NX], const T z[NX], T c, T u[NU])
{
    int i, j;
    for (i = 0; i < NU; ++i) {
        T s = 0, t = 0;
        for (j = 0; j < NX; ++j) {
            s += K[a][i][j] * z[j];
            t += K[b][i][j] * (x[j] - z[j]);
        }
        u[i] = s + c * la[i] + t + (1 - c) * lb[i];
    }
}
#endif

#if SAFE
/* The Euclidean projection of u onto S(x) = {u : G u <= h0 - H x}; returns its status bits. */
/* Row i of the filter's right-hand side at x: h_i = h0_i - H_i x. */
static T filter_rhs(int i, const T x[NX])
{
    T s = 0;
    int j;
    for (j = 0; j < NX; ++j) s += FH[i][j] * x[j];
    return FH0[i] - s;
}

/* m = 1 passes over the rows twice (their scale, then the interval), recomputing h_i: no
 * per-row array on the stack; m > 1 keeps h for the candidates' rows. */
static int project(const T x[NX], T u[NU])
{
    T tol, out[NU], hmax = 0;
    int i, empty = 0, changed = 0;
#if NU > 1
    T h[NF];
    int j;
#endif
    for (i = 0; i < NF; ++i) {
        T hr = filter_rhs(i, x);
#if NU > 1
        h[i] = hr;
#endif
        if ((hr < 0 ? -hr : hr) > hmax) hmax = hr < 0 ? -hr : hr;
    }
    tol = TOLF * (1 + hmax);
#if NU == 1
    {
        T hi = BIG, lo = -BIG;
        for (i = 0; i < NF; ++i) {
            T g = FG[i][0], hr = filter_rhs(i, x);
            if (g > tol) { if (hr / g < hi) hi = hr / g; }
            else if (g < -tol) { if (hr / g > lo) lo = hr / g; }
            else if (!(hr >= -tol)) empty = 1;
        }
        if (lo > hi + tol) empty = 1;
        out[0] = u[0] < lo ? lo : u[0];
        if (out[0] > (lo > hi ? lo : hi)) out[0] = lo > hi ? lo : hi;
    }
#else
    {   /* the closest feasible candidate: u itself, then the projection onto each active set */
        T cand[NU], dist, bestd = BIG;
        int t, found = 0;
        for (t = -1; t < NT; ++t) {
            int ok = 1;
            for (i = 0; i < NU; ++i) {
                T s = u[i];
                if (t >= 0) {
                    for (j = 0; j < NU; ++j) s += -CAND_PROJ[t][i][j] * u[j] + CAND_PINV[t][i][j] * h[CAND_ROWS[t][j]] * CAND_MASK[t][j];
                }
                cand[i] = s;
            }
            for (j = 0; j < NF; ++j) {
                T g = 0;
                for (i = 0; i < NU; ++i) g += FG[j][i] * cand[i];
                if (!(g <= h[j] + tol)) ok = 0;
            }
            dist = 0;
            for (i = 0; i < NU; ++i) dist += (cand[i] - u[i]) * (cand[i] - u[i]);
            if (ok && (!found || dist < bestd)) {
                bestd = dist;
                found = 1;
                for (i = 0; i < NU; ++i) out[i] = cand[i];
            }
        }
        empty = !found;
    }
#endif
    for (i = 0; i < NU; ++i) {
        if (empty) out[i] = u[i];
        if ((out[i] - u[i] < 0 ? u[i] - out[i] : out[i] - u[i]) > tol) changed = 1;
        u[i] = out[i];
    }
    return (changed ? 4 : 0) | (empty ? 8 : 0);
}
#endif

int @NAME@_step(const T x[NX], const T preview[(NP + 1) * NX], T u[NU])
{
    T ff[NLAWS][NU], raw[NU], span = 0;
    int i, status = 0;
    feedforward(preview, ff);
#if NPAIRS > 0
    {   /* the chain: the innermost feasible pair decides; none: the low-gain law, c = 1 */
        const T *r = preview;  /* r_k */
        T zero[NX], z[NX], c, zi[NX], ci, ui[NU];
        int p, any;
        for (i = 0; i < NX; ++i) zero[i] = 0;
        int got = solve_pair(0, x, zero, r, &c, z), maxed = got < 0;
        any = got > 0;
        if (!any) { c = 1; for (i = 0; i < NX; ++i) z[i] = x[i]; }
        blend(0, 1, ff[0], ff[1], x, z, c, raw);
        for (p = 1; p < NPAIRS; ++p) {
            got = solve_pair(p, x, r, r, &ci, zi);
            maxed |= got < 0;
            if (got > 0) {
                any = 1;
                blend(p, p + 1, ff[p], ff[p + 1], x, zi, ci, ui);
                for (i = 0; i < NU; ++i) raw[i] = ui[i];
            }
        }
        if (maxed) status |= 32;  /* the pivot limit: the low-gain fallback */
        else if (!any) status |= 2;
    }
#else
    {
        int j;
        for (i = 0; i < NU; ++i) {
            T s = 0;
            for (j = 0; j < NX; ++j) s += K[0][i][j] * x[j];
            raw[i] = s + ff[0][i];
        }
    }
#endif
    for (i = 0; i < NU; ++i) {
        T d = UPPER[i] - LOWER[i];
        if ((d < 0 ? -d : d) > span) span = d < 0 ? -d : d;
    }
    for (i = 0; i < NU; ++i) {
        T v = raw[i] < LOWER[i] ? LOWER[i] : (raw[i] > UPPER[i] ? UPPER[i] : raw[i]);
        if ((v - raw[i] < 0 ? raw[i] - v : v - raw[i]) > TOLF * (1 + span)) status |= 1;
        u[i] = v;
    }
#if SAFE
    status |= project(x, u);
#endif
    return status;
}
"""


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
        self.body = "\n".join(arrays) + _TEMPLATE.replace("@NAME@", name).replace("@EPS@", eps).replace("@HUGE@", "HUGE_VAL")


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
        f"#define {up}_SATURATED 1\n#define {up}_INFEASIBLE 2\n#define {up}_FILTERED 4\n#define {up}_EMPTY 8\n"
        f"#define {up}_MAX_PIVOTS 32\n"
        f"typedef {precision} {name}_real;\n\n"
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
