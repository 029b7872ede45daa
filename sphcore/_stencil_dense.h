/* AVX-512 only: the pairs of particle i computed straight on the candidate windows, no filter and no
 * neighbour buffer.  Why: on the filtered buffer every per-partner value is a gather and every
 * partner update a gather + scatter, whose cost grows with the number of lanes -- so float32 (16
 * lanes) ran barely faster than float64 (8), and the yardstick's own filtered C loop shows the same.
 * Here each window [l, u) of an x-sorted row (one periodic image) is read with contiguous masked
 * loads, the pair mask is r^2 < 4h^2 (and no wall-wall pair), masked-out lanes contribute exactly 0,
 * the partners' halves go into the private accumulator planes with masked load / subtract / store
 * of contiguous lanes (the j of one window are distinct), and no minimum image is needed (the
 * window's image shift is applied to i).  About a quarter of the window's lanes are pairs, but every
 * operation is a plain vector one, so the cost scales with vectors, not lanes.
 * Included from _stencil_impl.h inside the AVX-512 instantiation (SPH_F64 says which precision).  */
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
#define S_MADD(s, m, a, b) _mm512_mask_add_pd(s, m, a, b)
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
#define S_MADD(s, m, a, b) _mm512_mask_add_ps(s, m, a, b)
#define S_ZMUL(m, a, b) _mm512_maskz_mul_ps(m, a, b)
#define S_ZDIV(m, a, b) _mm512_maskz_div_ps(m, a, b)
#define S_LT(m, a, b) _mm512_mask_cmp_ps_mask(m, a, b, _CMP_LT_OQ)
#define S_GT(m, a, b) _mm512_mask_cmp_ps_mask(m, a, b, _CMP_GT_OQ)
#define S_SUM _mm512_reduce_add_ps
#endif

/* IN  e: i's walked cell (window ends advanced here); i; xs..vzs SoA positions / velocities; rho,
 *     mass, pr = P/rho^2, qm = mu/rho, mu, kind (n); c the pair constants; W the window half width,
 *     cut2 the squared support; VISC / DIFF / PLANAR compile-time at every call (PLANAR: a 2D scene,
 *     z = v_z = 0 everywhere: zs, vzs and w2 are not touched, the z terms not computed -- the same
 *     result, since they are exact zeros there).
 * OUT w0..w3 (private planes) -= the partners' halves; out4 = i's own sums (a_x, a_y, a_z, drho). */
SPH_ATTR static inline __attribute__((always_inline)) void SPH_FN(sph_dense_particle)(
    SPH_FN(sph_walk) *restrict e, int64_t i, const SPH_T *restrict xs, const SPH_T *restrict ys,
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
  const __m128i z8 = _mm_setzero_si128();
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
      const SM lm = left >= SVL ? SFULL : (SM)((1u << left) - 1u);
      const SV dx = S_SUB(xi, S_LOAD(lm, xs + j)), dy = S_SUB(yi, S_LOAD(lm, ys + j));
      const SV dz = PLANAR ? zero : S_SUB(zi, S_LOAD(lm, zs + j));
      const SV r2 = PLANAR ? S_FMA(dy, dy, S_MUL(dx, dx)) : S_FMA(dz, dz, S_FMA(dy, dy, S_MUL(dx, dx)));
      SM m = S_LT(lm, r2, vcut);
      SM fj = m; /* fluid partners (delta-SPH) */
      if (walls || DIFF) fj &= (SM)_mm_mask_cmpeq_epi8_mask((__mmask16)m, _mm_maskz_loadu_epi8((__mmask16)m, kind + j), z8);
      if (wall_i) m = fj;
      if (!m) continue;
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
      if (DIFF && fluid_i && fj) { /* delta-SPH, fluid-fluid pairs only */
        const SV rhoj = S_LOAD(fj, rho + j);
        const SV dd = S_ZDIV(fj, S_MUL(S_MUL(S_SUB(zero, d2hc0), fk), r2), S_ADD(r2, eta2));
        dr = S_ADD(dr, S_ZMUL(fj, S_ZDIV(fj, S_MUL(dd, mj), rhoj), S_SUB(rhoj, rhoi)));
        drj = S_ADD(drj, S_ZMUL(fj, S_ZDIV(fj, S_MUL(dd, mi), rhoi), S_SUB(rhoi, rhoj)));
      }
      S_STORE(w0 + j, m, S_FNMA(cj, dx, S_LOAD(m, w0 + j)));
      S_STORE(w1 + j, m, S_FNMA(cj, dy, S_LOAD(m, w1 + j)));
      if (!PLANAR) S_STORE(w2 + j, m, S_FNMA(cj, dz, S_LOAD(m, w2 + j)));
      S_STORE(w3 + j, m, S_ADD(S_LOAD(m, w3 + j), drj));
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
#undef S_MADD
#undef S_ZMUL
#undef S_ZDIV
#undef S_LT
#undef S_GT
#undef S_SUM
