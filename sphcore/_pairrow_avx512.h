/* Phase 1 of the reference-table interaction for one particle i, AVX-512 (run-time selected, see
 * _stencil.h for the dispatch): the same pair terms as SPH_ROW in _pairrow.h, written with
 * intrinsics because gcc's generic tuning will neither emit the hardware gathers nor a masked
 * remainder -- it emulated the 16-lane float32 gathers with scalar loads and ran up to 15 of a
 * row's ~37 pairs in a scalar tail, so an auto-vectorised AVX-512 build was slower than the SSE2
 * one.  Here the row runs in whole masked vectors: j's values are hardware gathers (positions and
 * velocities at 3 j + c), i's values are broadcast, and the pair records (c, g) are interleaved into
 * the (n_pairs, 2) pair buffer with one permute per vector, then stored with a length mask.
 * A gather costs about one load per element, whatever the element's width, so float32 gathers two
 * floats as one 64-bit element where they sit side by side -- a position's or velocity's (x, y), a
 * pair record (c, g) in phase 2 -- and takes them apart with a permute (R_GATHER_XYZ, R_GATHER_CG):
 * 3D 1e5, phase 1 72 -> 65-71 ns, phase 2 44 -> 39-41 ns per particle.  Packing each particle's
 * partner values into one aligned 32-byte record and loading 16 of them with an 8 x 8 transpose
 * instead of the gathers measured no faster (62-64 ns with the packing pass): phase 1 is bound by
 * its arithmetic and its stores as much as by its loads, and phase 2 by the scattered records.
 * One mass or one viscosity for every particle (SPH_ROW_SAME_MASS / _MU: the periodic box, most tanks)
 * skips that gather and uses i's value, which is j's -- bitwise the same records and sums.  Phase 1
 * gathers 10 partner values a pair in float64 (8 loads in float32); 2 fewer cut it at 3D 1e5, 2
 * threads, best of 12 alternating rounds: float64 86.6 -> 74.7 ns per particle, float32 57.5 -> 52.4
 * (the flag tested in the loop measured the same as compiled-in constants).
 * Same arithmetic per pair as SPH_ROW; the row sums are vector reductions (last-bit differences).
 * The float64 (8 lanes) and float32 (16 lanes) kernels are one body, _pairrow_avx512_body.h,
 * instantiated below with two sets of intrinsic-name macros; so is phase 2's sum (SPH_SUM2's terms,
 * R_L table entries a time), _sum2_avx512_body.h.  Each body also defines a two-row (two-particle)
 * version, R_NAME2 / R_SUM2_NAME2, which interleaves consecutive rows for the core's sake (see there). */
#ifndef SPHCORE_PAIRROW_AVX512_H
#define SPHCORE_PAIRROW_AVX512_H
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(SPHCORE_NO_DISPATCH)
#include <immintrin.h>
#define SPH_ROW512_ATTR __attribute__((target("avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,popcnt")))

/* the pair records (c, g) of 8 pairs into 2 vectors of 4 records: permute(c, ILV[0 / 1], g) */
static const int64_t sph_ilv_d[2][8] __attribute__((aligned(64))) = {{0, 8, 1, 9, 2, 10, 3, 11},
                                                                     {4, 12, 5, 13, 6, 14, 7, 15}};

/* The minimum image of both kernels (phase 1's row, phase 2's sum), written once in the R_ macros
 * of whichever instantiation expands it: constants from `box` and `periodic` (a non-periodic axis
 * never wraps: its half box is infinite), then a masked -L / +L.  Phase 2 rebuilds r_ij with it, so
 * both must be this one expression.  Needs `zero` in scope. */
#define R_MINIMAGE_CONSTS                                                                               \
  const R_V Lx = R_SET1((R_T)box[0]), Ly = R_SET1((R_T)box[1]), Lz = R_SET1((R_T)box[2]);              \
  const R_V hx = R_SET1(periodic & 1 ? (R_T)(0.5 * box[0]) : (R_T)INFINITY),                            \
            hy = R_SET1(periodic & 2 ? (R_T)(0.5 * box[1]) : (R_T)INFINITY),                            \
            hz = R_SET1(periodic & 4 ? (R_T)(0.5 * box[2]) : (R_T)INFINITY);                            \
  const R_V nhx = R_SUB(zero, hx), nhy = R_SUB(zero, hy), nhz = R_SUB(zero, hz);
#define R_MINIMAGE(dx, dy, dz)                                                                          \
  if (periodic) {                                                                                       \
    dx = R_MSUB(dx, R_CMP(dx, hx, _CMP_GT_OQ), dx, Lx);                                                 \
    dx = R_MADD(dx, R_CMP(dx, nhx, _CMP_LT_OQ), dx, Lx);                                                \
    dy = R_MSUB(dy, R_CMP(dy, hy, _CMP_GT_OQ), dy, Ly);                                                 \
    dy = R_MADD(dy, R_CMP(dy, nhy, _CMP_LT_OQ), dy, Ly);                                                \
    dz = R_MSUB(dz, R_CMP(dz, hz, _CMP_GT_OQ), dz, Lz);                                                 \
    dz = R_MADD(dz, R_CMP(dz, nhz, _CMP_LT_OQ), dz, Lz);                                                \
  }

#define R_ATTR SPH_ROW512_ATTR

/* Two particles a and b side by side, vector by vector (R_SUM2_NAME2; the row kernels call SPH_TWO_ROWS
 * through _pairrow_rowfns.h): VEC(S, k, end) is one vector of S; ka .. ea and kb .. eb the two ranges
 * (advanced here), the longer one's rest alone. */
#define R_TWO(VEC, ka, ea, kb, eb) SPH_TWO_ROWS(VEC, R_L, ka, ea, kb, eb)

/* float64: 8 lanes, int32 indices in a __m256i */
#define R_NAME sphcore_row_d_avx512
#define R_NAME2 sphcore_row2_d_avx512
#define R_T double
#define R_V __m512d
#define R_I __m256i
#define R_M __mmask8
#define R_L 8
#define R_ILV sph_ilv_d
#define R_LOADIDX _mm256_maskz_loadu_epi32
#define R_ADDI _mm256_add_epi32
#define R_MGATHER _mm512_mask_i32gather_pd
#define R_SUM2_NAME sphcore_sum2_d_avx512
#define R_SUM2_NAME2 sphcore_sum22_d_avx512
#define R_MGATHERI _mm256_mmask_i32gather_epi32
#define R_IZERO _mm256_setzero_si256
#define R_MULR(a, b) _mm512_mul_round_pd(a, b, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)
/* the three coordinates of rows j3 = 3 j of base (positions, velocities): three gathers */
#define R_GATHER_XYZ(m, j3, base, X, Y, Z)                                                              \
  {                                                                                                     \
    X = R_GATHER(m, j3, base);                                                                          \
    Y = R_GATHER(m, j3, (base) + 1);                                                                    \
    Z = R_GATHER(m, j3, (base) + 2);                                                                    \
  }
/* the records (c, g) of R_L entries k: two gathers at 2 k, 2 k + 1 */
#define R_GATHER_CG(m, k, c, g)                                                                         \
  {                                                                                                     \
    const R_I k2_ = R_ADDI(k, k);                                                                       \
    c = R_GATHER(m, k2_, fb);                                                                           \
    g = R_GATHER(m, k2_, fb + 1);                                                                       \
  }
#define R_SET1 _mm512_set1_pd
#define R_ZERO _mm512_setzero_pd
#define R_ADD _mm512_add_pd
#define R_SUB _mm512_sub_pd
#define R_MUL _mm512_mul_pd
#define R_FMA _mm512_fmadd_pd
#define R_SQRT _mm512_sqrt_pd
#define R_MIN _mm512_min_pd
#define R_MADD _mm512_mask_add_pd
#define R_MSUB _mm512_mask_sub_pd
#define R_CMP _mm512_cmp_pd_mask
#define R_MCMP _mm512_mask_cmp_pd_mask
#define R_MZDIV _mm512_maskz_div_pd
#define R_MZMUL _mm512_maskz_mul_pd
#define R_STORE _mm512_mask_storeu_pd
#define R_PERM2 _mm512_permutex2var_pd
#define R_REDUCE _mm512_reduce_add_pd
#include "_sum2_avx512_body.h"
#include "_pairrow_avx512_body.h"

/* the same for float32: 2 vectors of 8 records of 16 pairs */
static const int32_t sph_ilv_f[2][16] __attribute__((aligned(64))) = {
      {0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23},
      {8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31}};

/* float32: 16 lanes */
#define R_NAME sphcore_row_f_avx512
#define R_NAME2 sphcore_row2_f_avx512
#define R_T float
#define R_V __m512
#define R_I __m512i
#define R_M __mmask16
#define R_L 16
#define R_ILV sph_ilv_f
#define R_LOADIDX _mm512_maskz_loadu_epi32
#define R_ADDI _mm512_add_epi32
#define R_MGATHER _mm512_mask_i32gather_ps
#define R_SUM2_NAME sphcore_sum2_f_avx512
#define R_SUM2_NAME2 sphcore_sum22_f_avx512
#define R_MGATHERI _mm512_mask_i32gather_epi32
#define R_IZERO _mm512_setzero_si512
#define R_MULR(a, b) _mm512_mul_round_ps(a, b, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)
/* the records (c, g) of 16 entries k: a float32 record is 8 bytes, so 2 gathers of 8 records as
 * 64-bit elements (half the element loads of 2 gathers of 16 floats), then even / odd floats apart */
static const int32_t sph_deilv_f[2][16] __attribute__((aligned(64))) = {
      {0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30},
      {1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31}};
/* two floats side by side at base + scale * idx, for 16 lanes: 2 gathers of 8 64-bit elements, then
 * the even floats into A, the odd into B (masked-off lanes 0) */
#define R_GATHER2F(m, idx, base, scale, A, B)                                                           \
  {                                                                                                     \
    const __m512d lo_ = _mm512_mask_i32gather_pd(_mm512_setzero_pd(), (__mmask8)(m),                   \
                                                 _mm512_castsi512_si256(idx), (const double *)(base), scale); \
    const __m512d hi_ = _mm512_mask_i32gather_pd(_mm512_setzero_pd(), (__mmask8)((m) >> 8),            \
                                                 _mm512_extracti64x4_epi64(idx, 1), (const double *)(base), scale); \
    A = _mm512_permutex2var_ps(_mm512_castpd_ps(lo_), _mm512_load_si512((const void *)sph_deilv_f[0]),  \
                               _mm512_castpd_ps(hi_));                                                  \
    B = _mm512_permutex2var_ps(_mm512_castpd_ps(lo_), _mm512_load_si512((const void *)sph_deilv_f[1]),  \
                               _mm512_castpd_ps(hi_));                                                  \
  }
/* 16 rows j3 = 3 j of base: (x, y) at byte 4 j3 as pairs, z as one gather of 16 */
#define R_GATHER_XYZ(m, j3, base, X, Y, Z)                                                              \
  {                                                                                                     \
    R_GATHER2F(m, j3, base, 4, X, Y)                                                                    \
    Z = R_GATHER(m, j3, (base) + 2);                                                                    \
  }
#define R_GATHER_CG(m, k, c, g) R_GATHER2F(m, k, fb, 8, c, g)
#define R_SET1 _mm512_set1_ps
#define R_ZERO _mm512_setzero_ps
#define R_ADD _mm512_add_ps
#define R_SUB _mm512_sub_ps
#define R_MUL _mm512_mul_ps
#define R_FMA _mm512_fmadd_ps
#define R_SQRT _mm512_sqrt_ps
#define R_MIN _mm512_min_ps
#define R_MADD _mm512_mask_add_ps
#define R_MSUB _mm512_mask_sub_ps
#define R_CMP _mm512_cmp_ps_mask
#define R_MCMP _mm512_mask_cmp_ps_mask
#define R_MZDIV _mm512_maskz_div_ps
#define R_MZMUL _mm512_maskz_mul_ps
#define R_STORE _mm512_mask_storeu_ps
#define R_PERM2 _mm512_permutex2var_ps
#define R_REDUCE _mm512_reduce_add_ps
#include "_sum2_avx512_body.h"
#include "_pairrow_avx512_body.h"
#define SPHCORE_HAVE_ROW512 1
#else /* no x86 dispatch: the portable kernel under the same name (isa_index never asks for it) */
#define SPHCORE_HAVE_ROW512 0
#define sphcore_row_d_avx512 sphcore_row_d
#define sphcore_row_f_avx512 sphcore_row_f
#define sphcore_sum2_d_avx512 sphcore_sum2_d
#define sphcore_sum2_f_avx512 sphcore_sum2_f
#define sphcore_row2_d_avx512 sphcore_row2_d
#define sphcore_row2_f_avx512 sphcore_row2_f
#define sphcore_sum22_d_avx512 sphcore_sum22_d
#define sphcore_sum22_f_avx512 sphcore_sum22_f
#endif
#endif
