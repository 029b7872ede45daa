# Argument checks of the kernel modules' Python-facing functions (after scipy's cKDTree, which validates
# and coerces every input before it reaches C).  Each check raises a ValueError -- a TypeError for the
# wrong kind of object -- naming the function and the argument, with what was expected and what came,
# and each runs before the function's `with nogil` (nothing is raised inside a prange).
#
# All are O(1) except check_starts and check_cell_table, which read every entry of their arrays: those
# two serve only the functions off the per-step path (count_pairs, candidate_bound, fluid_per_cell,
# wall_contacts).  The per-step kernels check shapes and the ends of their offset arrays, never the
# index contents: those must come from sphcore's own builders (cells.counting_sort, cells.cell_neighbours,
# pairs.build_half_list, pairs.build_reftable), as each module's docstring says.
#
# Arrays are declared `not None` in the kernels' signatures.  A fused (float32 / float64) kernel is a plain
# def that refuses None for its first array and calls the typed `_name`: that array picks the
# specialization, and Cython's dispatcher would report None there as only 'No matching signature found'.

from libc.stdint cimport int64_t, int32_t

from ._openmp cimport omp_get_max_threads

cdef enum:
    # the largest thread count accepted (or OpenMP's own maximum, OMP_NUM_THREADS, when that is larger: every
    # count effective_threads() gives passes); a negative or huge num_threads made libgomp allocate terabytes
    # or crash
    SPHCORE_MAX_THREADS = 1024
    # entries per row of the neighbour-cell tables (cells.cell_neighbours: 27 in 3D, padded in 2D)
    SPHCORE_NBR_WIDTH = 27


cdef inline int check_threads(str fn, int threads) except -1:
    cdef int limit
    if threads < 1 or threads > SPHCORE_MAX_THREADS:
        limit = max(<int> SPHCORE_MAX_THREADS, omp_get_max_threads())
        if threads < 1 or threads > limit:
            raise ValueError(f"{fn}: threads must be in 1..{limit}, got {threads}")
    return 0


cdef inline int check_rows(str fn, str name, Py_ssize_t got, Py_ssize_t n) except -1:
    """An array of exactly n rows (one per particle, or per cell)."""
    if got != n:
        raise ValueError(f"{fn}: {name} must have {n} rows, got {got}")
    return 0


cdef inline int check_shape2(str fn, str name, Py_ssize_t rows, Py_ssize_t cols, Py_ssize_t n,
                             Py_ssize_t ncols) except -1:
    """A 2-D array of shape exactly (n, ncols): positions, velocities, rates (N, 3), cell tables (M, 27)."""
    if rows != n or cols != ncols:
        raise ValueError(f"{fn}: {name} must have shape ({n}, {ncols}), got ({rows}, {cols})")
    return 0


cdef inline int check_len3(str fn, str name, Py_ssize_t got) except -1:
    """A per-axis vector (box, periodic, inv_cs, ncell, domain bounds): 3 values in every dimension."""
    if got != 3:
        raise ValueError(f"{fn}: {name} must have 3 values (one per axis), got {got}")
    return 0


cdef inline int check_axes(str fn, str name, obj) except -1:
    """check_len3 for an untyped argument (box, periodic of the interaction and pair-list kernels)."""
    cdef Py_ssize_t k
    if obj is None:
        raise TypeError(f"{fn}: {name} must be a sequence of 3 values (one per axis), got None")
    try:
        k = len(obj)
    except TypeError:
        raise TypeError(f"{fn}: {name} must be a sequence of 3 values (one per axis), "
                        f"got {type(obj).__name__}") from None
    return check_len3(fn, name, k)


cdef inline int none_arg(str fn, str name) except -1:
    """The TypeError for None in a fused function's first array, which picks the specialization (Cython's
    dispatcher would say only 'No matching signature found')."""
    raise TypeError(f"{fn}: argument '{name}' must be an array, not None")


cdef inline int check_offsets(str fn, str name, const int64_t[::1] off, Py_ssize_t n, Py_ssize_t cap,
                              str capname, bint exact) except -1:
    """CSR offsets of n rows into an array of cap entries: (n + 1,), off[0] == 0, off[n] <= cap (== cap when
    `exact`).  O(1): the entries between are not read (they come from sphcore's builders)."""
    if off.shape[0] != n + 1:
        raise ValueError(f"{fn}: {name} must have {n + 1} entries (offsets of {n} rows), got {off.shape[0]}")
    if off[0] != 0:
        raise ValueError(f"{fn}: {name}[0] must be 0, got {off[0]}")
    if exact and off[n] != cap:
        raise ValueError(f"{fn}: {name}[-1] must equal {capname} = {cap}, got {off[n]}")
    if off[n] < 0 or off[n] > cap:
        raise ValueError(f"{fn}: {name}[-1] must be in 0..{capname} = {cap}, got {off[n]}")
    return 0


cdef inline int check_cells(str fn, Py_ssize_t m, const int64_t[::1] ustart, const int32_t[:, ::1] nbr,
                            Py_ssize_t n) except -1:
    """The cell list's shapes for m cells and n particles: ustart (m + 1,) from 0 to n, nbr (m, 27).  O(1)."""
    check_offsets(fn, "ustart", ustart, m, n, "the particle count", True)
    return check_shape2(fn, "nbr", nbr.shape[0], nbr.shape[1], m, SPHCORE_NBR_WIDTH)


cdef inline int check_starts(str fn, str name, const int64_t[::1] st) except -1:
    """O(len): offsets non-decreasing (with check_offsets: every row's range inside [0, st[-1]])."""
    cdef Py_ssize_t s
    for s in range(st.shape[0] - 1):
        if st[s + 1] < st[s]:
            raise ValueError(f"{fn}: {name} must be non-decreasing, got {name}[{s}] = {st[s]} > "
                             f"{name}[{s + 1}] = {st[s + 1]}")
    return 0


cdef inline int check_cell_table(str fn, const int32_t[:, ::1] nbr, const int32_t[::1] nnb) except -1:
    """O(27 M): 0 <= nnb[s] <= 27 and every listed neighbour slot nbr[s, q], q < nnb[s], in [0, M)."""
    cdef Py_ssize_t m = nnb.shape[0], s, q
    for s in range(m):
        if nnb[s] < 0 or nnb[s] > nbr.shape[1]:
            raise ValueError(f"{fn}: nnb[{s}] must be in 0..{nbr.shape[1]}, got {nnb[s]}")
        for q in range(nnb[s]):
            if nbr[s, q] < 0 or nbr[s, q] >= m:
                raise ValueError(f"{fn}: nbr[{s}, {q}] must be a cell slot in [0, {m}), got {nbr[s, q]}")
    return 0
