# cython: freethreading_compatible = True
"""Module 2 -- the interaction: dv/dt (Eq. 3 + body force) and drho/dt (Eq. 4) for every particle.

Why it is built this way
------------------------
Every strategy evaluates the same per-pair expression (``_pair``), for pair (i, j), r = r_i - r_j:

    grad_i W = gradc (|r|/2h - 1)^3 r                                  (Eq. 2; zero beyond 2h)
    s        = -(P_i/rho_i^2 + P_j/rho_j^2)
               + [viscous] 4 xi (mu_i/rho_i)(mu_j/rho_j)/(mu_i + mu_j) (v_ij . r)/(r^2 + eta^2)
    a_i += m_j s grad_i W,  a_j -= m_i s grad_i W                      (Eq. 3, F_ji = -F_ij)
    drho_i += m_j v_ij . grad_i W,  drho_j += m_i v_ij . grad_i W      (Eq. 4)

and differs only in how the two halves reach the particles, which is the paper's subject:

  reftable  (the paper's) each pair once: its record (c_k, G_k), c_k = m_i m_j s gradc (|r|/2h - 1)^3
            so that F_k = c_k r_ij, and G_k = m_i m_j v.gradW, goes to the pair buffer while the owner i
            sums its row;
            then each particle adds its reference-table entries (-F, +G) and divides by its mass.
            No two threads write one address; the order of every sum is fixed by the list, so the
            result is bitwise independent of the thread count.  Phase 1 is a C row kernel
            (_pairrow.h), with an AVX-512 intrinsics version chosen at run time (_pairrow_avx512.h:
            hardware gathers, masked row tail); phase 2 is C too (_pairrow.h: SPH_SUM2, and an AVX-512
            version with gathers, _sum2_avx512_body.h, chosen with phase 1's).  On AVX2 phase 1 has
            an intrinsics version too (_pairrow_avx2.h: partner values by scalar and 128-bit loads
            taken apart in registers, since AVX2's gathers were slower than scalar code on a Zen 3;
            phase 1 about half the portable rows' time there), and phase 2 runs the portable sum
            compiled for AVX2 + FMA (a vector one measured no faster: it waits on its records).
            The records are the method's memory traffic: phase 1 writes them, phase 2 reads them back
            through the table from rows far apart, and past ~1e4 particles in 3D they outgrow the
            caches (1.3 KB per particle as (F, G)).  So a record is the pair's two scalars, half the
            bytes of (F, G): phase 2 rebuilds F_k = c_k r_ij from the owner's position (`own`, one
            int per pair written in order by the table's build; a neighbour's position, in cache),
            with the subtraction and minimum image of phase 1, so the pair's value is phase 1's product
            bitwise (gcc may fuse the AVX2 / AVX-512 row sum's multiply-adds, and the AVX2 build of
            phase 2's sum its multiply-subtracts -- an empty asm that stops it cost float32's phase 2
            6-9 % -- so the owner's and the partner's terms may differ in the last bit: momentum to
            rounding, as before); and it
            prefetches the record and owner of the entry 128 ahead, since the table is read in order
            and its entries are independent loads (without the prefetch the two scattered lines per
            entry cost more than the halved records save).  Interaction at 2e6 particles in 3D:
            -20 % against the (F, G) records of 32 B; memory 1.92 -> 1.44 KB per particle (float32's
            (F, G), 16 B, was tried below AVX-512: phase 2 -20 %, phase 1 +30 %, no faster overall --
            docs/BENCHMARKS.md, section 0.3).  Running
            the phases block by block (phase 2 right after phase 1 of each block of rows, to re-read
            records from the cache) was tried and measured no faster (docs/BENCHMARKS.md, section 3).
            Both phases take two rows (particles) a call, i and i + 1 side by side in one loop: a
            float32 row of ~40 pairs is 3 vectors, too short a loop to hide the gathers' latency and
            the four horizontal sums that end it; two independent rows fill the core (float32
            interaction -5 to -13 %, float64 unchanged; bitwise the same rates).  An empty row
            (most wall particles of a tank) is not paired: the single-row kernel returns zeros for it
            before any set-up.
  atomic    half list, each pair once, the j-half added with `omp atomic`.
  private   half list, each pair once, the j-half added into a thread-private copy of the
            accumulators, reduced over threads afterwards (memory grows with the thread count).
  gather    no pair list: each particle walks its 27 (9) neighbour cells and computes every pair
            from its own side -- twice the arithmetic, no pair storage, fixed order.
  stencil   no pair list either: each particle walks its half stencil (own cell j > i, the later
            neighbour cells) with x-windows on x-sorted cells, each pair once, the partner's half
            into a thread-private accumulator -- the least memory traffic of all (a C kernel,
            _stencil.h, with run-time AVX2 / AVX-512 dispatch; see there for the design).

Optional delta-SPH density diffusion (Molteni & Colagrossi 2009) adds, on fluid-fluid pairs,
drho_i += 2 delta h c0 (m_j/rho_j)(rho_j - rho_i) |grad W| r/(r^2 + eta^2); in `reftable` it is a third
pair buffer H_k, summed with the sign of the pair side and weighted by rho/m.

Physics switches are decided once per call, outside the loops: with zero viscosity the viscous
term is never evaluated, with no gravity no body force is added, with delta = 0 no diffusion; wall-wall pairs are not in the
half list and are skipped by gather; with one mass (one viscosity) for every particle `reftable`'s phase 1 takes i's
for j's instead of gathering it (same_mass / same_mu: the same bits, 2 of float64's 10 partner gathers fewer).  P/rho^2 and mu/rho come precomputed per particle (update
module's EOS pass).  Every kernel is fused over float32/float64 and releases the GIL for one
parallel region per pass, and nothing inside a prange can raise.

Input checks (_checks.pxd, after scipy's cKDTree): before its parallel region every kernel checks
its thread count (1..1024, or OpenMP's maximum if larger), that no array is None, that x, v, acc
are (N, 3) and rho, mass, pr, qm, mu, kind, drho (N,), box and periodic 3 values, consts a dict
with the kernel constants, and the structure of its lists: off and roff (N + 1,) from 0 to at most
the pairs of pj / rev (own and the pair buffers at least as long), the cell list's ustart (M + 1,)
from 0 to N, nbr and nshift (M, 27), and the thread-private work (>= threads, N, 4).  The
ValueError or TypeError names the function and the argument.  These are a few comparisons a call.
These kernels run every step, so the contents of the index arrays are not re-checked (a pass over
the pairs or the cells would be a measurable part of the interaction): the interior of off / roff
/ ustart, the partners in pj, the table's rev and own, the slots in nbr and the counts in nnb must
come from sphcore's builders (pairs.build_half_list, pairs.build_reftable, cells.counting_sort,
cells.cell_neighbours), as Simulation passes them.
"""
import numpy as np
cimport numpy as cnp
from cython.parallel cimport prange, threadid, parallel
from cython cimport floating
from libc.stdint cimport int64_t, int32_t, int8_t
from libc.stdlib cimport malloc, free
from libc.math cimport INFINITY

from ._openmp cimport sphcore_atomic_add_d, sphcore_atomic_add_f
from .kernel cimport Geometry, MinImage, PairConst, delta_s, grad_factor, wendland_w, make_geometry, min_image
from ._checks cimport (check_threads, check_rows, check_shape2, check_axes, check_offsets,
                       check_cells, none_arg, SPHCORE_NBR_WIDTH)

cnp.import_array()

# reftable's kernels: the portable ones, the AVX2 ones or the AVX-512 ones, chosen once per call
ctypedef void (*row_d_t)(const double*, const double*, const double*, const double*, const double*,
                         const double*, const int32_t*, int64_t, int64_t, int64_t, double, double, double,
                         double, int, int, const double*, double*, double*, double*) noexcept nogil
ctypedef void (*row_f_t)(const float*, const float*, const float*, const float*, const float*,
                         const float*, const int32_t*, int64_t, int64_t, int64_t, float, float, float,
                         float, int, int, const double*, float*, float*, float*) noexcept nogil

ctypedef void (*sum2_d_t)(const double*, const int32_t*, const int32_t*, int64_t, int64_t, int64_t, int64_t, int,
                          const double*, const double*, const double*, double, double*, double*) noexcept nogil
ctypedef void (*sum2_f_t)(const float*, const int32_t*, const int32_t*, int64_t, int64_t, int64_t, int64_t, int,
                          const double*, const float*, const float*, float, float*, float*) noexcept nogil

ctypedef void (*row2_d_t)(const double*, const double*, const double*, const double*, const double*,
                          const double*, const int32_t*, int64_t, int64_t, int64_t, int64_t, double, double,
                          double, double, int, int, const double*, double*, double*, double*) noexcept nogil
ctypedef void (*row2_f_t)(const float*, const float*, const float*, const float*, const float*,
                          const float*, const int32_t*, int64_t, int64_t, int64_t, int64_t, float, float, float,
                          float, int, int, const double*, float*, float*, float*) noexcept nogil
ctypedef void (*sum22_d_t)(const double*, const int32_t*, const int32_t*, int64_t, int64_t, int64_t, int64_t,
                           int64_t, int, const double*, const double*, const double*, const double*, double*,
                           double*) noexcept nogil
ctypedef void (*sum22_f_t)(const float*, const int32_t*, const int32_t*, int64_t, int64_t, int64_t, int64_t,
                           int64_t, int, const double*, const float*, const float*, const float*, float*,
                           float*) noexcept nogil

cdef extern from "_pairrow.h" nogil:
    enum:
        SPH_ROW_VISCOUS
        SPH_ROW_SAME_MASS
        SPH_ROW_SAME_MU
    ctypedef struct sphcore_row_kernels:
        row_d_t row_d
        row_f_t row_f
        sum2_d_t sum2_d
        sum2_f_t sum2_f
        row2_d_t row2_d
        row2_f_t row2_f
        sum22_d_t sum22_d
        sum22_f_t sum22_f
    sphcore_row_kernels sphcore_row_kernels_for(int isa) noexcept

cdef extern from "_stencil.h" nogil:
    ctypedef struct sph_stencil_const:
        double inv2h, gradc, eta2, xi4, delta2hc0, cut2, window
        double g[3]
        double L[3]
        int viscous, gravity, diffusion, walls
        int planar
    int sphcore_stencil_isa() noexcept
    int sphcore_row_isa() noexcept
    int sphcore_stencil_d(int isa, int64_t n, int64_t m, const double* x, const double* v, const double* rho,
                          const double* mass, const double* pr, const double* qm, const double* mu,
                          const int8_t* kind, const int64_t* ukeys, int64_t ncx, const int64_t* ustart,
                          const int32_t* nbr, const int32_t* nnb,
                          const int8_t* nshift, const sph_stencil_const* c, double* work, double* scratch,
                          double* acc, double* drho, int threads) noexcept
    int sphcore_stencil_f(int isa, int64_t n, int64_t m, const float* x, const float* v, const float* rho,
                          const float* mass, const float* pr, const float* qm, const float* mu,
                          const int8_t* kind, const int64_t* ukeys, int64_t ncx, const int64_t* ustart,
                          const int32_t* nbr, const int32_t* nnb,
                          const int8_t* nshift, const sph_stencil_const* c, float* work, float* scratch,
                          float* acc, float* drho, int threads) noexcept

from .pairs import ISAS as STENCIL_ISAS, isa_index   # one definition of the variants, shared with the list build


def stencil_isa():
    """The best instruction set of the stencil kernel on this CPU: 'generic', 'avx2' or 'avx512'."""
    return STENCIL_ISAS[sphcore_stencil_isa()]


def row_isa(cap=None, rows=None):
    """The instruction set reftable's row kernels (both phases) run: `rows` if given (one of STENCIL_ISAS,
    capped at the CPU's), else their default capped at `cap` (the cell walk's cap, None: none).  The
    default is stencil_isa(), except 'avx2' on AMD's AVX-512 cores, whose hardware gathers make the
    AVX-512 rows the slower (_stencil.h)."""
    return STENCIL_ISAS[_row_isa_index(cap, rows)]


cdef int _row_isa_index(cap, rows, what="row_isa") except -1:
    """row_isa()'s answer as sphcore_stencil_isa()'s number (the row kernels' table takes it); a bad `rows`
    is a ValueError that names `what`, the caller's name."""
    if rows is not None:
        return isa_index(rows, what)
    return min(sphcore_row_isa(), isa_index(cap))


cdef PairConst _const(dict c, str fn="interaction") except *:
    try:
        return _const_of(c)
    except KeyError as e:
        raise ValueError(f"{fn}: consts lacks the kernel constant {e.args[0]!r}") from None
    except (TypeError, IndexError) as e:
        raise TypeError(f"{fn}: consts holds a wrong kind of value ({e}); g must be 3 numbers") from None


cdef PairConst _const_of(dict c) except *:
    cdef PairConst pc
    cdef int a
    pc.inv2h = c["inv2h"]
    pc.gradc = c["gradc"]
    pc.eta2 = c["eta2"]
    pc.xi4 = c["xi4"]
    pc.viscous = 1 if c["viscous"] else 0
    pc.gravity = 1 if c["gravity"] else 0
    pc.diffusion = 1 if c.get("delta", 0.0) > 0 else 0
    pc.delta2hc0 = 2.0 * c.get("delta", 0.0) * c.get("h", 0.0) * c.get("c0", 0.0)
    for a in range(3):
        pc.g[a] = c["g"][a]
    return pc


cdef inline void _pair(floating vxi, floating vyi, floating vzi, floating pri, floating qmi, floating mui,
                       int fluid_i, const floating* v, const floating* pr, const floating* qm, const floating* mu,
                       const int8_t* kind, Py_ssize_t j, floating dx, floating dy, floating dz,
                       floating r2, const PairConst* pc, floating* sf, floating* fd, floating* dd) noexcept nogil:
    """The pair terms of (i, j); particle i's values come in as scalars (loaded once per row).
    OUT sf: s * gradc (q-1)^3 (a_i += m_j sf r_ij); fd: v_ij . grad_i W (drho_i += m_j fd);
    dd: density-diffusion factor, symmetric in i and j (drho_i += dd m_j/rho_j (rho_j - rho_i)),
    -2 delta h c0 (grad W . r_ij / r^2) for fluid-fluid pairs, 0 otherwise or when delta-SPH is off."""
    cdef floating fk = grad_factor(r2, <floating> pc.inv2h, <floating> pc.gradc)
    cdef floating vr = (vxi - v[3 * j]) * dx + (vyi - v[3 * j + 1]) * dy + (vzi - v[3 * j + 2]) * dz
    cdef floating s = -(pri + pr[j])
    cdef floating musum
    if pc.viscous:
        musum = mui + mu[j]
        if musum > 0:
            s = s + (<floating> pc.xi4) * qmi * qm[j] * vr / (musum * (r2 + <floating> pc.eta2))
    sf[0] = fk * s
    fd[0] = fk * vr
    dd[0] = 0
    if pc.diffusion and fluid_i and kind[j] == 0:
        dd[0] = -(<floating> pc.delta2hc0) * fk * r2 / (r2 + <floating> pc.eta2)


cdef int _check_particles(str fn, const floating[:, ::1] x, const floating[:, ::1] v, const floating[::1] rho,
                          const floating[::1] mass, const floating[::1] pr, const floating[::1] qm,
                          const floating[::1] mu, const int8_t[::1] kind, floating[:, ::1] acc, floating[::1] drho,
                          box, periodic, int threads) except -1:
    """Every kernel's particle arrays against n = len(x) rows, (n, 3) for the vectors; box, periodic; threads."""
    cdef Py_ssize_t n = x.shape[0]
    check_threads(fn, threads)
    check_shape2(fn, "x", n, x.shape[1], n, 3)
    check_shape2(fn, "v", v.shape[0], v.shape[1], n, 3)
    check_rows(fn, "rho", rho.shape[0], n)
    check_rows(fn, "mass", mass.shape[0], n)
    check_rows(fn, "pr", pr.shape[0], n)
    check_rows(fn, "qm", qm.shape[0], n)
    check_rows(fn, "mu", mu.shape[0], n)
    check_rows(fn, "kind", kind.shape[0], n)
    check_shape2(fn, "acc", acc.shape[0], acc.shape[1], n, 3)
    check_rows(fn, "drho", drho.shape[0], n)
    check_axes(fn, "box", box)
    return check_axes(fn, "periodic", periodic)


cdef inline void _body_force(floating* acc, const int8_t* kind, Py_ssize_t i, const PairConst* pc) noexcept nogil:
    if pc.gravity and kind[i] == 0:
        acc[3 * i] += <floating> pc.g[0]
        acc[3 * i + 1] += <floating> pc.g[1]
        acc[3 * i + 2] += <floating> pc.g[2]


def reftable(x, v, rho, mass, pr, qm, mu, kind, off, pj, roff, rev, own, fbuf, hbuf, box, periodic, consts, acc,
             drho, threads, isa=None, same_mass=None, same_mu=None, reach=-1.0):
    """The paper's reference-table summation.
    IN  x, v (N, 3); mass, pr = P/rho^2, qm = mu/rho, mu, kind (N,); off/pj half list; roff/rev table,
        own (n_pairs,) each pair's owner (pairs.build_reftable).
    WORK fbuf (>= n_pairs, 2) the pair records (c, m_i m_j v_ij . grad W), F_ij = c r_ij: one record of
         16 bytes (float64) per pair, read back by phase 2 through the table; hbuf (>= n_pairs,) the density-diffusion
         pair term H_k = m_i m_j dd (rho_j - rho_i)/(rho_i rho_j) (only read when delta-SPH is on):
         rho_i H_k / m_i goes to i and -rho_j H_k / m_j to j.
    OUT acc (N, 3) dv/dt, drho (N,) drho/dt.
    isa: the instruction set of both phases, None (row_isa(): the fastest on this CPU) or one of STENCIL_ISAS
    (capped at the CPU's); avx512 has its own kernels (_pairrow_avx512.h), avx2 its row kernel (_pairrow_avx2.h)
    and the portable sum compiled for AVX2 + FMA, generic the portable ones as built.
    same_mass / same_mu: whether every particle has mass[0] / mu[0] (phase 1 then loads no partner's
    value: SPH_ROW_SAME_MASS / _MU in _pairrow.h). None: checked here; a caller that knows (Simulation
    keeps the answer, masses and viscosities do not change) passes it -- True must be true.
    reach: an upper bound of the distance of every listed pair now (Simulation: list cutoff + skin, each
    particle having moved less than half the skin), positions wrapped into the box on periodic axes; a
    row whose particle is farther than reach from every periodic face then skips the minimum image (none
    of its pairs crosses a face, so the plain difference is the minimum image, bitwise) -- a periodic box
    spent ~40 % of its interaction in those selects.  Negative (the default): the minimum image on every
    row.
    Checked: shapes, and off / roff from 0 to the same pair count; not the partners in pj nor the
    table's entries (see the module's docstring)."""
    if x is None:
        none_arg("reftable", "x")
    return _reftable(x, v, rho, mass, pr, qm, mu, kind, off, pj, roff, rev, own, fbuf, hbuf, box, periodic, consts,
                     acc, drho, threads, isa, same_mass, same_mu, reach)


def _reftable(const floating[:, ::1] x not None, const floating[:, ::1] v not None,
              const floating[::1] rho not None, const floating[::1] mass not None,
              const floating[::1] pr not None, const floating[::1] qm not None, const floating[::1] mu not None,
              const int8_t[::1] kind not None, const int64_t[::1] off not None, const int32_t[::1] pj not None,
              const int64_t[::1] roff not None, const int32_t[::1] rev not None, const int32_t[::1] own not None,
              floating[:, ::1] fbuf not None, floating[::1] hbuf not None, box, periodic, dict consts not None,
              floating[:, ::1] acc not None, floating[::1] drho not None, int threads, isa=None, same_mass=None,
              same_mu=None, double reach=-1.0):
    """reftable()'s fused kernel (reftable() turns None for x, which picks the specialization, into a named
    error)."""
    _check_particles("reftable", x, v, rho, mass, pr, qm, mu, kind, acc, drho, box, periodic, threads)
    cdef sphcore_row_kernels kern = sphcore_row_kernels_for(_row_isa_index(None, isa, "reftable"))
    cdef row_d_t row_d = kern.row_d          # phase 1's row kernel
    cdef row_f_t row_f = kern.row_f
    cdef sum2_d_t sum2_d = kern.sum2_d       # phase 2's
    cdef sum2_f_t sum2_f = kern.sum2_f
    cdef row2_d_t row2_d = kern.row2_d       # two rows a call
    cdef row2_f_t row2_f = kern.row2_f
    cdef sum22_d_t sum22_d = kern.sum22_d
    cdef sum22_f_t sum22_f = kern.sum22_f
    cdef Geometry geo = make_geometry(box, periodic, 0.0)
    cdef PairConst pc = _const(consts, "reftable")
    cdef MinImage mim = min_image(&geo)
    cdef Py_ssize_t n = x.shape[0], i, j, k, h
    cdef Py_ssize_t nh = (n + 1) // 2
    cdef floating xi, yi, zi, vxi, vyi, vzi, pri, qmi, mui
    cdef int fluid_i
    cdef floating dd, dx, dy, dz, r2, sf, fd, mi, mm, fx, fy, fz, g, c
    cdef floating ax, ay, az, dr, inv_m
    check_offsets("reftable", "off", off, n, pj.shape[0], "len(pj)", False)
    check_offsets("reftable", "roff", roff, n, off[n], "off[-1]", True)
    if rev.shape[0] < off[n] or own.shape[0] < off[n]:
        raise ValueError(f"reftable: inconsistent list/table for {n} particles: rev and own must hold the "
                         f"off[-1] = {off[n]} pairs, got {rev.shape[0]} and {own.shape[0]}")
    if n == 0:
        return
    if fbuf.shape[1] != 2 or fbuf.shape[0] < off[n]:
        raise ValueError(f"reftable: fbuf must have shape (>= {off[n]}, 2), got ({fbuf.shape[0]}, {fbuf.shape[1]})")
    if pc.diffusion and hbuf.shape[0] < off[n]:
        raise ValueError(f"reftable: hbuf must hold >= {off[n]} values with delta-SPH, got {hbuf.shape[0]}")
    cdef const floating* xp = &x[0, 0]
    cdef const floating* vp = &v[0, 0]
    cdef const floating* mp = &mass[0]
    cdef const floating* rhop = &rho[0]
    cdef const floating* prp = &pr[0]
    cdef const floating* qmp = &qm[0]
    cdef const floating* mup = &mu[0]
    cdef const int8_t* kp = &kind[0]
    cdef const int64_t* offp = &off[0]
    cdef const int32_t* pjp = &pj[0] if pj.shape[0] > 0 else NULL
    cdef const int64_t* roffp = &roff[0]
    cdef const int32_t* revp = &rev[0] if rev.shape[0] > 0 else NULL
    cdef const int32_t* ownp = &own[0] if own.shape[0] > 0 else NULL
    cdef floating* fb = &fbuf[0, 0] if fbuf.shape[0] > 0 else NULL
    cdef floating* hb = &hbuf[0] if hbuf.shape[0] > 0 else NULL
    cdef floating hh, hs
    cdef floating* ap = &acc[0, 0]
    cdef floating* dp = &drho[0]
    cdef int permask = geo.periodic[0] + 2 * geo.periodic[1] + 4 * geo.periodic[2]
    # rows farther than reach from every periodic face: no minimum image (a margin of 1e-5 of the box
    # over reach covers roundings, float32 included); the interior, per axis, is (lo, hi)
    cdef floating lo[3]
    cdef floating hi[3]
    cdef int a, pm0, pm1
    for a in range(3):
        if not geo.periodic[a]:
            lo[a] = -INFINITY
            hi[a] = INFINITY
        elif reach >= 0:
            lo[a] = <floating> (reach + 1e-5 * geo.box[a])
            hi[a] = <floating> (geo.box[a] - reach - 1e-5 * geo.box[a])
        else:                   # no interior: the minimum image on every row
            lo[a] = INFINITY
            hi[a] = -INFINITY
    if same_mass is None:
        same_mass = bool((np.asarray(mass) == mass[0]).all())
    if same_mu is None:
        same_mu = bool((np.asarray(mu) == mu[0]).all())
    cdef int flags = ((SPH_ROW_VISCOUS if pc.viscous else 0) | (SPH_ROW_SAME_MASS if same_mass else 0)
                      | (SPH_ROW_SAME_MU if same_mu else 0))
    # both phases' dynamic chunks: 512 row pairs, fewer in a small run so that each thread takes at
    # least 8 (a chunk of 512 is a tenth of a 1e4-particle run's rows at 2 threads: the last one decides),
    # but no fewer than 16 (below 128 row pairs a thread, fewer chunks: Simulation runs its smallest
    # scenes on fewer threads anyway)
    cdef Py_ssize_t chunk = max(16, min(512, nh // (8 * max(threads, 1))))
    with nogil:
        if not pc.diffusion:
            # phase 1 (common case): the C row kernels, rows two at a time (i, i + 1: one call
            # interleaves them, _pairrow_avx512_body.h), same arithmetic per row.  Dynamic chunks
            # (`chunk` row pairs), not guided: guided hands each thread half of what is left, so the
            # two threads work far apart; neighbouring chunks share partners' lines in the caches
            # (Zen 3, 2 threads, both phases, chunks of 512 side by side with guided: 3D dam break -6
            # to -11 %, periodic box of 1e5 -2 to -5 %; the rates do not depend on the schedule)
            for h in prange(nh, schedule="dynamic", chunksize=chunk, num_threads=threads):
                i = 2 * h
                if i + 1 < n and offp[i] < offp[i + 1] < offp[i + 2]:   # (an empty row goes alone)
                    pm0 = _row_periodic(xp, i, permask, lo, hi) | _row_periodic(xp, i + 1, permask, lo, hi)
                    if floating is double:
                        row2_d(xp, vp, mp, prp, qmp, mup, pjp, offp[i], offp[i + 1], offp[i + 2], i, pc.inv2h,
                               pc.gradc, pc.eta2, pc.xi4, flags, pm0, geo.box, fb, ap + 3 * i, dp + i)
                    else:
                        row2_f(xp, vp, mp, prp, qmp, mup, pjp, offp[i], offp[i + 1], offp[i + 2], i,
                               <float> pc.inv2h, <float> pc.gradc, <float> pc.eta2, <float> pc.xi4, flags,
                               pm0, geo.box, fb, ap + 3 * i, dp + i)
                else:
                    for j in range(i, i + 2 if i + 1 < n else n):
                        pm1 = _row_periodic(xp, j, permask, lo, hi)
                        if floating is double:
                            row_d(xp, vp, mp, prp, qmp, mup, pjp, offp[j], offp[j + 1], j, pc.inv2h, pc.gradc,
                                  pc.eta2, pc.xi4, flags, pm1, geo.box, fb, ap + 3 * j, dp + j)
                        else:
                            row_f(xp, vp, mp, prp, qmp, mup, pjp, offp[j], offp[j + 1], j, <float> pc.inv2h,
                                  <float> pc.gradc, <float> pc.eta2, <float> pc.xi4, flags, pm1,
                                  geo.box, fb, ap + 3 * j, dp + j)
        # phase 1: every pair once, into the pair buffers; the owner i sums its own row
        for i in prange(n if pc.diffusion else 0, schedule="guided", num_threads=threads):
            mi = mp[i]
            xi = xp[3 * i]; yi = xp[3 * i + 1]; zi = xp[3 * i + 2]
            vxi = vp[3 * i]; vyi = vp[3 * i + 1]; vzi = vp[3 * i + 2]
            pri = prp[i]; qmi = qmp[i]; mui = mup[i]; fluid_i = kp[i] == 0
            dx = 0; dy = 0; dz = 0; sf = 0; fd = 0; dd = 0  # assigned here so Cython makes them thread-private
            hh = 0
            hs = 0
            ax = 0
            ay = 0
            az = 0
            dr = 0
            for k in range(offp[i], offp[i + 1]):
                j = pjp[k]
                r2 = delta_s(xi, yi, zi, xp, j, &mim, &dx, &dy, &dz)
                _pair(vxi, vyi, vzi, pri, qmi, mui, fluid_i, vp, prp, qmp, mup, kp, j, dx, dy, dz, r2, &pc, &sf, &fd, &dd)
                mm = mi * mp[j]
                c = mm * sf
                fx = c * dx
                fy = c * dy
                fz = c * dz
                g = mm * fd
                fb[2 * k] = c
                fb[2 * k + 1] = g
                if pc.diffusion:
                    hh = mm * dd * (rhop[j] - rhop[i]) / (rhop[i] * rhop[j])
                    hb[k] = hh
                    hs = hs + hh
                ax = ax + fx
                ay = ay + fy
                az = az + fz
                dr = dr + g
            ap[3 * i] = ax
            ap[3 * i + 1] = ay
            ap[3 * i + 2] = az
            dp[i] = dr + rhop[i] * hs
        # phase 2: each particle adds the pairs it is the second member of, through the table; dynamic
        # chunks, since table lengths vary (wall particles are the second member of few pairs), of
        # `chunk` particle pairs as phase 1's (two particles a call, as phase 1's rows)
        for h in prange(nh, schedule="dynamic", chunksize=chunk, num_threads=threads):
            i = 2 * h
            if i + 1 < n and roffp[i] < roffp[i + 1] < roffp[i + 2]:
                pm0 = _row_periodic(xp, i, permask, lo, hi) | _row_periodic(xp, i + 1, permask, lo, hi)
                if floating is double:
                    sum22_d(xp, revp, ownp, roffp[i], roffp[i + 1], roffp[i + 2], roffp[n], i, pm0, geo.box,
                            fb, hb if pc.diffusion else NULL, rhop + i, ap + 3 * i, dp + i)
                else:
                    sum22_f(xp, revp, ownp, roffp[i], roffp[i + 1], roffp[i + 2], roffp[n], i, pm0, geo.box,
                            fb, hb if pc.diffusion else NULL, rhop + i, ap + 3 * i, dp + i)
            else:
                for j in range(i, i + 2 if i + 1 < n else n):
                    pm1 = _row_periodic(xp, j, permask, lo, hi)
                    if floating is double:
                        sum2_d(xp, revp, ownp, roffp[j], roffp[j + 1], roffp[n], j, pm1, geo.box, fb,
                               hb if pc.diffusion else NULL, rhop[j], ap + 3 * j, dp + j)
                    else:
                        sum2_f(xp, revp, ownp, roffp[j], roffp[j + 1], roffp[n], j, pm1, geo.box, fb,
                               hb if pc.diffusion else NULL, rhop[j], ap + 3 * j, dp + j)
            for j in range(i, i + 2 if i + 1 < n else n):
                inv_m = 1 / mp[j]
                ap[3 * j] = ap[3 * j] * inv_m
                ap[3 * j + 1] = ap[3 * j + 1] * inv_m
                ap[3 * j + 2] = ap[3 * j + 2] * inv_m
                dp[j] = dp[j] * inv_m
                _body_force(ap, kp, j, &pc)


cdef inline int _row_periodic(const floating* x, Py_ssize_t i, int permask, const floating* lo,
                              const floating* hi) noexcept nogil:
    """permask, or 0 when particle i lies strictly inside (lo, hi) on every axis (reftable's `reach`)."""
    if (lo[0] < x[3 * i] < hi[0]) and (lo[1] < x[3 * i + 1] < hi[1]) and (lo[2] < x[3 * i + 2] < hi[2]):
        return 0
    return permask


cdef inline void _atomic_add(floating* p, floating val) noexcept nogil:
    if floating is double:
        sphcore_atomic_add_d(p, val)
    else:
        sphcore_atomic_add_f(p, val)


def atomic(x, v, rho, mass, pr, qm, mu, kind, off, pj, box, periodic, consts, acc, drho, threads):
    """Half list, each pair once, the partner's half through `omp atomic` adds.
    IN as reftable (no table, no buffers); OUT acc (N, 3), drho (N,)."""
    if x is None:
        none_arg("atomic", "x")
    return _atomic(x, v, rho, mass, pr, qm, mu, kind, off, pj, box, periodic, consts, acc, drho, threads)


def _atomic(const floating[:, ::1] x not None, const floating[:, ::1] v not None, const floating[::1] rho not None,
            const floating[::1] mass not None, const floating[::1] pr not None, const floating[::1] qm not None,
            const floating[::1] mu not None, const int8_t[::1] kind not None, const int64_t[::1] off not None,
            const int32_t[::1] pj not None, box, periodic, dict consts not None, floating[:, ::1] acc not None,
            floating[::1] drho not None, int threads):
    """atomic()'s fused kernel (atomic() turns None for x, which picks the specialization, into a named error)."""
    _check_particles("atomic", x, v, rho, mass, pr, qm, mu, kind, acc, drho, box, periodic, threads)
    check_offsets("atomic", "off", off, x.shape[0], pj.shape[0], "len(pj)", False)
    cdef Geometry geo = make_geometry(box, periodic, 0.0)
    cdef PairConst pc = _const(consts, "atomic")
    cdef MinImage mim = min_image(&geo)
    cdef Py_ssize_t n = x.shape[0], i, j, k
    cdef floating xi, yi, zi, vxi, vyi, vzi, pri, qmi, mui
    cdef int fluid_i
    cdef floating dd, dx, dy, dz, r2, sf, fd, mi, mj, ax, ay, az, dr, cj
    if n == 0:
        return
    cdef const floating* xp = &x[0, 0]
    cdef const floating* vp = &v[0, 0]
    cdef const floating* mp = &mass[0]
    cdef const floating* rhop = &rho[0]
    cdef const floating* prp = &pr[0]
    cdef const floating* qmp = &qm[0]
    cdef const floating* mup = &mu[0]
    cdef const int8_t* kp = &kind[0]
    cdef const int64_t* offp = &off[0]
    cdef const int32_t* pjp = &pj[0] if pj.shape[0] > 0 else NULL
    cdef floating* ap = &acc[0, 0]
    cdef floating* dp = &drho[0]
    with nogil:
        for i in prange(n, schedule="static", num_threads=threads):
            ap[3 * i] = 0
            ap[3 * i + 1] = 0
            ap[3 * i + 2] = 0
            dp[i] = 0
        for i in prange(n, schedule="guided", num_threads=threads):
            mi = mp[i]
            xi = xp[3 * i]; yi = xp[3 * i + 1]; zi = xp[3 * i + 2]
            vxi = vp[3 * i]; vyi = vp[3 * i + 1]; vzi = vp[3 * i + 2]
            pri = prp[i]; qmi = qmp[i]; mui = mup[i]; fluid_i = kp[i] == 0
            dx = 0; dy = 0; dz = 0; sf = 0; fd = 0; dd = 0  # assigned here so Cython makes them thread-private
            ax = 0
            ay = 0
            az = 0
            dr = 0
            for k in range(offp[i], offp[i + 1]):
                j = pjp[k]
                r2 = delta_s(xi, yi, zi, xp, j, &mim, &dx, &dy, &dz)
                _pair(vxi, vyi, vzi, pri, qmi, mui, fluid_i, vp, prp, qmp, mup, kp, j, dx, dy, dz, r2, &pc, &sf, &fd, &dd)
                mj = mp[j]
                ax = ax + mj * sf * dx
                ay = ay + mj * sf * dy
                az = az + mj * sf * dz
                dr = dr + mj * fd
                cj = mi * sf
                _atomic_add(&ap[3 * j], -cj * dx)
                _atomic_add(&ap[3 * j + 1], -cj * dy)
                _atomic_add(&ap[3 * j + 2], -cj * dz)
                if pc.diffusion:
                    dr = dr + dd * mj / rhop[j] * (rhop[j] - rhop[i])
                    _atomic_add(&dp[j], mi * fd + dd * mi / rhop[i] * (rhop[i] - rhop[j]))
                else:
                    _atomic_add(&dp[j], mi * fd)
            _atomic_add(&ap[3 * i], ax)
            _atomic_add(&ap[3 * i + 1], ay)
            _atomic_add(&ap[3 * i + 2], az)
            _atomic_add(&dp[i], dr)
        for i in prange(n, schedule="static", num_threads=threads):
            _body_force(ap, kp, i, &pc)


def private(x, v, rho, mass, pr, qm, mu, kind, off, pj, box, periodic, consts, work, acc, drho, threads):
    """Half list, each pair once, both halves into thread-private accumulators, then reduced.
    IN as atomic; WORK work (>= threads, N, 4) (thread t accumulates into work[t]); OUT acc (N, 3), drho (N,)."""
    if x is None:
        none_arg("private", "x")
    return _private(x, v, rho, mass, pr, qm, mu, kind, off, pj, box, periodic, consts, work, acc, drho, threads)


def _private(const floating[:, ::1] x not None, const floating[:, ::1] v not None, const floating[::1] rho not None,
             const floating[::1] mass not None, const floating[::1] pr not None, const floating[::1] qm not None,
             const floating[::1] mu not None, const int8_t[::1] kind not None, const int64_t[::1] off not None,
             const int32_t[::1] pj not None, box, periodic, dict consts not None,
             floating[:, :, ::1] work not None, floating[:, ::1] acc not None, floating[::1] drho not None,
             int threads):
    """private()'s fused kernel (private() turns None for x, which picks the specialization, into a named
    error)."""
    _check_particles("private", x, v, rho, mass, pr, qm, mu, kind, acc, drho, box, periodic, threads)
    check_offsets("private", "off", off, x.shape[0], pj.shape[0], "len(pj)", False)
    # each thread writes work[threadid()], threadid() < threads: fewer planes than threads wrote past the block
    if work.shape[0] < threads or work.shape[1] != x.shape[0] or work.shape[2] != 4:
        raise ValueError(f"private: work must have shape (>= {threads}, {x.shape[0]}, 4), "
                         f"got ({work.shape[0]}, {work.shape[1]}, {work.shape[2]})")
    cdef Geometry geo = make_geometry(box, periodic, 0.0)
    cdef PairConst pc = _const(consts, "private")
    cdef MinImage mim = min_image(&geo)
    cdef Py_ssize_t n = x.shape[0], i, j, k, t
    cdef int nt = work.shape[0], tid
    cdef floating xi, yi, zi, vxi, vyi, vzi, pri, qmi, mui
    cdef int fluid_i
    cdef floating dd, dx, dy, dz, r2, sf, fd, mi, mj, ax, ay, az, dr, cj
    cdef floating* w
    if n == 0:
        return
    cdef const floating* xp = &x[0, 0]
    cdef const floating* vp = &v[0, 0]
    cdef const floating* mp = &mass[0]
    cdef const floating* rhop = &rho[0]
    cdef const floating* prp = &pr[0]
    cdef const floating* qmp = &qm[0]
    cdef const floating* mup = &mu[0]
    cdef const int8_t* kp = &kind[0]
    cdef const int64_t* offp = &off[0]
    cdef const int32_t* pjp = &pj[0] if pj.shape[0] > 0 else NULL
    cdef floating* wp = &work[0, 0, 0]
    cdef floating* ap = &acc[0, 0]
    cdef floating* dp = &drho[0]
    with nogil:
        for i in prange(n, schedule="static", num_threads=threads):
            for t in range(nt):
                wp[4 * (t * n + i)] = 0
                wp[4 * (t * n + i) + 1] = 0
                wp[4 * (t * n + i) + 2] = 0
                wp[4 * (t * n + i) + 3] = 0
        for i in prange(n, schedule="guided", num_threads=threads):
            tid = threadid()
            w = wp + 4 * n * tid
            mi = mp[i]
            xi = xp[3 * i]; yi = xp[3 * i + 1]; zi = xp[3 * i + 2]
            vxi = vp[3 * i]; vyi = vp[3 * i + 1]; vzi = vp[3 * i + 2]
            pri = prp[i]; qmi = qmp[i]; mui = mup[i]; fluid_i = kp[i] == 0
            dx = 0; dy = 0; dz = 0; sf = 0; fd = 0; dd = 0  # assigned here so Cython makes them thread-private
            ax = 0
            ay = 0
            az = 0
            dr = 0
            for k in range(offp[i], offp[i + 1]):
                j = pjp[k]
                r2 = delta_s(xi, yi, zi, xp, j, &mim, &dx, &dy, &dz)
                _pair(vxi, vyi, vzi, pri, qmi, mui, fluid_i, vp, prp, qmp, mup, kp, j, dx, dy, dz, r2, &pc, &sf, &fd, &dd)
                mj = mp[j]
                ax = ax + mj * sf * dx
                ay = ay + mj * sf * dy
                az = az + mj * sf * dz
                dr = dr + mj * fd
                cj = mi * sf
                w[4 * j] -= cj * dx
                w[4 * j + 1] -= cj * dy
                w[4 * j + 2] -= cj * dz
                w[4 * j + 3] += mi * fd
                if pc.diffusion:
                    dr = dr + dd * mj / rhop[j] * (rhop[j] - rhop[i])
                    w[4 * j + 3] += dd * mi / rhop[i] * (rhop[i] - rhop[j])
            w[4 * i] += ax
            w[4 * i + 1] += ay
            w[4 * i + 2] += az
            w[4 * i + 3] += dr
        for i in prange(n, schedule="static", num_threads=threads):
            ax = 0
            ay = 0
            az = 0
            dr = 0
            for t in range(nt):
                ax = ax + wp[4 * (t * n + i)]
                ay = ay + wp[4 * (t * n + i) + 1]
                az = az + wp[4 * (t * n + i) + 2]
                dr = dr + wp[4 * (t * n + i) + 3]
            ap[3 * i] = ax
            ap[3 * i + 1] = ay
            ap[3 * i + 2] = az
            dp[i] = dr
            _body_force(ap, kp, i, &pc)


def gather(x, v, rho, mass, pr, qm, mu, kind, ustart, nbr, nnb, nshift, box, periodic, support, consts, acc, drho,
           threads):
    """Every pair computed from both sides, straight from the cell list; no pair storage.
    Per particle the candidates of its 27 (9) cells are first compacted branch-free into a
    thread-private neighbour buffer, then the pair terms run over real neighbours only (a branch
    on r < 2h per candidate mispredicts for most of them).
    IN cells: ustart (M + 1,), nbr (M, 27), nnb (M,), nshift (M, 27) periodic image codes; support = 2h.
    OUT acc (N, 3), drho (N,)."""
    if x is None:
        none_arg("gather", "x")
    return _gather(x, v, rho, mass, pr, qm, mu, kind, ustart, nbr, nnb, nshift, box, periodic, support, consts, acc,
                   drho, threads)


def _gather(const floating[:, ::1] x not None, const floating[:, ::1] v not None, const floating[::1] rho not None,
            const floating[::1] mass not None, const floating[::1] pr not None, const floating[::1] qm not None,
            const floating[::1] mu not None, const int8_t[::1] kind not None, const int64_t[::1] ustart not None,
            const int32_t[:, ::1] nbr not None, const int32_t[::1] nnb not None,
            const int8_t[:, ::1] nshift not None, box, periodic, double support, dict consts not None,
            floating[:, ::1] acc not None, floating[::1] drho not None, int threads):
    """gather()'s fused kernel (gather() turns None for x, which picks the specialization, into a named error)."""
    _check_particles("gather", x, v, rho, mass, pr, qm, mu, kind, acc, drho, box, periodic, threads)
    check_cells("gather", nnb.shape[0], ustart, nbr, x.shape[0])
    check_shape2("gather", "nshift", nshift.shape[0], nshift.shape[1], nnb.shape[0], SPHCORE_NBR_WIDTH)
    cdef Geometry geo = make_geometry(box, periodic, support)
    cdef PairConst pc = _const(consts, "gather")
    cdef MinImage mim = min_image(&geo)
    cdef Py_ssize_t n = x.shape[0], m = nnb.shape[0], s, i, j, q, c, t
    cdef floating xi, yi, zi, vxi, vyi, vzi, pri, qmi, mui
    cdef int fluid_i
    cdef floating dd, dx, dy, dz, r2, sf, fd, mj, ax, ay, az, dr
    cdef floating cut2 = <floating> geo.cut2
    cdef int wall_i, keep
    cdef int64_t cnt
    cdef int32_t* nbuf
    if n == 0:
        return
    counts = np.diff(np.asarray(ustart))
    nb_np = np.asarray(nbr)
    cdef int64_t maxcand = int(np.where(nb_np >= 0, counts[np.maximum(nb_np, 0)], 0).sum(axis=1).max()) + 1
    cdef const floating* xp = &x[0, 0]
    cdef const floating* vp = &v[0, 0]
    cdef const floating* mp = &mass[0]
    cdef const floating* rhop = &rho[0]
    cdef const floating* prp = &pr[0]
    cdef const floating* qmp = &qm[0]
    cdef const floating* mup = &mu[0]
    cdef const int8_t* kp = &kind[0]
    cdef const int64_t* up = &ustart[0]
    cdef const int32_t* nb = &nbr[0, 0]
    cdef const int32_t* nn = &nnb[0]
    cdef floating* ap = &acc[0, 0]
    cdef floating* dp = &drho[0]
    cdef int failed[1]   # a C array is shared between the threads (a scalar would be private)
    failed[0] = 0
    cdef const int8_t* nsp = &nshift[0, 0]
    cdef floating Lx = <floating> geo.pbox[0], Ly = <floating> geo.pbox[1], Lz = <floating> geo.pbox[2]
    cdef floating xs, ys, zs
    cdef int code
    cdef int8_t* nimg
    with nogil, parallel(num_threads=threads):
        nbuf = <int32_t*> malloc(maxcand * sizeof(int32_t))
        nimg = <int8_t*> malloc(maxcand * sizeof(int8_t))
        if nbuf == NULL or nimg == NULL:
            failed[0] = 1
        for s in prange(m, schedule="guided"):
            if nbuf == NULL or nimg == NULL:
                continue
            for i in range(up[s], up[s + 1]):
                wall_i = kp[i] != 0
                xi = xp[3 * i]; yi = xp[3 * i + 1]; zi = xp[3 * i + 2]
                vxi = vp[3 * i]; vyi = vp[3 * i + 1]; vzi = vp[3 * i + 2]
                pri = prp[i]; qmi = qmp[i]; mui = mup[i]; fluid_i = kp[i] == 0
                dx = 0; dy = 0; dz = 0; sf = 0; fd = 0; dd = 0  # assigned here so Cython makes them thread-private
                cnt = 0
                for q in range(nn[s]):
                    c = nb[27 * s + q]
                    code = nsp[27 * s + q]          # the cell's periodic image: shift i, not each pair
                    xs = xi + (code % 3 - 1) * Lx
                    ys = yi + ((code // 3) % 3 - 1) * Ly
                    zs = zi + (code // 9 - 1) * Lz
                    for j in range(up[c], up[c + 1]):
                        dx = xs - xp[3 * j]
                        dy = ys - xp[3 * j + 1]
                        dz = zs - xp[3 * j + 2]
                        r2 = dx * dx + dy * dy + dz * dz
                        keep = (r2 < cut2) & (j != i) & (1 - (wall_i & (kp[j] != 0)))
                        nbuf[cnt] = <int32_t> j
                        nimg[cnt] = <int8_t> code
                        cnt = cnt + keep
                ax = 0
                ay = 0
                az = 0
                dr = 0
                for t in range(cnt):
                    j = nbuf[t]
                    code = nimg[t]
                    dx = xi + (code % 3 - 1) * Lx - xp[3 * j]
                    dy = yi + ((code // 3) % 3 - 1) * Ly - xp[3 * j + 1]
                    dz = zi + (code // 9 - 1) * Lz - xp[3 * j + 2]
                    r2 = dx * dx + dy * dy + dz * dz
                    _pair(vxi, vyi, vzi, pri, qmi, mui, fluid_i, vp, prp, qmp, mup, kp, j, dx, dy, dz, r2, &pc, &sf, &fd, &dd)
                    mj = mp[j]
                    ax = ax + mj * sf * dx
                    ay = ay + mj * sf * dy
                    az = az + mj * sf * dz
                    dr = dr + mj * fd
                    if pc.diffusion:
                        dr = dr + dd * mj / rhop[j] * (rhop[j] - rhop[i])
                ap[3 * i] = ax
                ap[3 * i + 1] = ay
                ap[3 * i + 2] = az
                dp[i] = dr
                _body_force(ap, kp, i, &pc)
        free(nbuf)
        free(nimg)
    if failed[0]:
        raise MemoryError("gather: cannot allocate the per-thread neighbour buffer")


def stencil(x, v, rho, mass, pr, qm, mu, kind, ukeys, ncx, ustart, nbr, nnb, nshift, box, periodic, support, window,
            consts, work, acc, drho, threads, isa=None, scratch=None):
    """Half-stencil cell pairs, each pair once, thread-private accumulators, no pair list.
    IN  particles sorted by cell and by x inside each cell (cells.sort_cells_by_x); cells as for
        gather, plus ukeys (M,) the cells' x-fastest keys and ncx the cells along x (to merge the cells
        of a row into one x-sorted range); support = 2h (pairs beyond it are skipped); window >= support: the cell-list cutoff
        (2h + skin when the cell list is reused, see _stencil.h).
    WORK work (>= threads, N, 4); scratch (>= 6 N) or None (allocated per call: pass one that is kept,
         a fresh block costs its page faults every evaluation).
    isa: None (best available) or one of STENCIL_ISAS (capped at the CPU's).
    OUT acc (N, 3), drho (N,)."""
    if x is None:
        none_arg("stencil", "x")
    return _stencil(x, v, rho, mass, pr, qm, mu, kind, ukeys, ncx, ustart, nbr, nnb, nshift, box, periodic, support,
                    window, consts, work, acc, drho, threads, isa, scratch)


def _stencil(const floating[:, ::1] x not None, const floating[:, ::1] v not None,
             const floating[::1] rho not None, const floating[::1] mass not None,
             const floating[::1] pr not None, const floating[::1] qm not None, const floating[::1] mu not None,
             const int8_t[::1] kind not None, const int64_t[::1] ukeys not None, int64_t ncx,
             const int64_t[::1] ustart not None, const int32_t[:, ::1] nbr not None,
             const int32_t[::1] nnb not None, const int8_t[:, ::1] nshift not None, box, periodic, double support,
             double window, dict consts not None, floating[:, :, ::1] work not None, floating[:, ::1] acc not None,
             floating[::1] drho not None, int threads, isa=None, floating[::1] scratch=None):
    """stencil()'s fused kernel (stencil() turns None for x, which picks the specialization, into a named
    error)."""
    cdef Py_ssize_t n = x.shape[0], m = nnb.shape[0]
    cdef sph_stencil_const c
    cdef int a, rc, isa_i
    _check_particles("stencil", x, v, rho, mass, pr, qm, mu, kind, acc, drho, box, periodic, threads)
    cdef PairConst pc = _const(consts, "stencil")
    check_rows("stencil", "ukeys", ukeys.shape[0], m)         # (m: the cells of nnb)
    check_cells("stencil", m, ustart, nbr, n)
    if ncx < 1:
        raise ValueError(f"stencil: ncx (the cells along x) must be >= 1, got {ncx}")
    check_shape2("stencil", "nshift", nshift.shape[0], nshift.shape[1], m, SPHCORE_NBR_WIDTH)
    if work.shape[0] < threads or work.shape[1] != n or work.shape[2] != 4:
        raise ValueError(f"stencil: work must have shape (>= {threads}, {n}, 4), "
                         f"got ({work.shape[0]}, {work.shape[1]}, {work.shape[2]})")
    cdef floating* scr = NULL
    if scratch is not None:
        if scratch.shape[0] < 6 * n:
            raise ValueError(f"stencil: scratch must hold >= {6 * n} values, got {scratch.shape[0]}")
        if n > 0:
            scr = &scratch[0]
    if window < support:
        raise ValueError(f"stencil: window {window} must be >= support {support}")
    isa_i = isa_index(isa, "stencil")
    if n == 0:
        return
    c.inv2h = pc.inv2h
    c.gradc = pc.gradc
    c.eta2 = pc.eta2
    c.xi4 = pc.xi4
    c.delta2hc0 = pc.delta2hc0
    c.cut2 = support * support
    c.window = window
    c.viscous = pc.viscous
    c.gravity = pc.gravity
    c.diffusion = pc.diffusion
    c.planar = 1 if consts.get("dim", 3) == 2 else 0     # 2D: z = v_z = 0 for every particle
    walls = consts.get("walls")
    c.walls = 1 if (np.any(np.asarray(kind) != 0) if walls is None else walls) else 0
    for a in range(3):
        c.g[a] = pc.g[a]
        c.L[a] = float(box[a]) if periodic[a] else 0.0
    with nogil:
        if floating is double:
            rc = sphcore_stencil_d(isa_i, n, m, &x[0, 0], &v[0, 0], &rho[0], &mass[0], &pr[0], &qm[0], &mu[0],
                                   &kind[0], &ukeys[0] if m > 0 else NULL, ncx, &ustart[0], &nbr[0, 0], &nnb[0], &nshift[0, 0], &c, &work[0, 0, 0],
                                   scr, &acc[0, 0], &drho[0], threads)
        else:
            rc = sphcore_stencil_f(isa_i, n, m, &x[0, 0], &v[0, 0], &rho[0], &mass[0], &pr[0], &qm[0], &mu[0],
                                   &kind[0], &ukeys[0] if m > 0 else NULL, ncx, &ustart[0], &nbr[0, 0], &nnb[0], &nshift[0, 0], &c, &work[0, 0, 0],
                                   scr, &acc[0, 0], &drho[0], threads)
    if rc != 0:
        raise MemoryError("stencil: cannot allocate the per-thread work buffers")


def kernel_values(const double[::1] r not None, double h, int dim):
    """W(r) and the gradient factor f(r) (grad_i W = f r_ij) from the same inline code the kernels use
    (for tests and plots).  IN r float64 distances, h > 0, dim 2 or 3.  OUT (W, f) arrays like r."""
    from math import pi, isfinite
    if not (h > 0 and isfinite(h)):
        raise ValueError(f"kernel_values: h must be a finite number > 0, got {h}")
    if dim != 2 and dim != 3:
        raise ValueError(f"kernel_values: dim must be 2 or 3, got {dim}")
    cdef Py_ssize_t n = r.shape[0], i
    cdef double norm = 21.0 / (16.0 * pi * h ** 3) if dim == 3 else 7.0 / (4.0 * pi * h ** 2)
    cdef double inv2h = 1.0 / (2.0 * h), gradc = 5.0 * norm / (h * h)
    cdef double[::1] w = np.empty(n), f = np.empty(n)
    for i in range(n):
        w[i] = wendland_w(r[i], inv2h, norm)
        f[i] = grad_factor(r[i] * r[i], inv2h, gradc)
    return np.asarray(w), np.asarray(f)
