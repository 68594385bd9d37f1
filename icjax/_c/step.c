/* The online law of an icjax controller: the template icjax/_c/step.c, its placeholders filled
 * in by icjax/_export_c.py (the status macros from icjax.Status, the tolerance's literal, the
 * code of the pair kinds the parts use, the parts' data); the #defines come before it.
 *
 * A controller is one or more parts (icjax.decoupled: several, on separate blocks of the
 * state, preview rows and input); each is a `static const struct part` of its sizes and
 * arrays, and part_step below is the one copy of the law for all of them. The arrays are
 * read through pointers to variable-length rows (C99's variably modified types), so that
 * lbar[a][l][i][j] indexes the part's own (nlaws, np, nu, nx) array. A size is read as
 * NX_OF(part), ...: a constant where every part has the same (so the compiler unrolls its
 * loops and folds its strides, as for one part), else the part's member. The local arrays have
 * the largest part's sizes (MAX_NX, ...): no allocation, no variable-length array, and every
 * loop runs over the part's fixed sizes. A few are zeroed where GCC's -Wmaybe-uninitialized
 * cannot match the loops that set and read them (runtime trip counts). */
@STATUS@/* ---------------------------------------------------------------- the online law (fixed cost) */
#define TOLF ((T)@TOLF@)  /* 1e3 units of rounding: the comparisons' tolerance */
#define BIG ((T)HUGE_VAL)

@PAIRS@
/* The safety filter S(x) = {u : G u <= h0 - H x} of a part: nf rows; with nu > 1 its nt
 * candidate active sets (their rows, a mask of the padding, the pseudo-inverse of their rows
 * of G and the projector onto their null space); nu = 1 is an interval and stores none. */
struct filter {
    int nf, nt;
    const T *g;           /* [nf][nu] */
    const T *h;           /* [nf][nx] */
    const T *h0;          /* [nf] */
    const int *cand_rows; /* [nt][nu] */
    const T *cand_mask;   /* [nt][nu] */
    const T *cand_pinv;   /* [nt][nu][nu] */
    const T *cand_proj;   /* [nt][nu][nu] */
};

/* One part: its sizes, its first state (of x and of every preview row) and first input, the
 * tracking laws (Lbar_1 .. Lbar_np and K of each), the box U, the data of its pairs' kind
 * (only that kind's pointer is set; none for the saturated LQR) and its filter (0: none). */
struct part {
    int nx, nu, np, nlaws, npairs;
    int x0, u0;
    const T *lbar;  /* [nlaws][np][nu][nx] */
    const T *k;     /* [nlaws][nu][nx] */
    const T *lower; /* [nu] */
    const T *upper; /* [nu] */
@PAIR_MEMBERS@    const struct filter *filter;
};

/* l_k of every law: sum_{i=1}^{np} Lbar_i r_{k+i} (zero samples past the end of the reference).
 * Each sample's nx products are summed directly; the np partial sums are accumulated with
 * Kahan's compensation (fixed cost, no branch): the error of the sum is a few roundings of
 * sum |Lbar_i r_{k+i}|, independent of np, where the plain running sum loses up to np of them.
 * ISO C99 without -ffast-math keeps the order of these operations (no reassociation). The
 * preview's rows have the whole state's stride NXS; preview points at this part's block. */
static void feedforward(const struct part *part, const T *preview, T ff[MAX_NLAWS][MAX_NU])
{
    const int nx = NX_OF(part), nu = NU_OF(part), np = NP_OF(part);
    const T (*lbar)[np][nu][nx] = (const T (*)[np][nu][nx])part->lbar;
    int a, i, j, l;
    for (a = 0; a < NLAWS_OF(part); ++a)
        for (i = 0; i < nu; ++i) {
            T s = 0, comp = 0;  /* the sum and the low part it has lost */
            for (l = 1; l <= np; ++l) {
                const T *r = preview + l * NXS;  /* r_{k+l} */
                T p = lbar[a][l - 1][i][0] * r[0], y, t;
                for (j = 1; j < nx; ++j) p += lbar[a][l - 1][i][j] * r[j];
                y = p - comp;
                t = s + y;
                comp = (t - s) - y;
                s = t;
            }
            ff[a][i] = s;
        }
}

/* The saturated LQR: K x + l. */
static void feedback(const struct part *part, const T x[], const T l[], T raw[])
{
    const int nx = NX_OF(part), nu = NU_OF(part);
    const T (*K)[nx] = (const T (*)[nx])part->k;
    int i, j;
    for (i = 0; i < nu; ++i) {
        T s = 0;
        for (j = 0; j < nx; ++j) s += K[i][j] * x[j];
        raw[i] = s + l[i];
    }
}

#if HAS_PAIRS
/* Pair p of the part's chain by its kind's solve: 1 feasible, 0 infeasible, -1 the pivot limit
 * (not feasible), 2 feasible by a capped solve's fallback (flagged as the pivot limit). */
static int solve_pair(const struct part *part, int p, const T x[], const T po[], const T io[], T *c, T z[])
{
@SOLVE@
}

/* c kappa_a(x_a) + (1 - c) kappa_{a+1}(x_b) with z = c x_a: K_a z + c l_a + K_{a+1} (x - z) + (1 - c) l_{a+1} */
static void blend(const struct part *part, int a, const T la[], const T lb[], const T x[], const T z[], T c, T u[])
{
    const int nx = NX_OF(part), nu = NU_OF(part);
    const T (*K)[nu][nx] = (const T (*)[nu][nx])part->k;
    int i, j;
    for (i = 0; i < nu; ++i) {
        T s = 0, t = 0;
        for (j = 0; j < nx; ++j) {
            s += K[a][i][j] * z[j];
            t += K[a + 1][i][j] * (x[j] - z[j]);
        }
        u[i] = s + c * la[i] + t + (1 - c) * lb[i];
    }
}

/* The chain: the innermost feasible pair decides; none: the low-gain law, c = 1. r is r_k; pair
 * 0's outer set is centred at 0, the others' at r. One call of each (the pairs in a loop) lets
 * the compiler inline them. */
static int chain(const struct part *part, const T x[], const T r[], T ff[MAX_NLAWS][MAX_NU], T raw[])
{
    T zero[MAX_NX] = {0}, z[MAX_NX], c;
    int i, p = 0, any = 0, maxed = 0;
    do {  /* pair 0 always blends (infeasible: c = 1, the low-gain law), the others where feasible */
        int got = solve_pair(part, p, x, p == 0 ? zero : r, r, &c, z);
        maxed |= got < 0 || got > 1;
        any |= got > 0;
        if (got > 0 || p == 0) {
            if (got <= 0) { c = 1; for (i = 0; i < NX_OF(part); ++i) z[i] = x[i]; }
            blend(part, p, ff[p], ff[p + 1], x, z, c, raw);
        }
    } while (++p < NPAIRS_OF(part));
    if (maxed) return ST_MAX_PIVOTS;  /* the pivot limit: the low-gain fallback */
    return any ? 0 : ST_INFEASIBLE;
}
#endif

/* The clip onto the box U and its flag (a move beyond the tolerance of the box's span). */
static int clip(const struct part *part, const T raw[], T u[])
{
    const T *lower = part->lower, *upper = part->upper;
    T span = 0;
    int i, status = 0;
    for (i = 0; i < NU_OF(part); ++i) {
        T d = upper[i] - lower[i], a = d < 0 ? -d : d;
        if (a > span) span = a;
    }
    for (i = 0; i < NU_OF(part); ++i) {
        T v = raw[i] < lower[i] ? lower[i] : (raw[i] > upper[i] ? upper[i] : raw[i]), e = v - raw[i];
        if ((e < 0 ? -e : e) > TOLF * (1 + span)) status |= ST_SATURATED;
        u[i] = v;
    }
    return status;
}

#if HAS_FILTER
/* Row i of the filter's right-hand side at x: h_i = h0_i - H_i x. */
static T filter_rhs(const struct filter *f, int nx, int i, const T x[])
{
    const T (*H)[nx] = (const T (*)[nx])f->h;
    T s = 0;
    int j;
    for (j = 0; j < nx; ++j) s += H[i][j] * x[j];
    return f->h0[i] - s;
}

/* The filter's tolerance at x, TOLF (1 + max_i |h_i|); h (when not 0) keeps the h_i. */
static T filter_tol(const struct filter *f, int nx, const T x[], T h[])
{
    T hmax = 0;
    int i;
    for (i = 0; i < NF_OF(f); ++i) {
        T hr = filter_rhs(f, nx, i, x), a = hr < 0 ? -hr : hr;
        if (h) h[i] = hr;
        if (a > hmax) hmax = a;
    }
    return TOLF * (1 + hmax);
}

/* The projection's result out in u, but where S(x) is empty (u unchanged); its status bits. */
static int filtered(int nu, T out[], T tol, int empty, T u[])
{
    int i, changed = 0;
    for (i = 0; i < nu; ++i) {
        T e;
        if (empty) out[i] = u[i];
        e = out[i] - u[i];
        if ((e < 0 ? -e : e) > tol) changed = 1;
        u[i] = out[i];
    }
    return (changed ? ST_FILTERED : 0) | (empty ? ST_EMPTY : 0);
}
#endif

#if HAS_INTERVAL
/* The Euclidean projection of u onto S(x) for nu = 1: S(x) is the interval [lo, hi] of the rows
 * g_i u <= h_i. Passes over the rows twice (their scale, then the interval), recomputing h_i:
 * no per-row array on the stack. Returns its status bits. */
static int interval(const struct filter *f, int nx, const T x[], T u[])
{
    T tol = filter_tol(f, nx, x, 0), hi = BIG, lo = -BIG, top, out[1];
    int i, empty = 0;
    for (i = 0; i < NF_OF(f); ++i) {
        T g = f->g[i], hr = filter_rhs(f, nx, i, x);
        if (g > tol) { T q = hr / g; if (q < hi) hi = q; }
        else if (g < -tol) { T q = hr / g; if (q > lo) lo = q; }
        else if (!(hr >= -tol)) empty = 1;
    }
    if (lo > hi + tol) empty = 1;
    top = lo > hi ? lo : hi;
    out[0] = u[0] < lo ? lo : u[0];
    if (out[0] > top) out[0] = top;
    return filtered(1, out, tol, empty, u);
}
#endif

#if HAS_ENUMERATION
/* The Euclidean projection of u onto S(x) for nu > 1: the closest feasible candidate, u itself,
 * then the projection onto each candidate active set; keeps h for the candidates' rows.
 * Returns its status bits. */
static int enumeration(const struct filter *f, int nx, int nu, const T x[], T u[])
{
    const T (*G)[nu] = (const T (*)[nu])f->g;
    const int (*rows)[nu] = (const int (*)[nu])f->cand_rows;
    const T (*mask)[nu] = (const T (*)[nu])f->cand_mask;
    const T (*pinv)[nu][nu] = (const T (*)[nu][nu])f->cand_pinv;
    const T (*proj)[nu][nu] = (const T (*)[nu][nu])f->cand_proj;
    T h[MAX_NF], cand[MAX_NU], out[MAX_NU] = {0}, bestd = BIG, tol = filter_tol(f, nx, x, h);  /* out zeroed: GCC cannot tell that it is read only once set */
    int t, i, j, found = 0;
    for (t = -1; t < NT_OF(f); ++t) {
        T dist = 0;
        int ok = 1;
        for (i = 0; i < nu; ++i) {
            T s = u[i];
            if (t >= 0)
                for (j = 0; j < nu; ++j) s += -proj[t][i][j] * u[j] + pinv[t][i][j] * h[rows[t][j]] * mask[t][j];
            cand[i] = s;
        }
        for (j = 0; j < NF_OF(f); ++j) {
            T g = 0;
            for (i = 0; i < nu; ++i) g += G[j][i] * cand[i];
            if (!(g <= h[j] + tol)) ok = 0;
        }
        for (i = 0; i < nu; ++i) {
            T e = cand[i] - u[i];
            dist += e * e;
        }
        if (ok && (!found || dist < bestd)) {
            bestd = dist;
            found = 1;
            for (i = 0; i < nu; ++i) out[i] = cand[i];
        }
    }
    return filtered(nu, out, tol, !found, u);
}
#endif

/* ST_NON_FINITE where one of the count values is NaN or inf: its exponent bits all ones (IEEE
 * 754), read through memcpy. Integer operations only: nothing to add to the count of
 * floating-point operations, and no -ffast-math rewriting of v != v can drop it. */
static int non_finite(int count, const T v[])
{
    int i, bad = 0;
    for (i = 0; i < count; ++i) {
        if (sizeof(T) == sizeof(uint32_t)) {
            uint32_t b = 0;
            memcpy(&b, &v[i], sizeof b);
            bad |= (b & 0x7f800000u) == 0x7f800000u;
        } else {
            uint64_t b = 0;
            memcpy(&b, &v[i], sizeof b);
            bad |= (b & 0x7ff0000000000000u) == 0x7ff0000000000000u;
        }
    }
    return bad ? ST_NON_FINITE : 0;
}

/* u of one part on its blocks of x, of the preview rows (of stride NXS) and of u. */
static int part_step(const struct part *part, const T x_all[], const T *preview_all, T u_all[])
{
    const T *x = x_all + X0_OF(part), *preview = preview_all + X0_OF(part);
    /* raw zeroed: GCC cannot tell that pair 0 always sets it */
    T ff[MAX_NLAWS][MAX_NU], raw[MAX_NU] = {0}, *u = u_all + U0_OF(part);
    int status = 0;
    feedforward(part, preview, ff);
#if HAS_PAIRS
    if (NPAIRS_OF(part) > 0)
        status = chain(part, x, preview, ff, raw);
    else
#endif
        feedback(part, x, ff[0], raw);
    status |= clip(part, raw, u);
#if HAS_INTERVAL
    if (part->filter && NU_OF(part) == 1) status |= interval(part->filter, NX_OF(part), x, u);
#endif
#if HAS_ENUMERATION
    if (part->filter && NU_OF(part) > 1) status |= enumeration(part->filter, NX_OF(part), NU_OF(part), x, u);
#endif
    return status | non_finite(NX_OF(part), x) | non_finite(NU_OF(part), u);  /* as the JAX step flags it */
}

/* ---------------------------------------------------------------- the parts' data */
@DATA@
/* Every part in order (a call each, on a constant struct: the compiler sees its data); their
 * status bits OR-ed. */
int @NAME@_step(const T x[@UP@_NX], const T preview[(@UP@_NP + 1) * @UP@_NX], T u[@UP@_NU])
{
    int status = 0;
@CALLS@    return status;
}
