/* The body of one AVX-512 phase-2 kernel of the reference table (SPH_SUM2 in _pairrow.h, same
 * terms), included by _pairrow_avx512.h with the float64 or float32 macros just before the row
 * kernel's body (which undefines the shared macros).  R_SUM2_NAME is the function; R_MGATHERI the
 * int32 gather (owners), R_IZERO its zero, R_MULR a multiply gcc may not fuse with the add that
 * follows (embedded rounding): the partner subtracts phase 1's product itself, bitwise.
 * Why vectors: in cache (~1e4 particles in 3D) the scalar loop's chain per entry -- table, owner,
 * owner's position, minimum image, product -- cost 2.5x the (F, G) records' phase 2; the gathers
 * take R_L entries at a time.  Past the caches it is the prefetch of the entries ahead that counts. */
R_ATTR static inline void R_SUM2_NAME(const R_T *restrict x, const int32_t *restrict rev,
                                      const int32_t *restrict own, int64_t q0, int64_t q1, int64_t qend,
                                      int64_t i, int periodic, const double *box, const R_T *restrict fb,
                                      const R_T *restrict hb, R_T rhoi, R_T *restrict acc3,
                                      R_T *restrict drho1) {
  const R_V zero = R_ZERO();
  const R_V xi = R_SET1(x[3 * i]), yi = R_SET1(x[3 * i + 1]), zi = R_SET1(x[3 * i + 2]);
  R_MINIMAGE_CONSTS
  const R_V rv = R_SET1(rhoi);
#define R_GATHER(m, idx, base) R_MGATHER(zero, m, idx, base, (int)sizeof(R_T))
  R_V ax = zero, ay = zero, az = zero, dr = zero;
  for (int64_t q = q0; q < q1; q += R_L) {
    const int64_t left = q1 - q;
    const int cnt = left >= R_L ? R_L : (int)left;
    const R_M m = (R_M)((1u << cnt) - 1u);
    if (q + R_L + SPH_SUM2_DIST <= qend)
      for (int o = 0; o < R_L; o++) {
        const int32_t kp = rev[q + SPH_SUM2_DIST + o];
        __builtin_prefetch(fb + 2 * (int64_t)kp, 0, 3);
        __builtin_prefetch(own + kp, 0, 3);
      }
    const R_I k = R_LOADIDX(m, rev + q);
    const R_I j = R_MGATHERI(R_IZERO(), m, k, own, 4);
    const R_I j3 = R_ADDI(j, R_ADDI(j, j));
    R_V dx, dy, dz;
    R_GATHER_XYZ(m, j3, x, dx, dy, dz)
    dx = R_SUB(dx, xi);
    dy = R_SUB(dy, yi);
    dz = R_SUB(dz, zi);
    R_MINIMAGE(dx, dy, dz)
    R_V c, g;                                        /* 0 on the tail lanes */
    R_GATHER_CG(m, k, c, g)
    ax = R_SUB(ax, R_MULR(c, dx));
    ay = R_SUB(ay, R_MULR(c, dy));
    az = R_SUB(az, R_MULR(c, dz));
    dr = R_ADD(dr, g);
    if (hb) dr = R_SUB(dr, R_MUL(rv, R_GATHER(m, k, hb)));
  }
#undef R_GATHER
  acc3[0] += R_REDUCE(ax);
  acc3[1] += R_REDUCE(ay);
  acc3[2] += R_REDUCE(az);
  drho1[0] += R_REDUCE(dr);
}
#undef R_SUM2_NAME
#undef R_MGATHERI
#undef R_IZERO
#undef R_MULR
#undef R_GATHER_CG
