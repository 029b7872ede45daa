# cython: freethreading_compatible = True
"""Module 1b -- the half pair list and its reference table.

Why it is built this way
------------------------
The paper's interaction module computes every pair once and needs, for each particle, the pairs
it takes part in.  With particles sorted by cell, the pairs (i, j), i < j, |r_ij| < cutoff are
stored as CSR *by i*: ``off[i] .. off[i+1]`` index ``pj``.  A particle's pairs as the second
member are the transpose: the *reference table* ``roff``/``rev`` lists, for each j, the pair
indices k with ``pj[k] == j``, in ascending k (and ``own[k]`` is each pair's first member, which the
interaction's phase 2 needs to rebuild the pair's force from its two-scalar record).  Summing a particle's row (+F) and its table entries
(-F) touches only that particle's accumulator, so threads never write the same address -- no
atomics, no locks, and a summation order fixed by the list, not by the thread schedule.

The list is built lock-free with one distance test per candidate: chunks of cells (several per
thread, taken dynamically) write their rows into private growing buffers; a prefix sum over the
row lengths then places every chunk, and the chunks are copied into the final array in parallel.
(Counting first and filling second doubles the distance tests; measured 2x slower.)  The chunks'
first buffers are shares of memory the caller keeps and that is dead during the build (reftable's
pair buffer): fresh ones cost their first-touch page faults at every build, ~45k per build at 2e6
particles in 3D.  The rows
themselves come from the cell walk in _stencil.h, shared with the stencil interaction: particles
are x-sorted inside cells, so each half-stencil row of cells is one x-sorted range of which only
the window |x_j - x_i| < cutoff is tested, with a branch-free (AVX-512: compress) filter chosen at
run time.  Wall-wall pairs are never listed (dynamic boundary particles interact with fluid only),
and wall particles skip wall-only cells.

Pair indices into ``pj``/``rev`` are int32: more than 2^31 - 1 pairs is refused with an error
before anything is allocated (offsets are int64).

Input checks (_checks.pxd, after scipy's cKDTree): before its parallel loop every function checks
its thread count (1..1024, or OpenMP's maximum if larger), that no array is None, the shapes -- x
(N, 3), kind (N,), the cell list of M cells as ukeys (M,), ustart (M + 1,) from 0 to N, nbr and
nshift (M, 27), nnb (M,); off (n + 1,) from 0 to len(pj); box and periodic of 3 values -- and
raises a ValueError or TypeError that names the function and the argument.  These are a few
comparisons a call.  build_half_list and build_reftable run at every rebuild, so they do not
re-check the contents of their index arrays (the interior of ustart and off, the slots in nbr and
the counts in nnb, the partners in pj): those must come from sphcore's builders
(cells.counting_sort, cells.cell_neighbours, build_half_list).  count_pairs, candidate_bound and
fluid_per_cell, off the per-step path (the guard before a list that may not fit, the benchmark),
check the cell list in full: slots, counts and starts.
"""
import numpy as np
cimport numpy as cnp
from cython.parallel cimport prange
from cython cimport floating
from libc.stdint cimport int64_t, int32_t, int8_t
from libc.stdlib cimport malloc, free
from libc.string cimport memcpy, memset

from .kernel cimport Geometry, make_geometry, lower_bound
from ._checks cimport (check_threads, check_rows, check_shape2, check_axes, check_offsets, check_cells,
                       check_starts, check_cell_table, none_arg, SPHCORE_NBR_WIDTH)

cdef extern from "_stencil.h" nogil:
    int sphcore_stencil_isa() noexcept
    int sphcore_halflist_cell_d(int isa, int64_t s, const double* xs, const double* ys, const double* zs,
                                const int8_t* kind, int walls, const int64_t* ukeys, int64_t ncx,
                                const int64_t* ustart, const int32_t* nbr, const int32_t* nnb, const int8_t* nshift,
                                const int32_t* nfl, const double* L, double window, double cut2, int32_t** buf,
                                int64_t* cap, int* owned, int64_t* used, int64_t* rowlen) noexcept
    int sphcore_halflist_cell_f(int isa, int64_t s, const float* xs, const float* ys, const float* zs,
                                const int8_t* kind, int walls, const int64_t* ukeys, int64_t ncx,
                                const int64_t* ustart, const int32_t* nbr, const int32_t* nnb, const int8_t* nshift,
                                const int32_t* nfl, const double* L, double window, double cut2, int32_t** buf,
                                int64_t* cap, int* owned, int64_t* used, int64_t* rowlen) noexcept

#: instruction-set variants of the cell walk (list build, stencil interaction), in sphcore_stencil_isa()'s numbering
ISAS = ("generic", "avx2", "avx512")


def isa_index(isa, what="cell walk"):
    """None -> the best instruction set this CPU supports; one of ISAS -> that one, capped at the best."""
    cdef int best = sphcore_stencil_isa()
    if isa is None:
        return best
    if isa not in ISAS:
        raise ValueError(f"{what}: isa must be None or one of {ISAS}, got {isa!r}")
    return min(best, ISAS.index(isa))

cnp.import_array()

MAX_PAIRS = 2**31 - 1


cdef inline int64_t _row_count(const floating* x, const int8_t* kind, const int64_t* ustart, const int32_t* nbr,
                               const int8_t* nsh, int nnb_s, Py_ssize_t s, Py_ssize_t i,
                               const Geometry* geo, const int32_t* nfl) noexcept nogil:
    """Number of partners j > i of particle i within the cutoff (no storage)."""
    cdef int64_t cnt = 0
    cdef Py_ssize_t q, j, j0, c
    cdef floating dx, dy, dz, r2
    cdef floating cut2 = <floating> geo.cut2
    cdef int wall_i = kind[i] != 0
    cdef floating xi0 = x[3 * i], yi0 = x[3 * i + 1], zi0 = x[3 * i + 2], xi, yi, zi
    cdef floating Lx = <floating> geo.pbox[0], Ly = <floating> geo.pbox[1], Lz = <floating> geo.pbox[2]
    cdef int code
    for q in range(nnb_s):
        c = nbr[q]
        if c < s or (wall_i and nfl[c] == 0):   # a wall particle has no partner in a wall-only cell
            continue
        j0 = ustart[c]
        if c == s:
            j0 = i + 1
        # the neighbour cell's periodic image: shift i instead of a minimum image per candidate
        code = nsh[q]
        xi = xi0 + (code % 3 - 1) * Lx
        yi = yi0 + ((code // 3) % 3 - 1) * Ly
        zi = zi0 + (code // 9 - 1) * Lz
        for j in range(j0, ustart[c + 1]):
            dx = xi - x[3 * j]
            dy = yi - x[3 * j + 1]
            dz = zi - x[3 * j + 2]
            r2 = dx * dx + dy * dy + dz * dz
            cnt = cnt + ((r2 < cut2) & (1 - (wall_i & (kind[j] != 0))))
    return cnt


def fluid_per_cell(const int8_t[::1] kind not None, const int64_t[::1] ustart not None, int threads):
    """IN kind (N,), ustart (M + 1,) from 0 to N (checked in full).  OUT (M,) int32: the fluid particles of
    every cell."""
    cdef Py_ssize_t m = ustart.shape[0] - 1, s, p
    check_threads("fluid_per_cell", threads)
    if m < 0:
        raise ValueError("fluid_per_cell: ustart must have >= 1 entries (M + 1 for M cells), got 0")
    check_offsets("fluid_per_cell", "ustart", ustart, m, kind.shape[0], "len(kind)", True)
    check_starts("fluid_per_cell", "ustart", ustart)
    cdef int32_t[::1] out = np.zeros(max(m, 1), dtype=np.int32)
    cdef int32_t f
    with nogil:
        for s in prange(m, schedule="static", num_threads=threads):
            f = 0
            for p in range(ustart[s], ustart[s + 1]):
                f = f + (kind[p] == 0)
            out[s] = f
    return np.asarray(out)


def count_pairs(x, kind, ustart, nbr, nnb, nshift, box, periodic, cutoff, threads):
    """Number of half-list pairs, without storing any (the guard before a list that may not fit).
    IN as build_half_list (x need not be x-sorted inside cells); the cell list is checked in full."""
    if x is None:
        none_arg("count_pairs", "x")
    return _count_pairs(x, kind, ustart, nbr, nnb, nshift, box, periodic, cutoff, threads)


def _count_pairs(const floating[:, ::1] x not None, const int8_t[::1] kind not None,
                 const int64_t[::1] ustart not None, const int32_t[:, ::1] nbr not None,
                 const int32_t[::1] nnb not None, const int8_t[:, ::1] nshift not None, box, periodic,
                 double cutoff, int threads):
    """count_pairs()' fused kernel (count_pairs() turns None for x, which picks the specialization, into a
    named error)."""
    cdef Py_ssize_t n = x.shape[0], m = nnb.shape[0], s, i
    check_threads("count_pairs", threads)
    check_shape2("count_pairs", "x", n, x.shape[1], n, 3)
    check_rows("count_pairs", "kind", kind.shape[0], n)
    check_cells("count_pairs", m, ustart, nbr, n)
    check_shape2("count_pairs", "nshift", nshift.shape[0], nshift.shape[1], m, SPHCORE_NBR_WIDTH)
    check_starts("count_pairs", "ustart", ustart)
    check_cell_table("count_pairs", nbr, nnb)
    check_axes("count_pairs", "box", box)
    check_axes("count_pairs", "periodic", periodic)
    cdef Geometry geo = make_geometry(box, periodic, cutoff)
    cdef int64_t total = 0
    if n == 0:
        return 0
    cdef const floating* xp = &x[0, 0]
    cdef const int8_t* kp = &kind[0]
    cdef const int64_t* up = &ustart[0]
    cdef const int32_t* nb = &nbr[0, 0]
    cdef const int32_t* nn = &nnb[0]
    cdef const int8_t* ns = &nshift[0, 0]
    cdef int32_t[::1] nfl = fluid_per_cell(kind, ustart, threads)
    cdef const int32_t* flp = &nfl[0]
    with nogil:
        for s in prange(m, schedule="dynamic", chunksize=4, num_threads=threads):
            for i in range(up[s], up[s + 1]):
                total += _row_count(xp, kp, up, nb + 27 * s, ns + 27 * s, nn[s], s, i, &geo, flp)
    return int(total)


def candidate_bound(const int64_t[::1] ustart not None, const int32_t[:, ::1] nbr not None,
                    const int32_t[::1] nnb not None):
    """Upper bound on the half-list candidates: sum over cells of count(s) x (particles in cells >= s).
    IN the cell list of M cells: ustart (M + 1,) from 0 (to the particle count), nbr (M, 27), nnb (M,);
    checked in full (a pass as long as the sum's own: this runs only before a list that may not fit)."""
    cdef Py_ssize_t m = nnb.shape[0], s, q
    cdef int64_t total = 0, b, c
    if ustart.shape[0] != m + 1:
        raise ValueError(f"candidate_bound: ustart must have {m + 1} entries (offsets of {m} cells), "
                         f"got {ustart.shape[0]}")
    check_cells("candidate_bound", m, ustart, nbr, ustart[m])
    check_starts("candidate_bound", "ustart", ustart)
    check_cell_table("candidate_bound", nbr, nnb)
    for s in range(m):
        b = 0
        for q in range(nnb[s]):
            c = nbr[s, q]
            if c >= s:
                b += ustart[c + 1] - ustart[c]
        total += (ustart[s + 1] - ustart[s]) * b
    return int(total)


def build_half_list(x, kind, ukeys, ncx, ustart, nbr, nnb, nshift, box, periodic, cutoff, threads, isa=None,
                    scratch=None, pool=None, staging=None):
    """IN x (N, 3) sorted by cell and by x inside every cell (cells.sort_cells_by_x); kind (N,);
       ukeys (M,) the occupied cells' x-fastest keys, ncx cells along x; ustart (M + 1,), nbr (M, 27),
       nnb (M,), nshift (M, 27) from cells; isa: None (best) or one of ISAS, capped at the CPU's.
    WORK scratch (>= 3 N) for the positions as three arrays, or None (allocated per call);
         pool: a dict the caller keeps between builds, holding the grow-only pj buffer ("pj"; pj is then
         a view of it, valid until the next build with the same pool), or None (a fresh pj per build);
         staging: None, or a writeable C-contiguous array of any dtype whose memory the chunks write
         their rows into first (its contents are overwritten; reftable passes its pair buffer fbuf,
         dead between one interaction and the next): each chunk gets a share proportional to its
         particles and moves to a malloc'd buffer only if it outgrows it.  Fresh malloc'd chunk
         buffers cost their first-touch page faults at every build (~45k per build at 2e6 particles
         in 3D, a tenth of the neighbour module).
    OUT off (N + 1,) int64, pj (n_pairs,) int32: the half list as CSR by i.

    The rows come from the same half-stencil walk as the stencil interaction (_stencil.h: x-windows
    on the x-sorted rows of cells, branch-free / AVX-512 compress filter).  One distance pass: the
    cells are cut into chunks (several per thread, taken dynamically); each chunk's rows go into its
    own growing buffer, then a prefix sum places every chunk and the buffers are copied into pj in
    parallel.
    Checked (O(1)): the shapes above and the ends of ustart; not the slots in nbr, the counts in nnb or the
    interior of ustart, which must be cells.counting_sort's and cells.cell_neighbours' (a pass over the
    cells at every rebuild)."""
    if x is None:
        none_arg("build_half_list", "x")
    return _build_half_list(x, kind, ukeys, ncx, ustart, nbr, nnb, nshift, box, periodic, cutoff, threads, isa,
                            scratch, pool, staging)


def _build_half_list(const floating[:, ::1] x not None, const int8_t[::1] kind not None,
                     const int64_t[::1] ukeys not None, int64_t ncx, const int64_t[::1] ustart not None,
                     const int32_t[:, ::1] nbr not None, const int32_t[::1] nnb not None,
                     const int8_t[:, ::1] nshift not None, box, periodic, double cutoff, int threads, isa=None,
                     floating[::1] scratch=None, dict pool=None, staging=None):
    """build_half_list()'s fused kernel (build_half_list() turns None for x, which picks the specialization,
    into a named error)."""
    cdef Py_ssize_t n = x.shape[0], m = nnb.shape[0], s, i, c, s0, s1
    check_threads("build_half_list", threads)
    check_shape2("build_half_list", "x", n, x.shape[1], n, 3)
    check_rows("build_half_list", "kind", kind.shape[0], n)
    check_rows("build_half_list", "ukeys", ukeys.shape[0], m)         # (m: the cells of nnb)
    check_cells("build_half_list", m, ustart, nbr, n)
    if ncx < 1:
        raise ValueError(f"build_half_list: ncx (the cells along x) must be >= 1, got {ncx}")
    check_shape2("build_half_list", "nshift", nshift.shape[0], nshift.shape[1], m, SPHCORE_NBR_WIDTH)
    check_axes("build_half_list", "box", box)
    check_axes("build_half_list", "periodic", periodic)
    cdef Geometry geo = make_geometry(box, periodic, cutoff)
    off_np = np.zeros(n + 1, dtype=np.int64)     # (the arrays kept as objects too: np.asarray of a
    cdef int64_t[::1] off = off_np               # memoryview costs microseconds that small runs feel)
    cdef int32_t[::1] pj
    if n == 0:
        return off_np, np.zeros(0, dtype=np.int32)
    cdef int isa_i = isa_index(isa, "pair list")
    cdef Py_ssize_t nchunk = max(1, min(m, 32 * threads))
    # per chunk: its row buffer, rows written, whether the buffer is malloc'd (else a share of staging);
    # numpy-owned tables, so only the malloc'd buffers need freeing on any path
    tab_np = np.zeros(3 * nchunk, dtype=np.int64)      # one numpy-owned block for the three tables
    cdef int32_t** bufs = <int32_t**> cnp.PyArray_DATA(tab_np)
    cdef int64_t* used = (<int64_t*> cnp.PyArray_DATA(tab_np)) + nchunk
    cdef int* owned = <int*> ((<int64_t*> cnp.PyArray_DATA(tab_np)) + 2 * nchunk)
    cdef int32_t* stp = NULL      # staging block (int32 units) and its size
    cdef int64_t stcap = 0, sb, se
    cdef cnp.ndarray st
    if staging is not None:
        st = np.asarray(staging)
        if not st.flags.c_contiguous or not st.flags.writeable:
            raise ValueError("pair list: staging must be a writeable C-contiguous array")
        stp = <int32_t*> cnp.PyArray_DATA(st)
        stcap = st.nbytes // 4
    cdef int flags[2]        # [failed, unsorted]: C array, shared by the threads (a scalar would be private)
    flags[0] = 0
    flags[1] = 0
    cdef int64_t cap, u
    cdef int32_t* buf
    cdef const int8_t* kp = &kind[0]
    cdef const int64_t* up = &ustart[0]
    cdef const int64_t* kyp = &ukeys[0]
    cdef const int32_t* nb = &nbr[0, 0]
    cdef const int32_t* nn = &nnb[0]
    cdef const int8_t* ns = &nshift[0, 0]
    cdef int64_t* offp = &off[0]
    cdef int32_t[::1] nfl = np.empty(max(m, 1), dtype=np.int32)   # the fluid particles of every cell
    cdef int32_t* flp = &nfl[0]
    cdef int32_t f
    cdef int64_t nfluid = 0
    cdef int walls
    cdef double L[3]
    cdef int a
    for a in range(3):
        L[a] = geo.pbox[a]
    # positions as three arrays for the filter, in the caller's scratch when given (a fresh block per
    # build costs its page faults every time)
    if scratch is None:
        scratch = np.empty(3 * n, dtype=np.asarray(x).dtype)
    elif scratch.shape[0] < 3 * n:
        raise ValueError(f"pair list: scratch must hold >= {3 * n} values, got {scratch.shape[0]}")
    cdef floating* x0 = &scratch[0]
    cdef floating* y0 = x0 + n
    cdef floating* z0 = x0 + 2 * n
    cdef const floating* xp = &x[0, 0]
    with nogil:
        # one pass over the cells (it was three parallel passes and an O(N) numpy temporary: fixed
        # costs that the smallest runs feel): the positions as three arrays, each cell's fluid count
        # (fluid_per_cell's), and the x order inside every cell that the windows need -- checked,
        # never trusted
        for s in prange(m, schedule="static", num_threads=threads):
            f = 0
            for i in range(up[s], up[s + 1]):
                x0[i] = xp[3 * i]
                y0[i] = xp[3 * i + 1]
                z0[i] = xp[3 * i + 2]
                f = f + (kp[i] == 0)
                if i > up[s] and x0[i] < x0[i - 1]:
                    flags[1] = 1
            flp[s] = f
            nfluid += f
    if flags[1]:
        raise ValueError("pair list: particles must be sorted by x inside every cell (cells.sort_cells_by_x)")
    walls = 1 if nfluid != n else 0
    # the exact candidate bound is a serial pass over the cells; a cheap bound first (every particle
    # against the most crowded cell's population in each of its neighbour cells)
    cdef int64_t maxpop = 0, maxnb = 0
    for s in range(m):
        if up[s + 1] - up[s] > maxpop:
            maxpop = up[s + 1] - up[s]
        if nn[s] > maxnb:
            maxnb = nn[s]
    if n * maxnb * maxpop > MAX_PAIRS and candidate_bound(ustart, nbr, nnb) > MAX_PAIRS:
        # the buffers could outgrow the int32 index space: count first, refuse before allocating
        n_req = count_pairs(x, kind, ustart, nbr, nnb, nshift, box, periodic, cutoff, threads)
        if n_req > MAX_PAIRS:
            raise MemoryError(f"pair list: {n_req} pairs exceed the int32 index limit of {MAX_PAIRS}; "
                              f"use fewer particles or a smaller h/dx")
    with nogil:
        for c in prange(nchunk, schedule="dynamic", chunksize=1, num_threads=threads):
            s0 = m * c // nchunk
            s1 = m * (c + 1) // nchunk
            # this chunk's share of the staging block, 64-byte aligned (no false sharing at the seams)
            sb = ((stcap * up[s0] // n + 15) // 16) * 16
            se = ((stcap * up[s1] // n) // 16) * 16
            if stp != NULL and se - sb >= 1024:
                buf = stp + sb
                cap = se - sb
                owned[c] = 0
            else:
                cap = 64 * (up[s1] - up[s0]) + 1024
                buf = <int32_t*> malloc(cap * sizeof(int32_t))
                owned[c] = 1
            u = 0
            for s in range(s0, s1):
                if buf == NULL:
                    break
                if floating is double:
                    if sphcore_halflist_cell_d(isa_i, s, x0, y0, z0, kp, walls, kyp, ncx, up, nb, nn, ns, flp, L,
                                               cutoff, geo.cut2, &buf, &cap, &owned[c], &u, offp + up[s] + 1) != 0:
                        flags[0] = 1
                        break
                else:
                    if sphcore_halflist_cell_f(isa_i, s, x0, y0, z0, kp, walls, kyp, ncx, up, nb, nn, ns, flp, L,
                                               cutoff, geo.cut2, &buf, &cap, &owned[c], &u, offp + up[s] + 1) != 0:
                        flags[0] = 1
                        break
            if buf == NULL:
                flags[0] = 1
            bufs[c] = buf
            used[c] = u
    with nogil:                  # the rows' prefix (np.cumsum's Python layers: a few us a build)
        for i in range(n):
            offp[i + 1] += offp[i]
    n_pairs = offp[n]
    if flags[0] or n_pairs > MAX_PAIRS:
        for c in range(nchunk):
            if owned[c]:
                free(bufs[c])
        if flags[0]:
            raise MemoryError("pair list: out of memory while building the half list")
        raise MemoryError(f"pair list: {n_pairs} pairs exceed the int32 index limit of {MAX_PAIRS}; "
                          f"use fewer particles or a smaller h/dx")
    pj_np = pool_buffer(pool, "pj", n_pairs)
    pj = pj_np
    cdef int32_t* pjp = &pj[0]
    with nogil:
        for c in prange(nchunk, schedule="static", num_threads=threads):
            s0 = m * c // nchunk
            if used[c] > 0:
                memcpy(pjp + off[up[s0]], bufs[c], used[c] * sizeof(int32_t))
            if owned[c]:
                free(bufs[c])
    return off_np, pj_np[:n_pairs]


cdef tuple _shape(Py_ssize_t rows, Py_ssize_t width):
    if width > 0:
        return (rows, width)
    return (rows,)


def pool_buffer(dict pool, str name, Py_ssize_t size, dtype=np.int32, Py_ssize_t width=0, Py_ssize_t slack=0):
    """A (>= max(size, 1),) array -- (.., width) when width > 0 -- of dtype: pool[name] when it is large
    enough and of that dtype and width, else a new one kept in pool (exact plus `slack` rows the first time, 10 %
    headroom once it grows; the pool's old one is freed first).  Rebuilding into the same pages spares the first-touch page
    faults of a fresh array, which at 1e6+ particles cost about as much as writing the list.  pool None:
    a fresh array every call.  Used for the pair list (pj, rev), reftable's pair buffers, the half-list
    staging block, and by Simulation for the reorder's scratch block and the predictor's cell keys."""
    if width < 0 or slack < 0:
        raise ValueError(f"pool_buffer: width and slack must be >= 0, got width {width}, slack {slack}")
    size = max(size, 1)
    if pool is None:
        return np.empty(_shape(size, width), dtype=dtype)
    buf = pool.get(name)
    if (buf is None or buf.shape[0] < size or buf.dtype != np.dtype(dtype)
            or buf.shape[1:] != _shape(size, width)[1:]):
        grow = 1.0 if buf is None else 1.1
        pool[name] = buf = None
        rows = max(int(size * grow), size) + slack
        buf = np.empty(_shape(rows, width), dtype=dtype)
        pool[name] = buf
    return buf


cdef extern from *:
    """
    static inline void sph_prefetch_w(const void *p) { __builtin_prefetch(p, 1, 3); }
    """
    void sph_prefetch_w(const void* p) noexcept nogil

# how many pairs ahead the table's scatter prefetches its write position (the positions are scattered
# stores whose lines miss the caches at large N; 128-512 measured alike, 2e6 particles in 3D: 89 ->
# 65 ns per particle against none)
DEF SCATTER_AHEAD = 128


def build_reftable(const int64_t[::1] off not None, const int32_t[::1] pj not None, int threads, dict pool=None):
    """IN off (n + 1,), pj (n_pairs,): the half list (row i holds the pairs (i, pj[k]), k in off[i]..off[i+1]).
    OUT roff (n + 1,) int64, rev (n_pairs,) int32: for each j the pairs k with pj[k] == j, ascending in
    k; own (n_pairs,) int32: the owner i of each pair k (off[i] <= k < off[i + 1]), written in order --
    interaction.reftable's phase 2 rebuilds the pair's force from the owner's position.  (Entries
    (k, owner) in the table instead double the bytes the scatter writes: measured 40 % slower.)
    A stable parallel counting sort of k by pj[k] over contiguous row ranges of about equal pair counts
    (per-thread counts turned into each thread's absolute write positions, so the scatter loads one
    cursor per pair; the write position SCATTER_AHEAD pairs ahead is prefetched).
    pool: as for build_half_list (the grow-only "rev" and "own" buffers).
    Checked (O(1)): off's ends; not its interior nor that pj's partners lie in [0, n) (a pass over the
    pairs at every rebuild): off and pj must be build_half_list's."""
    cdef Py_ssize_t n = off.shape[0] - 1, np_ = pj.shape[0], k, t, j, i
    check_threads("build_reftable", threads)
    if n < 0 or off[n] != np_:
        raise ValueError(f"reference table: off[-1] must equal the {np_} pairs of pj")
    if off[0] != 0:
        raise ValueError(f"build_reftable: off[0] must be 0, got {off[0]}")
    if np_ > MAX_PAIRS:
        raise ValueError(f"reference table: {np_} pairs, more than the int32 indices hold ({MAX_PAIRS})")
    cdef int nt = max(1, min(threads, <int> (np_ // 65536) + 1))
    # per-thread counts, then write cursors: pooled (a fresh (nt, n) block faulted in its pages at every
    # build, 16 MB at 2e6 particles and 2 threads), each thread zeroing its own row; int32, as the
    # pair indices (half the cursor bytes the scatter keeps in cache: the whole build 41 -> 19 ns per
    # particle against int64 cursors, 3D dam break of 148,728 particles, 2 threads)
    cdef int32_t[::1] pos = pool_buffer(pool, "rtpos", nt * max(n, 1), np.int32)
    roff_np = np.empty(n + 1, dtype=np.int64)
    rev_np = pool_buffer(pool, "rev", np_)
    own_np = pool_buffer(pool, "own", np_)
    cdef int64_t[::1] roff = roff_np
    cdef int32_t[::1] rev = rev_np
    cdef int32_t[::1] own = own_np
    # thread t's rows: [rows[t], rows[t + 1]), cut at the first row i with off[i] >= t np_ / nt (a binary
    # search, as np.searchsorted's left side)
    cdef int64_t rows[65]
    if nt > 64:
        nt = 64
    rows[0] = 0
    rows[nt] = n
    for t in range(1, nt):
        rows[t] = lower_bound(&off[0], n, t * np_ // nt)
    # the prefix over (j, t) runs in nb blocks of j: block totals, a scan over the blocks, then each block's
    # cursors from its start (it was one serial pass over nt x n: ~2 ns per particle at 2e6)
    cdef int nb = max(1, min(threads, <int> (n // 4096) + 1))
    cdef int64_t bstart[65]
    if nb > 64:
        nb = 64
    cdef int b
    cdef int64_t acc, c, kend
    cdef int32_t* pt
    cdef int32_t* pp = &pos[0]
    cdef int64_t* rop = &roff[0]
    cdef const int32_t* pjp = &pj[0] if np_ > 0 else NULL
    cdef const int64_t* offp = &off[0]
    cdef int32_t* rp = &rev[0]
    cdef int32_t* op = &own[0]
    with nogil:
        for t in prange(nt, schedule="static", num_threads=nt):
            pt = pp + t * n
            memset(pt, 0, n * sizeof(int32_t))
            for k in range(offp[rows[t]], offp[rows[t + 1]]):
                pt[pjp[k]] += 1
        for b in prange(nb, schedule="static", num_threads=nb):
            acc = 0
            for j in range(n * b // nb, n * (b + 1) // nb):
                for t in range(nt):
                    acc = acc + pp[t * n + j]
            bstart[b] = acc
        acc = 0
        for b in range(nb):
            c = bstart[b]
            bstart[b] = acc
            acc = acc + c
        for b in prange(nb, schedule="static", num_threads=nb):
            acc = bstart[b]
            for j in range(n * b // nb, n * (b + 1) // nb):
                rop[j] = acc
                for t in range(nt):
                    c = pp[t * n + j]
                    pp[t * n + j] = <int32_t> acc
                    acc = acc + c
        rop[n] = np_
        for t in prange(nt, schedule="static", num_threads=nt):
            pt = pp + t * n
            kend = offp[rows[t + 1]]
            for i in range(rows[t], rows[t + 1]):
                for k in range(offp[i], offp[i + 1]):
                    if k + SCATTER_AHEAD < kend:
                        sph_prefetch_w(rp + pt[pjp[k + SCATTER_AHEAD]])
                    j = pjp[k]
                    rp[pt[j]] = <int32_t> k
                    op[k] = <int32_t> i
                    pt[j] += 1
    return roff_np, rev_np[:np_], own_np[:np_]
