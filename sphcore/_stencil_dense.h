/* AVX2 and AVX-512: the pairs of particle i computed straight on the candidate windows, no filter and
 * no neighbour buffer.  Why: on the filtered buffer every per-partner value is a gather and every
 * partner update a gather + scatter, whose cost grows with the number of lanes -- so float32 (16
 * lanes) ran barely faster than float64 (8), and the yardstick's own filtered C loop shows the same;
 * AVX2 has no scatter at all, and on an AMD Zen 3 its gathers left float32 1.02x faster than float64.
 * Here each window [l, u) of an x-sorted row (one periodic image) is read with contiguous masked
 * loads, the pair mask is r^2 < 4h^2 (and no wall-wall pair), masked-out lanes contribute exactly 0,
 * the partners' halves go into the private accumulator planes with masked load / subtract / store
 * of contiguous lanes (the j of one window are distinct), and no minimum image is needed (the
 * window's image shift is applied to i).  About a quarter of the window's lanes are pairs, but every
 * operation is a plain vector one, so the cost scales with vectors, not lanes.
 * The two instruction sets share the loop through the S_* macros: AVX-512 has mask registers and
 * masked stores; AVX2 keeps a mask as a vector of all-ones lanes, and since its masked store is slow
 * on AMD cores (microcoded) the accumulator update there is a plain load / add / store of the whole
 * vector -- the masked-out lanes add an exact 0 to this thread's own plane -- except where the vector
 * would run past the end of a plane (j + lanes > n: the next thread's planes follow).
 * Included from _stencil_impl.h inside the AVX2 and AVX-512 instantiations (SPH_AVX512 and SPH_F64
 * say which).  */
#if SPH_AVX512
#if SPH_F64
#define SV __m512d
#define SM __mmask8
#define SVL 8
#define SFULL ((__mmask8)0xFF)
#define S_LOAD(m, p) _mm512_maskz_loadu_pd(m, p)
#define S_STORE(p, m, a) _mm512_mask_storeu_pd(p, m, a)
#define S_SET1(a) _mm512_set1_pd(a)
#define S_ZERO() _mm512_setzero_pd()
#define S_ADD _mm512_add_pd
#define S_SUB _mm512_sub_pd
#define S_MUL _mm512_mul_pd
#define S_FMA _mm512_fmadd_pd
#define S_FNMA _mm512_fnmadd_pd
#define S_SQRT _mm512_sqrt_pd
#define S_ZMUL(m, a, b) _mm512_maskz_mul_pd(m, a, b)
#define S_ZDIV(m, a, b) _mm512_maskz_div_pd(m, a, b)
#define S_LT(m, a, b) _mm512_mask_cmp_pd_mask(m, a, b, _CMP_LT_OQ)
#define S_GT(m, a, b) _mm512_mask_cmp_pd_mask(m, a, b, _CMP_GT_OQ)
#define S_SUM _mm512_reduce_add_pd
#else
#define SV __m512
#define SM __mmask16
#define SVL 16
#define SFULL ((__mmask16)0xFFFF)
#define S_LOAD(m, p) _mm512_maskz_loadu_ps(m, p)
#define S_STORE(p, m, a) _mm512_mask_storeu_ps(p, m, a)
#define S_SET1(a) _mm512_set1_ps(a)
#define S_ZERO() _mm512_setzero_ps()
#define S_ADD _mm512_add_ps
#define S_SUB _mm512_sub_ps
#define S_MUL _mm512_mul_ps
#define S_FMA _mm512_fmadd_ps
#define S_FNMA _mm512_fnmadd_ps
#define S_SQRT _mm512_sqrt_ps
#define S_ZMUL(m, a, b) _mm512_maskz_mul_ps(m, a, b)
#define S_ZDIV(m, a, b) _mm512_maskz_div_ps(m, a, b)
#define S_LT(m, a, b) _mm512_mask_cmp_ps_mask(m, a, b, _CMP_LT_OQ)
#define S_GT(m, a, b) _mm512_mask_cmp_ps_mask(m, a, b, _CMP_GT_OQ)
#define S_SUM _mm512_reduce_add_ps
#endif
/* the first `left` lanes; any lane set; the lanes of m whose kind is 0 (fluid) */
#define S_HEAD(left) ((left) >= SVL ? SFULL : (SM)((1u << (left)) - 1u))
#define S_ANY(m) (m)
#define S_FLUID(m, k, left) \
  ((SM)_mm_mask_cmpeq_epi8_mask((__mmask16)(m), _mm_maskz_loadu_epi8((__mmask16)(m), k), _mm_setzero_si128()))
/* p[lanes of m] -= a * b, += a (a is 0 outside m) */
#define S_ACC_SUB(p, m, a, b, whole) S_STORE(p, m, S_FNMA(a, b, S_LOAD(m, p)))
#define S_ACC_ADD(p, m, a, whole) S_STORE(p, m, S_ADD(S_LOAD(m, p), a))
#else /* AVX2: masks are vectors of all-ones lanes; the intrinsics' names end in S_SFX (pd / ps) */
#define S_OP(op) SPH_CAT(SPH_CAT(_mm256_, op), SPH_CAT(_, S_SFX))
#if SPH_F64
#define S_SFX pd
#define SV __m256d
#define SVL 4
#define S_IOTA_LT(left) _mm256_cmpgt_epi64(_mm256_set1_epi64x(left), _mm256_setr_epi64x(0, 1, 2, 3))
#define S_ALLONES _mm256_set1_epi64x(-1)
/* kind[j..j+3] == 0 as lanes */
SPH_ATTR static inline __m256d sph_avx2_fluid_d(const int8_t *k, int64_t left) {
  const __m256i kv = _mm256_cvtepi8_epi64(_mm_cvtsi32_si128((int)sph_kind_bytes(k, left, 4)));
  return _mm256_castsi256_pd(_mm256_cmpeq_epi64(kv, _mm256_setzero_si256()));
}
SPH_ATTR static inline double sph_avx2_sum_d(__m256d a) {
  const __m128d s = _mm_add_pd(_mm256_castpd256_pd128(a), _mm256_extractf128_pd(a, 1));
  return _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)));
}
#define S_FLUID(m, k, left) S_AND(m, sph_avx2_fluid_d(k, left))
#define S_SUM sph_avx2_sum_d
#else
#define S_SFX ps
#define SV __m256
#define SVL 8
#define S_IOTA_LT(left) _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(left)), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
#define S_ALLONES _mm256_set1_epi32(-1)
/* kind[j..j+7] == 0 as lanes */
SPH_ATTR static inline __m256 sph_avx2_fluid_f(const int8_t *k, int64_t left) {
  const __m256i kv = _mm256_cvtepi8_epi32(_mm_cvtsi64_si128((long long)sph_kind_bytes(k, left, 8)));
  return _mm256_castsi256_ps(_mm256_cmpeq_epi32(kv, _mm256_setzero_si256()));
}
SPH_ATTR static inline float sph_avx2_sum_f(__m256 a) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}
#define S_FLUID(m, k, left) S_AND(m, sph_avx2_fluid_f(k, left))
#define S_SUM sph_avx2_sum_f
#endif
#define SM SV
#define S_ITOV(a) SPH_CAT(_mm256_castsi256_, S_SFX)(a)
#define S_VTOI(a) SPH_CAT(SPH_CAT(_mm256_cast, S_SFX), _si256)(a)
#define SFULL S_ITOV(S_ALLONES)
#define S_HEAD(left) ((left) >= SVL ? SFULL : S_ITOV(S_IOTA_LT(left)))
#define S_LOAD(m, p) S_OP(maskload)(p, S_VTOI(m))
#define S_STORE(p, m, a) S_OP(maskstore)(p, S_VTOI(m), a)
#define S_LOADU S_OP(loadu)
#define S_STOREU S_OP(storeu)
#define S_SET1(a) S_OP(set1)(a)
#define S_ZERO() S_OP(setzero)()
#define S_ADD S_OP(add)
#define S_SUB S_OP(sub)
#define S_MUL S_OP(mul)
#define S_DIV S_OP(div)
#define S_AND S_OP(and)
#define S_FMA S_OP(fmadd)
#define S_FNMA S_OP(fnmadd)
#define S_SQRT S_OP(sqrt)
#define S_CMP S_OP(cmp)
#define S_ANY(m) S_OP(movemask)(m)
#define S_ZMUL(m, a, b) S_AND(m, S_MUL(a, b))
#define S_ZDIV(m, a, b) S_AND(m, S_DIV(a, b))
#define S_LT(m, a, b) S_AND(m, S_CMP(a, b, _CMP_LT_OQ))
#define S_GT(m, a, b) S_AND(m, S_CMP(a, b, _CMP_GT_OQ))
/* p[lanes of m] -= a * b, += a, where a is an exact 0 outside m and b finite: a whole vector when it
   stays inside the plane (whole), else the masked store */
#define S_ACC_SUB(p, m, a, b, whole) \
  ((whole) ? S_STOREU(p, S_FNMA(a, b, S_LOADU(p))) : S_STORE(p, m, S_FNMA(a, b, S_LOAD(m, p))))
#define S_ACC_ADD(p, m, a, whole) \
  ((whole) ? S_STOREU(p, S_ADD(S_LOADU(p), a)) : S_STORE(p, m, S_ADD(S_LOAD(m, p), a)))
#endif

/* IN  e: i's walked cell (window ends advanced here); i; n particles; xs..vzs SoA positions / velocities; rho,
 *     mass, pr = P/rho^2, qm = mu/rho, mu, kind (n); c the pair constants; W the window half width,
 *     cut2 the squared support; VISC / DIFF / PLANAR compile-time at every call (PLANAR: a 2D scene,
 *     z = v_z = 0 everywhere: zs, vzs and w2 are not touched, the z terms not computed -- the same
 *     result, since they are exact zeros there).
 * OUT w0..w3 (private planes) -= the partners' halves; out4 = i's own sums (a_x, a_y, a_z, drho). */
SPH_ATTR static inline __attribute__((always_inline)) void SPH_FN(sph_dense_particle)(
    SPH_FN(sph_walk) *restrict e, int64_t i, int64_t n, const SPH_T *restrict xs, const SPH_T *restrict ys,
    const SPH_T *restrict zs, const SPH_T *restrict vxs, const SPH_T *restrict vys,
    const SPH_T *restrict vzs, const SPH_T *restrict rho, const SPH_T *restrict mass,
    const SPH_T *restrict pr, const SPH_T *restrict qm, const SPH_T *restrict mu,
    const int8_t *restrict kind, int walls, SPH_T W, SPH_T cut2, const sph_stencil_const *c,
    const int VISC, const int DIFF, const int PLANAR, SPH_T *restrict w0, SPH_T *restrict w1, SPH_T *restrict w2,
    SPH_T *restrict w3, SPH_T *restrict out4) {
  const SPH_T xi0 = xs[i], yi0 = ys[i], zi0 = PLANAR ? (SPH_T)0 : zs[i];
  const SV vxi = S_SET1(vxs[i]), vyi = S_SET1(vys[i]), vzi = PLANAR ? S_ZERO() : S_SET1(vzs[i]);
  const SV pri = S_SET1(pr[i]), qmi = S_SET1(qm[i]), mui = S_SET1(mu[i]), mi = S_SET1(mass[i]);
  const SPH_T rhoi_s = rho[i];
  const SV rhoi = S_SET1(rhoi_s);
  const SV inv2h = S_SET1((SPH_T)c->inv2h), gradc = S_SET1((SPH_T)c->gradc), eta2 = S_SET1((SPH_T)c->eta2),
           xi4 = S_SET1((SPH_T)c->xi4), d2hc0 = S_SET1((SPH_T)c->delta2hc0), vcut = S_SET1(cut2),
           one = S_SET1((SPH_T)1), zero = S_ZERO();
  const int wall_i = walls && kind[i] != 0, fluid_i = kind[i] == 0;
  SV ax = zero, ay = zero, az = zero, dr = zero;
  for (int q = 0; q < e->nq; q++) {
    if (wall_i && !e->fluid[q]) continue; /* (its window ends catch up at the next fluid i) */
    const SPH_T xq = xi0 + e->sx[q], yq = yi0 + e->sy[q], zq = zi0 + e->sz[q];
    int64_t l = e->wl[q], u = e->wu[q];
    const int64_t end = e->re[q];
    if (e->self[q] && l < i + 1) l = i + 1;
    while (l < end && xs[l] <= xq - W) l++;
    if (u < l) u = l;
    while (u < end && xs[u] < xq + W) u++;
    e->wl[q] = l;
    e->wu[q] = u;
    const SV xi = S_SET1(xq), yi = S_SET1(yq), zi = S_SET1(zq);
    for (int64_t j = l; j < u; j += SVL) {
      const int64_t left = u - j;
      const SM lm = S_HEAD(left);
      const int whole = j + SVL <= n; /* the vector stays inside the arrays */
      (void)whole;
      const SV dx = S_SUB(xi, S_LOAD(lm, xs + j)), dy = S_SUB(yi, S_LOAD(lm, ys + j));
      const SV dz = PLANAR ? zero : S_SUB(zi, S_LOAD(lm, zs + j));
      const SV r2 = PLANAR ? S_FMA(dy, dy, S_MUL(dx, dx)) : S_FMA(dz, dz, S_FMA(dy, dy, S_MUL(dx, dx)));
      SM m = S_LT(lm, r2, vcut);
      SM fj = m; /* fluid partners (delta-SPH) */
      if (walls || DIFF) fj = S_FLUID(m, kind + j, whole ? SVL : left);
      if (wall_i) m = fj;
      if (!S_ANY(m)) continue;
      const SV t = S_SUB(S_MUL(S_SQRT(r2), inv2h), one);
      const SV fk = S_MUL(S_MUL(gradc, t), S_MUL(t, t));
      const SV vrxy = S_FMA(S_SUB(vyi, S_LOAD(m, vys + j)), dy, S_MUL(S_SUB(vxi, S_LOAD(m, vxs + j)), dx));
      const SV vr = PLANAR ? vrxy : S_FMA(S_SUB(vzi, S_LOAD(m, vzs + j)), dz, vrxy);
      SV s = S_SUB(zero, S_ADD(pri, S_LOAD(m, pr + j)));
      if (VISC) {
        const SV musum = S_ADD(mui, S_LOAD(m, mu + j));
        const SM mv = S_GT(m, musum, zero);
        const SV visc = S_ZDIV(mv, S_MUL(S_MUL(xi4, qmi), S_MUL(S_LOAD(m, qm + j), vr)),
                               S_MUL(musum, S_ADD(r2, eta2)));
        s = S_ADD(s, visc);
      }
      const SV mj = S_LOAD(m, mass + j);
      const SV sf = S_MUL(fk, s), fd = S_MUL(fk, vr);
      const SV ci = S_ZMUL(m, mj, sf), cj = S_ZMUL(m, mi, sf);
      ax = S_FMA(ci, dx, ax);
      ay = S_FMA(ci, dy, ay);
      if (!PLANAR) az = S_FMA(ci, dz, az);
      dr = S_FMA(mj, fd, dr);
      SV drj = S_ZMUL(m, mi, fd);
      if (DIFF && fluid_i && S_ANY(fj)) { /* delta-SPH, fluid-fluid pairs only */
        const SV rhoj = S_LOAD(fj, rho + j);
        const SV dd = S_ZDIV(fj, S_MUL(S_MUL(S_SUB(zero, d2hc0), fk), r2), S_ADD(r2, eta2));
        dr = S_ADD(dr, S_ZMUL(fj, S_ZDIV(fj, S_MUL(dd, mj), rhoj), S_SUB(rhoj, rhoi)));
        drj = S_ADD(drj, S_ZMUL(fj, S_ZDIV(fj, S_MUL(dd, mi), rhoi), S_SUB(rhoi, rhoj)));
      }
      S_ACC_SUB(w0 + j, m, cj, dx, whole);
      S_ACC_SUB(w1 + j, m, cj, dy, whole);
      if (!PLANAR) S_ACC_SUB(w2 + j, m, cj, dz, whole);
      S_ACC_ADD(w3 + j, m, drj, whole);
    }
  }
  out4[0] = S_SUM(ax);
  out4[1] = S_SUM(ay);
  out4[2] = S_SUM(az);
  out4[3] = S_SUM(dr);
}

#undef SV
#undef SM
#undef SVL
#undef SFULL
#undef S_LOAD
#undef S_STORE
#undef S_SET1
#undef S_ZERO
#undef S_ADD
#undef S_SUB
#undef S_MUL
#undef S_FMA
#undef S_FNMA
#undef S_SQRT
#undef S_ZMUL
#undef S_ZDIV
#undef S_LT
#undef S_GT
#undef S_SUM
#undef S_HEAD
#undef S_ANY
#undef S_FLUID
#undef S_ACC_SUB
#undef S_ACC_ADD
#undef S_LOADU
#undef S_STOREU
#undef S_DIV
#undef S_AND
#undef S_CMP
#undef S_OP
#undef S_SFX
#undef S_IOTA_LT
#undef S_ALLONES
#undef S_ITOV
#undef S_VTOI
