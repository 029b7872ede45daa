/* The pairs (i, nb[k]) of one particle: i's sums returned in out4, the partners' halves added into
 * the private accumulator planes w0..w3 (a_x, a_y, a_z, drho).  VISC / DIFF are compile-time
 * constants at every call, so each combination is its own loop.  Every per-partner access is
 * array[j] (positions and velocities as separate arrays, SoA accumulators): with a scaled or offset
 * index (x[3 j + 1]) gcc turns the 16-lane float32 scatters into a widened 64-bit index it cannot
 * emit, and gives up on the whole loop; the selects stay branch-free for the same reason. */
SPH_ATTR static inline __attribute__((always_inline)) void SPH_FN(sph_pairs)(
    const SPH_T *restrict x, const SPH_T *restrict v, const SPH_T *restrict xs, const SPH_T *restrict ys,
    const SPH_T *restrict zs, const SPH_T *restrict vxs, const SPH_T *restrict vys,
    const SPH_T *restrict vzs, const SPH_T *restrict rho,
    const SPH_T *restrict mass, const SPH_T *restrict pr, const SPH_T *restrict qm,
    const SPH_T *restrict mu, const int8_t *restrict kind, const int32_t *restrict nb, int nn,
    int64_t i, const sph_stencil_const *c, const int VISC, const int DIFF, SPH_T *restrict w0,
    SPH_T *restrict w1, SPH_T *restrict w2, SPH_T *restrict w3, SPH_T *restrict out4) {
  const SPH_T xi = x[3 * i], yi = x[3 * i + 1], zi = x[3 * i + 2];
  const SPH_T vxi = v[3 * i], vyi = v[3 * i + 1], vzi = v[3 * i + 2];
  const SPH_T pri = pr[i], qmi = qm[i], mui = mu[i], mi = mass[i], rhoi = rho[i];
  const SPH_T fluid_i = kind[i] == 0 ? (SPH_T)1 : (SPH_T)0;
  const SPH_T inv2h = (SPH_T)c->inv2h, gradc = (SPH_T)c->gradc, eta2 = (SPH_T)c->eta2,
              xi4 = (SPH_T)c->xi4, d2hc0 = (SPH_T)c->delta2hc0;
  const SPH_T Lx = (SPH_T)c->L[0], Ly = (SPH_T)c->L[1], Lz = (SPH_T)c->L[2];
  /* half lengths; +inf on non-periodic axes, so the selects below never fire there */
  const SPH_T hx = c->L[0] > 0 ? (SPH_T)(0.5 * c->L[0]) : (SPH_T)INFINITY;
  const SPH_T hy = c->L[1] > 0 ? (SPH_T)(0.5 * c->L[1]) : (SPH_T)INFINITY;
  const SPH_T hz = c->L[2] > 0 ? (SPH_T)(0.5 * c->L[2]) : (SPH_T)INFINITY;
  SPH_T ax = 0, ay = 0, az = 0, dr = 0;
  SPH_PRAGMA(omp simd reduction(+ : ax, ay, az, dr))
  for (int k = 0; k < nn; k++) {
    const int32_t j = nb[k];
    SPH_T dx = xi - xs[j], dy = yi - ys[j], dz = zi - zs[j];
    /* minimum image (exact here: the domain is >= 2 supports on periodic axes); unconditional selects
       (h = +inf off the periodic axes), so the loop body has no control flow to stop vectorisation */
    dx = dx > hx ? dx - Lx : dx;
    dx = dx < -hx ? dx + Lx : dx;
    dy = dy > hy ? dy - Ly : dy;
    dy = dy < -hy ? dy + Ly : dy;
    dz = dz > hz ? dz - Lz : dz;
    dz = dz < -hz ? dz + Lz : dz;
    const SPH_T r2 = dx * dx + dy * dy + dz * dz;
    const SPH_T t = SPH_SQRT(r2) * inv2h - (SPH_T)1; /* < 0: the filter kept r < 2h only */
    const SPH_T fk = gradc * t * t * t;
    const SPH_T vr = (vxi - vxs[j]) * dx + (vyi - vys[j]) * dy + (vzi - vzs[j]) * dz;
    SPH_T s = -(pri + pr[j]);
    if (VISC) {
      const SPH_T musum = mui + mu[j];
      const SPH_T visc = xi4 * qmi * qm[j] * vr / (musum * (r2 + eta2));
      s = s + (musum > (SPH_T)0 ? visc : (SPH_T)0);
    }
    const SPH_T sf = fk * s, fd = fk * vr, mj = mass[j];
    const SPH_T ci = mj * sf, cj = mi * sf;
    ax += ci * dx;
    ay += ci * dy;
    az += ci * dz;
    dr += mj * fd;
    w0[j] -= cj * dx;
    w1[j] -= cj * dy;
    w2[j] -= cj * dz;
    SPH_T drj = mi * fd;
    if (DIFF) { /* delta-SPH, fluid-fluid pairs only */
      const SPH_T ff = kind[j] == 0 ? fluid_i : (SPH_T)0;
      const SPH_T dd = -d2hc0 * fk * r2 / (r2 + eta2) * ff;
      const SPH_T rhoj = rho[j];
      dr += dd * mj / rhoj * (rhoj - rhoi);
      drj += dd * mi / rhoi * (rhoi - rhoj);
    }
    w3[j] += drj;
  }
  out4[0] = ax;
  out4[1] = ay;
  out4[2] = az;
  out4[3] = dr;
}

