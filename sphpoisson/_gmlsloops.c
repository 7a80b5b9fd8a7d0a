/* The GMLS Laplacian's loops in C: each row's neighbour list from the pairs, each row's weighted
 * least-squares system factorised by Householder QR, and both rows' weights of every pair.
 * Wrapped by sphpoisson/compiled.py (gmls_count, gmls_fill, gmls_rows, gmls_weights);
 * sphpoisson/laplacians/gmls.py holds the numpy passes they are tested against.  Indices of
 * particles are int32, offsets int64.
 */
#include "_buffers.h"

#define MAX_DEGREE 15

/* pw[k][e] = xi_k^e for e <= degree. */
static inline void powers(const double *xi, int d, int degree, double pw[3][MAX_DEGREE + 1])
{
    for (int k = 0; k < d; k++) {
        pw[k][0] = 1.0;
        for (int e = 1; e <= degree; e++)
            pw[k][e] = pw[k][e - 1] * xi[k];
    }
}

/* The monomials xi^alpha of one offset (expo: n_mono x d exponents), from the powers of its
 * components. */
static inline void monomials(const double *xi, int d, const int32_t *expo, Py_ssize_t n_mono, int degree,
                             double *out)
{
    double pw[3][MAX_DEGREE + 1];
    powers(xi, d, degree, pw);
    for (Py_ssize_t c = 0; c < n_mono; c++) {
        double v = pw[0][expo[c * d]];
        for (int k = 1; k < d; k++)
            v *= pw[k][expo[c * d + k]];
        out[c] = v;
    }
}

static int max_degree(const int32_t *expo, Py_ssize_t n_mono, int d)
{
    int degree = 0;
    for (Py_ssize_t c = 0; c < n_mono; c++) {
        int s = 0;
        for (int k = 0; k < d; k++)
            s += expo[c * d + k];
        if (s > degree)
            degree = s;
    }
    return degree;
}

/* gmls_count(a, b, g_lo, g_hi, count): count[row - g_lo] += 1 for every end of a pair that is
 * a row. */
static PyObject *gmls_count(PyObject *self, PyObject *args)
{
    PyObject *o[3];
    Py_ssize_t g_lo, g_hi;
    if (!PyArg_ParseTuple(args, "OOnnO", &o[0], &o[1], &g_lo, &g_hi, &o[2]))
        return NULL;
    Buf b[3];
    const char *names[3] = {"a", "b", "count"};
    const Py_ssize_t sizes[3] = {4, 4, 8};
    if (get_buffers(o, b, 3, names, sizes, FROM_ARG(2, 3)) < 0)
        return NULL;
    const Py_ssize_t n = COUNT(b[0]);
    if (COUNT(b[1]) != n || COUNT(b[2]) < g_hi - g_lo) {
        release(b, 3);
        PyErr_SetString(PyExc_ValueError, "gmls_count: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t);
    int64_t *count = DATA(b[2], int64_t);
    for (Py_ssize_t p = 0; p < n; p++) {
        if (pa[p] >= g_lo && pa[p] < g_hi)
            count[pa[p] - g_lo]++;
        if (pb[p] >= g_lo && pb[p] < g_hi)
            count[pb[p] - g_lo]++;
    }
    release(b, 3);
    Py_RETURN_NONE;
}

/* gmls_fill(a, b, r, g_lo, g_hi, fill, nbr, dist): every end of a pair that is a row gets the
 * other end and the distance at slot fill[row - g_lo], which then moves on. */
static PyObject *gmls_fill(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    Py_ssize_t g_lo, g_hi;
    if (!PyArg_ParseTuple(args, "OOOnnOOO", &o[0], &o[1], &o[2], &g_lo, &g_hi, &o[3], &o[4], &o[5]))
        return NULL;
    Buf b[6];
    const char *names[6] = {"a", "b", "r", "fill", "nbr", "dist"};
    const Py_ssize_t sizes[6] = {4, 4, 8, 8, 4, 8};
    if (get_buffers(o, b, 6, names, sizes, FROM_ARG(3, 6)) < 0)
        return NULL;
    const Py_ssize_t n = COUNT(b[0]), slots = COUNT(b[4]);
    if (COUNT(b[1]) != n || COUNT(b[2]) != n || COUNT(b[3]) < g_hi - g_lo || COUNT(b[5]) < slots) {
        release(b, 6);
        PyErr_SetString(PyExc_ValueError, "gmls_fill: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t);
    const double *r = DATA(b[2], double);
    int64_t *fill = DATA(b[3], int64_t);
    int32_t *nbr = DATA(b[4], int32_t);
    double *dist = DATA(b[5], double);
    int overflow = 0;
    for (Py_ssize_t p = 0; p < n && !overflow; p++) {
        const int32_t ends[2][2] = {{pa[p], pb[p]}, {pb[p], pa[p]}};
        for (int e = 0; e < 2; e++) {
            const int32_t row = ends[e][0];
            if (row < g_lo || row >= g_hi)
                continue;
            const int64_t slot = fill[row - g_lo]++;
            if (slot >= slots) {
                overflow = 1;
                break;
            }
            nbr[slot] = ends[e][1];
            dist[slot] = r[p];
        }
    }
    release(b, 6);
    if (overflow) {
        PyErr_SetString(PyExc_ValueError, "gmls_fill: more pairs than counted");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* (R^T R)^-1 rhs into out, R the upper triangle left by householder_qr (diagonal in diag). */
static void normal_solve(const double *a, Py_ssize_t n, Py_ssize_t M, const double *diag, const double *rhs,
                         double *y, double *out)
{
#define R_(i, j) ((i) == (j) ? diag[i] : a[(j) * n + (i)])
    for (Py_ssize_t i = 0; i < M; i++) {
        double s = rhs[i];
        for (Py_ssize_t k = 0; k < i; k++)
            s -= R_(k, i) * y[k];
        y[i] = s / diag[i];
    }
    for (Py_ssize_t i = M - 1; i >= 0; i--) {
        double s = y[i];
        for (Py_ssize_t k = i + 1; k < M; k++)
            s -= R_(i, k) * out[k];
        out[i] = s / diag[i];
    }
#undef R_
}

/* One row: A = diag(sqrt(omega)) P (n x M, column-major in `a`) factorised by Householder QR in
 * place; then c = R^-1 R^-T t (the normal equations' solution without forming them), with
 * g != NULL also e = R^-1 R^-T g (into e), and the Frobenius condition ||R||_F ||R^-1||_F of A.
 * Returns 1 where A is rank-deficient. */
static int solve_row(double *a, Py_ssize_t n, Py_ssize_t M, const double *t, double *c, double *cond,
                     double *work, const double *g, double *e)
{
    *cond = INFINITY;                                 /* until the factorisation succeeds */
    double frob2 = 0.0;
    for (Py_ssize_t k = 0; k < n * M; k++)
        frob2 += a[k] * a[k];
    for (Py_ssize_t col = 0; col < M; col++) {
        double *restrict v = a + col * n;
        double norm2 = 0.0;
#pragma omp simd reduction(+:norm2)
        for (Py_ssize_t r = col; r < n; r++)
            norm2 += v[r] * v[r];
        const double norm = sqrt(norm2);
        if (!(norm > 1e-14 * sqrt(frob2)))
            return 1;
        const double alpha = v[col] > 0.0 ? -norm : norm;
        v[col] -= alpha;
        const double f0 = 2.0 / (norm2 - 2.0 * alpha * (v[col] + alpha) + alpha * alpha);   /* 2 / |v|^2 */
        for (Py_ssize_t other = col + 1; other < M; other++) {
            double *restrict w = a + other * n, dot = 0.0;
#pragma omp simd reduction(+:dot)
            for (Py_ssize_t r = col; r < n; r++)
                dot += v[r] * w[r];
            const double f = f0 * dot;
#pragma omp simd
            for (Py_ssize_t r = col; r < n; r++)
                w[r] -= f * v[r];
        }
        work[col] = alpha;                 /* R's diagonal; R[i][j] = a[j * n + i] above it */
    }
    double *y = work + M;
    normal_solve(a, n, M, work, t, y, c);
    if (g != NULL)
        normal_solve(a, n, M, work, g, y, e);
    /* ||R^-1||_F: the columns of R^-1, each by back substitution on a unit vector. */
#define R_(i, j) ((i) == (j) ? work[i] : a[(j) * n + (i)])
    double inv2 = 0.0;
    double *x = y;
    for (Py_ssize_t j = 0; j < M; j++) {
        for (Py_ssize_t i = j; i >= 0; i--) {
            double s = i == j ? 1.0 : 0.0;
            for (Py_ssize_t k = i + 1; k <= j; k++)
                s -= R_(i, k) * x[k];
            x[i] = s / work[i];
            inv2 += x[i] * x[i];
        }
    }
#undef R_
    *cond = sqrt(frob2 * inv2);
    return !isfinite(*cond);
}

/* The derivative along `normal` of every monomial at xi (expo: M x d). */
static void normal_derivatives(const double *xi, const double *normal, int d, const int32_t *expo, Py_ssize_t M,
                               int degree, double *out)
{
    double pw[3][MAX_DEGREE + 1];
    powers(xi, d, degree, pw);
    for (Py_ssize_t c = 0; c < M; c++) {
        double sum = 0.0;
        for (int a = 0; a < d; a++) {
            const int ea = expo[c * d + a];
            if (ea == 0 || normal[a] == 0.0)
                continue;
            double v = ea * pw[a][ea - 1] * normal[a];
            for (int k = 0; k < d; k++)
                if (k != a)
                    v *= pw[k][expo[c * d + k]];
            sum += v;
        }
        out[c] = sum;
    }
}

/* The k-th smallest of v[0 .. n-1] (0-based; v is reordered). */
static double kth_smallest(double *v, Py_ssize_t n, Py_ssize_t k)
{
    Py_ssize_t lo = 0, hi = n - 1;
    while (lo < hi) {
        const double pivot = v[(lo + hi) / 2];
        Py_ssize_t i = lo, j = hi;
        while (i <= j) {
            while (v[i] < pivot)
                i++;
            while (v[j] > pivot)
                j--;
            if (i <= j) {
                const double t = v[i];
                v[i] = v[j];
                v[j] = t;
                i++;
                j--;
            }
        }
        if (k <= j)
            hi = j;
        else if (k >= i)
            lo = i;
        else
            break;
    }
    return v[k];
}

/* gmls_rows(ptr, nbr, dist, x, d, g_lo, nearest, nearest_constrained, reach, shape, expo, target,
 * limit, foot, normal, coef, radius, cond, bad, flux_weight): the fit of rows k = 0 .. m - 1,
 * whose neighbours are nbr[ptr[k]:ptr[k + 1]] at distances dist there.  The row's radius rho_i
 * (radius[g_lo + k]) is the distance of its nearest-th neighbour, at most reach; its points are
 * the neighbours within rho_i, weighted omega = exp(-(shape r / rho_i)^2), and its weight of
 * neighbour j is omega_j p((x_j - x_i) / rho_i) . c_i with c_i in coef[(g_lo + k) * M ...]
 * (M = monomials).  target: the Laplacian of each monomial at 0, divided by rho_i^2 on the way
 * out.  cond[k]: the Frobenius condition of the row's system; bad[k] = 1 (and c_i zero) where it
 * is rank-deficient, has fewer points than monomials or a condition above limit.  A row whose
 * foot (m x d: the offset of its nearest Neumann wall point, NaN for none) is given fits on its
 * nearest_constrained nearest neighbours instead and, where the foot lies within rho_i, honours
 * the flux there, n . grad p(foot) = q (normal: m x d): its coefficients become
 * c - (c . g / g . e) e with g the normal derivatives of the monomials at the foot and
 * e = (A^T A)^-1 g, and flux_weight[k] = (c . g / g . e) / rho_i, the weight of q in its row. */
static PyObject *gmls_rows(PyObject *self, PyObject *args)
{
    PyObject *o[13];
    Py_ssize_t d, g_lo, nearest, nearest_constrained;
    double reach, shape, limit;
    if (!PyArg_ParseTuple(args, "OOOOnnnnddOOdOOOOOOO", &o[0], &o[1], &o[2], &o[3], &d, &g_lo, &nearest,
                          &nearest_constrained, &reach, &shape, &o[4], &o[5], &limit, &o[6], &o[7], &o[8], &o[9],
                          &o[10], &o[11], &o[12]))
        return NULL;
    Buf b[13];
    const char *names[13] = {"ptr", "nbr", "dist", "x", "expo", "target", "foot", "normal", "coef", "radius",
                             "cond", "bad", "flux_weight"};
    const Py_ssize_t sizes[13] = {8, 4, 8, 8, 4, 8, 8, 8, 8, 8, 8, 1, 8};
    if (get_buffers(o, b, 13, names, sizes, FROM_ARG(8, 13)) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1, M = COUNT(b[5]);
    const int64_t *ptr = DATA(b[0], int64_t);
    const int32_t *expo = DATA(b[4], int32_t);
    if (d < 1 || d > 3 || m < 0 || M < 1 || nearest < 1 || nearest_constrained < 1 || COUNT(b[4]) != M * d ||
        COUNT(b[10]) < m ||
        COUNT(b[11]) < m || COUNT(b[8]) < (g_lo + m) * M || COUNT(b[9]) < g_lo + m || COUNT(b[6]) < m * d ||
        COUNT(b[7]) < m * d || COUNT(b[12]) < m || (m > 0 && (COUNT(b[1]) < ptr[m] || COUNT(b[2]) < ptr[m]))) {
        release(b, 13);
        PyErr_SetString(PyExc_ValueError, "gmls_rows: array lengths disagree");
        return NULL;
    }
    const int degree = max_degree(expo, M, (int)d);
    if (degree > MAX_DEGREE) {
        release(b, 13);
        PyErr_SetString(PyExc_ValueError, "gmls_rows: degree too high");
        return NULL;
    }
    Py_ssize_t widest = 0;
    for (Py_ssize_t k = 0; k < m; k++)
        if (ptr[k + 1] - ptr[k] > widest)
            widest = ptr[k + 1] - ptr[k];
    const int32_t *nbr = DATA(b[1], int32_t);
    const double *dist = DATA(b[2], double), *x = DATA(b[3], double), *target = DATA(b[5], double);
    const double *foot = DATA(b[6], double), *normal = DATA(b[7], double);
    double *coef = DATA(b[8], double), *radius = DATA(b[9], double), *cond = DATA(b[10], double);
    uint8_t *bad = DATA(b[11], uint8_t);
    double *flux_weight = DATA(b[12], double);
    double *a = malloc(sizeof(double) * (widest * M + 5 * M + widest + 1));
    if (a == NULL) {
        release(b, 13);
        return PyErr_NoMemory();
    }
    double *work = a + widest * M, *p = work + 2 * M, *g = p + M, *e = g + M, *sel = e + M;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t k = 0; k < m; k++) {
        const Py_ssize_t count = ptr[k + 1] - ptr[k];
        const int64_t i = g_lo + k;
        double *c = coef + i * M;
        double rho = reach;
        const Py_ssize_t want = isfinite(foot[k * d]) ? nearest_constrained : nearest;
        if (count >= want) {
            memcpy(sel, dist + ptr[k], sizeof(double) * count);
            const double r_k = kth_smallest(sel, count, want - 1);
            if (r_k < rho)
                rho = r_k;
        }
        radius[i] = rho;
        Py_ssize_t n = 0;
        for (Py_ssize_t e = 0; e < count; e++) {
            const int64_t slot = ptr[k] + e, j = nbr[slot];
            if (!(dist[slot] <= rho))
                continue;
            double xi[3];
            for (int q = 0; q < d; q++)
                xi[q] = (x[j * d + q] - x[i * d + q]) / rho;
            monomials(xi, (int)d, expo, M, degree, p);
            const double t = shape * dist[slot] / rho, s = exp(-0.5 * t * t);     /* sqrt(omega) */
            for (Py_ssize_t col = 0; col < M; col++)
                a[col * widest + n] = s * p[col];
            n++;
        }
        /* Compact the columns to a leading dimension of n. */
        if (n < widest)
            for (Py_ssize_t col = 1; col < M; col++)
                memmove(a + col * n, a + col * widest, sizeof(double) * n);
        /* The flux constraint where the row's foot lies within its fit. */
        const double *fk = foot + k * d;
        double fr2 = 0.0, fxi[3];
        for (int q = 0; q < d; q++) {
            fxi[q] = fk[q] / rho;
            fr2 += fxi[q] * fxi[q];
        }
        const int constrained = fr2 <= 1.0;           /* false for NaN: no Neumann wall near */
        if (constrained)
            normal_derivatives(fxi, normal + k * d, (int)d, expo, M, degree, g);
        int fail = n < M;
        flux_weight[k] = 0.0;
        if (!fail) {
            fail = solve_row(a, n, M, target, c, &cond[k], work, constrained ? g : NULL, e);
            fail = fail || !(cond[k] <= limit);
            if (!fail && constrained) {
                double cg = 0.0, ge = 0.0;
                for (Py_ssize_t col = 0; col < M; col++) {
                    cg += c[col] * g[col];
                    ge += g[col] * e[col];
                }
                const double f = cg / ge;
                fail = !isfinite(f);
                for (Py_ssize_t col = 0; col < M; col++)
                    c[col] -= f * e[col];
                flux_weight[k] = fail ? 0.0 : f / rho;
            }
        } else {
            cond[k] = INFINITY;
        }
        const double scale = 1.0 / (rho * rho);
        for (Py_ssize_t col = 0; col < M; col++)
            c[col] = fail ? 0.0 : c[col] * scale;
        if (fail)
            flux_weight[k] = 0.0;
        bad[k] = (uint8_t)fail;
    }
    Py_END_ALLOW_THREADS
    free(a);
    release(b, 13);
    Py_RETURN_NONE;
}

/* gmls_weights(a, b, r, x, d, radius, shape, vol, v0, coef, expo, s, t): V_a w_ab and V_b w_ba of
 * every pair, w_ab = omega(r / rho_a) p((x_b - x_a) / rho_a) . c_a (zero beyond rho_a) and w_ba the
 * same from b's side (radius: rho per particle, zero off the rows; coef: n_held x M, zero off the
 * rows; v0 > 0: every volume is v0). */
static PyObject *gmls_weights(PyObject *self, PyObject *args)
{
    PyObject *o[10];
    Py_ssize_t d;
    double shape, v0;
    if (!PyArg_ParseTuple(args, "OOOOnOdOdOOOO", &o[0], &o[1], &o[2], &o[3], &d, &o[4], &shape, &o[5], &v0,
                          &o[6], &o[7], &o[8], &o[9]))
        return NULL;
    Buf b[10];
    const char *names[10] = {"a", "b", "r", "x", "radius", "vol", "coef", "expo", "s", "t"};
    const Py_ssize_t sizes[10] = {4, 4, 8, 8, 8, 8, 8, 4, 8, 8};
    if (get_buffers(o, b, 10, names, sizes, FROM_ARG(8, 10)) < 0)
        return NULL;
    const Py_ssize_t n = COUNT(b[0]), M = d > 0 ? COUNT(b[7]) / d : 0;
    if (d < 1 || d > 3 || COUNT(b[1]) != n || COUNT(b[2]) != n || COUNT(b[8]) < n || COUNT(b[9]) < n) {
        release(b, 10);
        PyErr_SetString(PyExc_ValueError, "gmls_weights: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t), *expo = DATA(b[7], int32_t);
    const double *r = DATA(b[2], double), *x = DATA(b[3], double), *radius = DATA(b[4], double);
    const double *vol = DATA(b[5], double), *coef = DATA(b[6], double);
    double *s = DATA(b[8], double), *t = DATA(b[9], double);
    const int degree = max_degree(expo, M, (int)d);
    double *p = malloc(sizeof(double) * (M + 1));
    if (p == NULL || degree > MAX_DEGREE) {
        free(p);
        release(b, 10);
        if (degree > MAX_DEGREE) {
            PyErr_SetString(PyExc_ValueError, "gmls_weights: degree too high");
            return NULL;
        }
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t k = 0; k < n; k++) {
        const int64_t ends[2] = {pa[k], pb[k]};
        double *out[2] = {s + k, t + k};
        for (int e = 0; e < 2; e++) {
            const int64_t i = ends[e], j = ends[1 - e];
            const double rho = radius[i];
            if (!(r[k] <= rho)) {
                *out[e] = 0.0;
                continue;
            }
            double xi[3];
            for (int q = 0; q < d; q++)
                xi[q] = (x[j * d + q] - x[i * d + q]) / rho;
            monomials(xi, (int)d, expo, M, degree, p);
            const double *ci = coef + i * M;
            double sum = 0.0;
            for (Py_ssize_t c = 0; c < M; c++)
                sum += ci[c] * p[c];
            const double q = shape * r[k] / rho;
            *out[e] = (v0 > 0.0 ? v0 : vol[i]) * exp(-q * q) * sum;
        }
    }
    Py_END_ALLOW_THREADS
    free(p);
    release(b, 10);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"gmls_count", gmls_count, METH_VARARGS, "Neighbours of every row over one chunk of pairs."},
    {"gmls_fill", gmls_fill, METH_VARARGS, "Each row's neighbours and distances from one chunk of pairs."},
    {"gmls_rows", gmls_rows, METH_VARARGS, "GMLS row coefficients by Householder QR."},
    {"gmls_weights", gmls_weights, METH_VARARGS, "GMLS weights of both rows of every pair."},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_gmlsloops",
                                    "The GMLS passes (see sphpoisson/compiled.py).", -1, methods};

PyMODINIT_FUNC PyInit__gmlsloops(void) { return PyModule_Create(&module); }
