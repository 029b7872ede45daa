"""OpenMP facts and the one thread-count function every kernel call goes through.

Kernels never touch global OpenMP state (no omp_set_num_threads): the thread count is
resolved here once per call and handed to each ``prange`` as ``num_threads``.
"""
import math
import numbers
import os

cpdef int effective_threads(object n_threads=None):
    """Number of threads a kernel call will use.

    ``None`` means every core OpenMP offers (``OMP_NUM_THREADS`` is honoured because
    omp_get_max_threads reads it); a whole number >= 1 is capped at that, as scikit-learn's
    OpenMP helpers do (so OMP_NUM_THREADS=1 makes every run serial); without OpenMP it is 1.
    """
    cdef int avail
    if n_threads is not None:
        integral = isinstance(n_threads, numbers.Integral) or (
            isinstance(n_threads, (float, numbers.Real)) and math.isfinite(n_threads) and float(n_threads).is_integer())
        if isinstance(n_threads, bool) or not integral or n_threads < 1:
            raise ValueError(f"threads must be a whole number >= 1 or None, got {n_threads!r}")
        n = int(n_threads)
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
