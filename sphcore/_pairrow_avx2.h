/* Phase 1 of the reference-table interaction (the row kernels) for AVX2 + FMA, run-time selected
 * (isa `avx2`, see _stencil.h for the dispatch).  gcc 12 does not vectorise the portable rows of
 * _pairrow.h ("control flow in loop"); compiled for AVX2 they ran as scalar FMA code.  These are
 * the AVX-512 kernels' design (_pairrow_avx512.h) in 4 float64 / 8 float32 lanes -- i's values
 * broadcast, j's loaded a vector at a time, two rows interleaved a call -- but j's values are NOT
 * hardware gathers: AVX2's gathers on a Zen 3 were slower than scalar code in phase 2 and left
 * phase 1 at 168 (float64) / 123 (float32) ns per particle.  A particle's (x, y) are adjacent, so
 * each lane's pair is one 128-bit (float64) or 64-bit (float32) load and the lanes are taken apart
 * with unpacks / shuffles (A_LD2); single values are scalar loads inserted into the vector (A_LD1):
 * phase 1 112-120 / 84-95 ns, against 228-247 / 209-250 for the portable rows (3D periodic box of
 * 97,336 particles, 80 neighbours, viscous, 2 threads, side by side in one process).  Phase 2 stays
 * the portable sum compiled for AVX2 (_pairrow.h): a vector version of it, gathers or these loads,
 * measured no faster -- it waits on its scattered records, not on arithmetic.  No load here reads
 * past a particle's own values (z by itself: reading x..z as one vector would run past the array's
 * end at the last particle).  The body, _pairrow_avx2_body.h, is instantiated twice below. */
#ifndef SPHCORE_PAIRROW_AVX2_H
#define SPHCORE_PAIRROW_AVX2_H
#include <immintrin.h>
#define SPH_ROW256_ATTR __attribute__((target("avx2,fma")))

SPH_ROW256_ATTR static inline double sph_hsum_pd256(__m256d v) {
  const __m128d s = _mm_add_pd(_mm256_castpd256_pd128(v), _mm256_extractf128_pd(v, 1));
  return _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)));
}
SPH_ROW256_ATTR static inline float sph_hsum_ps256(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}
/* the first m records (c, g) of a vector of A_L / 2 of them to dst (a row's last, partial vector: no
 * store past its records, which end where the next row's, perhaps another thread's, begin) */
SPH_ROW256_ATTR static inline void sph_store_rec_pd(double *dst, __m256d r, int m) {
  if (m >= 2)
    _mm256_storeu_pd(dst, r);
  else if (m == 1)
    _mm_storeu_pd(dst, _mm256_castpd256_pd128(r));
}
SPH_ROW256_ATTR static inline void sph_store_rec_ps(float *dst, __m256 r, int m) {
  if (m >= 4) {
    _mm256_storeu_ps(dst, r);
    return;
  }
  const __m128 lo = _mm256_castps256_ps128(r);
  if (m >= 2) {
    _mm_storeu_ps(dst, lo);
    if (m == 3) _mm_storel_pi((__m64 *)(dst + 4), _mm256_extractf128_ps(r, 1));
  } else if (m == 1) {
    _mm_storel_pi((__m64 *)dst, lo);
  }
}

#define A_ATTR SPH_ROW256_ATTR

/* float64: 4 lanes */
#define A_NAME sphcore_row_d_avx2
#define A_NAME2 sphcore_row2_d_avx2
#define A_T double
#define A_V __m256d
#define A_L 4
#define A_ALLONES _mm256_castsi256_pd(_mm256_set1_epi64x(-1))
#define A_TAILMASK(cnt) _mm256_castsi256_pd(_mm256_cmpgt_epi64(_mm256_set1_epi64x(cnt), _mm256_setr_epi64x(0, 1, 2, 3)))
#define A_SET1 _mm256_set1_pd
#define A_ZERO _mm256_setzero_pd
#define A_ADD _mm256_add_pd
#define A_SUB _mm256_sub_pd
#define A_MUL _mm256_mul_pd
#define A_DIV _mm256_div_pd
#define A_FMA _mm256_fmadd_pd
#define A_SQRT _mm256_sqrt_pd
#define A_MIN _mm256_min_pd
#define A_AND _mm256_and_pd
#define A_CMP _mm256_cmp_pd
#define A_UNPACKLO _mm256_unpacklo_pd
#define A_UNPACKHI _mm256_unpackhi_pd
#define A_PERM128 _mm256_permute2f128_pd
#define A_STOREU _mm256_storeu_pd
#define A_STOREREC sph_store_rec_pd
#define A_HSUM sph_hsum_pd256
/* lane o's two adjacent values P[o][0], P[o][1] into A, B; lane o's P[o][0] (P: one pointer a lane) */
#define A_LD2(P, A, B)                                                                                  \
  {                                                                                                     \
    const __m256d p02_ = _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd((P)[0])), _mm_loadu_pd((P)[2]), 1); \
    const __m256d p13_ = _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd((P)[1])), _mm_loadu_pd((P)[3]), 1); \
    A = _mm256_unpacklo_pd(p02_, p13_);                                                                 \
    B = _mm256_unpackhi_pd(p02_, p13_);                                                                 \
  }
#define A_LD1(P)                                                                                        \
  _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadh_pd(_mm_load_sd((P)[0]), (P)[1])),              \
                       _mm_loadh_pd(_mm_load_sd((P)[2]), (P)[3]), 1)
#include "_pairrow_avx2_body.h"

/* float32: 8 lanes */
#define A_NAME sphcore_row_f_avx2
#define A_NAME2 sphcore_row2_f_avx2
#define A_T float
#define A_V __m256
#define A_L 8
#define A_ALLONES _mm256_castsi256_ps(_mm256_set1_epi32(-1))
#define A_TAILMASK(cnt) _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32(cnt), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7)))
#define A_SET1 _mm256_set1_ps
#define A_ZERO _mm256_setzero_ps
#define A_ADD _mm256_add_ps
#define A_SUB _mm256_sub_ps
#define A_MUL _mm256_mul_ps
#define A_DIV _mm256_div_ps
#define A_FMA _mm256_fmadd_ps
#define A_SQRT _mm256_sqrt_ps
#define A_MIN _mm256_min_ps
#define A_AND _mm256_and_ps
#define A_CMP _mm256_cmp_ps
#define A_UNPACKLO _mm256_unpacklo_ps
#define A_UNPACKHI _mm256_unpackhi_ps
#define A_PERM128 _mm256_permute2f128_ps
#define A_STOREU _mm256_storeu_ps
#define A_STOREREC sph_store_rec_ps
#define A_HSUM sph_hsum_ps256
/* as the float64 ones: two floats side by side as one 64-bit load, then even / odd apart */
#define A_PAIRF(P, a, b) _mm_loadh_pi(_mm_loadl_pi(_mm_setzero_ps(), (const __m64 *)(P)[a]), (const __m64 *)(P)[b])
#define A_LD2(P, A, B)                                                                                  \
  {                                                                                                     \
    const __m256 lo_ = _mm256_insertf128_ps(_mm256_castps128_ps256(A_PAIRF(P, 0, 1)), A_PAIRF(P, 4, 5), 1); \
    const __m256 hi_ = _mm256_insertf128_ps(_mm256_castps128_ps256(A_PAIRF(P, 2, 3)), A_PAIRF(P, 6, 7), 1); \
    A = _mm256_shuffle_ps(lo_, hi_, 0x88);                                                              \
    B = _mm256_shuffle_ps(lo_, hi_, 0xDD);                                                              \
  }
#define A_QUADF(P, a)                                                                                   \
  _mm_insert_ps(_mm_insert_ps(_mm_insert_ps(_mm_load_ss((P)[a]), _mm_load_ss((P)[a + 1]), 0x10),        \
                              _mm_load_ss((P)[a + 2]), 0x20),                                           \
                _mm_load_ss((P)[a + 3]), 0x30)
#define A_LD1(P) _mm256_insertf128_ps(_mm256_castps128_ps256(A_QUADF(P, 0)), A_QUADF(P, 4), 1)
#include "_pairrow_avx2_body.h"
#undef A_PAIRF
#undef A_QUADF
#undef A_ATTR
#endif
