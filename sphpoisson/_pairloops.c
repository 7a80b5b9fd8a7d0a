/* The assembly's pair loops in C: the cell-list search, the scatter into the CSR rows, the
 * kernel moments and the two passes of the Fatehi-Manzari form.  Wrapped (argument checks, array
 * types) by sphpoisson/compiled.py, which documents what each loop computes; arrays arrive
 * through the buffer protocol, so this needs Python.h only (no numpy headers).  Indices of
 * particles are int32, offsets int64.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    Py_buffer view;
    int held;
} Buf;

/* A C-contiguous buffer of at least `count` items of `itemsize` bytes (count < 0: any). */
static int get_buffer(PyObject *obj, Buf *b, Py_ssize_t itemsize, Py_ssize_t count, int writable,
                      const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, flags) < 0)
        return -1;
    b->held = 1;
    if (b->view.itemsize != itemsize) {
        PyErr_Format(PyExc_TypeError, "%s: items of %zd bytes expected, got %zd", name, itemsize,
                     b->view.itemsize);
        return -1;
    }
    if (count >= 0 && b->view.len / itemsize < count) {
        PyErr_Format(PyExc_ValueError, "%s: at least %zd items expected, got %zd", name, count,
                     b->view.len / itemsize);
        return -1;
    }
    return 0;
}

static void release(Buf *bufs, int n)
{
    for (int k = 0; k < n; k++)
        if (bufs[k].held)
            PyBuffer_Release(&bufs[k].view);
}

#define DATA(b, type) ((type *)(b).view.buf)
#define COUNT(b) ((b).view.len / (b).view.itemsize)

/* visit(x3, order, xs, cell_start, lo3, inv, dims3, radius, a0, a1, block_end, g_lo, g_hi, n_int,
 *       emit, a_out, b_out, r_out, n_int_partners, n_partners) -> (n_front, n_back) */
static PyObject *visit(PyObject *self, PyObject *args)
{
    PyObject *o[11];
    double inv, radius;
    Py_ssize_t a0, a1, block_end, g_lo, g_hi, n_int;
    int emit;
    if (!PyArg_ParseTuple(args, "OOOOOdOdnnnnnnpOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &inv, &o[5],
                          &radius, &a0, &a1, &block_end, &g_lo, &g_hi, &n_int, &emit, &o[6], &o[7],
                          &o[8], &o[9], &o[10]))
        return NULL;
    Buf b[11];
    memset(b, 0, sizeof b);
    const char *names[11] = {"x3", "order", "xs", "cell_start", "lo3", "dims3", "a_out", "b_out",
                             "r_out", "n_int_partners", "n_partners"};
    const Py_ssize_t sizes[11] = {8, 4, 8, 8, 8, 8, 4, 4, 8, 4, 4};
    for (int k = 0; k < 11; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k >= 6, names[k]) < 0) {
            release(b, 11);
            return NULL;
        }
    const double *x = DATA(b[0], double), *xs = DATA(b[2], double), *lo = DATA(b[4], double);
    const int32_t *order = DATA(b[1], int32_t);
    const int64_t *cell_start = DATA(b[3], int64_t), *dims = DATA(b[5], int64_t);
    int32_t *a_out = DATA(b[6], int32_t), *b_out = DATA(b[7], int32_t);
    double *r_out = DATA(b[8], double);
    int32_t *n_intp = DATA(b[9], int32_t), *n_p = DATA(b[10], int32_t);
    const Py_ssize_t cap = COUNT(b[8]);
    if (COUNT(b[0]) < 3 * a1 || COUNT(b[5]) < 3 || COUNT(b[4]) < 3 ||
        (emit && (COUNT(b[6]) < cap || COUNT(b[7]) < cap)) ||
        (!emit && (COUNT(b[9]) < g_hi - g_lo || COUNT(b[10]) < g_hi - g_lo))) {
        release(b, 11);
        PyErr_SetString(PyExc_ValueError, "visit: arrays too short");
        return NULL;
    }
    const int64_t nx = dims[0], ny = dims[1], nz = dims[2];
    Py_ssize_t front = 0, back = cap;
    int overflow = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t a = a0; a < a1 && !overflow; a++) {
        const int a_is_row = a >= g_lo;
        const double xa = x[3 * a], ya = x[3 * a + 1], za = x[3 * a + 2];
        int64_t cx = (int64_t)((xa - lo[0]) * inv), cy = (int64_t)((ya - lo[1]) * inv),
                cz = (int64_t)((za - lo[2]) * inv);
        cx = cx < 0 ? 0 : (cx >= nx ? nx - 1 : cx);
        cy = cy < 0 ? 0 : (cy >= ny ? ny - 1 : cy);
        cz = cz < 0 ? 0 : (cz >= nz ? nz - 1 : cz);
        for (int64_t ix = cx > 0 ? cx - 1 : 0; ix <= (cx + 1 < nx ? cx + 1 : nx - 1) && !overflow; ix++)
        for (int64_t iy = cy > 0 ? cy - 1 : 0; iy <= (cy + 1 < ny ? cy + 1 : ny - 1) && !overflow; iy++)
        for (int64_t iz = cz > 0 ? cz - 1 : 0; iz <= (cz + 1 < nz ? cz + 1 : nz - 1); iz++) {
            const int64_t c = (ix * ny + iy) * nz + iz;
            const int64_t first = cell_start[c], end = cell_start[c + 1];
            int64_t s = end;
            while (s > first && order[s - 1] > a)       /* indices increase within a cell */
                s--;
            for (int64_t q = s; q < end; q++) {
                const int64_t bb = order[q];
                if (!a_is_row) {
                    if (bb >= g_hi)
                        break;
                    if (bb < g_lo)
                        continue;
                }
                /* The sum of numpy's distances() (0 + dx^2 + dy^2 [+ dz^2]; + 0.0 is exact). */
                const double dx = xa - xs[3 * q], dy = ya - xs[3 * q + 1], dz = za - xs[3 * q + 2];
                const double r = sqrt(dx * dx + dy * dy + dz * dz);
                if (r > radius)
                    continue;
                if (emit) {
                    if (front >= back) {
                        overflow = 1;
                        break;
                    }
                    if (bb < block_end) {
                        a_out[front] = (int32_t)a;
                        b_out[front] = (int32_t)bb;
                        r_out[front++] = r;
                    } else {
                        --back;
                        a_out[back] = (int32_t)a;
                        b_out[back] = (int32_t)bb;
                        r_out[back] = r;
                    }
                } else {
                    if (a_is_row) {
                        n_p[a - g_lo]++;
                        if (bb < n_int)
                            n_intp[a - g_lo]++;
                    }
                    if (bb >= g_lo && bb < g_hi) {
                        n_p[bb - g_lo]++;
                        n_intp[bb - g_lo]++;
                    }
                }
            }
            if (overflow)
                break;
        }
    }
    if (emit && !overflow && back > front) {     /* the pairs leaving the block follow the others */
        memmove(a_out + front, a_out + back, (size_t)(cap - back) * sizeof *a_out);
        memmove(b_out + front, b_out + back, (size_t)(cap - back) * sizeof *b_out);
        memmove(r_out + front, r_out + back, (size_t)(cap - back) * sizeof *r_out);
    }
    Py_END_ALLOW_THREADS
    release(b, 11);
    if (overflow)
        return Py_BuildValue("nn", (Py_ssize_t)-1, (Py_ssize_t)-1);
    return Py_BuildValue("nn", front, cap - back);
}

/* cells(x3, lo3, inv, dims3, order, cell_start, xs): the points by cell (a counting sort, so by
 * increasing index within a cell), the start of every cell in that list, and the coordinates
 * in that order. */
static PyObject *cells(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    double inv;
    if (!PyArg_ParseTuple(args, "OOdOOOO", &o[0], &o[1], &inv, &o[2], &o[3], &o[4], &o[5]))
        return NULL;
    Buf b[6];
    memset(b, 0, sizeof b);
    const char *names[6] = {"x3", "lo3", "dims3", "order", "cell_start", "xs"};
    const Py_ssize_t sizes[6] = {8, 8, 8, 4, 8, 8};
    for (int k = 0; k < 6; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k >= 3, names[k]) < 0) {
            release(b, 6);
            return NULL;
        }
    const Py_ssize_t n = COUNT(b[0]) / 3;
    const double *x = DATA(b[0], double), *lo = DATA(b[1], double);
    const int64_t *dims = DATA(b[2], int64_t);
    int32_t *order = DATA(b[3], int32_t);
    int64_t *start = DATA(b[4], int64_t);
    double *xs = DATA(b[5], double);
    const int64_t ncells = COUNT(b[2]) >= 3 ? dims[0] * dims[1] * dims[2] : -1;
    if (ncells < 1 || COUNT(b[3]) < n || COUNT(b[4]) < ncells + 1 || COUNT(b[5]) < 3 * n) {
        release(b, 6);
        PyErr_SetString(PyExc_ValueError, "cells: array lengths disagree");
        return NULL;
    }
    int64_t *cid = malloc((size_t)(n > 0 ? n : 1) * sizeof *cid);
    if (!cid) {
        release(b, 6);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    memset(start, 0, (size_t)(ncells + 1) * sizeof *start);
    for (Py_ssize_t p = 0; p < n; p++) {
        int64_t c = 0;
        for (int k = 0; k < 3; k++) {
            int64_t ck = (int64_t)((x[3 * p + k] - lo[k]) * inv);
            ck = ck < 0 ? 0 : (ck >= dims[k] ? dims[k] - 1 : ck);
            c = c * dims[k] + ck;
        }
        cid[p] = c;
        start[c + 1]++;
    }
    for (int64_t c = 0; c < ncells; c++)
        start[c + 1] += start[c];
    for (Py_ssize_t p = 0; p < n; p++) {         /* start[c] runs ahead while cell c fills */
        const int64_t s = start[cid[p]]++;
        order[s] = (int32_t)p;
        xs[3 * s] = x[3 * p];
        xs[3 * s + 1] = x[3 * p + 1];
        xs[3 * s + 2] = x[3 * p + 2];
    }
    for (int64_t c = ncells; c > 0; c--)         /* back to the starts */
        start[c] = start[c - 1];
    start[0] = 0;
    Py_END_ALLOW_THREADS
    free(cid);
    release(b, 6);
    Py_RETURN_NONE;
}

/* scatter(a, b, s, t, g_lo, g_hi, n_int, column, bvalue, fill, indices, data, diag, rhs) */
static PyObject *scatter(PyObject *self, PyObject *args)
{
    PyObject *o[11];
    Py_ssize_t g_lo, g_hi, n_int;
    if (!PyArg_ParseTuple(args, "OOOOnnnOOOOOOO", &o[0], &o[1], &o[2], &o[3], &g_lo, &g_hi, &n_int, &o[4],
                          &o[5], &o[6], &o[7], &o[8], &o[9], &o[10]))
        return NULL;
    Buf b[11];
    memset(b, 0, sizeof b);
    const char *names[11] = {"a", "b", "s", "t", "column", "bvalue", "fill", "indices", "data", "diag", "rhs"};
    const Py_ssize_t sizes[11] = {4, 4, 8, 8, 4, 8, 8, 4, 8, 8, 8};
    for (int k = 0; k < 11; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k >= 6, names[k]) < 0) {
            release(b, 11);
            return NULL;
        }
    const Py_ssize_t n = COUNT(b[0]), m = g_hi - g_lo;
    if (COUNT(b[1]) != n || COUNT(b[2]) != n || COUNT(b[3]) != n || COUNT(b[6]) < m || COUNT(b[9]) < m ||
        COUNT(b[10]) < m || COUNT(b[4]) < n_int) {
        release(b, 11);
        PyErr_SetString(PyExc_ValueError, "scatter: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t), *column = DATA(b[4], int32_t);
    const double *s = DATA(b[2], double), *t = DATA(b[3], double), *bvalue = DATA(b[5], double);
    int64_t *fill = DATA(b[6], int64_t);
    int32_t *indices = DATA(b[7], int32_t);
    double *data = DATA(b[8], double), *diag = DATA(b[9], double), *rhs = DATA(b[10], double);
    const Py_ssize_t nnz = COUNT(b[7]);
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < n; p++) {
        const int64_t i = pa[p], j = pb[p];
        if (i >= g_lo) {                        /* row i (a < g_hi always) */
            const int64_t ri = i - g_lo;
            const double w = s[p];
            diag[ri] += w;
            if (j >= n_int)
                rhs[ri] += w * bvalue[j - n_int];
            else {
                const int64_t k = fill[ri]++;
                if (k >= nnz) { bad = 1; break; }
                indices[k] = column[j];
                data[k] = -w;
            }
        }
        if (j >= g_lo && j < g_hi) {            /* row j */
            const int64_t rj = j - g_lo;
            const double w = t[p];
            diag[rj] += w;
            const int64_t k = fill[rj]++;
            if (k >= nnz) { bad = 1; break; }
            indices[k] = column[i];
            data[k] = -w;
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 11);
    if (bad) {
        PyErr_SetString(PyExc_RuntimeError, "scatter: more pairs than counted");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* finish(indptr, indices, data, diag, own_column): diagonal into slot 0, rows sorted by column. */
static PyObject *finish(PyObject *self, PyObject *args)
{
    PyObject *o[5];
    if (!PyArg_ParseTuple(args, "OOOOO", &o[0], &o[1], &o[2], &o[3], &o[4]))
        return NULL;
    Buf b[5];
    memset(b, 0, sizeof b);
    const char *names[5] = {"indptr", "indices", "data", "diag", "own_column"};
    const Py_ssize_t sizes[5] = {8, 4, 8, 8, 4};
    for (int k = 0; k < 5; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k == 1 || k == 2, names[k]) < 0) {
            release(b, 5);
            return NULL;
        }
    const Py_ssize_t m = COUNT(b[0]) - 1;
    const int64_t *indptr = DATA(b[0], int64_t);
    if (m < 0 || COUNT(b[3]) < m || COUNT(b[4]) < m || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m]) {
        release(b, 5);
        PyErr_SetString(PyExc_ValueError, "finish: array lengths disagree");
        return NULL;
    }
    int32_t *indices = DATA(b[1], int32_t);
    double *data = DATA(b[2], double);
    const double *diag = DATA(b[3], double);
    const int32_t *own = DATA(b[4], int32_t);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m; i++) {
        const int64_t lo = indptr[i], hi = indptr[i + 1];
        indices[lo] = own[i];
        data[lo] = diag[i];
        for (int64_t k = lo + 1; k < hi; k++) {     /* insertion sort: rows hold tens of entries */
            const int32_t c = indices[k];
            const double v = data[k];
            int64_t q = k - 1;
            while (q >= lo && indices[q] > c) {
                indices[q + 1] = indices[q];
                data[q + 1] = data[q];
                q--;
            }
            indices[q + 1] = c;
            data[q + 1] = v;
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 5);
    Py_RETURN_NONE;
}

/* moments(a, b, r, w, q, x, d, vol, v0, g_lo, g_hi, total, nearest) */
static PyObject *moments(PyObject *self, PyObject *args)
{
    PyObject *o[9];
    Py_ssize_t d, g_lo, g_hi;
    double v0;
    if (!PyArg_ParseTuple(args, "OOOOOOnOdnnOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &d, &o[6], &v0,
                          &g_lo, &g_hi, &o[7], &o[8]))
        return NULL;
    Buf b[9];
    memset(b, 0, sizeof b);
    const char *names[9] = {"a", "b", "r", "w", "q", "x", "vol", "total", "nearest"};
    const Py_ssize_t sizes[9] = {4, 4, 8, 8, 8, 8, 8, 8, 8};
    for (int k = 0; k < 9; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k >= 7, names[k]) < 0) {
            release(b, 9);
            return NULL;
        }
    const Py_ssize_t n = COUNT(b[0]), m = g_hi - g_lo, ncomp = 1 + 2 * d + d * (d + 1) / 2;
    if (d < 1 || d > 3 || COUNT(b[1]) != n || COUNT(b[2]) != n || COUNT(b[3]) != n || COUNT(b[4]) != n ||
        COUNT(b[7]) < m * ncomp || COUNT(b[8]) < m) {
        release(b, 9);
        PyErr_SetString(PyExc_ValueError, "moments: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t);
    const double *r = DATA(b[2], double), *w = DATA(b[3], double), *qq = DATA(b[4], double);
    const double *x = DATA(b[5], double), *vol = DATA(b[6], double);
    double *total = DATA(b[7], double), *nearest = DATA(b[8], double);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < n; p++) {
        const int64_t i = pa[p], j = pb[p];
        double xd[3];
        for (int k = 0; k < d; k++)
            xd[k] = x[j * d + k] - x[i * d + k];     /* x_b - x_a */
        for (int end = 0; end < 2; end++) {
            const int64_t row = end == 0 ? i : j, other = end == 0 ? j : i;
            if (row < g_lo || row >= g_hi)
                continue;
            const double sign = end == 0 ? 1.0 : -1.0;   /* x_ji = sign (x_b - x_a) */
            double *t = total + (row - g_lo) * ncomp;
            const double v = v0 > 0.0 ? v0 : vol[other];
            const double vw = v * w[p], vq = v * qq[p];
            if (r[p] < nearest[row - g_lo])
                nearest[row - g_lo] = r[p];
            t[0] += vw;
            for (int k = 0; k < d; k++) {
                t[1 + k] += sign * vw * xd[k];
                t[1 + d + k] -= sign * vq * xd[k];       /* grad_i W = -(W'/r) x_ji */
            }
            int c = 1 + 2 * (int)d;
            for (int k = 0; k < d; k++)
                for (int l = k; l < d; l++)
                    t[c++] -= vq * xd[k] * xd[l];
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 9);
    Py_RETURN_NONE;
}

/* Products e_k1 e_k2 ... of the monomials listed in `mono` (count x degree, int32 axis indices),
 * each multiplied left to right as the numpy form multiplies them. */
static inline double monomial(const double *e, const int32_t *mono, int degree)
{
    double v = e[mono[0]];
    for (int k = 1; k < degree; k++)
        v *= e[mono[k]];
    return v;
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
    memset(b, 0, sizeof b);
    const char *names[9] = {"a", "b", "r", "dw", "x", "vol", "odd", "even", "total"};
    const Py_ssize_t sizes[9] = {4, 4, 8, 8, 8, 8, 4, 4, 8};
    for (int k = 0; k < 9; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k == 8, names[k]) < 0) {
            release(b, 9);
            return NULL;
        }
    const Py_ssize_t n = COUNT(b[0]), m = g_hi - g_lo;
    const Py_ssize_t n_odd = COUNT(b[6]) / 3, n_even = COUNT(b[7]) / 4, ncomp = 2 * n_odd + n_even;
    if (d < 1 || d > 3 || COUNT(b[1]) != n || COUNT(b[2]) != n || COUNT(b[3]) != n || COUNT(b[8]) < m * ncomp) {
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
    for (Py_ssize_t p = 0; p < n; p++) {
        const int64_t i = pa[p], j = pb[p];
        double e[3], ne[3];
        for (int k = 0; k < d; k++) {
            e[k] = (x[i * d + k] - x[j * d + k]) / r[p];      /* from b to a: row a's direction */
            ne[k] = -e[k];
        }
        for (int end = 0; end < 2; end++) {
            const int64_t row = end == 0 ? i : j, other = end == 0 ? j : i;
            if (row < g_lo || row >= g_hi)
                continue;
            const double *ee = end == 0 ? e : ne;
            const double kv = (v0 > 0.0 ? v0 : vol[other]) * dw[p];
            const double kr = kv * r[p], kr2 = kr * r[p];
            double *t = total + (row - g_lo) * ncomp;
            for (Py_ssize_t c = 0; c < n_odd; c++) {
                const double pw = monomial(ee, odd + 3 * c, 3);
                t[c] += kv * pw;
                t[n_odd + c] += kr2 * pw;
            }
            for (Py_ssize_t c = 0; c < n_even; c++)
                t[2 * n_odd + c] += kr * monomial(ee, even + 4 * c, 4);
        }
    }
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
    memset(b, 0, sizeof b);
    const char *names[10] = {"a", "b", "r", "dw", "x", "vol", "coef", "quad", "s", "t"};
    const Py_ssize_t sizes[10] = {4, 4, 8, 8, 8, 8, 8, 4, 8, 8};
    for (int k = 0; k < 10; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k >= 8, names[k]) < 0) {
            release(b, 10);
            return NULL;
        }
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
    memset(b, 0, sizeof b);
    const char *names[5] = {"total", "idx3", "idx4", "coef", "bad"};
    const Py_ssize_t sizes[5] = {8, 4, 4, 8, 1};
    for (int k = 0; k < 5; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k >= 3, names[k]) < 0) {
            release(b, 5);
            return NULL;
        }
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
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t row = 0; row < m; row++) {
        const double *t = total + row * ncomp;
        double *out = coef + row * width;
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
        bad[row] = (uint8_t)fail;
        if (fail)
            for (int k = 0; k < np_ + dd; k++)
                out[k] = 0.0;
    }
    Py_END_ALLOW_THREADS
#undef S_
#undef U_
#undef R_
    release(b, 5);
    Py_RETURN_NONE;
}

/* row_stats(indptr int64, indices, data, row0, n_local, dnnz) -> max_i sum_j |a_ij|: the entries
 * of every row inside the diagonal block [row0, row0 + n_local) into dnnz (int32), in one pass. */
static PyObject *row_stats(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    Py_ssize_t row0, n_local;
    if (!PyArg_ParseTuple(args, "OOOnnO", &o[0], &o[1], &o[2], &row0, &n_local, &o[3]))
        return NULL;
    Buf b[4];
    memset(b, 0, sizeof b);
    const char *names[4] = {"indptr", "indices", "data", "dnnz"};
    const Py_ssize_t sizes[4] = {8, 4, 8, 4};
    for (int k = 0; k < 4; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, k == 3, names[k]) < 0) {
            release(b, 4);
            return NULL;
        }
    const Py_ssize_t m = COUNT(b[0]) - 1;
    const int64_t *indptr = DATA(b[0], int64_t);
    if (m < 0 || COUNT(b[3]) < m || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m]) {
        release(b, 4);
        PyErr_SetString(PyExc_ValueError, "row_stats: array lengths disagree");
        return NULL;
    }
    const int32_t *indices = DATA(b[1], int32_t);
    const double *data = DATA(b[2], double);
    int32_t *dnnz = DATA(b[3], int32_t);
    double worst = 0.0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m; i++) {
        double sum = 0.0;
        int32_t inside = 0;
        for (int64_t k = indptr[i]; k < indptr[i + 1]; k++) {
            sum += fabs(data[k]);
            inside += indices[k] >= row0 && indices[k] < row0 + n_local;
        }
        dnnz[i] = inside;
        if (sum > worst)
            worst = sum;
    }
    Py_END_ALLOW_THREADS
    release(b, 4);
    return PyFloat_FromDouble(worst);
}

static PyMethodDef methods[] = {
    {"row_stats", row_stats, METH_VARARGS, "Diagonal-block entries per row and the largest absolute row sum."},
    {"cells", cells, METH_VARARGS, "The points sorted by cell, the cell starts, the sorted coordinates."},
    {"visit", visit, METH_VARARGS, "Pairs a < b of a range of a that touch a row (cell list)."},
    {"scatter", scatter, METH_VARARGS, "Pair entries of one chunk into the CSR rows."},
    {"finish", finish, METH_VARARGS, "Diagonals into the rows; rows sorted by column."},
    {"moments", moments, METH_VARARGS, "Kernel moments of the rows over one chunk of pairs."},
    {"fm_moments", fm_moments, METH_VARARGS, "Fatehi-Manzari moments of the rows over one chunk of pairs."},
    {"fm_rows", fm_rows, METH_VARARGS, "Fatehi-Manzari row tensors from the moments."},
    {"fm_weights", fm_weights, METH_VARARGS, "Fatehi-Manzari weights of both rows of every pair."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pairloops",
                                    "The assembly's pair loops in C (see sphpoisson.compiled).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__pairloops(void) { return PyModule_Create(&module); }
