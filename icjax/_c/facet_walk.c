/* The pairs solved by the certified facet walk (icjax/pairs/facet_walk.py), a template of
 * icjax/_c. The facets of every pair's P + O in one list (pair by pair, unpadded: wj in all),
 * each with its normal a_j, h_P(a_j) and h_O(a_j); their graph as compressed rows (facet j's
 * neighbours are nbr[nbr_start[j] .. nbr_start[j + 1])); pair p's nstart[p] start facets (those
 * with O's facet normals); each facet's cells as nx + 1 indices into its pair's stacked vertices
 * (P's nouter[p] first, then O's), facet j's from cell_start[j] to cell_start[j + 1]: no per-cell
 * real is stored, the weights are solved online; and the rows of every set of the chain, padded
 * to wrows (0'y <= 1). Facet ids and indices are unsigned short (the export checks that they
 * fit); a cell's indices are packed, wbits bits each. With wfold = 1 every pair is centrally
 * symmetric and facets 2h and 2h + 1 are mirrors (a_{2h+1} = -a_{2h}, the same support values,
 * the mirrored neighbours: k ^ 1 for each neighbour k of 2h): only facet 2h's reals and
 * neighbours are stored, at h. The loops are bounded, not fixed: at most wevals facet ratios
 * and wsteps moves, then the cells of two facets (wcells: the most of one facet). */
struct facet_walk {
    int wj, wstarts, wrows, wverts, wevals, wsteps, wcells, wfold, wbits;
    const T *normals;                  /* [wj >> wfold][nx] */
    const T *h_outer;                  /* [wj >> wfold] */
    const T *h_inner;                  /* [wj >> wfold] */
    const T *tol_scale;                /* [npairs] */
    const unsigned short *nbr_start;   /* [(wj >> wfold) + 1] */
    const unsigned short *nbr;         /* the neighbour lists */
    const unsigned short *start;       /* [npairs][wstarts] */
    const int *nstart;                 /* [npairs] */
    const unsigned short *cell_start;  /* [wj + 1] */
    const unsigned char *cells;        /* per cell nx + 1 indices of wbits bits, little-endian */
    const T *vertices;                 /* [npairs][wverts][nx] */
    const int *nouter;                 /* [npairs] */
    const T *setf;                     /* [npairs + 1][wrows][nx] */
    const T *setg;                     /* [npairs + 1][wrows] */
};

/* Whether y lies in set s: F_s y <= g_s + tol on every row (all rows are tested). */
static int facet_walk_in_set(const struct facet_walk *d, int nx, int s, const T y[], T tol)
{
    const int nr = WROWS_OF(d);
    const T (*setf)[nr][nx] = (const T (*)[nr][nx])d->setf;
    const T (*setg)[nr] = (const T (*)[nr])d->setg;
    int i, j, in = 1;
    for (i = 0; i < nr; ++i) {
        T f = 0;
        for (j = 0; j < nx; ++j) f += setf[s][i][j] * y[j];
        if (!(f <= setg[s][i] + tol)) in = 0;
    }
    return in;
}

/* The vertex indices of cell q (nx + 1 of wbits bits; three bytes hold any one of them). */
static void facet_walk_columns(const struct facet_walk *d, int nx, int q, int col[])
{
    const int bits = WBITS_OF(d), stride = ((nx + 1) * bits + 7) / 8;
    const unsigned char *row = d->cells + (long)q * stride;
    int k;
    for (k = 0; k <= nx; ++k) {
        const int at = k * bits;
        const unsigned long w = row[at >> 3] | ((unsigned long)row[(at >> 3) + 1] << 8) | ((unsigned long)row[(at >> 3) + 2] << 16);
        col[k] = (int)((w >> (at & 7)) & ((1ul << bits) - 1));
    }
}

/* l_j = num_j / den_j of facet j (-BIG where den_j <= tol), dx = x - io, dp = po - io; a folded
 * odd facet is its even mirror's with the normal negated (exact: negation does not round). */
static T facet_walk_ratio(const struct facet_walk *d, int nx, int j, const T dx[], const T dp[], T tol)
{
    const int f = j >> WFOLD_OF(d);
    const T *a = d->normals + (long)f * nx, outer = d->h_outer[f], inner = d->h_inner[f];
    T an = 0, ad = 0, num, den;
    int i;
    for (i = 0; i < nx; ++i) {
        an += a[i] * dx[i];
        ad += a[i] * dp[i];
    }
    if (j & WFOLD_OF(d)) {
        an = -an;
        ad = -ad;
    }
    num = an - inner;
    den = outer - inner + ad;
    return den > tol ? num / den : -BIG;
}

/* The weights of one cell (col: nx + 1 stacked vertices) at level c: with bp, bo its first vertex
 * of P and of O and e_k = v_k - (bp or bo) for its other nx - 1 vertices, rhs - c bp - (1 - c) bo
 * = sum_k alpha_k e_k on the facet's hyperplane, solved in the coordinates without `drop` (the
 * normal's largest entry: an affine bijection of the hyperplane) by Gaussian elimination with
 * partial pivoting. The base weights are c - (P's alphas) and 1 - c - (O's). Writes alpha and
 * the cell's roles (role[0] = bp, role[1] = bo, role[2..] the others, as positions in col);
 * returns the smallest weight. */
static T facet_walk_cell(const struct facet_walk *d, int nx, int p, const int col[], int drop, T c, T oc,
                         const T rhs[], T alpha[], int role[])
{
    const int nv = WVERTS_OF(d), no = d->nouter[p], nd = nx - 1;
    const T (*V)[nv][nx] = (const T (*)[nv][nx])d->vertices;
    T M[MAX_NX][MAX_NX], b[MAX_NX], wp = c, wo = oc, low;
    int axis[MAX_NX], i, j, k, m = 2, bp = -1, bo = -1;
    for (i = 0, k = 0; i < nx; ++i)
        if (i != drop) axis[k++] = i;
    for (i = 0; i <= nx; ++i) {  /* the roles: the first of each set is its base */
        if (col[i] < no && bp < 0) bp = i;
        else if (col[i] >= no && bo < 0) bo = i;
        else role[m++] = i;
    }
    role[0] = bp;
    role[1] = bo;
    for (i = 0; i < nd; ++i) {
        const int u = axis[i];
        b[i] = rhs[u] - c * V[p][col[bp]][u] - oc * V[p][col[bo]][u];
        for (k = 0; k < nd; ++k) {
            const int v = col[role[2 + k]], base = v < no ? col[bp] : col[bo];
            M[i][k] = V[p][v][u] - V[p][base][u];
        }
    }
    for (k = 0; k < nd; ++k) {  /* elimination, the largest pivot of column k */
        int piv = k;
        T big = M[k][k] < 0 ? -M[k][k] : M[k][k];
        for (i = k + 1; i < nd; ++i) {
            T a = M[i][k] < 0 ? -M[i][k] : M[i][k];
            if (a > big) { big = a; piv = i; }
        }
        if (piv != k) {
            T t;
            for (j = 0; j < nd; ++j) { t = M[k][j]; M[k][j] = M[piv][j]; M[piv][j] = t; }
            t = b[k]; b[k] = b[piv]; b[piv] = t;
        }
        for (i = k + 1; i < nd; ++i) {
            T f = M[i][k] / M[k][k];
            for (j = k + 1; j < nd; ++j) M[i][j] -= f * M[k][j];
            b[i] -= f * b[k];
        }
    }
    for (i = nd - 1; i >= 0; --i) {  /* back substitution */
        T s = b[i];
        for (j = i + 1; j < nd; ++j) s -= M[i][j] * alpha[j];
        alpha[i] = s / M[i][i];
    }
    for (k = 0; k < nd; ++k) {
        if (col[role[2 + k]] < no) wp -= alpha[k];
        else wo -= alpha[k];
    }
    low = wp;
    if (wo < low) low = wo;
    for (k = 0; k < nd; ++k)
        if (alpha[k] < low) low = alpha[k];
    return low;
}

/* The certificate at facet j of pair p with l = l_j: c = l clipped to [0, 1] and the best of j's
 * cells at c (the largest smallest weight); certified where that weight is >= -tol (the pair's
 * tolerance: the weights' rounding grows with the sets' size) and l lies in [0, 1] (within
 * TOLF, l is dimensionless): then x is in c (P + po) + (1 - c)(O + io), so c = c*, and z (0 at c = 0)
 * and c are written. Returns whether certified. */
static int facet_walk_face(const struct facet_walk *d, int nx, int p, int j, T l, const T x[], const T po[], const T io[],
                           T tol, T *c_out, T z[])
{
    const int nv = WVERTS_OF(d), no = d->nouter[p];
    const T (*V)[nv][nx] = (const T (*)[nv][nx])d->vertices;
    const T *a = d->normals + (long)(j >> WFOLD_OF(d)) * nx;  /* (a mirror's |a_i| are the same) */
    const T c = l < 0 ? 0 : (l > 1 ? 1 : l), oc = 1 - c;
    T rhs[MAX_NX], alpha[MAX_NX], keep[MAX_NX], top = -BIG, amax = 0, score;
    int i, k, q, drop = 0, cell = -1, role[MAX_NX + 1], roles[MAX_NX + 1], col[MAX_NX + 1], best[MAX_NX + 1];
    for (i = 0; i < MAX_NX; ++i) keep[i] = alpha[i] = 0;  /* (GCC cannot tell that keep is set before use) */
    for (i = 0; i < nx; ++i) rhs[i] = x[i] - c * po[i] - oc * io[i];
    for (i = 0; i < nx; ++i) {  /* the normal's largest entry: the coordinate left out */
        T m = a[i] < 0 ? -a[i] : a[i];
        if (i == 0 || m > amax) { amax = m; drop = i; }
    }
    for (q = d->cell_start[j]; q < d->cell_start[j + 1]; ++q) {  /* the cell with the largest smallest weight */
        facet_walk_columns(d, nx, q, col);
        score = facet_walk_cell(d, nx, p, col, drop, c, oc, rhs, alpha, role);
        if (!(score == score)) score = -BIG;  /* a NaN (a singular cell in T) never wins */
        if (q == d->cell_start[j] || score > top) {
            top = score;
            cell = q;
            for (i = 0; i < nx - 1; ++i) keep[i] = alpha[i];
            for (i = 0; i <= nx; ++i) {
                roles[i] = role[i];
                best[i] = col[i];
            }
        }
    }
    if (!(cell >= 0 && top >= -tol && l >= -TOLF && l <= 1 + TOLF)) return 0;
    for (i = 0; i < nx; ++i) {  /* z = c (bp + po) + the P alphas' e_k */
        T s = c * V[p][best[roles[0]]][i] + c * po[i];
        for (k = 0; k < nx - 1; ++k)
            if (best[roles[2 + k]] < no) s += keep[k] * (V[p][best[roles[2 + k]]][i] - V[p][best[roles[0]]][i]);
        z[i] = s;
    }
    if (!(c > 0))
        for (i = 0; i < nx; ++i) z[i] = 0;
    *c_out = c;
    return 1;
}

/* The optimum of min c s.t. x in c (P + po) + (1 - c)(O + io) for pair p by the certified walk
 * (icjax.pairs.facet_walk.walk_pair without a last facet): c = 0 where x - io is in O; else the
 * best start facet, then the ascent to the best neighbour while it is better, at most wsteps
 * moves, and no expansion that would take the ratios evaluated past wevals; the certificate is
 * the final facet's (facet_walk_face), else its best neighbour's where their ratios tie. Without
 * one, x - po in P gives the outer law (c = 1, z = x: feasible, the fallback); else the step is
 * infeasible. Returns 1 certified, 2 the fallback, 0 infeasible. */
static int facet_walk_solve(const struct facet_walk *d, int nx, int p, const T x[], const T po[], const T io[], T *c_out, T z[])
{
    const int ns = WSTARTS_OF(d);
    const unsigned short *nbr_start = d->nbr_start;
    T dx[MAX_NX], dp[MAX_NX], tol = TOLF * d->tol_scale[p], best, top = -BIG;
    int i, k, j, moves = 0, evals, up = 1, runner = -1;
    for (i = 0; i < nx; ++i) {
        dx[i] = x[i] - io[i];
        dp[i] = po[i] - io[i];
    }
    if (facet_walk_in_set(d, nx, p + 1, dx, tol)) {  /* x - io in O: c = 0, exact */
        for (i = 0; i < nx; ++i) z[i] = 0;
        *c_out = 0;
        return 1;
    }
    j = d->start[p * ns];
    best = facet_walk_ratio(d, nx, j, dx, dp, tol);
    for (k = 1; k < d->nstart[p]; ++k) {  /* the first best start */
        const int s = d->start[p * ns + k];
        T r = facet_walk_ratio(d, nx, s, dx, dp, tol);
        if (r > best) { best = r; j = s; }
    }
    evals = d->nstart[p];
    while (up && moves < WSTEPS_OF(d)) {
        const int f = j >> WFOLD_OF(d), flip = j & WFOLD_OF(d);  /* a mirror's neighbours: k ^ 1 */
        const int first = nbr_start[f], deg = nbr_start[f + 1] - first;
        T r;
        if (evals + deg > WEVALS_OF(d)) break;
        runner = j;
        top = -BIG;
        for (k = 0; k < deg; ++k) {  /* the first best neighbour */
            const int nk = d->nbr[first + k] ^ flip;
            r = facet_walk_ratio(d, nx, nk, dx, dp, tol);
            if (k == 0 || r > top) { top = r; runner = nk; }
        }
        evals += deg;
        up = top > best;
        if (up) { j = runner; best = top; ++moves; }
    }
    /* best is l_j of the final facet; in single precision its best neighbour (the runner) is
     * tried where j's certificate fails and their ratios tie within TOLF: near-parallel
     * neighbours whose order float rounding decides (as walk_pair in float32) */
    if (facet_walk_face(d, nx, p, j, best, x, po, io, tol, c_out, z)) return 1;
    if (sizeof(T) <= 4 && runner >= 0 && runner != j && top >= best - TOLF
        && facet_walk_face(d, nx, p, runner, top, x, po, io, tol, c_out, z))
        return 1;
    for (i = 0; i < nx; ++i) {
        dx[i] = x[i] - po[i];
        z[i] = x[i];
    }
    *c_out = 1;
    return facet_walk_in_set(d, nx, p, dx, tol) ? 2 : 0;  /* x - po in P: the outer law */
}
