/* The half-stencil cell walk: the `stencil` interaction (each pair once, no pair list) and the
 * half pair list build of module 1b (sphcore_halflist_cell_*) share it.
 *
 * Why it exists, and why it is C: the paper's strategies all go through a stored pair list, and on
 * this kind of machine building that list costs more than the force evaluation itself (the list
 * build writes and the evaluation re-reads ~4 B of index, plus 16-32 B of pair buffers, per pair).
 * The fastest CPU codes (the yardstick's C2 variant, DualSPHysics' cell-based interaction) skip the
 * list: each particle i walks the cells of its half stencil (its own cell with j > i, and the
 * neighbour cells whose slot comes after its own), filters the candidates into a short neighbour
 * buffer and computes every pair once, adding the partner's half (Newton's third law) into a
 * thread-private accumulator.  Two things make the walk cheap:
 *   - inside each cell the particles are sorted by x, so for every neighbour cell i only looks at
 *     the window |x_j - x_i| < W; the window's two ends move monotonically as i runs up its cell;
 *   - in the interaction on AVX2 and AVX-512 there is no filter at all (_stencil_dense.h): the pairs
 *     are computed straight on each window with contiguous masked loads and stores, the pair mask
 *     standing in for the filter, because gathers and scatters cost per lane and leave float32
 *     barely faster than float64 (on an AMD Zen 3, AVX2: 1.02x with the filtered loop below, 1.64x
 *     dense; the dense loop also cut float64 by a third there);
 *   - the baseline build and the half-list build filter branch-free (store every candidate, advance
 *     the cursor only for a pair); the baseline pair loop over the compacted buffer is `omp simd`,
 *     padded to whole vectors with j = i (a zero pair); gathers for j's values, scatters into the
 *     private accumulator -- the j of one row are distinct, so the scatters never collide.
 *
 * Threads own static blocks of cells balanced by an estimate of their candidate work, so each
 * thread's private accumulator only spans the particles its block can reach -- up to three intervals
 * (the cells reached directly, across a y face, across a z face), since across the periodic face of
 * the slowest axis the first rows reach the last ones; a final pass sums the (at most a few)
 * accumulators covering each particle.  Results therefore depend on the thread
 * count in the last bits (like `private`), not on the schedule.
 *
 * Neighbour-list reuse: with a skin the cell list is kept while no particle has moved more than
 * skin/2; W is then the list cutoff 2h + skin, which keeps the window exact although the x order
 * inside a cell is no longer perfectly sorted (each position is off by < skin/2), while the filter
 * still uses the kernel support 2h.  The caller rebuilds when a particle wraps across a periodic
 * face (its x jumps by L, which no window survives).
 *
 * Instruction sets: portable by default.  The kernel is compiled three times from
 * _stencil_impl.h -- baseline x86-64 (or whatever the build targets), AVX2+FMA and AVX-512, the
 * last two with the dense window loop -- and sphcore_stencil_isa() picks the best one the CPU (and OS) supports at run
 * time, so the same wheel runs everywhere.  Off x86-64 only the baseline exists.                */
#ifndef SPHCORE_STENCIL_H
#define SPHCORE_STENCIL_H
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(_OPENMP)
#include <omp.h>
#endif

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(SPHCORE_NO_DISPATCH)
#define SPH_X86_DISPATCH 1
#include <immintrin.h>
#else
#define SPH_X86_DISPATCH 0
#endif

typedef struct {
  double inv2h, gradc, eta2, xi4; /* the pair kernel's constants (see interaction.pyx) */
  double delta2hc0;               /* 2 delta h c0 (delta-SPH), used when diffusion is set  */
  double cut2;                    /* support^2: pairs beyond the kernel support are skipped   */
  double window;                  /* x-window half width: the cell-list cutoff 2h + skin      */
  double g[3];                    /* body force per unit mass (fluid only, when gravity)      */
  double L[3];                    /* periodic box lengths, 0 on the other axes               */
  int viscous, gravity, diffusion, walls;
  int planar;                     /* 1: a 2D scene, every z and v_z is 0 (AVX-512 skips the z terms) */
} sph_stencil_const;

#define SPH_ISA_GENERIC 0
#define SPH_ISA_AVX2 1
#define SPH_ISA_AVX512 2

/* ---- the kernel, three times ------------------------------------------------------------------ */
#define SPH_T double
#define SPH_F64 1
#define SPH_SQRT sqrt
#define SPH_SUF _d_generic
#define SPH_ATTR
#define SPH_AVX512 0
#define SPH_DENSE 0
#define SPH_VBYTES 16
#include "_stencil_impl.h"
#define SPH_T float
#define SPH_F64 0
#define SPH_SQRT sqrtf
#define SPH_SUF _f_generic
#define SPH_ATTR
#define SPH_AVX512 0
#define SPH_DENSE 0
#define SPH_VBYTES 16
#include "_stencil_impl.h"

#if SPH_X86_DISPATCH
#define SPH_T double
#define SPH_F64 1
#define SPH_SQRT sqrt
#define SPH_SUF _d_avx2
#define SPH_ATTR __attribute__((target("avx2,fma,popcnt")))
#define SPH_AVX512 0
#define SPH_DENSE 1
#define SPH_VBYTES 32
#include "_stencil_impl.h"
#define SPH_T float
#define SPH_F64 0
#define SPH_SQRT sqrtf
#define SPH_SUF _f_avx2
#define SPH_ATTR __attribute__((target("avx2,fma,popcnt")))
#define SPH_AVX512 0
#define SPH_DENSE 1
#define SPH_VBYTES 32
#include "_stencil_impl.h"
#define SPH_T double
#define SPH_F64 1
#define SPH_SQRT sqrt
#define SPH_SUF _d_avx512
#define SPH_ATTR __attribute__((target("avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,popcnt,prefer-vector-width=512")))
#define SPH_AVX512 1
#define SPH_DENSE 1
#define SPH_VBYTES 64
#include "_stencil_impl.h"
#define SPH_T float
#define SPH_F64 0
#define SPH_SQRT sqrtf
#define SPH_SUF _f_avx512
#define SPH_ATTR __attribute__((target("avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,popcnt,prefer-vector-width=512")))
#define SPH_AVX512 1
#define SPH_DENSE 1
#define SPH_VBYTES 64
#include "_stencil_impl.h"
#endif

/* The best instruction set this CPU and OS support (libgcc's checks include the OS's XSAVE state). */
static int sphcore_stencil_isa(void) {
#if SPH_X86_DISPATCH
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
      __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq"))
    return SPH_ISA_AVX512;
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return SPH_ISA_AVX2;
#endif
  return SPH_ISA_GENERIC;
}

/* isa < 0: the best available; otherwise the requested one, capped at what the CPU has.
   Returns 0, or -1 when a work buffer could not be allocated. */
#define SPH_DISPATCH(T, P)                                                                              \
  static int sphcore_stencil_##P(int isa, int64_t n, int64_t m, const T *x, const T *v, const T *rho,  \
                                 const T *mass, const T *pr, const T *qm, const T *mu,                  \
                                 const int8_t *kind, const int64_t *ukeys, int64_t ncx,                 \
                                 const int64_t *ustart, const int32_t *nbr,                             \
                                 const int32_t *nnb, const int8_t *nshift,                              \
                                 const sph_stencil_const *c, T *work, T *scratch, T *acc, T *drho,    \
                                 int threads) {                                                         \
    const int best = sphcore_stencil_isa();                                                             \
    if (isa < 0 || isa > best) isa = best;                                                              \
    SPH_DISPATCH_CALLS(P)                                                                               \
    return sph_stencil_##P##_generic(n, m, x, v, rho, mass, pr, qm, mu, kind, ukeys, ncx, ustart, nbr, nnb,         \
                                     nshift, c, work, scratch, acc, drho, threads);                              \
  }
#if SPH_X86_DISPATCH
#define SPH_DISPATCH_CALLS(P)                                                                           \
  if (isa == SPH_ISA_AVX512)                                                                            \
    return sph_stencil_##P##_avx512(n, m, x, v, rho, mass, pr, qm, mu, kind, ukeys, ncx, ustart, nbr, nnb, nshift,  \
                                    c, work, scratch, acc, drho, threads);                                       \
  if (isa == SPH_ISA_AVX2)                                                                              \
    return sph_stencil_##P##_avx2(n, m, x, v, rho, mass, pr, qm, mu, kind, ukeys, ncx, ustart, nbr, nnb, nshift,    \
                                  c, work, scratch, acc, drho, threads);
#else
#define SPH_DISPATCH_CALLS(P) (void)isa;
#endif
SPH_DISPATCH(double, d)
SPH_DISPATCH(float, f)

/* The half-list rows of one cell (module 1b), same walk and filter; isa: as returned by
   sphcore_stencil_isa() (the caller resolves it once per build). */
#define SPH_LIST_ARGS(T)                                                                                \
  int64_t s, const T *xs, const T *ys, const T *zs, const int8_t *kind, int walls, const int64_t *ukeys, \
      int64_t ncx, const int64_t *ustart, const int32_t *nbr, const int32_t *nnb, const int8_t *nshift,  \
      const int32_t *nfl, const double *L, double window, double cut2, int32_t **buf, int64_t *cap,      \
      int *owned, int64_t *used, int64_t *rowlen
#define SPH_LIST_PASS s, xs, ys, zs, kind, walls, ukeys, ncx, ustart, nbr, nnb, nshift, nfl, L, window, cut2, buf, cap, owned, used, rowlen
#if SPH_X86_DISPATCH
#define SPH_LIST_DISPATCH(T, P)                                                                         \
  static int sphcore_halflist_cell_##P(int isa, SPH_LIST_ARGS(T)) {                                     \
    if (isa == SPH_ISA_AVX512) return sph_halflist_cell_##P##_avx512(SPH_LIST_PASS);                    \
    if (isa == SPH_ISA_AVX2) return sph_halflist_cell_##P##_avx2(SPH_LIST_PASS);                        \
    return sph_halflist_cell_##P##_generic(SPH_LIST_PASS);                                              \
  }
#else
#define SPH_LIST_DISPATCH(T, P)                                                                         \
  static int sphcore_halflist_cell_##P(int isa, SPH_LIST_ARGS(T)) {                                     \
    (void)isa;                                                                                          \
    return sph_halflist_cell_##P##_generic(SPH_LIST_PASS);                                              \
  }
#endif
SPH_LIST_DISPATCH(double, d)
SPH_LIST_DISPATCH(float, f)

#endif
