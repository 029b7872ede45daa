/* The body of one AVX-512 reference-table row kernel, included twice by _pairrow_avx512.h: once
 * with the float64 macros (8 lanes, int32 indices in a __m256i), once with the float32 ones (16
 * lanes).  R_NAME is the function, R_T the scalar type, R_V / R_I / R_M the vector, index and mask
 * types, R_L the lane count, R_ILV the two tables that interleave the pair records (c, g) into
 * fb[2k ...]; the rest name the intrinsics.
 * Not a header of its own: it undefines its macros at the end, ready for the next instantiation. */
R_ATTR static inline void R_NAME(
    const R_T *restrict x, const R_T *restrict v, const R_T *restrict mass, const R_T *restrict pr,
    const R_T *restrict qm, const R_T *restrict mu, const int32_t *restrict pj, int64_t k0, int64_t k1,
    int64_t i, R_T inv2h_, R_T gradc_, R_T eta2_, R_T xi4_, int viscous, int periodic,
    const double *box, R_T *restrict fb, R_T *restrict acc3, R_T *restrict drho1) {
  const R_V xi = R_SET1(x[3 * i]), yi = R_SET1(x[3 * i + 1]), zi = R_SET1(x[3 * i + 2]);
  const R_V vxi = R_SET1(v[3 * i]), vyi = R_SET1(v[3 * i + 1]), vzi = R_SET1(v[3 * i + 2]);
  const R_V pri = R_SET1(pr[i]), qmi = R_SET1(qm[i]), mui = R_SET1(mu[i]), mi = R_SET1(mass[i]);
  const R_V inv2h = R_SET1(inv2h_), gradc = R_SET1(gradc_), eta2 = R_SET1(eta2_), xi4 = R_SET1(xi4_),
            one = R_SET1((R_T)1), zero = R_ZERO();
  R_MINIMAGE_CONSTS
  const __m512i plo = _mm512_load_si512((const void *)R_ILV[0]);
  const __m512i phi = _mm512_load_si512((const void *)R_ILV[1]);
#define R_GATHER(m, idx, base) R_MGATHER(zero, m, idx, base, (int)sizeof(R_T))
  R_V ax = zero, ay = zero, az = zero, dr = zero;
  for (int64_t k = k0; k < k1; k += R_L) {
    const int64_t left = k1 - k;
    const int cnt = left >= R_L ? R_L : (int)left;
    const R_M m = (R_M)((1u << cnt) - 1u);
    const R_I j = R_LOADIDX(m, pj + k);
    const R_I j3 = R_ADDI(j, R_ADDI(j, j));
    R_V dx, dy, dz, vxj, vyj, vzj;
    R_GATHER_XYZ(m, j3, x, dx, dy, dz)
    R_GATHER_XYZ(m, j3, v, vxj, vyj, vzj)
    const R_V prj = R_GATHER(m, j, pr), mj = R_GATHER(m, j, mass);
    dx = R_SUB(xi, dx);
    dy = R_SUB(yi, dy);
    dz = R_SUB(zi, dz);
    R_MINIMAGE(dx, dy, dz)
    const R_V r2 = R_FMA(dz, dz, R_FMA(dy, dy, R_MUL(dx, dx)));
    const R_V t = R_MIN(R_SUB(R_MUL(R_SQRT(r2), inv2h), one), zero);   /* r/2h - 1, 0 beyond 2h */
    const R_V fk = R_MUL(R_MUL(gradc, t), R_MUL(t, t));
    const R_V vr = R_FMA(R_SUB(vzi, vzj), dz, R_FMA(R_SUB(vyi, vyj), dy, R_MUL(R_SUB(vxi, vxj), dx)));
    R_V s = R_SUB(zero, R_ADD(pri, prj));
    if (viscous) {
      const R_V musum = R_ADD(mui, R_GATHER(m, j, mu));
      const R_M mv = R_MCMP(m, musum, zero, _CMP_GT_OQ);                  /* no wall-wall term */
      const R_V num = R_MUL(R_MUL(xi4, qmi), R_MUL(R_GATHER(m, j, qm), vr));
      s = R_ADD(s, R_MZDIV(mv, num, R_MUL(musum, R_ADD(r2, eta2))));
    }
    const R_V mm = R_MZMUL(m, mi, mj);                                    /* 0 on the tail lanes */
    const R_V msf = R_MUL(mm, R_MUL(fk, s));
    const R_V fx = R_MUL(msf, dx), fy = R_MUL(msf, dy), fz = R_MUL(msf, dz);
    const R_V g = R_MUL(mm, R_MUL(fk, vr));
    ax = R_ADD(ax, fx);
    ay = R_ADD(ay, fy);
    az = R_ADD(az, fz);
    dr = R_ADD(dr, g);
    {                                                /* records (c, g) into fb[2k ...] */
      const int nlo = 2 * cnt >= R_L ? R_L : 2 * cnt, nhi = 2 * cnt - nlo;
      R_STORE(fb + 2 * k, nlo >= R_L ? (R_M)~(R_M)0 : (R_M)((1u << nlo) - 1u), R_PERM2(msf, plo, g));
      if (nhi > 0)
        R_STORE(fb + 2 * k + R_L, nhi >= R_L ? (R_M)~(R_M)0 : (R_M)((1u << nhi) - 1u), R_PERM2(msf, phi, g));
    }
  }
#undef R_GATHER
  acc3[0] = R_REDUCE(ax);
  acc3[1] = R_REDUCE(ay);
  acc3[2] = R_REDUCE(az);
  drho1[0] = R_REDUCE(dr);
}

#undef R_NAME
#undef R_T
#undef R_V
#undef R_I
#undef R_M
#undef R_L
#undef R_ILV
#undef R_LOADIDX
#undef R_ADDI
#undef R_MGATHER
#undef R_SET1
#undef R_ZERO
#undef R_ADD
#undef R_SUB
#undef R_MUL
#undef R_FMA
#undef R_SQRT
#undef R_MIN
#undef R_MADD
#undef R_MSUB
#undef R_CMP
#undef R_MCMP
#undef R_MZDIV
#undef R_MZMUL
#undef R_STORE
#undef R_PERM2
#undef R_REDUCE
#undef R_GATHER_XYZ
#ifdef R_GATHER2F
#undef R_GATHER2F
#endif
