/* The pairs solved in closed form (icjax/pairs/closed_form.py), a template of icjax/_c: the
 * facets of every pair's Minkowski sum P + O (normals a_j, support values h_P(a_j), h_O(a_j))
 * padded to nj (inert: 0'x <= 0), and their cells in one flat list, facet j of pair p having
 * cell_count[p][j] of them from cell_start[p][j] on, nc the most of one facet (nc = 1: one cell
 * per facet, cell j of pair p at p nj + j, no selection, no weights, starts or counts stored). */
struct closed_form {
    int nj, nc;
    const T *normals;       /* [npairs][nj][nx] */
    const T *h_outer;       /* [npairs][nj] */
    const T *h_inner;       /* [npairs][nj] */
    const T *tol_scale;     /* [npairs] */
    const int *cell_start;  /* [npairs][nj] (nc > 1, else 0) */
    const int *cell_count;  /* [npairs][nj] (nc > 1, else 0) */
    const T *cell_pinv;     /* [cells][nx + 1][nx + 2] (nc > 1, else 0) */
    const T *cell_map;      /* [cells][nx][nx + 2] */
};

/* Facet a of a pair's Minkowski sum at x (outer, inner: h_P(a), h_O(a)): c den >= num is its
 * half of the LP. */
static void closed_form_facet(int nx, const T a[], T outer, T inner, const T x[], const T po[], const T io[], T *num, T *den)
{
    T an = 0, ad = 0;
    int i;
    for (i = 0; i < nx; ++i) {
        an += a[i] * (x[i] - io[i]);
        ad += a[i] * (po[i] - io[i]);
    }
    *num = an - inner;
    *den = outer - inner + ad;
}

/* The closed-form optimum of min c s.t. x in c (P + po) + (1 - c)(O + io) for pair p: the
 * coefficient from the facets, then their feasibility at it (a second pass over the facets,
 * recomputing num_j and den_j rather than keeping 2 nj reals on the stack). Every comparison
 * of the maxima is made at j = 0 too, so that the cost is the same at every x. */
static int closed_form_solve(const struct closed_form *d, int nx, int p, const T x[], const T po[], const T io[], T *c_out, T z[])
{
    const int nj = NJ_OF(d), nc = NC_OF(d);
    const T (*normals)[nj][nx] = (const T (*)[nj][nx])d->normals;
    const T (*h_outer)[nj] = (const T (*)[nj])d->h_outer;
    const T (*h_inner)[nj] = (const T (*)[nj])d->h_inner;
    const T (*cell_map)[nx][nx + 2] = (const T (*)[nx][nx + 2])d->cell_map;
    T rhs[MAX_NX + 2], best = 0, c, num, den, tol = TOLF * d->tol_scale[p];
    int j, i, k, jstar = 0, cell = 0, feasible = 1;
    for (j = 0; j < nj; ++j) {
        T ratio;
        closed_form_facet(nx, normals[p][j], h_outer[p][j], h_inner[p][j], x, po, io, &num, &den);
        ratio = den > tol ? num / den : -BIG;
        if (ratio > best || j == 0) { best = ratio; jstar = j; }  /* the first maximum */
    }
    c = best < 0 ? 0 : (best > 1 ? 1 : best);
    for (j = 0; j < nj; ++j) {  /* the same num_j, den_j again: no per-facet array on the stack */
        closed_form_facet(nx, normals[p][j], h_outer[p][j], h_inner[p][j], x, po, io, &num, &den);
        if (!(num <= c * den + tol)) feasible = 0;
    }
    for (i = 0; i < nx; ++i) rhs[i] = x[i] - c * po[i] - (1 - c) * io[i];
    rhs[nx] = c;
    rhs[nx + 1] = 1 - c;
    if (nc > 1) {  /* the cell of the active facet with the largest smallest weight */
        const T (*cell_pinv)[nx + 1][nx + 2] = (const T (*)[nx + 1][nx + 2])d->cell_pinv;
        const int first = d->cell_start[p * nj + jstar], count = d->cell_count[p * nj + jstar];
        T top = 0;
        for (k = 0; k < nc; ++k) {  /* nc slots at every x; past the facet's count a valid cell, masked */
            const int q = k < count ? first + k : first;
            T low = BIG, score;
            for (i = 0; i < nx + 1; ++i) {
                T w = 0;
                int l;
                for (l = 0; l < nx + 2; ++l) w += cell_pinv[q][i][l] * rhs[l];
                if (w < low) low = w;
            }
            score = k < count ? low : -BIG;
            if (score > top || k == 0) { top = score; cell = q; }
        }
    } else {
        cell = p * nj + jstar;
    }
    for (i = 0; i < nx; ++i) {
        T s = 0;
        for (k = 0; k < nx + 2; ++k) s += cell_map[cell][i][k] * rhs[k];
        z[i] = c > 0 ? s + c * po[i] : 0;  /* c = 0: nothing on the outer side */
    }
    *c_out = c;
    return feasible;
}
