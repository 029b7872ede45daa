/* The body of the AVX2 row kernel of the reference table (phase 1), included twice by
 * _pairrow_avx2.h: once with the float64 macros (4 lanes), once with the float32 ones (8 lanes).
 * A_NAME / A_NAME2 are the one- and two-row functions, A_T the scalar type, A_V the vector type, A_L
 * the lanes; A_LD1 / A_LD2 load one / two adjacent values of A_L particles (see _pairrow_avx2.h for
 * why loads, not gathers).  The same terms, in the same order per pair, as the AVX-512 body
 * (_pairrow_avx512_body.h; see there for the two-row interleave), with what AVX2 lacks done
 * otherwise: there are no mask registers, so a whole vector runs unmasked, and the row's last,
 * partial vector takes its indices from a small array padded with the vector's first index (a valid
 * particle), zeroes its tail lanes through the pair's mass product (an and with a lane mask), and
 * stores only its records (A_STOREREC) -- a whole-vector store would run into the next row's
 * records, which another thread may own (and AVX2's masked store is microcoded on AMD).  The
 * minimum image is a compare-and, then a subtract and an add: the value of the AVX-512 and portable
 * ones.  Not a header of its own: it undefines its macros at the end, ready for the next
 * instantiation. */
#define A_MINIMAGE1(d, h, nh, L)                                                                        \
  d = A_SUB(d, A_AND(A_CMP(d, h, _CMP_GT_OQ), L));                                                      \
  d = A_ADD(d, A_AND(A_CMP(d, nh, _CMP_LT_OQ), L));
#define A_MINIMAGE(dx, dy, dz)                                                                          \
  if (periodic) {                                                                                       \
    A_MINIMAGE1(dx, hx, nhx, Lx)                                                                        \
    A_MINIMAGE1(dy, hy, nhy, Ly)                                                                        \
    A_MINIMAGE1(dz, hz, nhz, Lz)                                                                        \
  }
/* the vector's A_L indices as ip: p itself for a whole vector (cnt == A_L), else a copy of the cnt
 * at p padded with the first; and the lane mask of the cnt valid lanes (all ones for a whole vector) */
#define A_INDICES(p, cnt, lanes, ip)                                                                    \
  int32_t t_[A_L];                                                                                      \
  const int32_t *ip = (p);                                                                              \
  if ((cnt) == A_L) {                                                                                   \
    lanes = A_ALLONES;                                                                                  \
  } else {                                                                                              \
    for (int o_ = 0; o_ < A_L; o_++) t_[o_] = (p)[o_ < (cnt) ? o_ : 0];                                 \
    ip = t_;                                                                                            \
    lanes = A_TAILMASK(cnt);                                                                            \
  }
/* base[ip[o]] in lane o */
#define A_LOAD1(ip, base)                                                                               \
  ({                                                                                                    \
    const A_T *q_[A_L];                                                                                 \
    for (int o_ = 0; o_ < A_L; o_++) q_[o_] = (base) + (ip)[o_];                                        \
    A_LD1(q_);                                                                                          \
  })

#define A_CONSTS                                                                                        \
  const A_V zero = A_ZERO();                                                                            \
  const A_V Lx = A_SET1((A_T)box[0]), Ly = A_SET1((A_T)box[1]), Lz = A_SET1((A_T)box[2]);              \
  const A_V hx = A_SET1(periodic & 1 ? (A_T)(0.5 * box[0]) : (A_T)INFINITY),                            \
            hy = A_SET1(periodic & 2 ? (A_T)(0.5 * box[1]) : (A_T)INFINITY),                            \
            hz = A_SET1(periodic & 4 ? (A_T)(0.5 * box[2]) : (A_T)INFINITY);                            \
  const A_V nhx = A_SUB(zero, hx), nhy = A_SUB(zero, hy), nhz = A_SUB(zero, hz);                      \
  const A_V inv2h = A_SET1(inv2h_), gradc = A_SET1(gradc_), eta2 = A_SET1(eta2_), xi4 = A_SET1(xi4_),    \
            one = A_SET1((A_T)1);
#define A_ROWSTATE(S, I)                                                                                \
  const A_V xi##S = A_SET1(x[3 * (I)]), yi##S = A_SET1(x[3 * (I) + 1]), zi##S = A_SET1(x[3 * (I) + 2]); \
  const A_V vxi##S = A_SET1(v[3 * (I)]), vyi##S = A_SET1(v[3 * (I) + 1]), vzi##S = A_SET1(v[3 * (I) + 2]); \
  const A_V pri##S = A_SET1(pr[I]), qmi##S = A_SET1(qm[I]), mui##S = A_SET1(mu[I]), mi##S = A_SET1(mass[I]); \
  A_V ax##S = zero, ay##S = zero, az##S = zero, dr##S = zero;
/* the vector of pairs k .. k + A_L - 1 (the last one partial, up to the row's end k1) of row S */
#define A_VEC(S, k, k1)                                                                                 \
  {                                                                                                     \
    const int64_t left = (k1) - (k);                                                                    \
    const int cnt = left >= A_L ? A_L : (int)left;                                                      \
    A_V lanes;                                                                                          \
    A_INDICES(pj + (k), cnt, lanes, jp)                                                                \
    A_V dx, dy, dz, vxj, vyj, vzj;                                                                      \
    const A_T *px_[A_L], *pv_[A_L];                                                                     \
    for (int o_ = 0; o_ < A_L; o_++) {                                                                  \
      px_[o_] = x + 3 * (int64_t)jp[o_];                                                                \
      pv_[o_] = v + 3 * (int64_t)jp[o_];                                                                \
    }                                                                                                   \
    A_LD2(px_, dx, dy)                                                                                  \
    A_LD2(pv_, vxj, vyj)                                                                                \
    for (int o_ = 0; o_ < A_L; o_++) {                                                                  \
      px_[o_] += 2;                                                                                     \
      pv_[o_] += 2;                                                                                     \
    }                                                                                                   \
    dz = A_LD1(px_);                                                                                    \
    vzj = A_LD1(pv_);                                                                                   \
    const A_V prj = A_LOAD1(jp, pr), mj = (flags & SPH_ROW_SAME_MASS) ? mi##S : A_LOAD1(jp, mass);     \
    dx = A_SUB(xi##S, dx);                                                                              \
    dy = A_SUB(yi##S, dy);                                                                              \
    dz = A_SUB(zi##S, dz);                                                                              \
    A_MINIMAGE(dx, dy, dz)                                                                              \
    const A_V r2 = A_FMA(dz, dz, A_FMA(dy, dy, A_MUL(dx, dx)));                                         \
    const A_V t = A_MIN(A_SUB(A_MUL(A_SQRT(r2), inv2h), one), zero);   /* r/2h - 1, 0 beyond 2h */      \
    const A_V fk = A_MUL(A_MUL(gradc, t), A_MUL(t, t));                                                 \
    const A_V vr = A_FMA(A_SUB(vzi##S, vzj), dz, A_FMA(A_SUB(vyi##S, vyj), dy, A_MUL(A_SUB(vxi##S, vxj), dx))); \
    A_V s = A_SUB(zero, A_ADD(pri##S, prj));                                                            \
    if (flags & SPH_ROW_VISCOUS) {                                                                      \
      const A_V musum = A_ADD(mui##S, (flags & SPH_ROW_SAME_MU) ? mui##S : A_LOAD1(jp, mu));            \
      const A_V mv = A_CMP(musum, zero, _CMP_GT_OQ);                      /* no wall-wall term */       \
      const A_V num = A_MUL(A_MUL(xi4, qmi##S), A_MUL(A_LOAD1(jp, qm), vr));                            \
      s = A_ADD(s, A_AND(mv, A_DIV(num, A_MUL(musum, A_ADD(r2, eta2)))));                               \
    }                                                                                                   \
    const A_V mm = A_AND(lanes, A_MUL(mi##S, mj));                        /* 0 on the tail lanes */     \
    const A_V msf = A_MUL(mm, A_MUL(fk, s));                                                            \
    const A_V fx = A_MUL(msf, dx), fy = A_MUL(msf, dy), fz = A_MUL(msf, dz);                            \
    const A_V g = A_MUL(mm, A_MUL(fk, vr));                                                             \
    ax##S = A_ADD(ax##S, fx);                                                                           \
    ay##S = A_ADD(ay##S, fy);                                                                           \
    az##S = A_ADD(az##S, fz);                                                                           \
    dr##S = A_ADD(dr##S, g);                                                                            \
    {                                                /* records (c, g) into fb[2k ...] */               \
      const A_V lo_ = A_UNPACKLO(msf, g), hi_ = A_UNPACKHI(msf, g);                                     \
      const A_V r0_ = A_PERM128(lo_, hi_, 0x20), r1_ = A_PERM128(lo_, hi_, 0x31);                       \
      if (cnt == A_L) {                                                                                 \
        A_STOREU(fb + 2 * (k), r0_);                                                                    \
        A_STOREU(fb + 2 * (k) + A_L, r1_);                                                              \
      } else {                                       /* the row's tail: its cnt records only */        \
        const int n0_ = cnt < A_L / 2 ? cnt : A_L / 2;                                                  \
        A_STOREREC(fb + 2 * (k), r0_, n0_);                                                             \
        A_STOREREC(fb + 2 * (k) + A_L, r1_, cnt - n0_);                                                 \
      }                                                                                                 \
    }                                                                                                   \
  }
#define A_ROWSUMS(S, A, D)                                                                              \
  (A)[0] = A_HSUM(ax##S);                                                                               \
  (A)[1] = A_HSUM(ay##S);                                                                               \
  (A)[2] = A_HSUM(az##S);                                                                               \
  (D)[0] = A_HSUM(dr##S);

/* the two row functions (_pairrow_rowfns.h) */
#define RF_NAME A_NAME
#define RF_NAME2 A_NAME2
#define RF_T A_T
#define RF_L A_L
#define RF_ATTR A_ATTR
#define RF_CONSTS A_CONSTS
#define RF_ROWSTATE A_ROWSTATE
#define RF_VEC A_VEC
#define RF_ROWSUMS A_ROWSUMS
#include "_pairrow_rowfns.h"

#undef A_MINIMAGE1
#undef A_MINIMAGE
#undef A_INDICES
#undef A_CONSTS
#undef A_ROWSTATE
#undef A_VEC
#undef A_ROWSUMS
#undef A_NAME
#undef A_NAME2
#undef A_T
#undef A_V
#undef A_L
#undef A_ALLONES
#undef A_TAILMASK
#undef A_SET1
#undef A_ZERO
#undef A_ADD
#undef A_SUB
#undef A_MUL
#undef A_DIV
#undef A_FMA
#undef A_SQRT
#undef A_MIN
#undef A_AND
#undef A_CMP
#undef A_UNPACKLO
#undef A_UNPACKHI
#undef A_PERM128
#undef A_STOREU
#undef A_STOREREC
#undef A_HSUM
#undef A_LD1
#undef A_LD2
#undef A_LOAD1
