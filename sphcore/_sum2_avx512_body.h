/* The body of one AVX-512 phase-2 kernel of the reference table (SPH_SUM2 in _pairrow.h, same
 * terms), included by _pairrow_avx512.h with the float64 or float32 macros just before the row
 * kernel's body (which undefines the shared macros).  R_SUM2_NAME is the function; R_MGATHERI the
 * int32 gather (owners), R_IZERO its zero, R_MULR a multiply gcc may not fuse with the add that
 * follows (embedded rounding): the partner subtracts phase 1's product itself, bitwise.
 * Why vectors: in cache (~1e4 particles in 3D) the scalar loop's chain per entry -- table, owner,
 * owner's position, minimum image, product -- cost 2.5x the (F, G) records' phase 2; the gathers
 * take R_L entries at a time.  Past the caches it is the prefetch of the entries ahead that counts.
 * R_SUM2_NAME2 sums particles i and i + 1 side by side, for the reason R_NAME2 runs two rows (short
 * loops, latency-bound ends; 3D 1e5 float32 44-46 -> 41-42 ns per particle); each particle's vectors
 * and sums are R_SUM2_NAME's, bitwise.  S2_VEC is one vector of particle S's table entries. */
#define R_GATHER(m, idx, base) R_MGATHER(zero, m, idx, base, (int)sizeof(R_T))
#define S2_STATE(S, I, RHO)                                                                             \
  const R_V xi##S = R_SET1(x[3 * (I)]), yi##S = R_SET1(x[3 * (I) + 1]), zi##S = R_SET1(x[3 * (I) + 2]); \
  const R_V rv##S = R_SET1(RHO);                                                                        \
  R_V ax##S = zero, ay##S = zero, az##S = zero, dr##S = zero;
/* table entries q .. q + R_L - 1 (masked at the particle's end q1) of particle S */
#define S2_VEC(S, q, q1)                                                                                \
  {                                                                                                     \
    const int64_t left = (q1) - (q);                                                                    \
    const int cnt = left >= R_L ? R_L : (int)left;                                                      \
    const R_M m = (R_M)((1u << cnt) - 1u);                                                              \
    if ((q) + R_L + SPH_SUM2_DIST <= qend)                                                              \
      for (int o = 0; o < R_L; o++) {                                                                   \
        const int32_t kp = rev[(q) + SPH_SUM2_DIST + o];                                                \
        __builtin_prefetch(fb + 2 * (int64_t)kp, 0, 3);                                                 \
        __builtin_prefetch(own + kp, 0, 3);                                                             \
      }                                                                                                 \
    const R_I k = R_LOADIDX(m, rev + (q));                                                              \
    const R_I j = R_MGATHERI(R_IZERO(), m, k, own, 4);                                                  \
    const R_I j3 = R_ADDI(j, R_ADDI(j, j));                                                             \
    R_V dx, dy, dz;                                                                                     \
    R_GATHER_XYZ(m, j3, x, dx, dy, dz)                                                                  \
    dx = R_SUB(dx, xi##S);                                                                              \
    dy = R_SUB(dy, yi##S);                                                                              \
    dz = R_SUB(dz, zi##S);                                                                              \
    R_MINIMAGE(dx, dy, dz)                                                                              \
    R_V c, g;                                        /* 0 on the tail lanes */                          \
    R_GATHER_CG(m, k, c, g)                                                                             \
    ax##S = R_SUB(ax##S, R_MULR(c, dx));                                                                \
    ay##S = R_SUB(ay##S, R_MULR(c, dy));                                                                \
    az##S = R_SUB(az##S, R_MULR(c, dz));                                                                \
    dr##S = R_ADD(dr##S, g);                                                                            \
    if (hb) dr##S = R_SUB(dr##S, R_MUL(rv##S, R_GATHER(m, k, hb)));                                     \
  }
#define S2_SUMS(S, A, D)                                                                                \
  (A)[0] += R_REDUCE(ax##S);                                                                            \
  (A)[1] += R_REDUCE(ay##S);                                                                            \
  (A)[2] += R_REDUCE(az##S);                                                                            \
  (D)[0] += R_REDUCE(dr##S);

R_ATTR static inline void R_SUM2_NAME(const R_T *restrict x, const int32_t *restrict rev,
                                      const int32_t *restrict own, int64_t q0, int64_t q1, int64_t qend,
                                      int64_t i, int periodic, const double *box, const R_T *restrict fb,
                                      const R_T *restrict hb, R_T rhoi, R_T *restrict acc3,
                                      R_T *restrict drho1) {
  if (q0 == q1) return;             /* no table entries: nothing to add */
  const R_V zero = R_ZERO();
  R_MINIMAGE_CONSTS
  S2_STATE(a, i, rhoi)
  for (int64_t q = q0; q < q1; q += R_L) S2_VEC(a, q, q1)
  S2_SUMS(a, acc3, drho1)
}

/* particles i (entries q0 .. q1, density rho[0]) and i + 1 (q1 .. q2, rho[1]), both non-empty (as R_NAME2);
 * IN/OUT acc3[0 .. 5], drho1[0 .. 1] (added to) */
R_ATTR static inline void R_SUM2_NAME2(const R_T *restrict x, const int32_t *restrict rev,
                                       const int32_t *restrict own, int64_t q0, int64_t q1, int64_t q2,
                                       int64_t qend, int64_t i, int periodic, const double *box,
                                       const R_T *restrict fb, const R_T *restrict hb, const R_T *rho,
                                       R_T *restrict acc3, R_T *restrict drho1) {
  const R_V zero = R_ZERO();
  R_MINIMAGE_CONSTS
  S2_STATE(a, i, rho[0])
  S2_STATE(b, i + 1, rho[1])
  int64_t qa = q0, qb = q1;
  R_TWO(S2_VEC, qa, q1, qb, q2)
  S2_SUMS(a, acc3, drho1)
  S2_SUMS(b, acc3 + 3, drho1 + 1)
}
#undef R_GATHER
#undef S2_STATE
#undef S2_VEC
#undef S2_SUMS
#undef R_SUM2_NAME
#undef R_SUM2_NAME2
#undef R_MGATHERI
#undef R_IZERO
#undef R_MULR
#undef R_GATHER_CG
