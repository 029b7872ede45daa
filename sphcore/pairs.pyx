# cython: freethreading_compatible = True
"""Module 1b -- the half pair list and its reference table.

Why it is built this way
------------------------
The paper's interaction module computes every pair once and needs, for each particle, the pairs
it takes part in.  With particles sorted by cell, the pairs (i, j), i < j, |r_ij| < cutoff are
stored as CSR *by i*: ``off[i] .. off[i+1]`` index ``pj``.  A particle's pairs as the second
member are the transpose: the *reference table* ``roff``/``rev`` lists, for each j, the pair
indices k with ``pj[k] == j``, in ascending k.  Summing a particle's row (+F) and its table entries
(-F) touches only that particle's accumulator, so threads never write the same address -- no
atomics, no locks, and a summation order fixed by the list, not by the thread schedule.

Both arrays are built lock-free in two passes: count per particle (parallel over cells), prefix
sum, fill (parallel, every particle writes its own slice).  The distance test is repeated in the
fill pass; that costs less than the per-thread buffers and the copy that a one-pass build needs.
Wall-wall pairs are never listed (dynamic boundary particles interact with fluid only).

Pair indices into ``pj``/``rev`` are int32: more than 2^31 - 1 pairs is refused with an error
before anything is allocated (offsets are int64).
"""
import numpy as np
cimport numpy as cnp
from cython.parallel cimport prange
from cython cimport floating
from libc.stdint cimport int64_t, int32_t, int8_t

from .kernel cimport Geometry, pair_delta

cnp.import_array()

MAX_PAIRS = 2**31 - 1


cdef Geometry make_geometry(box, periodic, double cutoff):
    cdef Geometry g
    cdef int a
    for a in range(3):
        g.box[a] = box[a]
        g.half[a] = 0.5 * box[a]
        g.periodic[a] = 1 if periodic[a] else 0
    g.cut2 = cutoff * cutoff
    return g


cdef inline int64_t _row(const floating[:, ::1] x, const int8_t[::1] kind, const int64_t[::1] ustart,
                         const int32_t[:, ::1] nbr, const int32_t[::1] nnb, Py_ssize_t s, Py_ssize_t i,
                         const Geometry* geo, int32_t* out, int64_t pos) noexcept nogil:
    """Count (out == NULL) or write the partners j > i of particle i (in cell slot s) within the cutoff."""
    cdef int64_t cnt = 0
    cdef Py_ssize_t q, j, j0, c
    cdef floating dx, dy, dz, r2
    cdef int wall_i = kind[i] != 0
    for q in range(nnb[s]):
        c = nbr[s, q]
        if c < s:
            continue
        j0 = ustart[c]
        if c == s:
            j0 = i + 1
        for j in range(j0, ustart[c + 1]):
            if wall_i and kind[j] != 0:
                continue
            r2 = pair_delta(x, i, j, geo, &dx, &dy, &dz)
            if r2 < geo.cut2:
                if out != NULL:
                    out[pos + cnt] = <int32_t> j
                cnt = cnt + 1
    return cnt


def build_half_list(const floating[:, ::1] x, const int8_t[::1] kind, const int64_t[::1] ustart,
                    const int32_t[:, ::1] nbr, const int32_t[::1] nnb, box, periodic, double cutoff, int threads):
    """IN x (N, 3) sorted by cell; kind (N,); ustart (M + 1,), nbr (M, 27), nnb (M,) from cells.
    OUT off (N + 1,) int64, pj (n_pairs,) int32: the half list as CSR by i."""
    cdef Geometry geo = make_geometry(box, periodic, cutoff)
    cdef Py_ssize_t n = x.shape[0], m = nnb.shape[0], s, i
    cdef int64_t[::1] off = np.zeros(n + 1, dtype=np.int64)
    cdef int32_t[::1] pj
    cdef int32_t* pj_ptr
    with nogil:
        for s in prange(m, schedule="dynamic", chunksize=16, num_threads=threads):
            for i in range(ustart[s], ustart[s + 1]):
                off[i + 1] = _row(x, kind, ustart, nbr, nnb, s, i, &geo, NULL, 0)
    off_np = np.asarray(off)
    np.cumsum(off_np, out=off_np)
    n_pairs = int(off_np[n])
    if n_pairs > MAX_PAIRS:
        raise MemoryError(f"pair list: {n_pairs} pairs exceed the int32 index limit of {MAX_PAIRS}; "
                          f"use fewer particles or a smaller h/dx")
    pj = np.empty(max(n_pairs, 1), dtype=np.int32)
    pj_ptr = &pj[0]
    with nogil:
        for s in prange(m, schedule="dynamic", chunksize=16, num_threads=threads):
            for i in range(ustart[s], ustart[s + 1]):
                _row(x, kind, ustart, nbr, nnb, s, i, &geo, pj_ptr, off[i])
    return off_np, np.asarray(pj)[:n_pairs]


def build_reftable(const int32_t[::1] pj, Py_ssize_t n, int threads):
    """IN pj (n_pairs,) second members of the pairs, n particles.
    OUT roff (n + 1,) int64, rev (n_pairs,) int32: for each j the pair indices k with pj[k] == j, ascending.
    A stable parallel counting sort of k by pj[k] (per-thread counts over contiguous k ranges)."""
    cdef Py_ssize_t np_ = pj.shape[0], k, t, j
    cdef int nt = max(1, min(threads, <int> (np_ // 65536) + 1))
    cdef int32_t[:, ::1] cnt = np.zeros((nt, n), dtype=np.int32)
    cdef int64_t[::1] roff = np.empty(n + 1, dtype=np.int64)
    cdef int32_t[::1] rev = np.empty(max(np_, 1), dtype=np.int32)
    cdef int64_t acc, c
    cdef Py_ssize_t lo, hi
    with nogil:
        for t in prange(nt, schedule="static", num_threads=nt):
            lo = np_ * t // nt
            hi = np_ * (t + 1) // nt
            for k in range(lo, hi):
                cnt[t, pj[k]] += 1
        acc = 0
        for j in range(n):
            roff[j] = acc
            for t in range(nt):
                c = cnt[t, j]
                cnt[t, j] = <int32_t> (acc - roff[j])
                acc = acc + c
        roff[n] = acc
        for t in prange(nt, schedule="static", num_threads=nt):
            lo = np_ * t // nt
            hi = np_ * (t + 1) // nt
            for k in range(lo, hi):
                j = pj[k]
                rev[roff[j] + cnt[t, j]] = <int32_t> k
                cnt[t, j] += 1
    return np.asarray(roff), np.asarray(rev)[:np_]
