# cython: freethreading_compatible = True
"""Module 1a -- the sorted-particle cell list.

Why it is built this way
------------------------
The paper's neighbour search bins particles into cells of edge >= the interaction cutoff, sorts
the particles by cell (counting sort) and then reorders every particle array, so that particles
that interact sit close together in memory and the 27 (9 in 2D) cells around a particle are a few
contiguous index ranges.  Everything after this module walks arrays in that order.

Memory must stay bounded when a few particles sit in a huge box (1e9 potential cells): the grid is
never allocated densely then.  Only *occupied* cells are kept, as sorted keys with start offsets;
a cell's neighbours are found by direct lookup in a dense key->slot map when the grid is small
(<= 4 N + 4096 cells) and by binary search in the sorted occupied keys otherwise.  Particles
outside the grid on a non-periodic axis are clamped into its edge cells; clamping never separates
two particles closer than the cutoff by more than one cell, so no pair is lost.

The counting sort is stable and parallel (per-thread histograms over contiguous chunks), so the
order -- and every result downstream -- does not depend on the number of threads.  Inside every cell
the particles are then ordered by x (sort_cells_by_x): with x the fastest cell index, each row of
neighbour cells becomes one x-sorted range, and the cell walk of the list build and of the stencil
interaction (_stencil.h) only tests the window |x_j - x_i| < cutoff of it.

Input checks (_checks.pxd, after scipy's cKDTree): before its parallel loop every function checks
its thread count (1..1024, or OpenMP's maximum if larger), that no array is None, the shapes -- x
(N, 3), per-axis vectors of 3 values, ncell >= 1 on every axis, counting_sort's total >= 1, ustart
(M + 1,) from 0 to N, order (N,) -- and the first and last of the sorted occupied keys against the
grid; the ValueError or TypeError names the function and the argument.  These are a few
comparisons a call.  Not re-checked, because these functions run at every rebuild and a scan would
cost a pass over the particles: that counting_sort's keys lie in [0, total) (cell_keys and the
predictor clamp them into the grid), the interior of ustart, and that `order` is a permutation of
[0, N) (counting_sort builds it; reorder_rows_inplace checks its moved rows, not their sources).
Those arrays must come from this module's own functions.
"""
import numpy as np
cimport numpy as cnp
from cython.parallel cimport prange, parallel
from cython cimport floating
from libc.stdint cimport int64_t, int32_t, int8_t
from libc.stdlib cimport malloc, free
from libc.string cimport memcmp, memcpy

from ._openmp cimport omp_get_thread_num
from .kernel cimport cell_key, lower_bound
from ._checks cimport check_threads, check_rows, check_shape2, check_len3, check_offsets, none_arg

cnp.import_array()


cdef inline int _check_ncell(str fn, const int64_t[::1] ncell) except -1:
    check_len3(fn, "ncell", ncell.shape[0])
    if ncell[0] < 1 or ncell[1] < 1 or ncell[2] < 1:
        raise ValueError(f"{fn}: ncell must be >= 1 on every axis, got ({ncell[0]}, {ncell[1]}, {ncell[2]})")
    return 0


def cell_keys(x, inv_cs, ncell, threads):
    """IN x (N, 3) local coordinates; inv_cs (3) 1/cell size; ncell (3) cells per axis (>= 1).
    OUT keys (N,) int64, x-fastest linear cell index (clamped into the grid)."""
    if x is None:
        none_arg("cell_keys", "x")
    return _cell_keys(x, inv_cs, ncell, threads)


def _cell_keys(const floating[:, ::1] x not None, double[::1] inv_cs not None, int64_t[::1] ncell not None,
               int threads):
    """cell_keys()' fused kernel (cell_keys() turns None for x, which picks the specialization, into a named
    error)."""
    cdef Py_ssize_t n = x.shape[0], i
    check_threads("cell_keys", threads)
    check_shape2("cell_keys", "x", n, x.shape[1], n, 3)
    check_len3("cell_keys", "inv_cs", inv_cs.shape[0])
    _check_ncell("cell_keys", ncell)
    cdef int64_t[::1] keys = np.empty(n, dtype=np.int64)
    with nogil:
        for i in prange(n, schedule="static", num_threads=threads):
            keys[i] = cell_key(x[i, 0], x[i, 1], x[i, 2], &inv_cs[0], &ncell[0])
    return np.asarray(keys)


def counting_sort(const int64_t[::1] keys not None, int64_t total, int threads):
    """Stable parallel counting sort of dense keys in [0, total), total >= 1.
    OUT order (N,) int64 (sorted position -> original index), ukeys (M,) occupied keys,
    ustart (M + 1,) int64 start of each occupied cell in sorted order.
    The keys' range is not checked (a pass over the particles at every rebuild): they must come from
    cell_keys or the predictor (update.symplectic_predict), which clamp them into the grid."""
    cdef Py_ssize_t n = keys.shape[0], i, t, c
    check_threads("counting_sort", threads)
    if total < 1:
        raise ValueError(f"counting_sort: total must be >= 1 (the cells of the grid), got {total}")
    cdef int nt = max(1, min(threads, <int> (n // 4096) + 1))
    cdef int64_t[:, ::1] hist = np.zeros((nt, total), dtype=np.int64)
    cdef int64_t[::1] order = np.empty(n, dtype=np.int64)
    cdef int64_t[::1] start = np.empty(total + 1, dtype=np.int64)
    cdef int64_t acc, cnt, before, m = 0, q
    cdef Py_ssize_t lo, hi
    with nogil:
        for t in prange(nt, schedule="static", num_threads=nt):
            lo = n * t // nt
            hi = n * (t + 1) // nt
            for i in range(lo, hi):
                hist[t, keys[i]] += 1
        acc = 0
        for c in range(total):
            start[c] = acc
            before = acc
            for t in range(nt):
                cnt = hist[t, c]
                hist[t, c] = acc
                acc = acc + cnt
            m = m + (acc > before)
        start[total] = acc
        for t in prange(nt, schedule="static", num_threads=nt):
            lo = n * t // nt
            hi = n * (t + 1) // nt
            for i in range(lo, hi):
                order[hist[t, keys[i]]] = i
                hist[t, keys[i]] += 1
    # the occupied cells and their starts, in C (numpy's diff / flatnonzero / take were five calls and
    # three O(cells) temporaries: fixed costs a small run feels at every rebuild)
    ukeys_np = np.empty(m, dtype=np.int64)
    ustart_np = np.empty(m + 1, dtype=np.int64)
    cdef int64_t[::1] uk = ukeys_np
    cdef int64_t[::1] us = ustart_np
    with nogil:
        q = 0
        for c in range(total):
            if start[c + 1] > start[c]:
                uk[q] = c
                us[q] = start[c]
                q = q + 1
        us[m] = n
    return np.asarray(order), ukeys_np, ustart_np


cdef inline Py_ssize_t _find(const int64_t[::1] ukeys, const int32_t[::1] dense, int use_dense,
                             int64_t key) noexcept nogil:
    cdef Py_ssize_t lo
    if use_dense:
        return dense[key]
    if ukeys.shape[0] == 0:
        return -1
    lo = lower_bound(&ukeys[0], ukeys.shape[0], key)
    if lo < ukeys.shape[0] and ukeys[lo] == key:
        return lo
    return -1


def cell_neighbours(const int64_t[::1] ukeys not None, int64_t[::1] ncell not None, int[::1] periodic not None,
                    bint use_dense, int threads):
    """IN ukeys (M,) sorted occupied keys (counting_sort's: ascending, in [0, prod(ncell)); the first and
    the last are checked); ncell (3) >= 1; periodic (3).
    OUT nbr (M, 27) int32 slots of the occupied neighbour cells (self included), padded with -1;
    nnb (M,) int32 how many; nshift (M, 27) int8 the periodic image of each: code (sx+1) + 3(sy+1) + 9(sz+1),
    where s = +1 / -1 means the neighbour was reached across the low / high face, so the pair distance
    is (x_i + s L) - x_j without any per-pair minimum image.  Entries are sorted by (slot, code) and
    unique as pairs: with 2 cells on a periodic axis the other cell is a neighbour twice, once directly
    and once across the face, and both images are needed."""
    cdef Py_ssize_t m = ukeys.shape[0], s, q, r
    check_threads("cell_neighbours", threads)
    _check_ncell("cell_neighbours", ncell)
    check_len3("cell_neighbours", "periodic", periodic.shape[0])
    if m > 0 and (ukeys[0] < 0 or ukeys[m - 1] >= ncell[0] * ncell[1] * ncell[2] or ukeys[m - 1] < ukeys[0]):
        raise ValueError(f"cell_neighbours: ukeys must be ascending in [0, {ncell[0] * ncell[1] * ncell[2]}), "
                         f"got first {ukeys[0]}, last {ukeys[m - 1]}")
    cdef int32_t[::1] dense
    cdef int32_t[:, ::1] nbr = np.full((m, 27), -1, dtype=np.int32)
    cdef int8_t[:, ::1] nsh = np.full((m, 27), 13, dtype=np.int8)
    cdef int32_t[::1] nnb = np.zeros(m, dtype=np.int32)
    cdef int64_t total = ncell[0] * ncell[1] * ncell[2]
    cdef int64_t key, cx, cy, cz, nx, ny, nz
    cdef int ox, oy, oz, k, ok, dup, sx, sy, sz, code
    cdef int32_t slot, tmp
    cdef int8_t tmpc
    # a neighbour cell can come up twice (directly and across the face) only with < 3 cells on a
    # periodic axis; the duplicate test is skipped otherwise
    cdef int maybe_dup = 0, axis
    for axis in range(3):
        if periodic[axis] and ncell[axis] < 3:
            maybe_dup = 1
    if use_dense:
        dense_np = np.full(total, -1, dtype=np.int32)
        dense_np[np.asarray(ukeys)] = np.arange(m, dtype=np.int32)
        dense = dense_np
    else:
        dense = np.zeros(1, dtype=np.int32)
    with nogil:
        for s in prange(m, schedule="static", num_threads=threads):
            key = ukeys[s]
            cx = key % ncell[0]
            cy = (key // ncell[0]) % ncell[1]
            cz = key // (ncell[0] * ncell[1])
            k = 0
            for oz in range(-1, 2):
                for oy in range(-1, 2):
                    for ox in range(-1, 2):
                        nx = cx + ox
                        ny = cy + oy
                        nz = cz + oz
                        ok = 1
                        sx = 0
                        sy = 0
                        sz = 0
                        if nx < 0 or nx >= ncell[0]:
                            if periodic[0]:
                                sx = 1 if nx < 0 else -1
                                nx = (nx + ncell[0]) % ncell[0]
                            else:
                                ok = 0
                        if ny < 0 or ny >= ncell[1]:
                            if periodic[1]:
                                sy = 1 if ny < 0 else -1
                                ny = (ny + ncell[1]) % ncell[1]
                            else:
                                ok = 0
                        if nz < 0 or nz >= ncell[2]:
                            if periodic[2]:
                                sz = 1 if nz < 0 else -1
                                nz = (nz + ncell[2]) % ncell[2]
                            else:
                                ok = 0
                        if not ok:
                            continue
                        slot = <int32_t> _find(ukeys, dense, use_dense, (nz * ncell[1] + ny) * ncell[0] + nx)
                        if slot < 0:
                            continue
                        code = (sx + 1) + 3 * (sy + 1) + 9 * (sz + 1)
                        dup = 0
                        if maybe_dup:
                            for q in range(k):
                                if nbr[s, q] == slot and nsh[s, q] == code:
                                    dup = 1
                        if not dup:
                            nbr[s, k] = slot
                            nsh[s, k] = <int8_t> code
                            k = k + 1
            # insertion sort by (slot, code): a fixed, thread-independent walk order
            for q in range(1, k):
                tmp = nbr[s, q]
                tmpc = nsh[s, q]
                r = q - 1
                while r >= 0 and (nbr[s, r] > tmp or (nbr[s, r] == tmp and nsh[s, r] > tmpc)):
                    nbr[s, r + 1] = nbr[s, r]
                    nsh[s, r + 1] = nsh[s, r]
                    r = r - 1
                nbr[s, r + 1] = tmp
                nsh[s, r + 1] = tmpc
            nnb[s] = k
    return np.asarray(nbr), np.asarray(nnb), np.asarray(nsh)


def sort_cells_by_x(x, ustart, order, threads):
    """Order the particles of every cell by x (ties by index), in place in `order` (sorted position ->
    original index, as counting_sort returns it; x (N, 3) in original order; ustart (M + 1,) from 0 to N).
    The cell walk's x-windows (half list build, stencil interaction) need it.  Insertion sort per cell:
    cells hold ~10-30 particles and arrive mostly sorted when the list is rebuilt every few steps.
    `order` must be counting_sort's (a permutation of [0, N): not re-checked, a pass per rebuild)."""
    if x is None:
        none_arg("sort_cells_by_x", "x")
    return _sort_cells_by_x(x, ustart, order, threads)


def _sort_cells_by_x(const floating[:, ::1] x not None, const int64_t[::1] ustart not None,
                     int64_t[::1] order not None, int threads):
    """sort_cells_by_x()'s fused kernel (sort_cells_by_x() turns None for x into a named error)."""
    cdef Py_ssize_t n = x.shape[0], m = ustart.shape[0] - 1, s, k, r
    check_threads("sort_cells_by_x", threads)
    check_shape2("sort_cells_by_x", "x", n, x.shape[1], n, 3)
    check_rows("sort_cells_by_x", "order", order.shape[0], n)
    if m < 0:
        raise ValueError("sort_cells_by_x: ustart must have >= 1 entries (M + 1 for M cells), got 0")
    check_offsets("sort_cells_by_x", "ustart", ustart, m, n, "the particle count", True)
    cdef int64_t o
    cdef double key
    with nogil:
        for s in prange(m, schedule="static", num_threads=threads):
            for k in range(ustart[s] + 1, ustart[s + 1]):
                o = order[k]
                key = x[o, 0]
                r = k - 1
                while r >= ustart[s] and (x[order[r], 0] > key or (x[order[r], 0] == key and order[r] > o)):
                    order[r + 1] = order[r]
                    r = r - 1
                order[r + 1] = o


cdef inline void _copy_row(char* d, const char* s, Py_ssize_t rb) noexcept nogil:
    # constant-size memcpy: gcc turns these into plain moves (a libc memcpy call per row per array
    # was most of the in-place reorder's time)
    if rb == 8:
        memcpy(d, s, 8)
    elif rb == 24:
        memcpy(d, s, 24)
    elif rb == 1:
        memcpy(d, s, 1)
    elif rb == 4:
        memcpy(d, s, 4)
    elif rb == 12:
        memcpy(d, s, 12)
    else:
        memcpy(d, s, rb)


cdef inline Py_ssize_t _array_count(str fn, arrays) except -1:
    """len(arrays), every item a numpy array of >= 1 dimension (the row checks read its first axis)."""
    if not isinstance(arrays, (list, tuple)):
        raise TypeError(f"{fn}: arrays must be a list or tuple of numpy arrays, got {type(arrays).__name__}")
    for a, arr in enumerate(arrays):
        if not isinstance(arr, np.ndarray) or (<cnp.ndarray> arr).ndim < 1:
            raise TypeError(f"{fn}: arrays[{a}] must be a numpy array of >= 1 dimension, got "
                            f"{type(arr).__name__}{'' if not isinstance(arr, np.ndarray) else ' of 0 dimensions'}")
    return len(arrays)


def reorder_rows(arrays, const int64_t[::1] order not None, int threads):
    """[a[order] for a in arrays] in one parallel pass (the reorder step moves every particle array;
    one pass instead of one per array).  Arrays: C-contiguous, first axis N, rows of 1..64 bytes.
    order (N,): a permutation of [0, N) (counting_sort's; not re-checked, a pass per rebuild)."""
    cdef Py_ssize_t n = order.shape[0], na = _array_count("reorder_rows", arrays), i, a, rb
    check_threads("reorder_rows", threads)
    cdef cnp.ndarray arr, out
    for a in range(na):
        arr = arrays[a]
        if not arr.flags.c_contiguous or arr.shape[0] != n or (n > 0 and arr.nbytes // n > 64):
            raise ValueError(f"reorder: array {a} must be C-contiguous with {n} rows of <= 64 bytes")
    outs = [np.empty_like(arr) for arr in arrays]
    if n == 0 or na == 0:
        return outs
    cdef char** src = <char**> malloc(na * sizeof(char*))
    cdef char** dst = <char**> malloc(na * sizeof(char*))
    cdef Py_ssize_t* rows = <Py_ssize_t*> malloc(na * sizeof(Py_ssize_t))
    if src == NULL or dst == NULL or rows == NULL:
        free(src); free(dst); free(rows)
        raise MemoryError("reorder: cannot allocate the array table")
    try:
        for a in range(na):
            arr = arrays[a]
            out = outs[a]
            if not arr.flags.c_contiguous or arr.shape[0] != n or arr.nbytes // n > 64:
                raise ValueError(f"reorder: array {a} must be C-contiguous with {n} rows of <= 64 bytes")
            src[a] = <char*> cnp.PyArray_DATA(arr)
            dst[a] = <char*> cnp.PyArray_DATA(out)
            rows[a] = arr.nbytes // n
        with nogil:
            for i in prange(n, schedule="static", num_threads=threads):
                for a in range(na):
                    rb = rows[a]
                    _copy_row(dst[a] + i * rb, src[a] + order[i] * rb, rb)
    finally:
        free(src); free(dst); free(rows)
    return outs



def same_keys(const int64_t[::1] a not None, const int64_t[::1] b not None):
    """IN a, b (M,) occupied-cell keys.  OUT whether they are equal (same length, same keys): the
    rebuild's test for reusing the last neighbour-cell table, one memcmp where np.array_equal's
    Python layers cost a few microseconds every step."""
    if a.shape[0] != b.shape[0]:
        return False
    if a.shape[0] == 0:
        return True
    return memcmp(&a[0], &b[0], a.shape[0] * sizeof(int64_t)) == 0


def moved_rows(const int64_t[::1] order not None, int threads=1):
    """IN order (N,) a permutation.  OUT the indices i with order[i] != i, ascending (int64).
    Parallel: per-block counts, their prefix, then each block writes its own stretch."""
    cdef Py_ssize_t n = order.shape[0], i, b, lo, hi, c
    check_threads("moved_rows", threads)
    cdef Py_ssize_t nb = max(1, min(64, n // 16384))
    cdef int64_t[::1] cnt = np.zeros(nb + 1, dtype=np.int64)
    with nogil:
        for b in prange(nb, schedule="static", num_threads=threads):
            lo = n * b // nb
            hi = n * (b + 1) // nb
            c = 0
            for i in range(lo, hi):
                c = c + (order[i] != i)
            cnt[b + 1] = c
    for b in range(nb):
        cnt[b + 1] += cnt[b]
    cdef int64_t[::1] out = np.empty(cnt[nb], dtype=np.int64)
    cdef int64_t* op = &out[0] if cnt[nb] > 0 else NULL
    with nogil:
        for b in prange(nb, schedule="static", num_threads=threads):
            lo = n * b // nb
            hi = n * (b + 1) // nb
            c = cnt[b]
            for i in range(lo, hi):
                if order[i] != i:
                    op[c] = i
                    c = c + 1
    return np.asarray(out)


# a moved row whose source lies within this many rows of its destination is gathered just before it is
# written back, in each thread's pass over its share (the live scratch stays in L1/L2).  A rebuild's
# moved rows are nearly all such: in the 2D periodic box at 2e6 particles 21 % of the rows move, in
# runs of ~8 with displacements of 2 (median) to 11 (99th percentile) rows; the few farther ones (a
# particle that changed cell row or plane) are gathered first
DEF REORDER_WINDOW = 512


cdef inline bint _early(Py_ssize_t k, const int64_t[::1] order, const int64_t[::1] moved,
                        const Py_ssize_t* kcut, int nt) noexcept nogil:
    """Gathered before any write: a far source, or a destination within the window of a seam between
    two threads' shares (its source may lie in the other share)."""
    cdef int64_t i = moved[k], d = order[moved[k]] - moved[k]
    cdef int t
    if d > REORDER_WINDOW or d < -REORDER_WINDOW:
        return True
    for t in range(1, nt):
        if i >= moved[kcut[t]] - REORDER_WINDOW and i < moved[kcut[t]] + REORDER_WINDOW:
            return True
    return False


cdef inline void _copy_rows(Py_ssize_t k, Py_ssize_t r, bint put, const int64_t[::1] order,
                            const int64_t[::1] moved, Py_ssize_t na, char** base, const Py_ssize_t* rows,
                            const Py_ssize_t* offs, char* tmp, Py_ssize_t nm) noexcept nogil:
    """Moved rows k .. k + r - 1 (consecutive destinations and, to gather, consecutive sources) between
    the arrays and their scratch slots: gather (put False) or write back (put True)."""
    cdef Py_ssize_t a, rb
    cdef char* sl
    cdef char* ar
    for a in range(na):
        rb = rows[a]
        sl = tmp + nm * offs[a] + k * rb
        ar = base[a] + (moved[k] if put else order[moved[k]]) * rb
        if r == 1:
            if put:
                _copy_row(ar, sl, rb)
            else:
                _copy_row(sl, ar, rb)
        elif put:
            memcpy(ar, sl, r * rb)
        else:
            memcpy(sl, ar, r * rb)


def reorder_rows_inplace(arrays, const int64_t[::1] order not None, const int64_t[::1] moved not None, int threads,
                         scratch=None):
    """In place, a[moved] = a[order[moved]] for every array -- the same result as reorder_rows when
    `moved` holds every i with order[i] != i (moved_rows): the other rows stay where they are, and a
    permutation maps the moved rows onto each other, so a row may be overwritten once the row that
    reads it has been gathered into the scratch (each thread's share in order, REORDER_WINDOW above).
    Why: between two rebuilds only the particles that changed cell or x rank move (0.3-30 % of them
    per rebuild in the benchmark scenes), so this touches that fraction of the arrays instead of
    streaming all of them into fresh ones -- at 1e6+ particles the full reorder, and the page faults
    of its new arrays, were a third of the neighbour module.
    Arrays: writeable, C-contiguous, first axis N, rows of 1..64 bytes.
    scratch: None, or a writeable C-contiguous array of >= len(moved) x (bytes of one row of every
    array) bytes for the gathered rows, kept by the caller: a fresh block of that size (~90 MB at
    2e6 particles in 3D) costs its first-touch page faults at every rebuild."""
    cdef Py_ssize_t n = order.shape[0], na = _array_count("reorder_rows_inplace", arrays), nm = moved.shape[0]
    cdef Py_ssize_t k, a, rb, R = 0
    check_threads("reorder_rows_inplace", threads)
    if nm > n:
        raise ValueError(f"reorder_rows_inplace: moved must have <= {n} rows (distinct rows of order), got {nm}")
    if nm == 0 or na == 0:
        return
    cdef cnp.ndarray arr
    for a in range(na):
        arr = arrays[a]
        if (not arr.flags.c_contiguous or not arr.flags.writeable or arr.shape[0] != n
                or arr.nbytes // max(n, 1) > 64):
            raise ValueError(f"reorder: array {a} must be writeable and C-contiguous with {n} rows of <= 64 bytes")
    # contiguous arrays share memory exactly when their byte ranges overlap (np.may_share_memory's
    # bounds test, without a Python call per pair: a rebuild's fixed cost)
    cdef char* pa
    cdef char* pk
    cdef cnp.ndarray ak
    for a in range(na):
        arr = arrays[a]
        pa = <char*> cnp.PyArray_DATA(arr)
        for k in range(a):
            ak = arrays[k]
            pk = <char*> cnp.PyArray_DATA(ak)
            if pa < pk + cnp.PyArray_NBYTES(ak) and pk < pa + cnp.PyArray_NBYTES(arr):
                raise ValueError(f"reorder: arrays {k} and {a} share memory (each would be moved twice)")
    cdef int64_t lo_m = n, hi_m = -1
    with nogil:
        for k in range(nm):
            if moved[k] < lo_m:
                lo_m = moved[k]
            if moved[k] > hi_m:
                hi_m = moved[k]
    if lo_m < 0 or hi_m >= n:
        raise ValueError(f"reorder: moved rows must lie in [0, {n})")
    cdef char** base = <char**> malloc(na * sizeof(char*))
    cdef Py_ssize_t* rows = <Py_ssize_t*> malloc(na * sizeof(Py_ssize_t))
    cdef Py_ssize_t* offs = <Py_ssize_t*> malloc(na * sizeof(Py_ssize_t))
    cdef char* tmp = NULL
    cdef bint own_tmp = True
    cdef int nt, t
    cdef Py_ssize_t kw, r
    cdef int64_t lim
    cdef Py_ssize_t kcut[65]
    cdef cnp.ndarray sc
    try:
        if base == NULL or rows == NULL or offs == NULL:
            raise MemoryError("reorder: cannot allocate the array table")
        for a in range(na):
            arr = arrays[a]
            base[a] = <char*> cnp.PyArray_DATA(arr)
            rows[a] = arr.nbytes // n
            offs[a] = R
            R += rows[a]
        if scratch is not None:
            sc = np.asarray(scratch)
            if not sc.flags.c_contiguous or not sc.flags.writeable or sc.nbytes < nm * R:
                raise ValueError(f"reorder: scratch must be a writeable C-contiguous array of >= {nm * R} bytes")
            tmp = <char*> cnp.PyArray_DATA(sc)
            own_tmp = False
        else:
            tmp = <char*> malloc(nm * R)
            if tmp == NULL:
                raise MemoryError(f"reorder: cannot allocate {nm * R} bytes of scratch")
        # the scratch as one block per array (array a's moved rows at tmp + nm * offs[a]): aligned rows.
        # Gathering every source before writing any back made the scratch a second copy of the moved
        # rows in memory; instead each thread walks its share of the moved rows in order and writes a
        # row back once no later row of its share can still read it (a near source lies within
        # REORDER_WINDOW rows of its destination), so the live part of the scratch stays in cache.
        # Rows whose source is farther (a particle that changed cell row or plane) or near the shares'
        # seams are gathered first, by all threads, before anyone writes.
        nt = max(1, min(threads, <int> (n // (8 * REORDER_WINDOW))))
        if nt > 64:
            nt = 64
        for t in range(nt + 1):
            kcut[t] = nm * t // nt
        with nogil:
            for k in prange(nm, schedule="static", num_threads=threads):   # far and seam rows first
                if _early(k, order, moved, kcut, nt):
                    _copy_rows(k, 1, 0, order, moved, na, base, rows, offs, tmp, nm)
            for t in prange(nt, schedule="static", num_threads=nt):        # then each share in order
                kw = kcut[t]
                k = kcut[t]
                while k < kcut[t + 1]:
                    # a run of rows whose destinations and sources are both consecutive (the shifted
                    # runs of a rebuild) is gathered with one copy per array
                    if _early(k, order, moved, kcut, nt):
                        r = 1
                    else:
                        r = 1
                        while (k + r < kcut[t + 1] and moved[k + r] == moved[k] + r
                               and order[moved[k + r]] == order[moved[k]] + r
                               and not _early(k + r, order, moved, kcut, nt)):
                            r = r + 1
                        _copy_rows(k, r, 0, order, moved, na, base, rows, offs, tmp, nm)
                    k = k + r
                    lim = moved[k - 1] - REORDER_WINDOW
                    while kw < k and moved[kw] <= lim:
                        r = 1
                        while kw + r < k and moved[kw + r] == moved[kw] + r and moved[kw + r] <= lim:
                            r = r + 1
                        _copy_rows(kw, r, 1, order, moved, na, base, rows, offs, tmp, nm)
                        kw = kw + r
                while kw < kcut[t + 1]:
                    r = 1
                    while kw + r < kcut[t + 1] and moved[kw + r] == moved[kw] + r:
                        r = r + 1
                    _copy_rows(kw, r, 1, order, moved, na, base, rows, offs, tmp, nm)
                    kw = kw + r
    finally:
        free(base); free(rows); free(offs)
        if own_tmp:
            free(tmp)
