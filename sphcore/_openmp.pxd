# OpenMP shim shared by every kernel module (after scikit-learn's _openmp_helpers.pxd).
# Builds without OpenMP still compile: the functions below then report one thread, and
# Cython's prange runs serially.  Atomic adds are spelled in C so `#pragma omp atomic`
# reaches the compiler; without OpenMP they are plain adds (one thread, no race).

cdef extern from *:
    """
    #ifdef _OPENMP
      #include <omp.h>
      #define SPHCORE_OPENMP_ENABLED 1
      #define SPHCORE_PRAGMA_(x) _Pragma(#x)
      #define SPHCORE_ATOMIC SPHCORE_PRAGMA_(omp atomic)
    #else
      #define SPHCORE_OPENMP_ENABLED 0
      #define SPHCORE_ATOMIC
      static inline int omp_get_thread_num(void) { return 0; }
      static inline int omp_get_max_threads(void) { return 1; }
      static inline int omp_get_num_procs(void) { return 1; }
    #endif
    static inline void sphcore_atomic_add_d(double *p, double v) { SPHCORE_ATOMIC *p += v; }
    static inline void sphcore_atomic_add_f(float *p, float v) { SPHCORE_ATOMIC *p += v; }
    """
    bint SPHCORE_OPENMP_ENABLED
    int omp_get_thread_num() noexcept nogil
    int omp_get_max_threads() noexcept nogil
    int omp_get_num_procs() noexcept nogil
    void sphcore_atomic_add_d(double *p, double v) noexcept nogil
    void sphcore_atomic_add_f(float *p, float v) noexcept nogil


cpdef int effective_threads(object n_threads=*)
