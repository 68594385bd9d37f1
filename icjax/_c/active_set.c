/* The pairs solved by the active set (icjax/pairs/active_set.py), a template of icjax/_c: every
 * set of the chain as rows F y <= g padded to ns rows (0'y <= 1), and each pair's cold basis
 * (n rows I of its outer set) and F_I^{-1}; at most maxpiv pivots per solve. */
struct active_set {
    int ns, maxpiv;
    const T *setf;    /* [npairs + 1][ns][nx] */
    const T *setg;    /* [npairs + 1][ns] */
    const int *init;  /* [npairs][nx] */
    const T *initinv; /* [npairs][nx][nx] */
};

/* The optimum of min c s.t. x in c (P + po) + (1 - c)(O + io) for pair p by the dual simplex
 * method from the cold basis {c >= 0} + I rows, at most maxpiv pivots: rows of A y <= b are the
 * outer set's, the inner set's (both ns rows), c >= 0 and c <= 1. Returns 1 optimal, 0
 * infeasible, -1 the pivot limit. The state of the loop: 0 running, 1 optimal, 2 infeasible,
 * 3 the pivot limit. Every comparison of a pass is made whatever the ones before it found,
 * so that a pass costs the same at every x. */
static int active_set_solve(const struct active_set *d, int nx, int p, const T x[], const T po[], const T io[], T *c_out, T z[])
{
    const int ns = NS_OF(d), nr = 2 * ns + 2;
    const T (*setf)[ns][nx] = (const T (*)[ns][nx])d->setf;
    const T (*setg)[ns] = (const T (*)[ns])d->setg;
    const int (*init)[nx] = (const int (*)[nx])d->init;
    const T (*initinv)[nx][nx] = (const T (*)[nx][nx])d->initinv;
    T A[2 * MAX_NS + 2][MAX_NX + 1], b[2 * MAX_NS + 2], inv[MAX_NX + 1][MAX_NX + 1], y[MAX_NX + 1], s[2 * MAX_NS + 2];
    T cost[MAX_NX + 1], tol, big = 0, c;
    int B[MAX_NX + 1], i, j, k, it, state = 0, q = 0;
    for (i = 0; i < ns; ++i) {
        T fpp = 0, foo = 0, fox = 0;
        for (j = 0; j < nx; ++j) {
            fpp += setf[p][i][j] * po[j];
            foo += setf[p + 1][i][j] * io[j];
            fox += setf[p + 1][i][j] * x[j];
            A[i][j] = setf[p][i][j];
            A[ns + i][j] = -setf[p + 1][i][j];
        }
        A[i][nx] = -(setg[p][i] + fpp);
        b[i] = 0;
        A[ns + i][nx] = setg[p + 1][i] + foo;
        b[ns + i] = setg[p + 1][i] + foo - fox;
    }
    for (j = 0; j < nx; ++j) A[2 * ns][j] = A[2 * ns + 1][j] = 0;
    A[2 * ns][nx] = -1; b[2 * ns] = 0;
    A[2 * ns + 1][nx] = 1; b[2 * ns + 1] = 1;
    for (i = 0; i < nr; ++i) {
        T m = b[i] < 0 ? -b[i] : b[i];
        if (m > big) big = m;
    }
    {
        T amax = 0;
        for (i = 0; i < nr; ++i)
            for (j = 0; j <= nx; ++j) {
                T a = A[i][j] < 0 ? -A[i][j] : A[i][j];
                if (a > amax) amax = a;
            }
        tol = TOLF * (1 + big + amax);
    }
    /* the perturbed objective e_c + eps w, w = (-sum_{i in I} F_i, 0) */
    for (j = 0; j < nx; ++j) {
        T sum = 0;
        for (i = 0; i < nx; ++i) sum += setf[p][init[p][i]][j];
        cost[j] = -(T)1e-10 * sum;
    }
    cost[nx] = 1;
    /* the cold basis and its inverse [[F_I^{-1} h, F_I^{-1}], [-1, 0]], h = A[I][nx] */
    B[0] = 2 * ns;
    for (i = 0; i < nx; ++i) B[i + 1] = init[p][i];
    for (i = 0; i < nx; ++i) {
        T t = 0;
        for (j = 0; j < nx; ++j) { t += initinv[p][i][j] * A[init[p][j]][nx]; inv[i][j + 1] = initinv[p][i][j]; }
        inv[i][0] = t;
    }
    inv[nx][0] = -1;
    for (j = 1; j <= nx; ++j) inv[nx][j] = 0;
    for (it = 0; it <= MAXPIV_OF(d); ++it) {  /* a fixed number of passes; a finished solve idles */
        T dir[MAX_NX + 1], mu[MAX_NX + 1], best = BIG;
        int first = -1, l = -1;
        if (state) break;
        for (i = 0; i <= nx; ++i) {
            y[i] = 0;
            for (j = 0; j <= nx; ++j) y[i] += inv[i][j] * b[B[j]];
        }
        q = 0;
        for (k = 0; k < nr; ++k) {
            T a = 0;
            for (j = 0; j <= nx; ++j) a += A[k][j] * y[j];
            s[k] = b[k] - a;
            if (s[k] < s[q]) q = k;  /* the most violated row: the first minimum */
            if (s[k] < -tol && first < 0) first = k;
        }
        if (first < 0) { state = 1; break; }  /* optimal */
        if (it == MAXPIV_OF(d)) { state = 3; break; }  /* the pivot limit */
        if (it >= 4 * (nx + 1)) q = first;  /* Bland's rule as a safeguard */
        for (i = 0; i <= nx; ++i) {
            dir[i] = 0;
            mu[i] = 0;
            for (j = 0; j <= nx; ++j) { dir[i] += inv[j][i] * A[q][j]; mu[i] -= inv[j][i] * cost[j]; }
            if (mu[i] < 0) mu[i] = 0;
        }
        for (i = 0; i <= nx; ++i)
            if (dir[i] > tol) {
                T ratio = mu[i] / dir[i];
                if (ratio < best) best = ratio;
            }
        for (i = 0; i <= nx; ++i)  /* ties leave by the smallest row */
            if (dir[i] > tol && mu[i] / dir[i] <= best + tol * (1 + (best < 0 ? -best : best)) && (l < 0 || B[i] < B[l])) l = i;
        if (l < 0) {  /* no dir > 0: infeasible, unless the violation is rounding (as the JAX solve) */
            T imax = 0, smin = 0;
            for (i = 0; i <= nx; ++i)
                for (j = 0; j <= nx; ++j) {
                    T a = inv[i][j] < 0 ? -inv[i][j] : inv[i][j];
                    if (a > imax) imax = a;
                }
            for (k = 0; k < nr; ++k) if (s[k] < smin) smin = s[k];
            state = smin >= -tol * (1 + (nx + 1) * imax) ? 1 : 2;
            break;
        }
        {   /* Sherman-Morrison for row l of A_B replaced by a_q */
            T w[MAX_NX + 1], col[MAX_NX + 1], dl = dir[l];
            for (j = 0; j <= nx; ++j) {
                T t = 0;
                for (k = 0; k <= nx; ++k) t += A[q][k] * inv[k][j];
                w[j] = t - (j == l ? 1 : 0);
            }
            for (i = 0; i <= nx; ++i) col[i] = inv[i][l];
            for (i = 0; i <= nx; ++i)
                for (j = 0; j <= nx; ++j) inv[i][j] -= col[i] * w[j] / dl;
            B[l] = q;
        }
    }
    if (state != 1) {  /* infeasible (0) or the pivot limit (-1): the caller's fallback */
        *c_out = 1;
        for (i = 0; i < nx; ++i) z[i] = x[i];
        return state == 3 ? -1 : 0;
    }
    {   /* one step of iterative refinement, as the JAX solve (y2 zeroed: GCC cannot tell that the loop sets y2[nx]) */
        T res[MAX_NX + 1], y2[MAX_NX + 1] = {0};
        for (i = 0; i <= nx; ++i) {
            T a = 0;
            for (j = 0; j <= nx; ++j) a += A[B[i]][j] * y[j];
            res[i] = b[B[i]] - a;
        }
        for (i = 0; i <= nx; ++i) {
            T t = 0;
            for (j = 0; j <= nx; ++j) t += inv[i][j] * res[j];
            y2[i] = y[i] + t;
        }
        c = y2[nx] < 0 ? 0 : (y2[nx] > 1 ? 1 : y2[nx]);
        for (i = 0; i < nx; ++i) z[i] = c > 0 ? y2[i] : 0;
    }
    *c_out = c;
    return 1;
}
