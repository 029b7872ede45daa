/* One instantiation of the `stencil` kernel (see _stencil.h for why it is built this way).
 * Included with SPH_T (double / float), SPH_SQRT, SPH_SUF (name suffix), SPH_ATTR (the function
 * attribute naming the instruction set) and SPH_AVX512 (1: the compress filter); undefines them.  */
#define SPH_CAT_(a, b) a##b
#define SPH_CAT(a, b) SPH_CAT_(a, b)
#define SPH_FN(name) SPH_CAT(name, SPH_SUF)
#if defined(_OPENMP)
#define SPH_PRAGMA(x) _Pragma(#x)
#else
#define SPH_PRAGMA(x)
#endif

/* Append to nb the j in [l, u) with |r_ij|^2 < cut2 (xi, yi, zi: i's coordinates in the image of
 * this cell); wall_i: skip wall partners (wall-wall pairs are never formed).  Branch-free: nb must
 * have room for every candidate (+ 16 for the vector stores).  Returns the new count. */
SPH_ATTR static inline int SPH_FN(sph_filter)(const SPH_T *restrict xs, const SPH_T *restrict ys,
                                              const SPH_T *restrict zs, const int8_t *restrict kind,
                                              int wall_i, int64_t l, int64_t u, SPH_T xi, SPH_T yi,
                                              SPH_T zi, SPH_T cut2, int32_t *restrict nb, int nn) {
#if SPH_AVX512
  if (sizeof(SPH_T) == 8) {
    const __m512d vxi = _mm512_set1_pd((double)xi), vyi = _mm512_set1_pd((double)yi),
                  vzi = _mm512_set1_pd((double)zi), vc = _mm512_set1_pd((double)cut2);
    __m256i jv = _mm256_add_epi32(_mm256_set1_epi32((int)l), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
    const __m256i e8 = _mm256_set1_epi32(8);
    const __m128i zero = _mm_setzero_si128();
    const double *X = (const double *)xs, *Y = (const double *)ys, *Z = (const double *)zs;
    for (int64_t j = l; j < u; j += 8) {
      const int64_t left = u - j;
      const __mmask8 lm = left >= 8 ? (__mmask8)0xFF : (__mmask8)((1u << left) - 1u);
      const __m512d dx = _mm512_sub_pd(vxi, _mm512_maskz_loadu_pd(lm, X + j));
      const __m512d dy = _mm512_sub_pd(vyi, _mm512_maskz_loadu_pd(lm, Y + j));
      const __m512d dz = _mm512_sub_pd(vzi, _mm512_maskz_loadu_pd(lm, Z + j));
      const __m512d r2 = _mm512_fmadd_pd(dz, dz, _mm512_fmadd_pd(dy, dy, _mm512_mul_pd(dx, dx)));
      __mmask8 k = _mm512_mask_cmp_pd_mask(lm, r2, vc, _CMP_LT_OQ);
      if (wall_i) {
        const __m128i kb = _mm_maskz_loadu_epi8((__mmask16)lm, kind + j);
        k &= (__mmask8)_mm_cmpeq_epi8_mask(kb, zero);
      }
      _mm256_storeu_si256((__m256i *)(nb + nn), _mm256_maskz_compress_epi32(k, jv));
      nn += __builtin_popcount((unsigned)k);
      jv = _mm256_add_epi32(jv, e8);
    }
  } else {
    const __m512 vxi = _mm512_set1_ps((float)xi), vyi = _mm512_set1_ps((float)yi),
                 vzi = _mm512_set1_ps((float)zi), vc = _mm512_set1_ps((float)cut2);
    __m512i jv = _mm512_add_epi32(_mm512_set1_epi32((int)l),
                                  _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15));
    const __m512i e16 = _mm512_set1_epi32(16);
    const __m128i zero = _mm_setzero_si128();
    const float *X = (const float *)xs, *Y = (const float *)ys, *Z = (const float *)zs;
    for (int64_t j = l; j < u; j += 16) {
      const int64_t left = u - j;
      const __mmask16 lm = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
      const __m512 dx = _mm512_sub_ps(vxi, _mm512_maskz_loadu_ps(lm, X + j));
      const __m512 dy = _mm512_sub_ps(vyi, _mm512_maskz_loadu_ps(lm, Y + j));
      const __m512 dz = _mm512_sub_ps(vzi, _mm512_maskz_loadu_ps(lm, Z + j));
      const __m512 r2 = _mm512_fmadd_ps(dz, dz, _mm512_fmadd_ps(dy, dy, _mm512_mul_ps(dx, dx)));
      __mmask16 k = _mm512_mask_cmp_ps_mask(lm, r2, vc, _CMP_LT_OQ);
      if (wall_i) {
        const __m128i kb = _mm_maskz_loadu_epi8(lm, kind + j);
        k &= _mm_cmpeq_epi8_mask(kb, zero);
      }
      _mm512_storeu_si512((void *)(nb + nn), _mm512_maskz_compress_epi32(k, jv));
      nn += __builtin_popcount((unsigned)k);
      jv = _mm512_add_epi32(jv, e16);
    }
  }
  return nn;
#else
  if (wall_i) {
    for (int64_t j = l; j < u; j++) {
      const SPH_T dx = xi - xs[j], dy = yi - ys[j], dz = zi - zs[j];
      nb[nn] = (int32_t)j;
      nn += (dx * dx + dy * dy + dz * dz < cut2) & (kind[j] == 0);
    }
  } else {
    for (int64_t j = l; j < u; j++) {
      const SPH_T dx = xi - xs[j], dy = yi - ys[j], dz = zi - zs[j];
      nb[nn] = (int32_t)j;
      nn += (dx * dx + dy * dy + dz * dz < cut2);
    }
  }
  return nn;
#endif
}

/* The pairs (i, nb[k]) of one particle: i's sums returned in out4, the partners' halves added into
 * the private accumulator w (4 per particle: a_x, a_y, a_z, drho).  VISC / DIFF are compile-time
 * constants at every call, so each combination is its own loop. */
SPH_ATTR static inline __attribute__((always_inline)) void SPH_FN(sph_pairs)(
    const SPH_T *restrict x, const SPH_T *restrict v, const SPH_T *restrict rho,
    const SPH_T *restrict mass, const SPH_T *restrict pr, const SPH_T *restrict qm,
    const SPH_T *restrict mu, const int8_t *restrict kind, const int32_t *restrict nb, int nn,
    int64_t i, const sph_stencil_const *c, const int VISC, const int DIFF, SPH_T *restrict w,
    SPH_T *restrict out4) {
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
  const int per = c->any_periodic;
  SPH_T ax = 0, ay = 0, az = 0, dr = 0;
  SPH_PRAGMA(omp simd reduction(+ : ax, ay, az, dr))
  for (int k = 0; k < nn; k++) {
    const int32_t j = nb[k];
    SPH_T dx = xi - x[3 * j], dy = yi - x[3 * j + 1], dz = zi - x[3 * j + 2];
    if (per) { /* minimum image (exact here: the domain is >= 2 supports on periodic axes) */
      dx = dx > hx ? dx - Lx : dx;
      dx = dx < -hx ? dx + Lx : dx;
      dy = dy > hy ? dy - Ly : dy;
      dy = dy < -hy ? dy + Ly : dy;
      dz = dz > hz ? dz - Lz : dz;
      dz = dz < -hz ? dz + Lz : dz;
    }
    const SPH_T r2 = dx * dx + dy * dy + dz * dz;
    const SPH_T t = SPH_SQRT(r2) * inv2h - (SPH_T)1; /* < 0: the filter kept r < 2h only */
    const SPH_T fk = gradc * t * t * t;
    const SPH_T vr = (vxi - v[3 * j]) * dx + (vyi - v[3 * j + 1]) * dy + (vzi - v[3 * j + 2]) * dz;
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
    w[4 * (int64_t)j] -= cj * dx;
    w[4 * (int64_t)j + 1] -= cj * dy;
    w[4 * (int64_t)j + 2] -= cj * dz;
    SPH_T drj = mi * fd;
    if (DIFF) { /* delta-SPH, fluid-fluid pairs only */
      const SPH_T ff = kind[j] == 0 ? fluid_i : (SPH_T)0;
      const SPH_T dd = -d2hc0 * fk * r2 / (r2 + eta2) * ff;
      const SPH_T rhoj = rho[j];
      dr += dd * mj / rhoj * (rhoj - rhoi);
      drj += dd * mi / rhoi * (rhoi - rhoj);
    }
    w[4 * (int64_t)j + 3] += drj;
  }
  out4[0] = ax;
  out4[1] = ay;
  out4[2] = az;
  out4[3] = dr;
}

/* The half stencil of cell s as candidate ranges ("entries"): own cell (j > i), then the later
 * neighbour cells; x-neighbours of one row with the same periodic image merged into one x-sorted
 * range; wall-only cells dropped when s is wall-only too. */
typedef struct {
  int64_t rs[27], re[27], wl[27], wu[27]; /* range, window ends */
  SPH_T sx[27], sy[27], sz[27];          /* periodic image shift of i for this range */
  int self[27], fluid[27];                /* own cell (j > i); holds fluid */
  int nq;
} SPH_FN(sph_walk);

SPH_ATTR static inline void SPH_FN(sph_walk_cell)(SPH_FN(sph_walk) *restrict e, int64_t s,
                                                  const int64_t *ukeys, int64_t ncx, const int64_t *ustart,
                                                  const int32_t *nbr, const int32_t *nnb,
                                                  const int8_t *nshift, const int32_t *nfl, const double *L) {
  int nq = 0;
  int64_t lastkey = -2;
  const int cell_fluid = nfl[s] > 0;
  for (int q = 0; q < nnb[s]; q++) {
    const int32_t cc = nbr[27 * s + q];
    if (cc < s) continue;
    if (!cell_fluid && nfl[cc] == 0) continue; /* wall-only with wall-only */
    const int code = nshift[27 * s + q];
    const SPH_T ox = (SPH_T)((code % 3 - 1) * L[0]), oy = (SPH_T)(((code / 3) % 3 - 1) * L[1]),
                oz = (SPH_T)((code / 9 - 1) * L[2]);
    /* cells next to each other in x with the same image are one contiguous, x-sorted range
       (a row of up to 3 cells): merge them, so the filter runs over fewer, longer ranges */
    if (nq > 0 && e->re[nq - 1] == ustart[cc] && ukeys[cc] == lastkey + 1 && ukeys[cc] / ncx == lastkey / ncx &&
        e->sx[nq - 1] == ox && e->sy[nq - 1] == oy && e->sz[nq - 1] == oz &&
        cc != s) { /* x-neighbours in one row (a merged own cell keeps its j > i lower bound) */
      lastkey = ukeys[cc];
      e->re[nq - 1] = ustart[cc + 1];
      e->fluid[nq - 1] |= nfl[cc] > 0;
      continue;
    }
    e->rs[nq] = ustart[cc];
    e->re[nq] = ustart[cc + 1];
    e->wl[nq] = e->wu[nq] = e->rs[nq];
    e->sx[nq] = ox;
    e->sy[nq] = oy;
    e->sz[nq] = oz;
    e->self[nq] = cc == s;
    e->fluid[nq] = nfl[cc] > 0;
    lastkey = ukeys[cc];
    nq++;
  }
  e->nq = nq;
}

/* Upper bound of the candidates of one particle of the walked cell. */
SPH_ATTR static inline int64_t SPH_FN(sph_walk_bound)(const SPH_FN(sph_walk) *e) {
  int64_t b = 0;
  for (int q = 0; q < e->nq; q++) b += e->re[q] - e->rs[q];
  return b;
}

/* The partners of particle i (the next one up its cell): window ends advanced, ranges filtered into
 * nb; returns how many.  W: window half width, cut2: squared pair cutoff. */
SPH_ATTR static inline int SPH_FN(sph_walk_particle)(SPH_FN(sph_walk) *restrict e, int64_t i,
                                                     const SPH_T *restrict xs, const SPH_T *restrict ys,
                                                     const SPH_T *restrict zs, const int8_t *restrict kind,
                                                     int walls, SPH_T W, SPH_T cut2, int32_t *restrict nb) {
  const SPH_T xi0 = xs[i], yi0 = ys[i], zi0 = zs[i];
  const int wall_i = walls && kind[i] != 0;
  int nn = 0;
  for (int q = 0; q < e->nq; q++) {
    if (wall_i && !e->fluid[q]) continue; /* (its window ends catch up at the next fluid i) */
    const SPH_T xi = xi0 + e->sx[q], yi = yi0 + e->sy[q], zi = zi0 + e->sz[q];
    const SPH_T xlo = xi - W, xhi = xi + W;
    int64_t l = e->wl[q], u = e->wu[q], end = e->re[q];
    if (e->self[q] && l < i + 1) l = i + 1;
    while (l < end && xs[l] <= xlo) l++;
    if (u < l) u = l;
    while (u < end && xs[u] < xhi) u++;
    e->wl[q] = l;
    e->wu[q] = u;
    nn = SPH_FN(sph_filter)(xs, ys, zs, kind, wall_i, l, u, xi, yi, zi, cut2, nb, nn);
  }
  return nn;
}

/* Module 1b's half list, one cell at a time: the rows of the particles of cell s (partners j of the
 * half stencil with r^2 < cut2, no wall-wall pair) appended to *buf, grown with realloc when needed;
 * rowlen[k] = row length of particle ustart[s] + k.  xs/ys/zs: positions as three arrays; nfl: fluid
 * particles per cell; L: periodic lengths (0 elsewhere).  Returns 0, or -1 when out of memory (*buf
 * then still holds the rows so far and must be freed by the caller). */
SPH_ATTR static int SPH_CAT(sph_halflist_cell, SPH_SUF)(int64_t s, const SPH_T *xs, const SPH_T *ys,
                                                       const SPH_T *zs, const int8_t *kind, int walls,
                                                       const int64_t *ukeys, int64_t ncx,
                                                       const int64_t *ustart, const int32_t *nbr,
                                                       const int32_t *nnb, const int8_t *nshift,
                                                       const int32_t *nfl, const double *L, double window,
                                                       double cut2, int32_t **buf, int64_t *cap,
                                                       int64_t *used, int64_t *rowlen) {
  SPH_FN(sph_walk) e;
  SPH_FN(sph_walk_cell)(&e, s, ukeys, ncx, ustart, nbr, nnb, nshift, nfl, L);
  const int64_t bound = SPH_FN(sph_walk_bound)(&e) + 32; /* + the vector stores' overhang */
  for (int64_t i = ustart[s]; i < ustart[s + 1]; i++) {
    if (*used + bound > *cap) {
      int64_t nc = 2 * *cap > *used + bound ? 2 * *cap : *used + bound;
      int32_t *g = (int32_t *)realloc(*buf, sizeof(int32_t) * (size_t)nc);
      if (!g) return -1;
      *buf = g;
      *cap = nc;
    }
    const int nn = SPH_FN(sph_walk_particle)(&e, i, xs, ys, zs, kind, walls, (SPH_T)window, (SPH_T)cut2,
                                             *buf + *used);
    rowlen[i - ustart[s]] = nn;
    *used += nn;
  }
  return 0;
}

/* IN  n particles sorted by cell and by x inside each cell; m occupied cells: ukeys (m) their
 *     x-fastest keys (ncx cells along x), ustart (m + 1), nbr / nnb / nshift (m, 27) from
 *     cells.cell_neighbours; x, v (n, 3); rho, mass, pr = P/rho^2,
 *     qm = mu/rho, mu, kind (n).
 * WORK work (threads, n, 4) private accumulators (only each thread's reachable span is touched).
 * OUT acc (n, 3) dv/dt incl. body force on fluid; drho (n) drho/dt.  Returns 0, or -1 when a work buffer could not
 * be allocated (the outputs are then incomplete and the caller raises MemoryError). */
SPH_ATTR static int SPH_CAT(sph_stencil, SPH_SUF)(int64_t n, int64_t m, const SPH_T *x, const SPH_T *v,
                                                 const SPH_T *rho, const SPH_T *mass, const SPH_T *pr,
                                                 const SPH_T *qm, const SPH_T *mu, const int8_t *kind,
                                                 const int64_t *ukeys, int64_t ncx, const int64_t *ustart,
                                                 const int32_t *nbr,
                                                 const int32_t *nnb, const int8_t *nshift,
                                                 const sph_stencil_const *c, SPH_T *work, SPH_T *acc,
                                                 SPH_T *drho, int threads) {
  if (n == 0) return 0;
  if (threads < 1) threads = 1;
  int failed = 0;
  SPH_T *xs = (SPH_T *)malloc(sizeof(SPH_T) * (size_t)(3 * n + 16));
  int64_t *cw = (int64_t *)malloc(sizeof(int64_t) * (size_t)(m + 1));
  int64_t *span = (int64_t *)malloc(sizeof(int64_t) * (size_t)(2 * threads));
  int32_t *nfl = (int32_t *)malloc(sizeof(int32_t) * (size_t)(m + 1)); /* fluid particles per cell */
  if (!xs || !cw || !span || !nfl) {
    free(xs);
    free(cw);
    free(span);
    free(nfl);
    return -1;
  }
  SPH_T *ys = xs + n, *zs = xs + 2 * n;
  const SPH_T cut2 = (SPH_T)c->cut2, W = (SPH_T)c->window;
  const int walls = c->walls;
  int nt_used = 1;
  SPH_PRAGMA(omp parallel num_threads(threads))
  {
#if defined(_OPENMP)
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
#else
    const int t = 0, nt = 1;
#endif
    /* positions as three contiguous arrays for the filter; work estimate per cell */
    SPH_PRAGMA(omp for schedule(static))
    for (int64_t p = 0; p < n; p++) {
      xs[p] = x[3 * p];
      ys[p] = x[3 * p + 1];
      zs[p] = x[3 * p + 2];
    }
    /* wall-only cells: a wall particle has no partner there (wall-wall pairs are never formed), so
       wall particles skip them -- with a thick tank most candidates are such wall-wall ones */
    SPH_PRAGMA(omp for schedule(static))
    for (int64_t s = 0; s < m; s++) {
      int32_t f = 0;
      if (walls)
        for (int64_t p = ustart[s]; p < ustart[s + 1]; p++) f += kind[p] == 0;
      else
        f = (int32_t)(ustart[s + 1] - ustart[s]);
      nfl[s] = f;
    }
    SPH_PRAGMA(omp for schedule(static))
    for (int64_t s = 0; s < m; s++) {
      int64_t cand = 0;
      for (int q = 0; q < nnb[s]; q++) {
        const int32_t cc = nbr[27 * s + q];
        if (cc >= s && (nfl[s] > 0 || nfl[cc] > 0)) cand += ustart[cc + 1] - ustart[cc];
      }
      cw[s + 1] = (ustart[s + 1] - ustart[s]) * (cand + 8);
    }
    SPH_PRAGMA(omp single)
    {
      cw[0] = 0;
      for (int64_t s = 0; s < m; s++) cw[s + 1] += cw[s];
      nt_used = nt;
    }
    /* this thread's block of cells [c0, c1): equal shares of the estimated work */
    int64_t c0, c1;
    {
      const double tot = (double)cw[m];
      int64_t lo = 0, hi = m;
      const double w0 = tot * t / nt, w1 = tot * (t + 1) / nt;
      while (lo < hi) {
        const int64_t mid = (lo + hi) / 2;
        if ((double)cw[mid] < w0) lo = mid + 1; else hi = mid;
      }
      c0 = t == 0 ? 0 : lo;
      lo = 0;
      hi = m;
      while (lo < hi) {
        const int64_t mid = (lo + hi) / 2;
        if ((double)cw[mid] < w1) lo = mid + 1; else hi = mid;
      }
      c1 = t == nt - 1 ? m : lo;
      if (c1 < c0) c1 = c0;
    }
    /* the particles this block can write, and the longest candidate list of a particle */
    int64_t plo = ustart[c0], phi = ustart[c1], maxc = 0;
    for (int64_t s = c0; s < c1; s++) {
      int64_t cand = 0;
      for (int q = 0; q < nnb[s]; q++) {
        const int32_t cc = nbr[27 * s + q];
        if (cc < s) continue;
        cand += ustart[cc + 1] - ustart[cc];
        if (ustart[cc + 1] > phi) phi = ustart[cc + 1];
      }
      if (cand > maxc) maxc = cand;
    }
    span[2 * t] = plo;
    span[2 * t + 1] = phi;
    SPH_T *restrict w = work + (int64_t)t * n * 4;
    if (phi > plo) memset(w + 4 * plo, 0, sizeof(SPH_T) * 4 * (size_t)(phi - plo));
    int32_t *nb = (int32_t *)malloc(sizeof(int32_t) * (size_t)(maxc + 32));
    if (!nb) {
      SPH_PRAGMA(omp atomic write)
      failed = 1;
    }
    SPH_FN(sph_walk) e;
    for (int64_t s = c0; s < c1 && nb; s++) {
      SPH_FN(sph_walk_cell)(&e, s, ukeys, ncx, ustart, nbr, nnb, nshift, nfl, c->L);
      for (int64_t i = ustart[s]; i < ustart[s + 1]; i++) {
        const int nn = SPH_FN(sph_walk_particle)(&e, i, xs, ys, zs, kind, walls, W, cut2, nb);
        SPH_T o[4];
        if (c->viscous) {
          if (c->diffusion)
            SPH_FN(sph_pairs)(x, v, rho, mass, pr, qm, mu, kind, nb, nn, i, c, 1, 1, w, o);
          else
            SPH_FN(sph_pairs)(x, v, rho, mass, pr, qm, mu, kind, nb, nn, i, c, 1, 0, w, o);
        } else {
          if (c->diffusion)
            SPH_FN(sph_pairs)(x, v, rho, mass, pr, qm, mu, kind, nb, nn, i, c, 0, 1, w, o);
          else
            SPH_FN(sph_pairs)(x, v, rho, mass, pr, qm, mu, kind, nb, nn, i, c, 0, 0, w, o);
        }
        w[4 * i] += o[0];
        w[4 * i + 1] += o[1];
        w[4 * i + 2] += o[2];
        w[4 * i + 3] += o[3];
      }
    }
    free(nb);
    SPH_PRAGMA(omp barrier)
    /* each particle sums the accumulators whose span covers it */
    const SPH_T gx = (SPH_T)c->g[0], gy = (SPH_T)c->g[1], gz = (SPH_T)c->g[2];
    const int grav = c->gravity, nu = nt_used;
    SPH_PRAGMA(omp for schedule(static))
    for (int64_t p = 0; p < n; p++) {
      SPH_T a0 = 0, a1 = 0, a2 = 0, d = 0;
      for (int u = 0; u < nu; u++) {
        if (p >= span[2 * u] && p < span[2 * u + 1]) {
          const SPH_T *wu_ = work + ((int64_t)u * n + p) * 4;
          a0 += wu_[0];
          a1 += wu_[1];
          a2 += wu_[2];
          d += wu_[3];
        }
      }
      if (grav && kind[p] == 0) {
        a0 += gx;
        a1 += gy;
        a2 += gz;
      }
      acc[3 * p] = a0;
      acc[3 * p + 1] = a1;
      acc[3 * p + 2] = a2;
      drho[p] = d;
    }
  }
  free(xs);
  free(cw);
  free(span);
  free(nfl);
  return failed ? -1 : 0;
}

#undef SPH_T
#undef SPH_SQRT
#undef SPH_SUF
#undef SPH_ATTR
#undef SPH_AVX512
#undef SPH_FN
#undef SPH_CAT
#undef SPH_CAT_
#undef SPH_PRAGMA
