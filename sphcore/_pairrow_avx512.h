/* Phase 1 of the reference-table interaction for one particle i, AVX-512 (run-time selected, see
 * _stencil.h for the dispatch): the same pair terms as SPH_ROW in _pairrow.h, written with
 * intrinsics because gcc's generic tuning will neither emit the hardware gathers nor a masked
 * remainder -- it emulated the 16-lane float32 gathers with scalar loads and ran up to 15 of a
 * row's ~37 pairs in a scalar tail, so an auto-vectorised AVX-512 build was slower than the SSE2
 * one.  Here the row runs in whole masked vectors: j's values are hardware gathers (positions and
 * velocities at 3 j + c), i's values are broadcast, and the three force components are interleaved
 * into the (n_pairs, 3) pair buffer with two permutes each, then stored with a length mask.
 * Same arithmetic per pair as SPH_ROW; the row sums are vector reductions (last-bit differences).
 * The float64 (8 lanes) and float32 (16 lanes) kernels are one body, _pairrow_avx512_body.h,
 * instantiated below with two sets of intrinsic-name macros.                                      */
#ifndef SPHCORE_PAIRROW_AVX512_H
#define SPHCORE_PAIRROW_AVX512_H
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(SPHCORE_NO_DISPATCH)
#include <immintrin.h>
#define SPH_ROW512_ATTR __attribute__((target("avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,popcnt")))

/* the pair records (fx, fy, fz, g) of 8 pairs into 4 vectors of 2 records: out[o] =
 * permute(permute(fx, ILV1[o], fy), ILV2, permute(fz, ILV1[o], g)) -- ILV1[o] puts the x/y (z/g)
 * values of pairs 2o, 2o+1 at positions 0,1 / 4,5, ILV2 merges the two halves of each record */
static const int64_t sph_ilv1_d[4][8] __attribute__((aligned(64))) = {
      {0, 8, 0, 0, 1, 9, 0, 0},
      {2, 10, 0, 0, 3, 11, 0, 0},
      {4, 12, 0, 0, 5, 13, 0, 0},
      {6, 14, 0, 0, 7, 15, 0, 0}};
static const int64_t sph_ilv2_d[8] __attribute__((aligned(64))) = {0, 1, 8, 9, 4, 5, 12, 13};

#define R_ATTR SPH_ROW512_ATTR

/* float64: 8 lanes, int32 indices in a __m256i */
#define R_NAME sphcore_row_d_avx512
#define R_T double
#define R_V __m512d
#define R_I __m256i
#define R_M __mmask8
#define R_L 8
#define R_ILV1 sph_ilv1_d
#define R_ILV2 sph_ilv2_d
#define R_LOADIDX _mm256_maskz_loadu_epi32
#define R_ADDI _mm256_add_epi32
#define R_MGATHER _mm512_mask_i32gather_pd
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
#include "_pairrow_avx512_body.h"

/* the same for float32: 4 vectors of 4 records of 16 pairs */
static const int32_t sph_ilv1_f[4][16] __attribute__((aligned(64))) = {
      {0, 16, 0, 0, 1, 17, 0, 0, 2, 18, 0, 0, 3, 19, 0, 0},
      {4, 20, 0, 0, 5, 21, 0, 0, 6, 22, 0, 0, 7, 23, 0, 0},
      {8, 24, 0, 0, 9, 25, 0, 0, 10, 26, 0, 0, 11, 27, 0, 0},
      {12, 28, 0, 0, 13, 29, 0, 0, 14, 30, 0, 0, 15, 31, 0, 0}};
static const int32_t sph_ilv2_f[16] __attribute__((aligned(64))) = {0, 1, 16, 17, 4, 5, 20, 21,
                                                                    8, 9, 24, 25, 12, 13, 28, 29};

/* float32: 16 lanes */
#define R_NAME sphcore_row_f_avx512
#define R_T float
#define R_V __m512
#define R_I __m512i
#define R_M __mmask16
#define R_L 16
#define R_ILV1 sph_ilv1_f
#define R_ILV2 sph_ilv2_f
#define R_LOADIDX _mm512_maskz_loadu_epi32
#define R_ADDI _mm512_add_epi32
#define R_MGATHER _mm512_mask_i32gather_ps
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
#include "_pairrow_avx512_body.h"
#define SPHCORE_HAVE_ROW512 1
#else /* no x86 dispatch: the portable kernel under the same name (isa_index never asks for it) */
#define SPHCORE_HAVE_ROW512 0
#define sphcore_row_d_avx512 sphcore_row_d
#define sphcore_row_f_avx512 sphcore_row_f
#endif
#endif
