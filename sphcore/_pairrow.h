/* Phase 1 of the reference-table interaction for one particle i: every pair (i, j) of its row once,
 * written to the pair buffers, the row summed.  In C rather than Cython for two things Cython cannot
 * say: `restrict` on the buffers (so i's values stay in registers while the pair buffers are written)
 * and `#pragma omp simd` over the row (the minimum image and the viscous guard are written as selects
 * so the loop vectorises).  Same arithmetic, in the same order per pair, as interaction.pyx's _pair;
 * the row sums are vector reductions, so their rounding differs from the scalar strategies only in
 * the last bits (the strategies agree to 1e-12; results stay independent of the thread count).
 * The pair's record is its two scalars (c, g) at fb[2k], F_ij = c r_ij: phase 2 (SPH_SUM2) reads one
 * record per table entry and rebuilds F from the owner's position (the 4-value records (F, g) were
 * twice the bytes; interaction.pyx's essay has the measurements).
 *
 * `flags` (SPH_ROW_*) says which terms the scene has: the viscous one, and whether every particle has
 * one mass / one viscosity (the periodic box, most tanks) -- then j's value is i's and is not loaded,
 * which matters to the AVX-512 kernel, where each partner value is a gather (_pairrow_avx512.h).
 *
 * SPH_ROW(T, NAME) defines NAME for T = double / float; SPH_ROW2 / SPH_SUM22 two rows a call, the
 * interface of the AVX2 and AVX-512 row kernels that interleave them.  Delta-SPH runs through the Cython path.
 * This is the portable row kernel; on AVX2 and AVX-512 CPUs interaction.reftable runs the intrinsics
 * versions in _pairrow_avx2.h / _pairrow_avx512.h instead (same terms, chosen at run time like the
 * stencil's variants).                                                                             */
#ifndef SPHCORE_PAIRROW_H
#define SPHCORE_PAIRROW_H
#include <math.h>
#include <stdint.h>

#if defined(_OPENMP)
#define SPH_SIMD_REDUCE _Pragma("omp simd reduction(+ : ax, ay, az, dr)")
#else
#define SPH_SIMD_REDUCE
#endif

/* The minimum image as selects, shared by phase 1 (SPH_ROW) and phase 2 (SPH_SUM2): phase 2 rebuilds
 * each pair's r_ij with it, so both must be this one expression (bitwise the same value).
 * SPH_MINIMAGE_CONSTS(T) declares the box constants from `box` and `periodic` (bit a: axis a). */
#define SPH_MINIMAGE_CONSTS(T)                                                                          \
  const T Lx = (T)box[0], Ly = (T)box[1], Lz = (T)box[2];                                               \
  const T hx = (T)(0.5 * box[0]), hy = (T)(0.5 * box[1]), hz = (T)(0.5 * box[2]);                       \
  const T px = periodic & 1 ? (T)1 : (T)0, py = periodic & 2 ? (T)1 : (T)0,                             \
          pz = periodic & 4 ? (T)1 : (T)0;
#define SPH_MINIMAGE(T, dx, dy, dz)                                                                     \
  if (periodic) {                                                                                       \
    dx -= px * ((dx > hx ? Lx : (T)0) - (dx < -hx ? Lx : (T)0));                                         \
    dy -= py * ((dy > hy ? Ly : (T)0) - (dy < -hy ? Ly : (T)0));                                         \
    dz -= pz * ((dz > hz ? Lz : (T)0) - (dz < -hz ? Lz : (T)0));                                         \
  }

/* the instruction set the SPH_ROW* / SPH_SUM2* kernels are compiled for: empty, the build's own;
 * set for the AVX2 instantiation at the end of this file */
#define SPH_ROW_ATTR

/* the row kernels' flags */
#define SPH_ROW_VISCOUS 1   /* the viscous term */
#define SPH_ROW_SAME_MASS 2 /* mass[j] == mass[i] for every pair: not loaded */
#define SPH_ROW_SAME_MU 4   /* mu[j] == mu[i] for every pair: not loaded */

#define SPH_ROW(T, SQRT, NAME)                                                                          \
  SPH_ROW_ATTR                                                                                          \
  static inline void NAME(const T *restrict x, const T *restrict v, const T *restrict mass,             \
                          const T *restrict pr, const T *restrict qm, const T *restrict mu,             \
                          const int32_t *restrict pj, int64_t k0, int64_t k1, int64_t i, T inv2h,       \
                          T gradc, T eta2, T xi4, int flags, int periodic, const double *box,           \
                          T *restrict fb, T *restrict acc3, T *restrict drho1) {                        \
    const T xi = x[3 * i], yi = x[3 * i + 1], zi = x[3 * i + 2];                                        \
    const T vxi = v[3 * i], vyi = v[3 * i + 1], vzi = v[3 * i + 2];                                     \
    const T pri = pr[i], qmi = qm[i], mui = mu[i], mi = mass[i];                                        \
    SPH_MINIMAGE_CONSTS(T)                                                                              \
    T ax = 0, ay = 0, az = 0, dr = 0;                                                                   \
    SPH_SIMD_REDUCE                                                                                     \
    for (int64_t k = k0; k < k1; k++) {                                                                 \
      const int32_t j = pj[k];                                                                          \
      T dx = xi - x[3 * j], dy = yi - x[3 * j + 1], dz = zi - x[3 * j + 2];                             \
      SPH_MINIMAGE(T, dx, dy, dz)                                                                       \
      const T r2 = dx * dx + dy * dy + dz * dz;                                                         \
      T t = SQRT(r2) * inv2h - (T)1;                                                                    \
      t = t > (T)0 ? (T)0 : t;                                                                          \
      const T fk = gradc * t * t * t;                                                                   \
      const T vr = (vxi - v[3 * j]) * dx + (vyi - v[3 * j + 1]) * dy + (vzi - v[3 * j + 2]) * dz;       \
      T s = -(pri + pr[j]);                                                                             \
      if (flags & SPH_ROW_VISCOUS) {                                                                    \
        const T musum = mui + ((flags & SPH_ROW_SAME_MU) ? mui : mu[j]);                                \
        const T visc = xi4 * qmi * qm[j] * vr / (musum * (r2 + eta2));                                  \
        s = s + (musum > (T)0 ? visc : (T)0);                                                           \
      }                                                                                                 \
      const T sf = fk * s, fd = fk * vr, mm = mi * ((flags & SPH_ROW_SAME_MASS) ? mi : mass[j]);        \
      const T c = mm * sf, g = mm * fd;                                                                 \
      const T fx = c * dx, fy = c * dy, fz = c * dz;                                                    \
      fb[2 * k] = c;                                                                                    \
      fb[2 * k + 1] = g;                                                                                \
      ax += fx;                                                                                         \
      ay += fy;                                                                                         \
      az += fz;                                                                                         \
      dr += g;                                                                                          \
    }                                                                                                   \
    acc3[0] = ax;                                                                                       \
    acc3[1] = ay;                                                                                       \
    acc3[2] = az;                                                                                       \
    drho1[0] = dr;                                                                                      \
  }

SPH_ROW(double, sqrt, sphcore_row_d)
SPH_ROW(float, sqrtf, sphcore_row_f)


/* Phase 2 for one particle i: the pairs it is the second member of, through its table entries
 * k = rev[q], q in q0..q1, and their owners j = own[k].  The record is the pair's two scalars
 * (c, g); F_jk = c r_ji is rebuilt from the owner's position with the same subtraction and minimum
 * image as phase 1 (the value of phase 1's product, bitwise), and a_i -= F, drho_i += g.  Why not store F: the records
 * are the traffic of the method -- written by phase 1, read back through the table from rows far
 * apart -- and 2 values per pair are half the bytes of (F, g); the owner's position is a
 * neighbour's, in cache.  Each entry's record and owner are scattered loads, independent of each
 * other, so those of the entry SPH_SUM2_DIST ahead are prefetched (the table itself is read in
 * order; distances of 64-512 measured alike at 2e6 particles, the whole interaction 1.8x faster than
 * with no prefetch).  hb: the delta-SPH pair
 * terms (drho_i -= rho_i H_k), or NULL.  qend: the table's end (no prefetch past it).             */
#define SPH_SUM2_DIST 128
#define SPH_SUM2(T, NAME)                                                                               \
  SPH_ROW_ATTR                                                                                           \
  static inline void NAME(const T *restrict x, const int32_t *restrict rev, const int32_t *restrict own, \
                          int64_t q0, int64_t q1, int64_t qend, int64_t i, int periodic,                \
                          const double *box, const T *restrict fb, const T *restrict hb, T rhoi,        \
                          T *restrict acc3, T *restrict drho1) {                                        \
    const T xi = x[3 * i], yi = x[3 * i + 1], zi = x[3 * i + 2];                                        \
    SPH_MINIMAGE_CONSTS(T)                                                                              \
    T ax = acc3[0], ay = acc3[1], az = acc3[2], dr = drho1[0];                                          \
    for (int64_t q = q0; q < q1; q++) {                                                                 \
      if (q + SPH_SUM2_DIST < qend) {                                                                   \
        const int32_t kp = rev[q + SPH_SUM2_DIST];                                                      \
        __builtin_prefetch(fb + 2 * (int64_t)kp, 0, 3);                                                 \
        __builtin_prefetch(own + kp, 0, 3);                                                             \
      }                                                                                                 \
      const int64_t k = rev[q], j = own[k];                                                             \
      T dx = x[3 * j] - xi, dy = x[3 * j + 1] - yi, dz = x[3 * j + 2] - zi;                             \
      SPH_MINIMAGE(T, dx, dy, dz)                                                                       \
      const T c = fb[2 * k];                                                                            \
      ax -= c * dx;                                                                                     \
      ay -= c * dy;                                                                                     \
      az -= c * dz;                                                                                     \
      dr += fb[2 * k + 1];                                                                              \
      if (hb) dr -= rhoi * hb[k];                                                                       \
    }                                                                                                   \
    acc3[0] = ax;                                                                                       \
    acc3[1] = ay;                                                                                       \
    acc3[2] = az;                                                                                       \
    drho1[0] = dr;                                                                                      \
  }

SPH_SUM2(double, sphcore_sum2_d)
SPH_SUM2(float, sphcore_sum2_f)

/* Two consecutive rows / particles, i and i + 1, in one call: the interface of the AVX2 and AVX-512
 * kernels that interleave them (_pairrow_avx2_body.h, _pairrow_avx512_body.h, _sum2_avx512_body.h);
 * the portable ones just run one after the other.
 * OUT acc3[0 .. 5], drho1[0 .. 1] (phase 2: added to). */
#define SPH_ROW2(T, ROW, NAME)                                                                          \
  SPH_ROW_ATTR                                                                                          \
  static inline void NAME(const T *restrict x, const T *restrict v, const T *restrict mass,             \
                          const T *restrict pr, const T *restrict qm, const T *restrict mu,             \
                          const int32_t *restrict pj, int64_t k0, int64_t k1, int64_t k2, int64_t i,    \
                          T inv2h, T gradc, T eta2, T xi4, int flags, int periodic, const double *box,   \
                          T *restrict fb, T *restrict acc3, T *restrict drho1) {                        \
    ROW(x, v, mass, pr, qm, mu, pj, k0, k1, i, inv2h, gradc, eta2, xi4, flags, periodic, box, fb,       \
        acc3, drho1);                                                                                   \
    ROW(x, v, mass, pr, qm, mu, pj, k1, k2, i + 1, inv2h, gradc, eta2, xi4, flags, periodic, box, fb,   \
        acc3 + 3, drho1 + 1);                                                                           \
  }
#define SPH_SUM22(T, SUM2, NAME)                                                                        \
  SPH_ROW_ATTR                                                                                           \
  static inline void NAME(const T *restrict x, const int32_t *restrict rev, const int32_t *restrict own, \
                          int64_t q0, int64_t q1, int64_t q2, int64_t qend, int64_t i, int periodic,    \
                          const double *box, const T *restrict fb, const T *restrict hb, const T *rho,  \
                          T *restrict acc3, T *restrict drho1) {                                        \
    SUM2(x, rev, own, q0, q1, qend, i, periodic, box, fb, hb, rho[0], acc3, drho1);                    \
    SUM2(x, rev, own, q1, q2, qend, i + 1, periodic, box, fb, hb, rho[1], acc3 + 3, drho1 + 1);        \
  }
SPH_ROW2(double, sphcore_row_d, sphcore_row2_d)
SPH_ROW2(float, sphcore_row_f, sphcore_row2_f)
SPH_SUM22(double, sphcore_sum2_d, sphcore_sum22_d)
SPH_SUM22(float, sphcore_sum2_f, sphcore_sum22_f)

/* The intrinsics kernels' two-row loop: VEC(S, k, end) is one vector (L lanes) of row S, ka .. ea and
 * kb .. eb the ranges of rows a and b (advanced here); side by side while both have pairs, then the
 * longer one's rest alone. */
#define SPH_TWO_ROWS(VEC, L, ka, ea, kb, eb)                                                            \
  for (; (ka) < (ea) && (kb) < (eb); (ka) += L, (kb) += L) {                                            \
    VEC(a, ka, ea)                                                                                      \
    VEC(b, kb, eb)                                                                                      \
  }                                                                                                     \
  for (; (ka) < (ea); (ka) += L) VEC(a, ka, ea)                                                         \
  for (; (kb) < (eb); (kb) += L) VEC(b, kb, eb)

/* AVX2 + FMA, where x86 dispatch is built: phase 1 the intrinsics rows of _pairrow_avx2.h, phase 2
 * the portable sums above compiled for AVX2 (gcc does not vectorise their loop, it only pairs a few
 * operations two-wide; neither hardware gathers nor vectors built from scalar loads beat that code
 * -- phase 2 waits on its scattered records, see _pairrow_avx2.h).  gcc may fuse a sum's multiply
 * with its subtraction here, so the partner's -c r_ij can differ from the owner's product in the
 * last bit (momentum to rounding, as on AVX-512 the row sums). */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(SPHCORE_NO_DISPATCH)
#include "_pairrow_avx2.h"
#undef SPH_ROW_ATTR
#define SPH_ROW_ATTR __attribute__((target("avx2,fma")))
SPH_SUM2(double, sphcore_sum2_d_avx2)
SPH_SUM2(float, sphcore_sum2_f_avx2)
SPH_SUM22(double, sphcore_sum2_d_avx2, sphcore_sum22_d_avx2)
SPH_SUM22(float, sphcore_sum2_f_avx2, sphcore_sum22_f_avx2)
#undef SPH_ROW_ATTR
#define SPH_ROW_ATTR
#define SPHCORE_ROW_AVX2(name) name##_avx2
#else
#define SPHCORE_ROW_AVX2(name) name
#endif

#include "_pairrow_avx512.h"

/* The kernels of one instruction set, as the Cython caller takes them: isa 0 the portable ones, 1
 * AVX2 (_pairrow_avx2.h's rows, the portable sums compiled for it), 2 AVX-512 (_pairrow_avx512.h; where that cannot be built
 * its names stand for the portable kernels, and isa_index never asks for it). */
typedef struct {
  __typeof__(&sphcore_row_d) row_d;
  __typeof__(&sphcore_row_f) row_f;
  __typeof__(&sphcore_sum2_d) sum2_d;
  __typeof__(&sphcore_sum2_f) sum2_f;
  __typeof__(&sphcore_row2_d) row2_d;
  __typeof__(&sphcore_row2_f) row2_f;
  __typeof__(&sphcore_sum22_d) sum22_d;
  __typeof__(&sphcore_sum22_f) sum22_f;
} sphcore_row_kernels;
#define SPHCORE_ROW_SET(SUF)                                                                            \
  (sphcore_row_kernels) {                                                                               \
    SUF(sphcore_row_d), SUF(sphcore_row_f), SUF(sphcore_sum2_d), SUF(sphcore_sum2_f), SUF(sphcore_row2_d), \
        SUF(sphcore_row2_f), SUF(sphcore_sum22_d), SUF(sphcore_sum22_f)                                 \
  }
#define SPHCORE_ROW_GENERIC(name) name
#define SPHCORE_ROW_AVX512(name) name##_avx512
static inline sphcore_row_kernels sphcore_row_kernels_for(int isa) {
  if (isa == 2) return SPHCORE_ROW_SET(SPHCORE_ROW_AVX512);
  if (isa == 1) return SPHCORE_ROW_SET(SPHCORE_ROW_AVX2);
  return SPHCORE_ROW_SET(SPHCORE_ROW_GENERIC);
}

#endif
