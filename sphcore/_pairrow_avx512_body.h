/* The body of one AVX-512 reference-table row kernel, included twice by _pairrow_avx512.h: once
 * with the float64 macros (8 lanes, int32 indices in a __m256i), once with the float32 ones (16
 * lanes).  R_NAME is the function, R_T the scalar type, R_V / R_I / R_M the vector, index and mask
 * types, R_L the lane count, R_ILV the two tables that interleave the pair records (c, g) into
 * fb[2k ...]; the rest name the intrinsics.
 * Not a header of its own: it undefines its macros at the end, ready for the next instantiation.
 * R_NAME2 runs two consecutive rows, i and i + 1, vector by vector in one loop.  Why: in float32 a
 * row of ~40 pairs is only 3 vectors (5 in float64), and each row ends in a chain of four horizontal
 * sums, so one row at a time leaves the core waiting on the gathers' and that chain's latency; two
 * independent rows side by side fill it (3D 1e5, 2 threads: phase 1 in float32 69-71 -> 57-60 ns per
 * particle, float64 unchanged; four rows measured no better than two).  Each row's vectors, lanes and
 * sums are those of R_NAME, so the results are bitwise the same.  An empty row (most wall particles of a tank:
 * 73 % of the 3D dam break's rows) returns zeros from R_NAME before any set-up.  R_VEC is one vector of one row,
 * R_ROWSTATE the row's broadcast values and accumulators, suffixed by the row's letter. */
#define R_GATHER(m, idx, base) R_MGATHER(zero, m, idx, base, (int)sizeof(R_T))
#define R_CONSTS                                                                                        \
  const R_V inv2h = R_SET1(inv2h_), gradc = R_SET1(gradc_), eta2 = R_SET1(eta2_), xi4 = R_SET1(xi4_),    \
            one = R_SET1((R_T)1), zero = R_ZERO();                                                      \
  R_MINIMAGE_CONSTS                                                                                     \
  const __m512i plo = _mm512_load_si512((const void *)R_ILV[0]);                                        \
  const __m512i phi = _mm512_load_si512((const void *)R_ILV[1]);
#define R_ROWSTATE(S, I)                                                                                \
  const R_V xi##S = R_SET1(x[3 * (I)]), yi##S = R_SET1(x[3 * (I) + 1]), zi##S = R_SET1(x[3 * (I) + 2]); \
  const R_V vxi##S = R_SET1(v[3 * (I)]), vyi##S = R_SET1(v[3 * (I) + 1]), vzi##S = R_SET1(v[3 * (I) + 2]); \
  const R_V pri##S = R_SET1(pr[I]), qmi##S = R_SET1(qm[I]), mui##S = R_SET1(mu[I]), mi##S = R_SET1(mass[I]); \
  R_V ax##S = zero, ay##S = zero, az##S = zero, dr##S = zero;
/* the vector of pairs k .. k + R_L - 1 (masked at the row's end k1) of row S */
#define R_VEC(S, k, k1)                                                                                 \
  {                                                                                                     \
    const int64_t left = (k1) - (k);                                                                    \
    const int cnt = left >= R_L ? R_L : (int)left;                                                      \
    const R_M m = (R_M)((1u << cnt) - 1u);                                                              \
    const R_I j = R_LOADIDX(m, pj + (k));                                                               \
    const R_I j3 = R_ADDI(j, R_ADDI(j, j));                                                             \
    R_V dx, dy, dz, vxj, vyj, vzj;                                                                      \
    R_GATHER_XYZ(m, j3, x, dx, dy, dz)                                                                  \
    R_GATHER_XYZ(m, j3, v, vxj, vyj, vzj)                                                               \
    const R_V prj = R_GATHER(m, j, pr), mj = (flags & SPH_ROW_SAME_MASS) ? mi##S : R_GATHER(m, j, mass); \
    dx = R_SUB(xi##S, dx);                                                                              \
    dy = R_SUB(yi##S, dy);                                                                              \
    dz = R_SUB(zi##S, dz);                                                                              \
    R_MINIMAGE(dx, dy, dz)                                                                              \
    const R_V r2 = R_FMA(dz, dz, R_FMA(dy, dy, R_MUL(dx, dx)));                                         \
    const R_V t = R_MIN(R_SUB(R_MUL(R_SQRT(r2), inv2h), one), zero);   /* r/2h - 1, 0 beyond 2h */      \
    const R_V fk = R_MUL(R_MUL(gradc, t), R_MUL(t, t));                                                 \
    const R_V vr = R_FMA(R_SUB(vzi##S, vzj), dz, R_FMA(R_SUB(vyi##S, vyj), dy, R_MUL(R_SUB(vxi##S, vxj), dx))); \
    R_V s = R_SUB(zero, R_ADD(pri##S, prj));                                                            \
    if (flags & SPH_ROW_VISCOUS) {                                                                      \
      const R_V musum = R_ADD(mui##S, (flags & SPH_ROW_SAME_MU) ? mui##S : R_GATHER(m, j, mu));         \
      const R_M mv = R_MCMP(m, musum, zero, _CMP_GT_OQ);                  /* no wall-wall term */       \
      const R_V num = R_MUL(R_MUL(xi4, qmi##S), R_MUL(R_GATHER(m, j, qm), vr));                         \
      s = R_ADD(s, R_MZDIV(mv, num, R_MUL(musum, R_ADD(r2, eta2))));                                    \
    }                                                                                                   \
    const R_V mm = R_MZMUL(m, mi##S, mj);                                 /* 0 on the tail lanes */     \
    const R_V msf = R_MUL(mm, R_MUL(fk, s));                                                            \
    const R_V fx = R_MUL(msf, dx), fy = R_MUL(msf, dy), fz = R_MUL(msf, dz);                            \
    const R_V g = R_MUL(mm, R_MUL(fk, vr));                                                             \
    ax##S = R_ADD(ax##S, fx);                                                                           \
    ay##S = R_ADD(ay##S, fy);                                                                           \
    az##S = R_ADD(az##S, fz);                                                                           \
    dr##S = R_ADD(dr##S, g);                                                                            \
    {                                                /* records (c, g) into fb[2k ...] */               \
      const int nlo = 2 * cnt >= R_L ? R_L : 2 * cnt, nhi = 2 * cnt - nlo;                              \
      R_STORE(fb + 2 * (k), nlo >= R_L ? (R_M)~(R_M)0 : (R_M)((1u << nlo) - 1u), R_PERM2(msf, plo, g)); \
      if (nhi > 0)                                                                                      \
        R_STORE(fb + 2 * (k) + R_L, nhi >= R_L ? (R_M)~(R_M)0 : (R_M)((1u << nhi) - 1u),                 \
                R_PERM2(msf, phi, g));                                                                  \
    }                                                                                                   \
  }
#define R_ROWSUMS(S, A, D)                                                                              \
  (A)[0] = R_REDUCE(ax##S);                                                                             \
  (A)[1] = R_REDUCE(ay##S);                                                                             \
  (A)[2] = R_REDUCE(az##S);                                                                             \
  (D)[0] = R_REDUCE(dr##S);

/* the two row functions (_pairrow_rowfns.h) */
#define RF_NAME R_NAME
#define RF_NAME2 R_NAME2
#define RF_T R_T
#define RF_L R_L
#define RF_ATTR R_ATTR
#define RF_CONSTS R_CONSTS
#define RF_ROWSTATE R_ROWSTATE
#define RF_VEC R_VEC
#define RF_ROWSUMS R_ROWSUMS
#include "_pairrow_rowfns.h"
#undef R_GATHER
#undef R_CONSTS
#undef R_ROWSTATE
#undef R_VEC
#undef R_ROWSUMS

#undef R_NAME
#undef R_NAME2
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
