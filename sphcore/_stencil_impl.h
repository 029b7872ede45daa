/* One instantiation of the `stencil` kernel (see _stencil.h for why it is built this way).
 * Included with SPH_T (double / float), SPH_SQRT, SPH_SUF (name suffix), SPH_ATTR (the function
 * attribute naming the instruction set), SPH_AVX512 (1: the compress filter) and SPH_DENSE (1: the dense
 * window loop of _stencil_dense.h, AVX2 and AVX-512); undefines them.  */
#define SPH_CAT_(a, b) a##b
#define SPH_CAT(a, b) SPH_CAT_(a, b)
#define SPH_FN(name) SPH_CAT(name, SPH_SUF)
#define SPH_VLANES (SPH_VBYTES / (int)sizeof(SPH_T))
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
#elif SPH_DENSE
  /* AVX2: eight candidates at a time (two vectors of four in float64, so that a typical window of
     5-8 candidates is one pass either way), the kept ones left-packed through sph_pack8 */
  const int vl = 8;
  for (int64_t j = l; j < u; j += vl) {
    const int64_t left = u - j;
    unsigned k;
    if (SPH_F64) {
      const double *X = (const double *)xs, *Y = (const double *)ys, *Z = (const double *)zs;
      const __m256d vx = _mm256_set1_pd((double)xi), vy = _mm256_set1_pd((double)yi),
                    vz = _mm256_set1_pd((double)zi), vc = _mm256_set1_pd((double)cut2);
      k = 0;
      for (int h = 0; h < 2; h++) {
        const int64_t jh = j + 4 * h, lh = left - 4 * h;
        if (lh <= 0) break;
        const __m256i lm = _mm256_cmpgt_epi64(_mm256_set1_epi64x(lh), _mm256_setr_epi64x(0, 1, 2, 3));
        const __m256d dx = _mm256_sub_pd(vx, lh >= 4 ? _mm256_loadu_pd(X + jh) : _mm256_maskload_pd(X + jh, lm));
        const __m256d dy = _mm256_sub_pd(vy, lh >= 4 ? _mm256_loadu_pd(Y + jh) : _mm256_maskload_pd(Y + jh, lm));
        const __m256d dz = _mm256_sub_pd(vz, lh >= 4 ? _mm256_loadu_pd(Z + jh) : _mm256_maskload_pd(Z + jh, lm));
        const __m256d r2 = _mm256_fmadd_pd(dz, dz, _mm256_fmadd_pd(dy, dy, _mm256_mul_pd(dx, dx)));
        k |= (unsigned)_mm256_movemask_pd(_mm256_and_pd(_mm256_castsi256_pd(lm), _mm256_cmp_pd(r2, vc, _CMP_LT_OQ)))
             << (4 * h);
      }
    } else {
      const __m256i lm = _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(left < 8 ? left : 8)),
                                            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
      const float *X = (const float *)xs, *Y = (const float *)ys, *Z = (const float *)zs;
      const __m256 dx = _mm256_sub_ps(_mm256_set1_ps((float)xi), left >= 8 ? _mm256_loadu_ps(X + j) : _mm256_maskload_ps(X + j, lm));
      const __m256 dy = _mm256_sub_ps(_mm256_set1_ps((float)yi), left >= 8 ? _mm256_loadu_ps(Y + j) : _mm256_maskload_ps(Y + j, lm));
      const __m256 dz = _mm256_sub_ps(_mm256_set1_ps((float)zi), left >= 8 ? _mm256_loadu_ps(Z + j) : _mm256_maskload_ps(Z + j, lm));
      const __m256 r2 = _mm256_fmadd_ps(dz, dz, _mm256_fmadd_ps(dy, dy, _mm256_mul_ps(dx, dx)));
      k = (unsigned)_mm256_movemask_ps(_mm256_and_ps(_mm256_castsi256_ps(lm),
                                                     _mm256_cmp_ps(r2, _mm256_set1_ps((float)cut2), _CMP_LT_OQ)));
    }
    if (wall_i && k) { /* fluid partners only: kind[j..] == 0, a byte a lane (the tail byte by byte) */
      const uint64_t w = sph_kind_bytes(kind + j, left, vl);
      k &= (unsigned)_mm_movemask_epi8(_mm_cmpeq_epi8(_mm_cvtsi64_si128((long long)w), _mm_setzero_si128()));
    }
    const __m256i idx = _mm256_add_epi32(_mm256_set1_epi32((int)j),
                                         _mm256_cvtepu8_epi32(_mm_cvtsi64_si128((long long)sph_pack8[k])));
    _mm256_storeu_si256((__m256i *)(nb + nn), idx);
    nn += __builtin_popcount(k);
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

#include "_stencil_pairs.h"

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

#if SPH_DENSE
#include "_stencil_dense.h"
#endif

/* Module 1b's half list, one cell at a time: the rows of the particles of cell s (partners j of the
 * half stencil with r^2 < cut2, no wall-wall pair) appended to *buf, grown when needed: with realloc
 * when *owned (malloc'd), else (a region of the caller's staging block) into a new malloc'd buffer
 * that then is *owned; rowlen[k] = row length of particle ustart[s] + k.  xs/ys/zs: positions as
 * three arrays; nfl: fluid particles per cell; L: periodic lengths (0 elsewhere).  Returns 0, or -1
 * when out of memory (*buf then still holds the rows so far; the caller frees it when *owned). */
SPH_ATTR static int SPH_CAT(sph_halflist_cell, SPH_SUF)(int64_t s, const SPH_T *xs, const SPH_T *ys,
                                                       const SPH_T *zs, const int8_t *kind, int walls,
                                                       const int64_t *ukeys, int64_t ncx,
                                                       const int64_t *ustart, const int32_t *nbr,
                                                       const int32_t *nnb, const int8_t *nshift,
                                                       const int32_t *nfl, const double *L, double window,
                                                       double cut2, int32_t **buf, int64_t *cap,
                                                       int *owned, int64_t *used, int64_t *rowlen) {
  SPH_FN(sph_walk) e;
  SPH_FN(sph_walk_cell)(&e, s, ukeys, ncx, ustart, nbr, nnb, nshift, nfl, L);
  const int64_t bound = SPH_FN(sph_walk_bound)(&e) + 32; /* + the vector stores' overhang */
  for (int64_t i = ustart[s]; i < ustart[s + 1]; i++) {
    if (*used + bound > *cap) {
      int64_t nc = 2 * *cap > *used + bound ? 2 * *cap : *used + bound;
      int32_t *g;
      if (*owned) {
        g = (int32_t *)realloc(*buf, sizeof(int32_t) * (size_t)nc);
      } else {
        g = (int32_t *)malloc(sizeof(int32_t) * (size_t)nc);
        if (g && *used) memcpy(g, *buf, sizeof(int32_t) * (size_t)*used);
      }
      if (!g) return -1;
      *owned = 1;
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
 * WORK work (threads, n, 4) private accumulators, used as four planes of n per thread (only each
 *      thread's reachable span is touched); scratch (>= 6 n) or NULL (then allocated here).
 * OUT acc (n, 3) dv/dt incl. body force on fluid; drho (n) drho/dt.  Returns 0, or -1 when a work buffer could not
 * be allocated (the outputs are then incomplete and the caller raises MemoryError). */
SPH_ATTR static int SPH_CAT(sph_stencil, SPH_SUF)(int64_t n, int64_t m, const SPH_T *x, const SPH_T *v,
                                                 const SPH_T *rho, const SPH_T *mass, const SPH_T *pr,
                                                 const SPH_T *qm, const SPH_T *mu, const int8_t *kind,
                                                 const int64_t *ukeys, int64_t ncx, const int64_t *ustart,
                                                 const int32_t *nbr,
                                                 const int32_t *nnb, const int8_t *nshift,
                                                 const sph_stencil_const *c, SPH_T *work, SPH_T *scratch,
                                                 SPH_T *acc, SPH_T *drho, int threads) {
  if (n == 0) return 0;
  if (threads < 1) threads = 1;
  int failed = 0;
  /* SoA copies of x and v: in the caller's scratch (>= 6 n) when given -- a fresh 6 n block per call
     costs its page faults every evaluation, about a third of the kernel for 1e5 particles */
  SPH_T *xs = scratch ? scratch : (SPH_T *)malloc(sizeof(SPH_T) * (size_t)(6 * n + 16));
  int64_t *cw = (int64_t *)malloc(sizeof(int64_t) * (size_t)(m + 1));
  int64_t *span = (int64_t *)malloc(sizeof(int64_t) * (size_t)(6 * threads)); /* 3 intervals a thread */
  int32_t *nfl = (int32_t *)malloc(sizeof(int32_t) * (size_t)(m + 1)); /* fluid particles per cell */
  if (!xs || !cw || !span || !nfl) {
    if (!scratch) free(xs);
    free(cw);
    free(span);
    free(nfl);
    return -1;
  }
  SPH_T *ys = xs + n, *zs = xs + 2 * n, *vxs = xs + 3 * n, *vys = xs + 4 * n, *vzs = xs + 5 * n;
  const SPH_T cut2 = (SPH_T)c->cut2, W = (SPH_T)c->window;
  const int walls = c->walls;
  /* 2D scene on AVX2 / AVX-512: the dense pair loop never reads z, v_z or the a_z plane (all exact zeros) */
  const int planar = SPH_DENSE && c->planar;
  int nt_used = 1;
  SPH_PRAGMA(omp parallel num_threads(threads))
  {
#if defined(_OPENMP)
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
#else
    const int t = 0, nt = 1;
#endif
    /* positions and velocities as separate arrays (SoA) for the filter and the pair loop */
    SPH_PRAGMA(omp for schedule(static))
    for (int64_t p = 0; p < n; p++) {
      xs[p] = x[3 * p];
      ys[p] = x[3 * p + 1];
      vxs[p] = v[3 * p];
      vys[p] = v[3 * p + 1];
      if (!planar) {
        zs[p] = x[3 * p + 2];
        vzs[p] = v[3 * p + 2];
      }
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
    /* the particles this block can write, and the longest candidate list of a particle.  Up to three
       intervals, not one hull: the cells reached without a periodic shift, those reached across a y
       face and those across a z face (the nshift digits).  Across the slowest axis's face (y in 2D, z
       in 3D) the half stencil of the first rows reaches the last ones, so the hull of thread 0 was
       every particle -- all of its planes zeroed and then read back by the final pass. */
    int64_t iv[3][2] = {{ustart[c0], ustart[c1]}, {INT64_MAX, -1}, {INT64_MAX, -1}}, maxc = 0;
    for (int64_t s = c0; s < c1; s++) {
      int64_t cand = 0;
      for (int q = 0; q < nnb[s]; q++) {
        const int32_t cc = nbr[27 * s + q];
        if (cc < s) continue;
        cand += ustart[cc + 1] - ustart[cc];
        const int code = nshift[27 * s + q];
        const int k = code / 9 != 1 ? 2 : ((code / 3) % 3 != 1 ? 1 : 0);
        if (ustart[cc] < iv[k][0]) iv[k][0] = ustart[cc];
        if (ustart[cc + 1] > iv[k][1]) iv[k][1] = ustart[cc + 1];
      }
      if (cand > maxc) maxc = cand;
    }
    /* sorted, merged where they overlap or touch; unused slots empty ([0, 0)) */
    int nv = 0;
    int64_t lo3[3], hi3[3];
    for (int k = 0; k < 3; k++) {
      if (iv[k][1] <= iv[k][0]) continue;
      int r = nv++;
      while (r > 0 && lo3[r - 1] > iv[k][0]) {
        lo3[r] = lo3[r - 1];
        hi3[r] = hi3[r - 1];
        r--;
      }
      lo3[r] = iv[k][0];
      hi3[r] = iv[k][1];
    }
    int nm_ = 0;
    for (int k = 0; k < nv; k++) {
      if (nm_ > 0 && lo3[k] <= hi3[nm_ - 1]) {
        if (hi3[k] > hi3[nm_ - 1]) hi3[nm_ - 1] = hi3[k];
      } else {
        lo3[nm_] = lo3[k];
        hi3[nm_] = hi3[k];
        nm_++;
      }
    }
    /* this thread's accumulator: four planes of n (a_x, a_y, a_z, drho), zeroed on its intervals */
    SPH_T *restrict w0 = work + (int64_t)t * n * 4, *restrict w1 = w0 + n, *restrict w2 = w0 + 2 * n,
                    *restrict w3 = w0 + 3 * n;
    for (int k = 0; k < 3; k++) {
      const int64_t lo = k < nm_ ? lo3[k] : 0, hi = k < nm_ ? hi3[k] : 0;
      span[6 * t + 2 * k] = lo;
      span[6 * t + 2 * k + 1] = hi;
      if (hi > lo) {
        memset(w0 + lo, 0, sizeof(SPH_T) * (size_t)(hi - lo));
        memset(w1 + lo, 0, sizeof(SPH_T) * (size_t)(hi - lo));
        if (!planar) memset(w2 + lo, 0, sizeof(SPH_T) * (size_t)(hi - lo));
        memset(w3 + lo, 0, sizeof(SPH_T) * (size_t)(hi - lo));
      }
    }
    int32_t *nb = (int32_t *)malloc(sizeof(int32_t) * (size_t)(maxc + 32));
    if (!nb) {
      SPH_PRAGMA(omp atomic write)
      failed = 1;
    }
    SPH_FN(sph_walk) e;
    for (int64_t s = c0; s < c1 && nb; s++) {
      SPH_FN(sph_walk_cell)(&e, s, ukeys, ncx, ustart, nbr, nnb, nshift, nfl, c->L);
      for (int64_t i = ustart[s]; i < ustart[s + 1]; i++) {
        SPH_T o[4];
#if SPH_DENSE
#define SPH_DENSE_CALL(V, D, P)                                                                       \
  SPH_FN(sph_dense_particle)(&e, i, n, xs, ys, zs, vxs, vys, vzs, rho, mass, pr, qm, mu, kind, walls, W, cut2, c, \
                             V, D, P, w0, w1, w2, w3, o)
        /* the physics switches as compile-time constants: one specialised loop per combination
           (nested predictable branches: a jump table looked ~5 % slower in 3 alternating float64 runs) */
#define SPH_DENSE_VD(P)                                                                               \
  do {                                                                                                \
    if (c->viscous) {                                                                                 \
      if (c->diffusion) SPH_DENSE_CALL(1, 1, P); else SPH_DENSE_CALL(1, 0, P);                        \
    } else {                                                                                          \
      if (c->diffusion) SPH_DENSE_CALL(0, 1, P); else SPH_DENSE_CALL(0, 0, P);                        \
    }                                                                                                 \
  } while (0)
        if (planar) SPH_DENSE_VD(1); else SPH_DENSE_VD(0);
#undef SPH_DENSE_VD
#undef SPH_DENSE_CALL
#else
        int nn = SPH_FN(sph_walk_particle)(&e, i, xs, ys, zs, kind, walls, W, cut2, nb);
        /* pad the row to whole vectors with j = i: r = 0 and v_ij = 0 make every term of that pair
           exactly 0 (the scatters of the duplicate lanes write back unchanged values), and the pair
           loop then runs no scalar remainder, which was up to 15 of ~37 pairs in float32 */
        while (nn % SPH_VLANES) nb[nn++] = (int32_t)i;
#define SPH_PAIRS_CALL(V, D) \
  SPH_FN(sph_pairs)(x, v, xs, ys, zs, vxs, vys, vzs, rho, mass, pr, qm, mu, kind, nb, nn, i, c, V, D, w0, w1, w2, w3, o)
        if (c->viscous) {
          if (c->diffusion) SPH_PAIRS_CALL(1, 1); else SPH_PAIRS_CALL(1, 0);
        } else {
          if (c->diffusion) SPH_PAIRS_CALL(0, 1); else SPH_PAIRS_CALL(0, 0);
        }
#undef SPH_PAIRS_CALL
#endif
        w0[i] += o[0];
        w1[i] += o[1];
        w2[i] += o[2];
        w3[i] += o[3];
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
        const int64_t *su = span + 6 * u;
        if ((p >= su[0] && p < su[1]) || (p >= su[2] && p < su[3]) || (p >= su[4] && p < su[5])) {
          const SPH_T *wu_ = work + (int64_t)u * n * 4 + p;
          a0 += wu_[0];
          a1 += wu_[n];
          if (!planar) a2 += wu_[2 * n];
          d += wu_[3 * n];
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
  if (!scratch) free(xs);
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
#undef SPH_DENSE
#undef SPH_F64
#undef SPH_VBYTES
#undef SPH_VLANES
#undef SPH_FN
#undef SPH_CAT
#undef SPH_CAT_
#undef SPH_PRAGMA
