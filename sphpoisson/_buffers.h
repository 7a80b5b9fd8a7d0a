/* What the compiled loops share: C-contiguous buffers of the arrays they are given (the buffer
 * protocol, so Python.h alone and no numpy headers) and their release. */
#ifndef SPHPOISSON_BUFFERS_H
#define SPHPOISSON_BUFFERS_H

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

/* The buffers of the n arguments o[k] (get_buffer, any length), writable where bit k of
 * `writable` is set; on a failure those taken are released and -1 returned. */
static int get_buffers(PyObject **o, Buf *b, int n, const char **names, const Py_ssize_t *sizes,
                       unsigned writable)
{
    memset(b, 0, sizeof(Buf) * n);
    for (int k = 0; k < n; k++)
        if (get_buffer(o[k], &b[k], sizes[k], -1, (writable >> k) & 1u, names[k]) < 0) {
            release(b, n);
            return -1;
        }
    return 0;
}

/* The bits of the arguments k .. n - 1 (the outputs, which come last). */
#define FROM_ARG(k, n) ((1u << (n)) - (1u << (k)))

#define DATA(b, type) ((type *)(b).view.buf)
#define COUNT(b) ((b).view.len / (b).view.itemsize)

#endif
