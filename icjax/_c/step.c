/* The online law of an icjax controller: the template icjax/_c/step.c, its placeholders filled
 * in by icjax/_export_c.py (the step's name, the precision's epsilon, the status macros from
 * icjax.Status); the #defines and the data arrays come before it. */
@STATUS@/* ---------------------------------------------------------------- the online law (fixed cost) */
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
    return (changed ? ST_FILTERED : 0) | (empty ? ST_EMPTY : 0);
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
        if (maxed) status |= ST_MAX_PIVOTS;  /* the pivot limit: the low-gain fallback */
        else if (!any) status |= ST_INFEASIBLE;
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
        if ((v - raw[i] < 0 ? raw[i] - v : v - raw[i]) > TOLF * (1 + span)) status |= ST_SATURATED;
        u[i] = v;
    }
#if SAFE
    status |= project(x, u);
#endif
    return status;
}
