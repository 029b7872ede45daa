/* The two row functions of an intrinsics phase-1 kernel, included by _pairrow_avx2_body.h and
 * _pairrow_avx512_body.h once per instantiation: RF_NAME (one row) and RF_NAME2 (rows i and i + 1
 * side by side, both non-empty: the caller runs a pair with an empty row through RF_NAME -- a test
 * here slowed the AVX-512 float64 loop by 2-3 %).  The including body defines RF_T (scalar type),
 * RF_L (lanes), RF_ATTR (target attribute) and its own pieces: RF_CONSTS (the broadcast constants),
 * RF_ROWSTATE(S, I) (row I's values and accumulators, suffixed S), RF_VEC(S, k, end) (one vector of
 * row S) and RF_ROWSUMS(S, acc3, drho1) (the horizontal sums).  Undefines them all at the end. */

/* row i: pairs k0 .. k1 */
RF_ATTR static inline void RF_NAME(
    const RF_T *restrict x, const RF_T *restrict v, const RF_T *restrict mass, const RF_T *restrict pr,
    const RF_T *restrict qm, const RF_T *restrict mu, const int32_t *restrict pj, int64_t k0, int64_t k1,
    int64_t i, RF_T inv2h_, RF_T gradc_, RF_T eta2_, RF_T xi4_, int flags, int periodic,
    const double *box, RF_T *restrict fb, RF_T *restrict acc3, RF_T *restrict drho1) {
  if (k0 == k1) {                   /* no pairs (most wall particles): no set-up, no horizontal sums */
    acc3[0] = acc3[1] = acc3[2] = drho1[0] = (RF_T)0;
    return;
  }
  RF_CONSTS
  RF_ROWSTATE(a, i)
  for (int64_t k = k0; k < k1; k += RF_L) RF_VEC(a, k, k1)
  RF_ROWSUMS(a, acc3, drho1)
}

/* rows i (pairs k0 .. k1) and i + 1 (k1 .. k2), interleaved; OUT acc3[0 .. 5], drho1[0 .. 1] */
RF_ATTR static inline void RF_NAME2(
    const RF_T *restrict x, const RF_T *restrict v, const RF_T *restrict mass, const RF_T *restrict pr,
    const RF_T *restrict qm, const RF_T *restrict mu, const int32_t *restrict pj, int64_t k0, int64_t k1,
    int64_t k2, int64_t i, RF_T inv2h_, RF_T gradc_, RF_T eta2_, RF_T xi4_, int flags, int periodic,
    const double *box, RF_T *restrict fb, RF_T *restrict acc3, RF_T *restrict drho1) {
  RF_CONSTS
  RF_ROWSTATE(a, i)
  RF_ROWSTATE(b, i + 1)
  int64_t ka = k0, kb = k1;
  SPH_TWO_ROWS(RF_VEC, RF_L, ka, k1, kb, k2)
  RF_ROWSUMS(a, acc3, drho1)
  RF_ROWSUMS(b, acc3 + 3, drho1 + 1)
}

#undef RF_NAME
#undef RF_NAME2
#undef RF_T
#undef RF_L
#undef RF_ATTR
#undef RF_CONSTS
#undef RF_ROWSTATE
#undef RF_VEC
#undef RF_ROWSUMS
