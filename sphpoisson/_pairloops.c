/* The assembly's pair loops in C: the cell-list search, the scatter into the CSR rows and the
 * kernel moments.  Wrapped (argument checks, array types) by sphpoisson/compiled.py, which
 * documents what each loop computes.  Indices of particles are int32, offsets int64.
 */
#include "_buffers.h"

/* count_pairs(a, b, g_lo, g_hi, n_int, n_int_partners, n_partners): the partners of every row
 * [g_lo, g_hi) among the pairs a < b, added as visit's counting pass adds them (whole rows):
 * every pair touching a row counts for it, as an interior partner where the other particle is
 * below n_int. */
static PyObject *count_pairs(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    Py_ssize_t g_lo, g_hi, n_int;
    if (!PyArg_ParseTuple(args, "OOnnnOO", &o[0], &o[1], &g_lo, &g_hi, &n_int, &o[2], &o[3]))
        return NULL;
    Buf b[4];
    const char *names[4] = {"a", "b", "n_int_partners", "n_partners"};
    const Py_ssize_t sizes[4] = {4, 4, 4, 4};
    if (get_buffers(o, b, 4, names, sizes, FROM_ARG(2, 4)) < 0)
        return NULL;
    const Py_ssize_t n = COUNT(b[0]);
    if (COUNT(b[1]) != n || COUNT(b[2]) < g_hi - g_lo || COUNT(b[3]) < g_hi - g_lo) {
        release(b, 4);
        PyErr_SetString(PyExc_ValueError, "count_pairs: array lengths disagree");
        return NULL;
    }
    const int32_t *pa = DATA(b[0], int32_t), *pb = DATA(b[1], int32_t);
    int32_t *n_intp = DATA(b[2], int32_t), *n_p = DATA(b[3], int32_t);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < n; p++) {
        const int64_t i = pa[p], j = pb[p];
        if (i >= g_lo && i < g_hi) {
            n_p[i - g_lo]++;
            n_intp[i - g_lo] += j < n_int;
        }
        if (j >= g_lo && j < g_hi) {
            n_p[j - g_lo]++;
            n_intp[j - g_lo] += i < n_int;
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 4);
    Py_RETURN_NONE;
}

/* visit(x3, order, xs, cell_start, lo3, inv, dims3, radius, a0, a1, block_end, g_lo, g_hi, n_int,
 *       emit, a_out, b_out, r_out, n_int_partners, n_partners, column, upper) -> (n_front, n_back)
 * upper (counting only): a row counts an interior partner only where the partner's column is
 * above its own (the rows' upper triangle). */
static PyObject *visit(PyObject *self, PyObject *args)
{
    PyObject *o[12];
    double inv, radius;
    Py_ssize_t a0, a1, block_end, g_lo, g_hi, n_int;
    int emit, upper;
    if (!PyArg_ParseTuple(args, "OOOOOdOdnnnnnnpOOOOOOp", &o[0], &o[1], &o[2], &o[3], &o[4], &inv, &o[5],
                          &radius, &a0, &a1, &block_end, &g_lo, &g_hi, &n_int, &emit, &o[6], &o[7],
                          &o[8], &o[9], &o[10], &o[11], &upper))
        return NULL;
    Buf b[12];
    const char *names[12] = {"x3", "order", "xs", "cell_start", "lo3", "dims3", "a_out", "b_out",
                             "r_out", "n_int_partners", "n_partners", "column"};
    const Py_ssize_t sizes[12] = {8, 4, 8, 8, 8, 8, 4, 4, 8, 4, 4, 4};
    if (get_buffers(o, b, 12, names, sizes, FROM_ARG(6, 11)) < 0)
        return NULL;
    const int32_t *column = DATA(b[11], int32_t);
    if (upper && COUNT(b[11]) < n_int) {
        release(b, 12);
        PyErr_SetString(PyExc_ValueError, "visit: column too short");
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
        release(b, 12);
        PyErr_SetString(PyExc_ValueError, "visit: arrays too short");
        return NULL;
    }
    const int64_t nx = dims[0], ny = dims[1], nz = dims[2];
    /* sqrt is correctly rounded, so sqrt(r2) <= radius implies r2 <= radius^2 (1 + 2.3 eps): a
     * squared distance above r2_max is outside whatever the rounding, and the rest are decided
     * by the test on sqrt(r2) that the numpy predicate makes. */
    const double r2_max = radius * radius * (1.0 + 1e-12);
    /* On a flat grid (1D, 2D) a third of the candidates is a pair, in no order a branch
     * predictor follows: they are emitted without a branch on the outcome.  In 3D the ball fills
     * a sixth of the 27 cells, and skipping the rest before the square root costs less; smaller
     * cells cost more than the candidates they spare (docs/dev/performance.md). */
    const int branchless = emit && nz == 1;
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
            /* The partners b > a: indices increase within a cell, so a cell is often wholly
             * past a or wholly before it; otherwise its first b > a is searched for. */
            if (first == end || order[end - 1] <= a)
                continue;
            int64_t s = first;
            if (order[first] <= a) {
                s = end - 1;
                while (order[s - 1] > a)
                    s--;
            }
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
                const double r2 = dx * dx + dy * dy + dz * dz;
                if (branchless) {
                    if (front >= back) {
                        overflow = 1;
                        break;
                    }
                    /* Every candidate is written at the front, which moves past the pairs
                     * inside the block only; a pair beyond the block (rare) goes to the back. */
                    const double r = sqrt(r2);
                    const int keep = r <= radius, inside = bb < block_end;
                    a_out[front] = (int32_t)a;
                    b_out[front] = (int32_t)bb;
                    r_out[front] = r;
                    front += keep & inside;
                    if (keep & !inside) {
                        --back;
                        a_out[back] = (int32_t)a;
                        b_out[back] = (int32_t)bb;
                        r_out[back] = r;
                    }
                    continue;
                }
                if (r2 > r2_max)                 /* surely outside: no square root */
                    continue;
                const double r = sqrt(r2);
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
                        if (bb < n_int && (!upper || column[bb] > column[a]))
                            n_intp[a - g_lo]++;
                    }
                    if (bb >= g_lo && bb < g_hi) {
                        n_p[bb - g_lo]++;
                        if (!upper || column[a] > column[bb])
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
    release(b, 12);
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
    const char *names[6] = {"x3", "lo3", "dims3", "order", "cell_start", "xs"};
    const Py_ssize_t sizes[6] = {8, 8, 8, 4, 8, 8};
    if (get_buffers(o, b, 6, names, sizes, FROM_ARG(3, 6)) < 0)
        return NULL;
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

/* scatter(a, b, s, t, g_lo, g_hi, n_int, column, bvalue, fill, indices, data, diag, rhs, upper):
 * upper: an entry goes into a row only where its column is above the row's own (the counting of
 * visit with upper), while the diagonal and the right-hand side take every pair. */
static PyObject *scatter(PyObject *self, PyObject *args)
{
    PyObject *o[11];
    Py_ssize_t g_lo, g_hi, n_int;
    int upper;
    if (!PyArg_ParseTuple(args, "OOOOnnnOOOOOOOp", &o[0], &o[1], &o[2], &o[3], &g_lo, &g_hi, &n_int, &o[4],
                          &o[5], &o[6], &o[7], &o[8], &o[9], &o[10], &upper))
        return NULL;
    Buf b[11];
    const char *names[11] = {"a", "b", "s", "t", "column", "bvalue", "fill", "indices", "data", "diag", "rhs"};
    const Py_ssize_t sizes[11] = {4, 4, 8, 8, 4, 8, 8, 4, 8, 8, 8};
    if (get_buffers(o, b, 11, names, sizes, FROM_ARG(6, 11)) < 0)
        return NULL;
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
            else if (!upper || column[j] > column[i]) {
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
            if (upper && column[i] <= column[j])
                continue;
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
    const char *names[5] = {"indptr", "indices", "data", "diag", "own_column"};
    const Py_ssize_t sizes[5] = {8, 4, 8, 8, 4};
    if (get_buffers(o, b, 5, names, sizes, 1u << 1 | 1u << 2) < 0)
        return NULL;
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
    const char *names[9] = {"a", "b", "r", "w", "q", "x", "vol", "total", "nearest"};
    const Py_ssize_t sizes[9] = {4, 4, 8, 8, 8, 8, 8, 8, 8};
    if (get_buffers(o, b, 9, names, sizes, FROM_ARG(7, 9)) < 0)
        return NULL;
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

/* row_stats(indptr int64, indices, data, row0, n_local, dnnz) -> max_i sum_j |a_ij|: the entries
 * of every row inside the diagonal block [row0, row0 + n_local) into dnnz (int32), in one pass. */
static PyObject *row_stats(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    Py_ssize_t row0, n_local;
    if (!PyArg_ParseTuple(args, "OOOnnO", &o[0], &o[1], &o[2], &row0, &n_local, &o[3]))
        return NULL;
    Buf b[4];
    const char *names[4] = {"indptr", "indices", "data", "dnnz"};
    const Py_ssize_t sizes[4] = {8, 4, 8, 4};
    if (get_buffers(o, b, 4, names, sizes, 1u << 3) < 0)
        return NULL;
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

/* Where column j's numbers are: its index in [row0, row0 + n_scale) (>= 0), or -2 - its place in
 * the sorted off_cols, or -1 where it is in neither. */
static Py_ssize_t column_slot(int64_t j, Py_ssize_t row0, Py_ssize_t n_scale, const int32_t *off_cols,
                              Py_ssize_t n_off)
{
    if (j >= row0 && j < row0 + n_scale)
        return j - row0;
    Py_ssize_t lo = 0, hi = n_off;
    while (lo < hi) {
        const Py_ssize_t mid = lo + (hi - lo) / 2;
        if (off_cols[mid] < j)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo < n_off && off_cols[lo] == j ? -2 - lo : -1;
}

/* drop_small(indptr int64, indices, data, row0, tol, scale, off_cols, off_scale, out_indptr int64,
 *            out_indices, out_data, col_lump, off_lump) -> kept:
 * the rows without their off-diagonal entries |a_ij| < tol |a_ii| (row i's diagonal column is
 * row0 + i) or, where scale is not empty, |a_ij| < tol sqrt(|a_ii| |a_jj|) with |a_jj| from
 * scale[j - row0] or off_scale at j's place in the sorted off_cols (0 where j is in neither: kept
 * unless a_ij is 0); the dropped entries of a row are added to its diagonal so that every row sum
 * stays; a row without a diagonal entry is copied whole.  Where col_lump (n_scale) and off_lump
 * (n_off) are given, each dropped a_ij is also added to its column's (the rows of an upper
 * triangle: their mirrored entries' rows).  The outputs hold at least as many entries as the
 * input; the number written is returned. */
static PyObject *drop_small(PyObject *self, PyObject *args)
{
    PyObject *o[11];
    Py_ssize_t row0;
    double tol;
    if (!PyArg_ParseTuple(args, "OOOndOOOOOOOO", &o[0], &o[1], &o[2], &row0, &tol, &o[3], &o[4], &o[5], &o[6],
                          &o[7], &o[8], &o[9], &o[10]))
        return NULL;
    Buf b[11];
    const char *names[11] = {"indptr", "indices", "data", "scale", "off_cols", "off_scale", "out_indptr",
                             "out_indices", "out_data", "col_lump", "off_lump"};
    const Py_ssize_t sizes[11] = {8, 4, 8, 8, 4, 8, 8, 4, 8, 8, 8};
    if (get_buffers(o, b, 11, names, sizes, FROM_ARG(6, 11)) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1, n_scale = COUNT(b[3]), n_off = COUNT(b[4]);
    const int lumps = COUNT(b[9]) > 0 || COUNT(b[10]) > 0;
    const int64_t *indptr = DATA(b[0], int64_t);
    if (m < 0 || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m] || COUNT(b[5]) != n_off
        || COUNT(b[6]) < m + 1 || COUNT(b[7]) < indptr[m] || COUNT(b[8]) < indptr[m]
        || (lumps && (COUNT(b[9]) != n_scale || COUNT(b[10]) != n_off || n_scale == 0))) {
        release(b, 11);
        PyErr_SetString(PyExc_ValueError, "drop_small: array lengths disagree");
        return NULL;
    }
    const int32_t *indices = DATA(b[1], int32_t), *off_cols = DATA(b[4], int32_t);
    const double *data = DATA(b[2], double), *scale = DATA(b[3], double), *off_scale = DATA(b[5], double);
    int64_t *out_ptr = DATA(b[6], int64_t);
    int32_t *out_j = DATA(b[7], int32_t);
    double *out_v = DATA(b[8], double), *col_lump = DATA(b[9], double), *off_lump = DATA(b[10], double);
    int64_t w = 0;
    Py_BEGIN_ALLOW_THREADS
    out_ptr[0] = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        const int64_t col = row0 + i;
        int64_t kd = -1;
        for (int64_t k = indptr[i]; k < indptr[i + 1]; k++)
            if (indices[k] == col) {
                kd = k;
                break;
            }
        const double a_ii = kd < 0 ? 0.0 : fabs(data[kd]);
        double lumped = 0.0;
        int64_t wd = -1;
        if (kd < 0) {                        /* no diagonal: the row whole */
            for (int64_t k = indptr[i]; k < indptr[i + 1]; k++) {
                out_j[w] = indices[k];
                out_v[w++] = data[k];
            }
        } else if (!n_scale) {
            /* The row-wise test without branches on its outcome (about half the entries go,
             * in no order a branch predictor could follow): every entry is written, the
             * write position advances past the kept ones only. */
            const double limit = tol * a_ii;
            for (int64_t k = indptr[i]; k < indptr[i + 1]; k++) {
                const double v = data[k];
                const int keep = k == kd || !(fabs(v) < limit);
                lumped += keep ? 0.0 : v;
                wd = k == kd ? w : wd;
                out_j[w] = indices[k];
                out_v[w] = v;
                w += keep;
            }
        } else {
            /* The symmetric test, |a_ij| < tol sqrt(|a_ii| |a_jj|), its drops lumped at their
             * columns too where asked. */
            for (int64_t k = indptr[i]; k < indptr[i + 1]; k++) {
                if (k != kd) {
                    const Py_ssize_t slot = column_slot(indices[k], row0, n_scale, off_cols, n_off);
                    const double a = fabs(data[k]);
                    const double a_jj = slot >= 0 ? scale[slot] : (slot <= -2 ? off_scale[-2 - slot] : 0.0);
                    if (a * a < tol * tol * a_ii * a_jj) {
                        lumped += data[k];
                        if (lumps && slot >= 0)
                            col_lump[slot] += data[k];
                        else if (lumps && slot <= -2)
                            off_lump[-2 - slot] += data[k];
                        continue;
                    }
                } else
                    wd = w;
                out_j[w] = indices[k];
                out_v[w] = data[k];
                w++;
            }
        }
        if (wd >= 0)
            out_v[wd] += lumped;
        out_ptr[i + 1] = w;
    }
    Py_END_ALLOW_THREADS
    release(b, 11);
    return PyLong_FromLongLong((long long)w);
}

/* abs_diagonal(indptr int64, indices, data, row0, diag): |a_ii| of every row i (its column is
 * row0 + i) into diag, 0 for a row without a diagonal entry. */
static PyObject *abs_diagonal(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    Py_ssize_t row0;
    if (!PyArg_ParseTuple(args, "OOOnO", &o[0], &o[1], &o[2], &row0, &o[3]))
        return NULL;
    Buf b[4];
    const char *names[4] = {"indptr", "indices", "data", "diag"};
    const Py_ssize_t sizes[4] = {8, 4, 8, 8};
    if (get_buffers(o, b, 4, names, sizes, FROM_ARG(3, 4)) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1;
    const int64_t *indptr = DATA(b[0], int64_t);
    if (m < 0 || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m] || COUNT(b[3]) < m) {
        release(b, 4);
        PyErr_SetString(PyExc_ValueError, "abs_diagonal: array lengths disagree");
        return NULL;
    }
    const int32_t *indices = DATA(b[1], int32_t);
    const double *data = DATA(b[2], double);
    double *diag = DATA(b[3], double);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m; i++) {
        diag[i] = 0.0;
        for (int64_t k = indptr[i]; k < indptr[i + 1]; k++)
            if (indices[k] == row0 + i) {
                diag[i] = fabs(data[k]);
                break;
            }
    }
    Py_END_ALLOW_THREADS
    release(b, 4);
    Py_RETURN_NONE;
}

/* sign_sums(indptr int64, indices int32, data, row0, mirror, d, q, p): of every row i (its
 * diagonal in column row0 + i) the diagonal d[i], the off-diagonal magnitude sum q[i] and the
 * wrong-signed sum p[i] (of the positive entries).  With mirror set (the rows are an upper
 * triangle), every off-diagonal entry also counts in the row of its column where that row is one
 * of these (row0 <= j < row0 + m); the caller sends the others to their owners. */
static PyObject *sign_sums(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    Py_ssize_t row0;
    int mirror;
    if (!PyArg_ParseTuple(args, "OOOnpOOO", &o[0], &o[1], &o[2], &row0, &mirror, &o[3], &o[4], &o[5]))
        return NULL;
    Buf b[6];
    const char *names[6] = {"indptr", "indices", "data", "d", "q", "p"};
    const Py_ssize_t sizes[6] = {8, 4, 8, 8, 8, 8};
    if (get_buffers(o, b, 6, names, sizes, FROM_ARG(3, 6)) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1;
    const int64_t *indptr = DATA(b[0], int64_t);
    if (m < 0 || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m] || COUNT(b[3]) < m || COUNT(b[4]) < m
            || COUNT(b[5]) < m) {
        release(b, 6);
        PyErr_SetString(PyExc_ValueError, "sign_sums: array lengths disagree");
        return NULL;
    }
    const int32_t *indices = DATA(b[1], int32_t);
    const double *data = DATA(b[2], double);
    double *d = DATA(b[3], double), *q = DATA(b[4], double), *p = DATA(b[5], double);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m; i++)
        d[i] = q[i] = p[i] = 0.0;
    for (Py_ssize_t i = 0; i < m; i++) {
        for (int64_t k = indptr[i]; k < indptr[i + 1]; k++) {
            const double a = data[k];
            if (indices[k] == row0 + i) {
                d[i] = a;
                continue;
            }
            const double wrong = a > 0.0 ? a : 0.0;
            q[i] += fabs(a);
            p[i] += wrong;
            if (mirror) {
                const Py_ssize_t j = (Py_ssize_t)indices[k] - row0;
                if (j >= 0 && j < m) {
                    q[j] += fabs(a);
                    p[j] += wrong;
                }
            }
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 6);
    Py_RETURN_NONE;
}

/* abs_sums(indptr int32, indices int32, data, row_sums, col_sums): row_sums[i] += |a_ik| over the
 * entries of row i and col_sums[j] += |a_ij| at their columns j (below len(col_sums)), one pass:
 * the row and column sums of the 1- and infinity-norms. */
static PyObject *abs_sums(PyObject *self, PyObject *args)
{
    PyObject *o[5];
    if (!PyArg_ParseTuple(args, "OOOOO", &o[0], &o[1], &o[2], &o[3], &o[4]))
        return NULL;
    Buf b[5];
    const char *names[5] = {"indptr", "indices", "data", "row_sums", "col_sums"};
    const Py_ssize_t sizes[5] = {4, 4, 8, 8, 8};
    if (get_buffers(o, b, 5, names, sizes, FROM_ARG(3, 5)) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1, n_cols = COUNT(b[4]);
    const int32_t *indptr = DATA(b[0], int32_t), *indices = DATA(b[1], int32_t);
    if (m < 0 || COUNT(b[3]) < m || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m]) {
        release(b, 5);
        PyErr_SetString(PyExc_ValueError, "abs_sums: array lengths disagree");
        return NULL;
    }
    const double *data = DATA(b[2], double);
    double *row_sums = DATA(b[3], double), *col_sums = DATA(b[4], double);
    int outside = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m; i++) {
        double s = 0.0;
        for (int32_t k = indptr[i]; k < indptr[i + 1]; k++) {
            const double a = fabs(data[k]);
            const int32_t j = indices[k];
            s += a;
            if (j < 0 || j >= n_cols) {
                outside = 1;
                continue;
            }
            col_sums[j] += a;
        }
        row_sums[i] += s;
    }
    Py_END_ALLOW_THREADS
    release(b, 5);
    if (outside) {
        PyErr_SetString(PyExc_ValueError, "abs_sums: a column beyond col_sums");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* rows_sorted(indptr int64, indices int32) -> bool: the columns increase strictly within every
 * row. */
static PyObject *rows_sorted(PyObject *self, PyObject *args)
{
    PyObject *o[2];
    if (!PyArg_ParseTuple(args, "OO", &o[0], &o[1]))
        return NULL;
    Buf b[2];
    const char *names[2] = {"indptr", "indices"};
    const Py_ssize_t sizes[2] = {8, 4};
    if (get_buffers(o, b, 2, names, sizes, 0) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1;
    const int64_t *indptr = DATA(b[0], int64_t);
    if (m < 0 || COUNT(b[1]) < indptr[m]) {
        release(b, 2);
        PyErr_SetString(PyExc_ValueError, "rows_sorted: array lengths disagree");
        return NULL;
    }
    const int32_t *indices = DATA(b[1], int32_t);
    int sorted = 1;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < m && sorted; i++)
        for (int64_t k = indptr[i] + 1; k < indptr[i + 1]; k++)
            sorted &= indices[k] > indices[k - 1];
    Py_END_ALLOW_THREADS
    release(b, 2);
    return PyBool_FromLong(sorted);
}

/* count_outside(indices int32, lo, hi) -> n: the entries outside [lo, hi). */
static PyObject *count_outside(PyObject *self, PyObject *args)
{
    PyObject *o[1];
    Py_ssize_t lo, hi;
    if (!PyArg_ParseTuple(args, "Onn", &o[0], &lo, &hi))
        return NULL;
    Buf b[1];
    const char *names[1] = {"indices"};
    const Py_ssize_t sizes[1] = {4};
    if (get_buffers(o, b, 1, names, sizes, 0) < 0)
        return NULL;
    const Py_ssize_t n = COUNT(b[0]);
    const int32_t *indices = DATA(b[0], int32_t);
    if (hi <= lo || lo > INT32_MAX || hi <= INT32_MIN) {        /* nothing is inside */
        release(b, 1);
        return PyLong_FromSsize_t(n);
    }
    /* 32-bit compares counted in blocks, which SSE2 vectorises (64-bit compares it cannot). */
    const int32_t lo32 = (int32_t)(lo < INT32_MIN ? INT32_MIN : lo);
    const int open_top = hi > INT32_MAX;                 /* no upper bound within int32 */
    const int32_t hi32 = open_top ? INT32_MAX : (int32_t)hi;
    Py_ssize_t outside = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t start = 0; start < n; start += 1 << 20) {
        const Py_ssize_t end = start + (1 << 20) < n ? start + (1 << 20) : n;
        int32_t block = 0;
        if (open_top)
            for (Py_ssize_t k = start; k < end; k++)
                block += indices[k] < lo32;
        else
            for (Py_ssize_t k = start; k < end; k++)
                block += (indices[k] < lo32) | (indices[k] >= hi32);
        outside += block;
    }
    Py_END_ALLOW_THREADS
    release(b, 1);
    return PyLong_FromSsize_t(outside);
}

/* keep_upper(indptr int64, indices, data, row0) -> kept: the entries of every row i with a column
 * >= row0 + i moved to the front of the arrays, in place and in order (a write never overtakes
 * the read), indptr rewritten to match; the number kept is returned. */
static PyObject *keep_upper(PyObject *self, PyObject *args)
{
    PyObject *o[3];
    Py_ssize_t row0;
    if (!PyArg_ParseTuple(args, "OOOn", &o[0], &o[1], &o[2], &row0))
        return NULL;
    Buf b[3];
    const char *names[3] = {"indptr", "indices", "data"};
    const Py_ssize_t sizes[3] = {8, 4, 8};
    if (get_buffers(o, b, 3, names, sizes, 7u) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1;
    int64_t *indptr = DATA(b[0], int64_t);
    if (m < 0 || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m]) {
        release(b, 3);
        PyErr_SetString(PyExc_ValueError, "keep_upper: array lengths disagree");
        return NULL;
    }
    int32_t *indices = DATA(b[1], int32_t);
    double *data = DATA(b[2], double);
    int64_t w = 0;
    Py_BEGIN_ALLOW_THREADS
    int64_t start = indptr[0];
    indptr[0] = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        const int64_t end = indptr[i + 1], row = row0 + i;
        for (int64_t k = start; k < end; k++)
            if (indices[k] >= row) {
                indices[w] = indices[k];
                data[w] = data[k];
                w++;
            }
        start = end;
        indptr[i + 1] = w;
    }
    Py_END_ALLOW_THREADS
    release(b, 3);
    return PyLong_FromLongLong((long long)w);
}

/* split_block(indptr int64, indices, data, row0, n_local, off_ptr int64, off_j, off_v) -> n_inside:
 * the entries of every row inside the diagonal block [row0, row0 + n_local) moved to the front of
 * the arrays in place and in order, their columns made local (column - row0), indptr rewritten to
 * match; the other entries copied, in order, into off_ptr/off_j/off_v (global columns), which hold
 * at least as many as there are.  PETSc's split arrays (MatCreateMPIAIJWithSplitArrays) without a
 * second copy of the diagonal block. */
static PyObject *split_block(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    Py_ssize_t row0, n_local;
    if (!PyArg_ParseTuple(args, "OOOnnOOO", &o[0], &o[1], &o[2], &row0, &n_local, &o[3], &o[4], &o[5]))
        return NULL;
    Buf b[6];
    const char *names[6] = {"indptr", "indices", "data", "off_ptr", "off_j", "off_v"};
    const Py_ssize_t sizes[6] = {8, 4, 8, 8, 4, 8};
    if (get_buffers(o, b, 6, names, sizes, 0x3fu) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1, cap = COUNT(b[4]);
    int64_t *indptr = DATA(b[0], int64_t), *off_ptr = DATA(b[3], int64_t);
    if (m < 0 || COUNT(b[1]) < indptr[m] || COUNT(b[2]) < indptr[m] || COUNT(b[3]) < m + 1 || COUNT(b[5]) < cap) {
        release(b, 6);
        PyErr_SetString(PyExc_ValueError, "split_block: array lengths disagree");
        return NULL;
    }
    int32_t *indices = DATA(b[1], int32_t), *off_j = DATA(b[4], int32_t);
    double *data = DATA(b[2], double), *off_v = DATA(b[5], double);
    int64_t w = 0, wo = 0;
    int overflow = 0;
    Py_BEGIN_ALLOW_THREADS
    int64_t start = indptr[0];
    indptr[0] = 0;
    off_ptr[0] = 0;
    for (Py_ssize_t i = 0; i < m && !overflow; i++) {
        const int64_t end = indptr[i + 1];
        for (int64_t k = start; k < end; k++) {
            const int64_t j = indices[k];
            if (j >= row0 && j < row0 + n_local) {
                indices[w] = (int32_t)(j - row0);
                data[w] = data[k];
                w++;
            } else if (wo < cap) {
                off_j[wo] = indices[k];
                off_v[wo] = data[k];
                wo++;
            } else {
                overflow = 1;
                break;
            }
        }
        start = end;
        indptr[i + 1] = w;
        off_ptr[i + 1] = wo;
    }
    Py_END_ALLOW_THREADS
    release(b, 6);
    if (overflow) {
        PyErr_SetString(PyExc_ValueError, "split_block: more entries outside the block than off_j holds");
        return NULL;
    }
    return PyLong_FromLongLong((long long)w);
}

/* mirror_upper(kp int64, kj, kv, row0, recv_ptr int64, recv_j, recv_v, out_ptr int64, fill int64,
 *              out_j, out_v): the whole rows of a symmetric matrix from this rank's rows of its upper
 * triangle (kp/kj/kv, sorted, global columns) and the mirrored entries that other ranks' rows send
 * (recv: CSR by this rank's rows, columns below row0, sorted).  out_ptr holds the whole rows'
 * pointers; each row gets the received entries, then the mirrors of the rows above it on this
 * rank (in their order, so by column), then its own: sorted.  fill is scratch (n_local). */
static PyObject *mirror_upper(PyObject *self, PyObject *args)
{
    PyObject *o[10];
    Py_ssize_t row0;
    if (!PyArg_ParseTuple(args, "OOOnOOOOOOO", &o[0], &o[1], &o[2], &row0, &o[3], &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9]))
        return NULL;
    Buf b[10];
    const char *names[10] = {"kp", "kj", "kv", "recv_ptr", "recv_j", "recv_v", "out_ptr", "fill", "out_j",
                             "out_v"};
    const Py_ssize_t sizes[10] = {8, 4, 8, 8, 4, 8, 8, 8, 4, 8};
    if (get_buffers(o, b, 10, names, sizes, FROM_ARG(7, 10)) < 0)
        return NULL;
    const Py_ssize_t m = COUNT(b[0]) - 1;
    const int64_t *kp = DATA(b[0], int64_t), *rp = DATA(b[3], int64_t), *op = DATA(b[6], int64_t);
    if (m < 0 || COUNT(b[3]) != m + 1 || COUNT(b[6]) != m + 1 || COUNT(b[7]) < m || COUNT(b[1]) < kp[m] ||
        COUNT(b[2]) < kp[m] || COUNT(b[4]) < rp[m] || COUNT(b[5]) < rp[m] || COUNT(b[8]) < op[m] ||
        COUNT(b[9]) < op[m]) {
        release(b, 10);
        PyErr_SetString(PyExc_ValueError, "mirror_upper: array lengths disagree");
        return NULL;
    }
    const int32_t *kj = DATA(b[1], int32_t), *rj = DATA(b[4], int32_t);
    const double *kv = DATA(b[2], double), *rv = DATA(b[5], double);
    int64_t *fill = DATA(b[7], int64_t);
    int32_t *out_j = DATA(b[8], int32_t);
    double *out_v = DATA(b[9], double);
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t r = 0; r < m; r++) {
        int64_t w = op[r];
        for (int64_t k = rp[r]; k < rp[r + 1]; k++, w++) {
            out_j[w] = rj[k];
            out_v[w] = rv[k];
        }
        fill[r] = w;
    }
    for (Py_ssize_t i = 0; i < m && !bad; i++)
        for (int64_t k = kp[i]; k < kp[i + 1]; k++) {
            const int64_t j = (int64_t)kj[k] - row0;
            if (j <= i || j >= m)
                continue;                        /* the diagonal, or another rank's row */
            const int64_t w = fill[j]++;
            if (w >= op[j + 1]) {
                bad = 1;
                break;
            }
            out_j[w] = (int32_t)(row0 + i);
            out_v[w] = kv[k];
        }
    for (Py_ssize_t i = 0; i < m && !bad; i++) {
        int64_t w = fill[i];
        if (w + (kp[i + 1] - kp[i]) != op[i + 1]) {
            bad = 1;
            break;
        }
        for (int64_t k = kp[i]; k < kp[i + 1]; k++, w++) {
            out_j[w] = kj[k];
            out_v[w] = kv[k];
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 10);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "mirror_upper: the rows' counts disagree with out_ptr");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"drop_small", drop_small, METH_VARARGS, "The rows without their small off-diagonal entries, lumped."},
    {"mirror_upper", mirror_upper, METH_VARARGS, "The whole rows from the upper triangle's."},
    {"split_block", split_block, METH_VARARGS, "The diagonal block in place, the rest copied out."},
    {"keep_upper", keep_upper, METH_VARARGS, "The upper triangle of the rows, in place."},
    {"abs_diagonal", abs_diagonal, METH_VARARGS, "|a_ii| of every row."},
    {"abs_sums", abs_sums, METH_VARARGS, "Absolute row and column sums of CSR rows."},
    {"sign_sums", sign_sums, METH_VARARGS, "Diagonal, off-diagonal magnitude and positive sums of every row."},
    {"rows_sorted", rows_sorted, METH_VARARGS, "Whether the columns increase within every row."},
    {"count_outside", count_outside, METH_VARARGS, "The entries outside a range of columns."},
    {"row_stats", row_stats, METH_VARARGS, "Diagonal-block entries per row and the largest absolute row sum."},
    {"cells", cells, METH_VARARGS, "The points sorted by cell, the cell starts, the sorted coordinates."},
    {"visit", visit, METH_VARARGS, "Pairs a < b of a range of a that touch a row (cell list)."},
    {"count_pairs", count_pairs, METH_VARARGS, "The partners of the rows among given pairs."},
    {"scatter", scatter, METH_VARARGS, "Pair entries of one chunk into the CSR rows."},
    {"finish", finish, METH_VARARGS, "Diagonals into the rows; rows sorted by column."},
    {"moments", moments, METH_VARARGS, "Kernel moments of the rows over one chunk of pairs."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pairloops",
                                    "The assembly's pair loops in C (see sphpoisson.compiled).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__pairloops(void) { return PyModule_Create(&module); }
