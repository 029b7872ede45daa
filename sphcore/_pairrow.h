/* Phase 1 of the reference-table interaction for one particle i: every pair (i, j) of its row once,
 * written to the pair buffers, the row summed.  In C rather than Cython for two things Cython cannot
 * say: `restrict` on the buffers (so i's values stay in registers while the pair buffers are written)
 * and `#pragma omp simd` over the row (the minimum image and the viscous guard are written as selects
 * so the loop vectorises).  Same arithmetic, in the same order per pair, as interaction.pyx's _pair;
 * the row sums are vector reductions, so their rounding differs from the scalar strategies only in
 * the last bits (the strategies agree to 1e-12; results stay independent of the thread count).
 * The pair's record (fx, fy, fz, g) is 4 values at fb[4k]: phase 2 reads one record per table entry,
 * and records of 32 B (float64) never straddle a cache line, where a 3-vector plus a separate g
 * touched two or three lines per entry.
 *
 * SPH_ROW(T, NAME) defines NAME for T = double / float.  Delta-SPH runs through the Cython path.
 * This is the portable row kernel; on AVX-512 CPUs interaction.reftable runs the intrinsics version
 * in _pairrow_avx512.h instead (same terms, chosen at run time like the stencil's variants).       */
#ifndef SPHCORE_PAIRROW_H
#define SPHCORE_PAIRROW_H
#include <math.h>
#include <stdint.h>

#if defined(_OPENMP)
#define SPH_SIMD_REDUCE _Pragma("omp simd reduction(+ : ax, ay, az, dr)")
#else
#define SPH_SIMD_REDUCE
#endif

#define SPH_ROW(T, SQRT, NAME)                                                                          \
  static inline void NAME(const T *restrict x, const T *restrict v, const T *restrict mass,             \
                          const T *restrict pr, const T *restrict qm, const T *restrict mu,             \
                          const int32_t *restrict pj, int64_t k0, int64_t k1, int64_t i, T inv2h,       \
                          T gradc, T eta2, T xi4, int viscous, int periodic, const double *box,         \
                          T *restrict fb, T *restrict acc3, T *restrict drho1) {                        \
    const T xi = x[3 * i], yi = x[3 * i + 1], zi = x[3 * i + 2];                                        \
    const T vxi = v[3 * i], vyi = v[3 * i + 1], vzi = v[3 * i + 2];                                     \
    const T pri = pr[i], qmi = qm[i], mui = mu[i], mi = mass[i];                                        \
    const T Lx = (T)box[0], Ly = (T)box[1], Lz = (T)box[2];                                             \
    const T hx = (T)(0.5 * box[0]), hy = (T)(0.5 * box[1]), hz = (T)(0.5 * box[2]);                     \
    const T px = periodic & 1 ? (T)1 : (T)0, py = periodic & 2 ? (T)1 : (T)0,                           \
            pz = periodic & 4 ? (T)1 : (T)0;                                                            \
    T ax = 0, ay = 0, az = 0, dr = 0;                                                                   \
    SPH_SIMD_REDUCE                                                                                     \
    for (int64_t k = k0; k < k1; k++) {                                                                 \
      const int32_t j = pj[k];                                                                          \
      T dx = xi - x[3 * j], dy = yi - x[3 * j + 1], dz = zi - x[3 * j + 2];                             \
      if (periodic) {                                                                                   \
        dx -= px * ((dx > hx ? Lx : (T)0) - (dx < -hx ? Lx : (T)0));                                     \
        dy -= py * ((dy > hy ? Ly : (T)0) - (dy < -hy ? Ly : (T)0));                                     \
        dz -= pz * ((dz > hz ? Lz : (T)0) - (dz < -hz ? Lz : (T)0));                                     \
      }                                                                                                 \
      const T r2 = dx * dx + dy * dy + dz * dz;                                                         \
      T t = SQRT(r2) * inv2h - (T)1;                                                                    \
      t = t > (T)0 ? (T)0 : t;                                                                          \
      const T fk = gradc * t * t * t;                                                                   \
      const T vr = (vxi - v[3 * j]) * dx + (vyi - v[3 * j + 1]) * dy + (vzi - v[3 * j + 2]) * dz;       \
      T s = -(pri + pr[j]);                                                                             \
      if (viscous) {                                                                                    \
        const T musum = mui + mu[j];                                                                    \
        const T visc = xi4 * qmi * qm[j] * vr / (musum * (r2 + eta2));                                  \
        s = s + (musum > (T)0 ? visc : (T)0);                                                           \
      }                                                                                                 \
      const T sf = fk * s, fd = fk * vr, mm = mi * mass[j];                                             \
      const T fx = mm * sf * dx, fy = mm * sf * dy, fz = mm * sf * dz, g = mm * fd;                     \
      fb[4 * k] = fx;                                                                                   \
      fb[4 * k + 1] = fy;                                                                               \
      fb[4 * k + 2] = fz;                                                                               \
      fb[4 * k + 3] = g;                                                                                \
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

#include "_pairrow_avx512.h"

#endif
