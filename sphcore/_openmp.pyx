"""OpenMP facts and the one thread-count function every kernel call goes through.

Kernels never touch global OpenMP state (no omp_set_num_threads): the thread count is
resolved here once per call and handed to each ``prange`` as ``num_threads``.
"""
import os

cpdef int effective_threads(object n_threads=None):
    """Number of threads a kernel call will use.

    ``None`` means every core OpenMP offers (``OMP_NUM_THREADS`` is honoured because
    omp_get_max_threads reads it); a positive int is capped at that; without OpenMP it is 1.
    """
    cdef int avail
    if n_threads is not None:
        n = int(n_threads)
        if n < 1:
            raise ValueError(f"threads must be >= 1 (got {n_threads})")
    if not SPHCORE_OPENMP_ENABLED:
        return 1
    avail = omp_get_max_threads()
    if n_threads is None:
        return max(1, avail)
    return min(n, max(1, avail))


def openmp_info():
    """Dict with whether OpenMP is compiled in and how many threads a run uses by default."""
    return {
        "openmp": bool(SPHCORE_OPENMP_ENABLED),
        "max_threads": int(effective_threads(None)),
        # (the processors OpenMP sees; os.cpu_count() in a build without OpenMP, whose stub says 1)
        "num_procs": int(omp_get_num_procs()) if SPHCORE_OPENMP_ENABLED else int(os.cpu_count() or 1),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
    }
