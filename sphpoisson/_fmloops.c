/* The Fatehi-Manzari Laplacian's loops in C: its moments summed over the pairs, each row's small
 * solves, and both rows' weights of every pair.  Wrapped by sphpoisson/compiled.py (fm_moments,
 * fm_rows, fm_weights); sphpoisson/laplacians/fatehi_manzari.py holds the numpy passes they are
 * tested against.  Indices of particles are int32.
 */
#include "_buffers.h"

/* Products e_k1 e_k2 ... of the monomials listed in `mono` (count x degree, int32 axis indices),
 * each multiplied left to right as the numpy form multiplies them. */
static inline double monomial(const double *e, const int32_t *mono, int degree)
{
    double v = e[mono[0]];
    for (int k = 1; k < degree; k++)
        v *= e[mono[k]];
    return v;
}

/* The moments of both rows of pairs [0, n) into total (see fm_moments); inlined with constant
 * d, n_odd and n_even where the caller gives them. */
static inline __attribute__((always_inline)) void moments_of_pairs(
    const int32_t *pa, const int32_t *pb, const double *r, const double *dw, const double *x,
    const double *vol, double v0, Py_ssize_t g_lo, Py_ssize_t g_hi, const int32_t *odd,
    const int32_t *even, double *total, Py_ssize_t n, const int d, const int n_odd, const int n_even)
{
    const int ncomp = 2 * n_odd + n_even;
    for (Py_ssize_t p = 0; p < n; p++) {
        const int64_t i = pa[p], j = pb[p];
        const int a_row = i >= g_lo && i < g_hi, b_row = j >= g_lo && j < g_hi;
        if (!a_row && !b_row)
            continue;
        double e[3], odd_pw[10], even_pw[15];
        for (int k = 0; k < d; k++)
            e[k] = (x[i * d + k] - x[j * d + k]) / r[p];      /* from b to a: row a's direction */
        /* The monomials once for both rows: row b's direction is -e, which flips the sign of
         * the odd ones exactly and leaves the even ones as they are. */
        for (int c = 0; c < n_odd; c++)
            odd_pw[c] = monomial(e, odd + 3 * c, 3);
        for (int c = 0; c < n_even; c++)
            even_pw[c] = monomial(e, even + 4 * c, 4);
        for (int end = 0; end < 2; end++) {
            if (!(end == 0 ? a_row : b_row))
                continue;
            const int64_t row = end == 0 ? i : j, other = end == 0 ? j : i;
            const double kv = (v0 > 0.0 ? v0 : vol[other]) * dw[p];
            const double kr = kv * r[p], kr2 = kr * r[p];
            /* (-kv) pw == kv (-pw) bit for bit: row b adds the odd terms with kv negated. */
            const double kvo = end == 0 ? kv : -kv, kr2o = end == 0 ? kr2 : -kr2;
            double *t = total + (row - g_lo) * ncomp;
            for (int c = 0; c < n_odd; c++) {
                t[c] += kvo * odd_pw[c];
                t[n_odd + c] += kr2o * odd_pw[c];
            }
            for (int c = 0; c < n_even; c++)
                t[2 * n_odd + c] += kr * even_pw[c];
        }
    }
}

/* fm_moments(a, b, r, dw, x, d, vol, v0, g_lo, g_hi, odd, even, total): the Fatehi-Manzari
 * moments S (odd), U (odd) and R (even) of both rows of every pair, row by row in `total`
 * (m x (2 n_odd + n_even)). */
static PyObject *fm_moments(PyObject *self, PyObject *args)
{
    PyObject *o[9];
    Py_ssize_t d, g_lo, g_hi;
    double v0;
    if (!PyArg_ParseTuple(args, "OOOOOnOdnnOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &d, &o[5], &v0,
                          &g_lo, &g_hi, &o[6], &o[7], &o[8]))
        return NULL;
    Buf b[9];
    const char *names[9] = {"a", "b", "r", "dw", "x", "vol", "odd", "even", "total"};
    const Py_ssize_t sizes[9] = {4, 4, 8, 8, 8, 8, 4, 4, 8};
    if (get_buffers(o, b, 9, names, sizes, 1u << 8) < 0)
        return NULL;
    const Py_ssize_t n = COUNT(b[0]), m = g_hi - g_lo;
    const Py_ssize_t n_odd = COUNT(b[6]) / 3, n_even = COUNT(b[7]) / 4, ncomp = 2 * n_odd + n_even;
    /* at most 10 odd and 15 even monomials (3D) */
    if (d < 1 || d > 3 || COUNT(b[1]) != n || COUNT(b[2]) != n || COUNT(b[3]) != n || COUNT(b[8]) < m * ncomp
        || n_odd > 10 || n_even > 15) {
        release(b, 9);
        PyErr_SetString(PyExc_ValueError, "fm_moments: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t);
    const int32_t *odd = DATA(b[6], int32_t), *even = DATA(b[7], int32_t);
    const double *r = DATA(b[2], double), *dw = DATA(b[3], double), *x = DATA(b[4], double);
    const double *vol = DATA(b[5], double);
    double *total = DATA(b[8], double);
    Py_BEGIN_ALLOW_THREADS
    /* With the counts known at compile time the loops unroll (2D: 4 odd and 5 even monomials,
     * 3D: 10 and 15); other tables take the general loop. */
    if (d == 2 && n_odd == 4 && n_even == 5)
        moments_of_pairs(pa, pb, r, dw, x, vol, v0, g_lo, g_hi, odd, even, total, n, 2, 4, 5);
    else if (d == 3 && n_odd == 10 && n_even == 15)
        moments_of_pairs(pa, pb, r, dw, x, vol, v0, g_lo, g_hi, odd, even, total, n, 3, 10, 15);
    else
        moments_of_pairs(pa, pb, r, dw, x, vol, v0, g_lo, g_hi, odd, even, total, n, (int)d, (int)n_odd,
                         (int)n_even);
    Py_END_ALLOW_THREADS
    release(b, 9);
    Py_RETURN_NONE;
}

/* fm_weights(a, b, r, dw, x, d, vol, v0, coef, quad, s, t): V_a w_ab and V_b w_ba of the
 * Fatehi-Manzari form from the coefficients of rows a and b (coef: n_held x (n_quad + d), the
 * quadratic's coefficients then c; quad: n_quad x 2 axis pairs). */
static PyObject *fm_weights(PyObject *self, PyObject *args)
{
    PyObject *o[10];
    Py_ssize_t d;
    double v0;
    if (!PyArg_ParseTuple(args, "OOOOOnOdOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &d, &o[5], &v0, &o[6],
                          &o[7], &o[8], &o[9]))
        return NULL;
    Buf b[10];
    const char *names[10] = {"a", "b", "r", "dw", "x", "vol", "coef", "quad", "s", "t"};
    const Py_ssize_t sizes[10] = {4, 4, 8, 8, 8, 8, 8, 4, 8, 8};
    if (get_buffers(o, b, 10, names, sizes, FROM_ARG(8, 10)) < 0)
        return NULL;
    const Py_ssize_t n = COUNT(b[0]), n_quad = COUNT(b[7]) / 2, width = n_quad + d;
    if (d < 1 || d > 3 || COUNT(b[1]) != n || COUNT(b[2]) != n || COUNT(b[3]) != n || COUNT(b[8]) < n ||
        COUNT(b[9]) < n) {
        release(b, 10);
        PyErr_SetString(PyExc_ValueError, "fm_weights: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t), *quad = DATA(b[7], int32_t);
    const double *r = DATA(b[2], double), *dw = DATA(b[3], double), *x = DATA(b[4], double);
    const double *vol = DATA(b[5], double), *coef = DATA(b[6], double);
    double *s = DATA(b[8], double), *t = DATA(b[9], double);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < n; p++) {
        const int64_t i = pa[p], j = pb[p];
        double e[3];
        for (int k = 0; k < d; k++)
            e[k] = (x[i * d + k] - x[j * d + k]) / r[p];
        const double *ca = coef + i * width, *cb = coef + j * width;
        double qa = 0.0, qb = 0.0, la = 0.0, lb = 0.0;
        for (Py_ssize_t c = 0; c < n_quad; c++) {
            const double ee = e[quad[2 * c]] * e[quad[2 * c + 1]];      /* shared by both rows */
            qa += ca[c] * ee;
            qb += cb[c] * ee;
        }
        for (int k = 0; k < d; k++) {
            la += ca[n_quad + k] * e[k];
            lb += cb[n_quad + k] * e[k];
        }
        /* V_a w_ab = -V_a V_b dW [2 q_a / r + c_a . e],  V_b w_ba = -V_a V_b dW [2 q_b / r - c_b . e] */
        const double f = -(dw[p] * (v0 > 0.0 ? v0 * v0 : vol[i] * vol[j]));
        const double two_r = 2.0 / r[p];
        s[p] = (qa * two_r + la) * f;
        t[p] = (qb * two_r - lb) * f;
    }
    Py_END_ALLOW_THREADS
    release(b, 10);
    Py_RETURN_NONE;
}

/* Determinant and inverse (row-major, k x k, k <= 6) as the numpy form computes them: cofactors
 * up to 3 x 3, Gauss-Jordan elimination with partial pivoting beyond. */
static double det_inv(const double *A, int k, double *inv)
{
    if (k == 1) {
        inv[0] = 1.0 / A[0];
        return A[0];
    }
    if (k == 2) {
        const double det = A[0] * A[3] - A[1] * A[2];
        inv[0] = A[3] / det;
        inv[1] = -A[1] / det;
        inv[2] = -A[2] / det;
        inv[3] = A[0] / det;
        return det;
    }
    if (k == 3) {
        double cof[9];
        for (int a = 0; a < 3; a++) {
            const int r0 = a == 0 ? 1 : 0, r1 = a == 2 ? 1 : 2;
            for (int b = 0; b < 3; b++) {
                const int c0 = b == 0 ? 1 : 0, c1 = b == 2 ? 1 : 2;
                cof[a * 3 + b] = (A[r0 * 3 + c0] * A[r1 * 3 + c1] - A[r0 * 3 + c1] * A[r1 * 3 + c0]) *
                                 ((a + b) % 2 == 0 ? 1.0 : -1.0);
            }
        }
        const double det = A[0] * cof[0] + A[1] * cof[1] + A[2] * cof[2];
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < 3; b++)
                inv[a * 3 + b] = cof[b * 3 + a] / det;
        return det;
    }
    double w[36];
    memcpy(w, A, sizeof(double) * k * k);
    for (int a = 0; a < k * k; a++)
        inv[a] = (a / k == a % k) ? 1.0 : 0.0;
    double det = 1.0;
    for (int col = 0; col < k; col++) {
        int piv = col;
        for (int row = col + 1; row < k; row++)
            if (fabs(w[row * k + col]) > fabs(w[piv * k + col]))
                piv = row;
        if (w[piv * k + col] == 0.0)
            return 0.0;
        if (piv != col) {
            det = -det;
            for (int c = 0; c < k; c++) {
                double t = w[col * k + c]; w[col * k + c] = w[piv * k + c]; w[piv * k + c] = t;
                t = inv[col * k + c]; inv[col * k + c] = inv[piv * k + c]; inv[piv * k + c] = t;
            }
        }
        const double p = w[col * k + col];
        det *= p;
        for (int c = 0; c < k; c++) {
            w[col * k + c] /= p;
            inv[col * k + c] /= p;
        }
        for (int row = 0; row < k; row++) {
            if (row == col)
                continue;
            const double f = w[row * k + col];
            if (f == 0.0)
                continue;
            for (int c = 0; c < k; c++) {
                w[row * k + c] -= f * w[col * k + c];
                inv[row * k + c] -= f * inv[col * k + c];
            }
        }
    }
    return det;
}

static double frobenius(const double *A, int n)
{
    double s = 0.0;
    for (int a = 0; a < n; a++)
        s += A[a] * A[a];
    return sqrt(s);
}

/* The singularity test of sphpoisson.batched.singular: ||A||_F^k / |det A| not finite or above
 * the limit. */
static int is_singular(double det, double frob, int k, double limit)
{
    const double proxy = pow(frob, k) / fabs(det);
    return !isfinite(proxy) || proxy > limit;
}

/* One row of fm_rows: its q then c into out (zero where it fails), 1 returned where the row
 * falls back to MCG.  Inlined with a constant dd where the caller gives one, so that the small
 * loops unroll. */
static inline __attribute__((always_inline)) int fm_row(const double *t, double *out, const int dd,
                                                        const int32_t *idx3, const int32_t *idx4, int n_odd,
                                                        double limit, double cancelled)
{
    const int np_ = dd * (dd + 1) / 2;
    int pa[6], pb[6];                       /* the pairs (a <= b) in the order of _monomials(d, 2) */
    {
        int k = 0;
        for (int a = 0; a < dd; a++)
            for (int c = a; c < dd; c++) {
                pa[k] = a;
                pb[k++] = c;
            }
    }
#define S_(x, y, z) t[idx3[((x) * dd + (y)) * dd + (z)]]
#define U_(x, y, z) t[n_odd + idx3[((x) * dd + (y)) * dd + (z)]]
#define R_(x, y, z, w) t[2 * n_odd + idx4[(((x) * dd + (y)) * dd + (z)) * dd + (w)]]
    double M[9], L[9], T[3 * 6], C[36], Ci[36], Rp[36], bs[6], gamma[3];
    int fail = 0;
    for (int a = 0; a < dd; a++)
        for (int c = 0; c < dd; c++) {
            double s = 0.0;
            for (int q = 0; q < dd; q++)
                s += R_(q, q, a, c);
            M[a * dd + c] = -s;
        }
    const double det_m = det_inv(M, dd, L);
    fail = is_singular(det_m, frobenius(M, dd * dd), dd, limit);
    if (!fail) {
        for (int a = 0; a < dd; a++)
            for (int k = 0; k < np_; k++) {
                double s = 0.0;
                for (int c = 0; c < dd; c++)
                    s += L[a * dd + c] * U_(c, pa[k], pb[k]);
                T[a * np_ + k] = s;
            }
        for (int r = 0; r < np_; r++)           /* row mn, column op */
            for (int k = 0; k < np_; k++) {
                const double factor = pa[k] == pb[k] ? 1.0 : 2.0;
                const double rr = R_(pa[k], pb[k], pa[r], pb[r]);
                double s = 0.0;
                for (int a = 0; a < dd; a++)
                    s += S_(pa[k], pb[k], a) * T[a * np_ + r];
                C[r * np_ + k] = (rr + s) * factor;
                Rp[r * np_ + k] = rr * factor;
            }
        const double det_c = det_inv(C, np_, Ci);
        const double frob_c = frobenius(C, np_ * np_);
        fail = is_singular(det_c, frob_c, np_, limit) || frob_c <= cancelled * frobenius(Rp, np_ * np_);
    }
    if (!fail) {
        for (int k = 0; k < np_; k++) {
            double s = 0.0;
            for (int r = 0; r < np_; r++)
                if (pa[r] == pb[r])
                    s += Ci[k * np_ + r];
            bs[k] = -s;
        }
        for (int a = 0; a < dd; a++) {
            double s = 0.0;
            for (int q = 0; q < dd; q++)
                for (int p = 0; p < dd; p++) {
                    const int lo = q < p ? q : p, hi = q < p ? p : q;
                    int k = 0;
                    while (pa[k] != lo || pb[k] != hi)
                        k++;
                    s += S_(q, a, p) * bs[k];
                }
            gamma[a] = 2.0 * s;
        }
        for (int k = 0; k < np_; k++)
            out[k] = bs[k] * (pa[k] == pb[k] ? 1.0 : 2.0);
        for (int a = 0; a < dd; a++) {
            double s = 0.0;
            for (int c = 0; c < dd; c++)
                s += L[c * dd + a] * gamma[c];
            out[np_ + a] = s;
        }
        for (int k = 0; k < np_ + dd; k++)
            if (!isfinite(out[k]))
                fail = 1;
    }
    if (fail)
        for (int k = 0; k < np_ + dd; k++)
            out[k] = 0.0;
#undef S_
#undef U_
#undef R_
    return fail;
}

/* fm_rows(total, d, idx3, idx4, limit, cancelled, coef, width, bad): the row tensors of the
 * Fatehi-Manzari form from the moments of fm_moments (sphpoisson.laplacians.fatehi_manzari.
 * row_tensors is the reference): per row the quadratic's coefficients q then c into the first
 * n_pairs + d entries of coef[row] (width entries per row), 1 into bad[row] where the row falls
 * back to MCG (q and c then zero).  idx3[(a d + b) d + c] is the component of S and U of the
 * monomial e_a e_b e_c, idx4 likewise for R. */
static PyObject *fm_rows(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    Py_ssize_t d, width;
    double limit, cancelled;
    if (!PyArg_ParseTuple(args, "OnOOddOnO", &o[0], &d, &o[1], &o[2], &limit, &cancelled, &o[3], &width, &o[4]))
        return NULL;
    Buf b[5];
    const char *names[5] = {"total", "idx3", "idx4", "coef", "bad"};
    const Py_ssize_t sizes[5] = {8, 4, 4, 8, 1};
    if (get_buffers(o, b, 5, names, sizes, FROM_ARG(3, 5)) < 0)
        return NULL;
    const int dd = (int)d, np_ = dd * (dd + 1) / 2;
    const Py_ssize_t m = COUNT(b[4]);
    const int32_t *idx3 = DATA(b[1], int32_t), *idx4 = DATA(b[2], int32_t);
    int n_odd = 0, n_even = 0;                 /* the largest component index + 1 */
    if (d >= 1 && d <= 3 && COUNT(b[1]) == d * d * d && COUNT(b[2]) == d * d * d * d)
        for (Py_ssize_t k = 0; k < d * d * d * d; k++) {
            if (k < d * d * d && idx3[k] + 1 > n_odd)
                n_odd = idx3[k] + 1;
            if (idx4[k] + 1 > n_even)
                n_even = idx4[k] + 1;
        }
    const Py_ssize_t ncomp = 2 * n_odd + n_even;
    if (n_odd == 0 || width < np_ + d || COUNT(b[0]) < m * ncomp || COUNT(b[3]) < m * width) {
        release(b, 5);
        PyErr_SetString(PyExc_ValueError, "fm_rows: array lengths disagree");
        return NULL;
    }
    const double *total = DATA(b[0], double);
    double *coef = DATA(b[3], double);
    uint8_t *bad = DATA(b[4], uint8_t);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t row = 0; row < m; row++) {
        const double *t = total + row * ncomp;
        double *out = coef + row * width;
        const int fail = dd == 2 ? fm_row(t, out, 2, idx3, idx4, n_odd, limit, cancelled)
                       : dd == 3 ? fm_row(t, out, 3, idx3, idx4, n_odd, limit, cancelled)
                       : fm_row(t, out, dd, idx3, idx4, n_odd, limit, cancelled);
        bad[row] = (uint8_t)fail;
    }
    Py_END_ALLOW_THREADS
    release(b, 5);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"fm_moments", fm_moments, METH_VARARGS, "Fatehi-Manzari moments of the rows over one chunk of pairs."},
    {"fm_rows", fm_rows, METH_VARARGS, "Fatehi-Manzari row tensors from the moments."},
    {"fm_weights", fm_weights, METH_VARARGS, "Fatehi-Manzari weights of both rows of every pair."},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fmloops",
                                    "The Fatehi-Manzari passes (see sphpoisson/compiled.py).", -1, methods};

PyMODINIT_FUNC PyInit__fmloops(void) { return PyModule_Create(&module); }
