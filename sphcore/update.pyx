# cython: freethreading_compatible = True
"""Module 3 -- update of particle information: equation of state, time integration, periodic wrap,
the numbers the time step and the health checks need.

Why it is built this way
------------------------
Everything here is one pass over the particle arrays, so each function is a single parallel loop
that does all the per-particle work of its stage at once (numpy would stream the arrays once per
operation).  Past a few 1e5 particles the arrays no longer fit the caches and every pass streams
them from memory, so the stages that can share a pass do: the predictor wraps the periodic axes and,
when every evaluation rebuilds the cell list, writes the cell keys (as DualSPHysics' position update
computes each particle's cell); the corrector wraps too and, for `pec` (whose next step starts from
the same rates), also reduces the next step's statistics (correct_stats).  Measured on the 3D
reftable at 2e6 particles with the other changes of the day, the update module per step fell from
23-27 to 14-16 ns per particle.  Wall particles (kind != 0) are dynamic boundary particles as in DualSPHysics: they
move only with their prescribed velocity (``v`` of a wall is its motion, never integrated), their
density follows the continuity equation and, by default, never drops below rho0, so they repel
the fluid and cannot suck it in.  That density counts how much fluid has come into a wall particle's
support since the start, not the fluid's pressure: a dry wall the water climbs is compressed as if the
water were squeezed into it and pushes it back (a sloshing tank's period 8 % short in 2D, 23 % between
close 3D side walls).  wall_pressure is the alternative (physics.wall_model = "adami"): before each
interaction every wall particle takes the Shepard-weighted pressure of the fluid around it plus the
head across the gap (Adami, Hu & Adams 2012).  Each wall row is written by one thread, as the
reference table's rule asks, summing its fluid neighbours in a fixed order (the result does not depend
on the thread count).  With the reftable strategy the neighbours are the wall's pairs in the reference
table (wall_pressure_table); the others keep no table, and wall_pressure gathers over the cell list's 27
cells, skipping those with no fluid (a tank's deep and dry wall cells, most of them) -- about ten
candidates a pair, so 3-4x the table's time (3D dam break, one thread).

Integrators (the paper is silent; both are standard in WCSPH):
  symplectic  DualSPHysics' symplectic position-Verlet (Leimkuhler 1996; Monaghan 2005), second
              order, two force evaluations per step:
                 x' = x + dt/2 v,  v' = v + dt/2 a,  rho' = rho + dt/2 D          (predict)
                 a', D' at (x', v', rho')
                 v+ = v + dt a',  x+ = x' + dt/2 v+,  rho+ = rho (2 - e)/(2 + e), e = -D'/rho' dt
  pec         the same predictor and corrector with one force evaluation per step: the predictor
              uses the previous step's midpoint rates a', D' instead of a fresh a, D (PySPH's
              predict-evaluate-correct).  A kick-drift-kick leapfrog was tried first and rejected:
              its density lags the positions by half a step, the pressure response is delayed, and
              the dam break diverged at every CFL number down to 0.2.

Input checks (_checks.pxd, after scipy's cKDTree): before its parallel loop every function checks
its thread count (1..1024, or OpenMP's maximum if larger), that no array is None, that every
per-particle array has the N rows of the function's particle count (len(rho), or len(x) where there
is no rho) -- (N, 3) for x, v, acc, v_n, x_ref, read as rows of three -- and that the per-axis
vectors (box, periodic, lo_bound, hi_bound, inv_cs, ncell) hold 3 values; the ValueError or
TypeError names the function and the argument.  That is a few comparisons a call.  Only
wall_contacts reads an index array (the cell list): it checks the whole list (starts, counts,
slots), which costs little against its own walk and runs once per output frame, not per step.
(Each fused function is a def that refuses None for its first array -- which picks the float32 or
float64 kernel, so Cython's dispatcher would only say 'No matching signature found' -- and calls
the typed _name kernel, which checks the rest.)
"""
import numpy as np
cimport numpy as cnp
from cython.parallel cimport prange
from cython cimport floating
from libc.math cimport pow, sqrt, isfinite, floor
from libc.stdint cimport int8_t, int64_t, int32_t

from .kernel cimport cell_key, wendland_w
from ._checks cimport (check_threads, check_rows, check_shape2, check_len3, check_axes, none_arg, check_cells,
                       check_offsets, check_starts, check_cell_table)

cnp.import_array()


cdef inline floating _tait_ratio(floating r, double gamma) noexcept nogil:
    cdef floating r2
    if gamma == 7.0:
        r2 = r * r
        return r2 * r2 * r2 * r
    return <floating> pow(r, gamma)


def eos(rho, mu, p, pr, qm, rho0, c0, gamma, viscous, threads):
    """Tait EOS (Eq. 5).  IN rho, mu (N,).  OUT p, pr = P/rho^2, qm = mu/rho (only when viscous; qm is
    (N,) in any case)."""
    if rho is None:
        none_arg("eos", "rho")
    return _eos(rho, mu, p, pr, qm, rho0, c0, gamma, viscous, threads)


def _eos(const floating[::1] rho not None, const floating[::1] mu not None, floating[::1] p not None,
         floating[::1] pr not None, floating[::1] qm not None, double rho0, double c0, double gamma, bint viscous,
         int threads):
    """eos()'s fused kernel (eos() turns None for rho, which picks the specialization, into a named error)."""
    cdef Py_ssize_t n = rho.shape[0], i
    check_threads("eos", threads)
    check_rows("eos", "mu", mu.shape[0], n)
    check_rows("eos", "p", p.shape[0], n)
    check_rows("eos", "pr", pr.shape[0], n)
    check_rows("eos", "qm", qm.shape[0], n)
    cdef floating b = <floating> (c0 * c0 * rho0 / gamma)
    cdef floating inv_rho0 = <floating> (1.0 / rho0)
    cdef floating r, pi
    with nogil:
        for i in prange(n, schedule="static", num_threads=threads):
            r = rho[i]
            pi = b * (_tait_ratio(r * inv_rho0, gamma) - 1)
            p[i] = pi
            pr[i] = pi / (r * r)
            if viscous:
                qm[i] = mu[i] / r


DEF NBLOCK = 256


cdef inline floating _wrap1(floating c, floating L) noexcept nogil:
    """c mapped back into [0, L) (a periodic coordinate)."""
    if c < 0 or c >= L:
        c = c - L * <floating> floor(c / L)
        if c >= L:
            c = c - L
        if c < 0:
            c = 0
    return c


cdef inline double _min_image1(double d, double L, int periodic) noexcept nogil:
    """d, one component of a separation, folded to its nearest periodic image when the axis is
    periodic (branchy: used only by the wall-contact and list-reuse checks, not the hot pair loops,
    which take kernel.pxd's branch-free delta_s)."""
    if periodic:
        if d > 0.5 * L:
            return d - L
        if d < -0.5 * L:
            return d + L
    return d


cdef inline floating _wall_rho(floating r, int8_t kind, floating rho0, bint floor_on) noexcept nogil:
    if kind != 0 and floor_on and r < rho0:
        return rho0
    return r


cdef inline void _correct_row(floating* x, floating* v, floating* rho, const floating* acc, const floating* drho,
                              const floating* v_n, const floating* rho_n, const int8_t* kind, Py_ssize_t i,
                              floating fdt, floating hdt, floating r0, bint wall_floor, const int* per,
                              const floating* L) noexcept nogil:
    """The corrector for particle i (x, v, rho at the half step -> t + dt), periodic axes wrapped."""
    cdef int a
    cdef floating eps
    for a in range(3):
        if kind[i] == 0:
            v[3 * i + a] = v_n[3 * i + a] + fdt * acc[3 * i + a]
        x[3 * i + a] = x[3 * i + a] + hdt * v[3 * i + a]
        if per[a]:
            x[3 * i + a] = _wrap1(x[3 * i + a], L[a])
    eps = -drho[i] / rho[i] * fdt
    rho[i] = _wall_rho(rho_n[i] * (2 - eps) / (2 + eps), kind[i], r0, wall_floor)


cdef inline int _periodic_axes(periodic, box, int* per, floating* L) except -1:
    cdef int a
    for a in range(3):
        per[a] = 0
        L[a] = 0
    if periodic is None:
        return 0
    for a in range(3):
        per[a] = 1 if periodic[a] else 0
        L[a] = <floating> box[a]
    return 0


cdef dict _blocked_stats(Py_ssize_t n, floating* xp, floating* vp, floating* rp, const floating* ap,
                         const floating* mass, const int8_t* kp, double[::1] lo_bound, double[::1] hi_bound,
                         int[::1] periodic, int threads, bint correct, const floating* dp, const floating* vnp,
                         const floating* rnp, double dt, double rho0, bint wall_floor, box):
    """stats(); with `correct`, each row first gets the corrector (and its periodic wrap), so the
    reductions see the state at t + dt -- one pass instead of two (nothing is written otherwise)."""
    cdef Py_ssize_t i, blk, lo, hi
    # per-block partials in C arrays (shared by the threads, one row per block; two numpy tables were
    # a fixed cost of every step)
    cdef double part[NBLOCK][5]
    cdef int64_t cnt[NBLOCK][3]
    cdef double vmax2, amax2, rmin, rmax, ke, v2, a2, r
    cdef int64_t bad, outside, nfluid
    cdef int a, out
    cdef int per[3]
    cdef floating L[3]
    cdef floating fdt = <floating> dt, hdt = <floating> (0.5 * dt), r0 = <floating> rho0
    _periodic_axes(periodic if correct else None, box, per, L)
    with nogil:
        for blk in prange(NBLOCK, schedule="static", num_threads=threads):
            lo = n * blk // NBLOCK
            hi = n * (blk + 1) // NBLOCK
            vmax2 = 0
            amax2 = 0
            rmin = 1e300
            rmax = -1e300
            ke = 0
            bad = 0
            outside = 0
            nfluid = 0
            for i in range(lo, hi):
                if correct:
                    _correct_row(xp, vp, rp, ap, dp, vnp, rnp, kp, i, fdt, hdt, r0, wall_floor, per, L)
                v2 = vp[3 * i] * vp[3 * i] + vp[3 * i + 1] * vp[3 * i + 1] + vp[3 * i + 2] * vp[3 * i + 2]
                a2 = ap[3 * i] * ap[3 * i] + ap[3 * i + 1] * ap[3 * i + 1] + ap[3 * i + 2] * ap[3 * i + 2]
                r = rp[i]
                if not (isfinite(v2) and isfinite(a2) and isfinite(r)
                        and isfinite(xp[3 * i]) and isfinite(xp[3 * i + 1]) and isfinite(xp[3 * i + 2])):
                    bad = bad + 1
                    continue
                if kp[i] != 0:
                    continue
                nfluid = nfluid + 1
                if v2 > vmax2:
                    vmax2 = v2
                if a2 > amax2:
                    amax2 = a2
                if r < rmin:
                    rmin = r
                if r > rmax:
                    rmax = r
                ke = ke + 0.5 * mass[i] * v2
                out = 0
                for a in range(3):
                    if not periodic[a] and (xp[3 * i + a] < lo_bound[a] or xp[3 * i + a] > hi_bound[a]):
                        out = 1
                outside = outside + out
            part[blk][0] = vmax2
            part[blk][1] = amax2
            part[blk][2] = rmin
            part[blk][3] = rmax
            part[blk][4] = ke
            cnt[blk][0] = bad
            cnt[blk][1] = outside
            cnt[blk][2] = nfluid
    # combine the blocks in order (serial, in C: deterministic and cheap)
    vmax2 = 0
    amax2 = 0
    rmin = 1e300
    rmax = -1e300
    ke = 0
    bad = 0
    outside = 0
    nfluid = 0
    for blk in range(NBLOCK):
        vmax2 = max(vmax2, part[blk][0])
        amax2 = max(amax2, part[blk][1])
        rmin = min(rmin, part[blk][2])
        rmax = max(rmax, part[blk][3])
        ke = ke + part[blk][4]
        bad = bad + cnt[blk][0]
        outside = outside + cnt[blk][1]
        nfluid = nfluid + cnt[blk][2]
    return {"vmax2": vmax2, "amax2": amax2, "rho_min": rmin, "rho_max": rmax, "ke": ke,
            "nonfinite": int(bad), "outside": int(outside), "n_fluid": int(nfluid)}


def stats(v, acc, rho, mass, x, kind, lo_bound, hi_bound, periodic, threads):
    """Per-step reductions over the particles (nothing is written).
    IN v, acc, x (N, 3); rho, mass, kind (N,); lo_bound, hi_bound (3,) the domain; periodic (3,).
    OUT dict: vmax2, amax2 (fluid), rho_min, rho_max (fluid), ke (fluid), nonfinite (any particle, any
    field), outside (fluid outside the domain on a non-periodic axis), n_fluid.
    The particles are cut into a fixed number of blocks, each reduced serially, and the blocks are
    combined in order: the result (the sum in ke included) does not depend on the thread count.
    (A max() inside a prange is not a reduction in Cython; only in-place operators are.)"""
    if v is None:
        none_arg("stats", "v")
    return _stats(v, acc, rho, mass, x, kind, lo_bound, hi_bound, periodic, threads)


def _stats(const floating[:, ::1] v not None, const floating[:, ::1] acc not None, const floating[::1] rho not None,
           const floating[::1] mass not None, const floating[:, ::1] x not None, const int8_t[::1] kind not None,
           double[::1] lo_bound not None, double[::1] hi_bound not None, int[::1] periodic not None, int threads):
    """stats()' fused kernel (stats() turns None for v, which picks the specialization, into a named error)."""
    cdef Py_ssize_t n = rho.shape[0]
    check_threads("stats", threads)
    check_shape2("stats", "v", v.shape[0], v.shape[1], n, 3)
    check_shape2("stats", "acc", acc.shape[0], acc.shape[1], n, 3)
    check_shape2("stats", "x", x.shape[0], x.shape[1], n, 3)
    check_rows("stats", "mass", mass.shape[0], n)
    check_rows("stats", "kind", kind.shape[0], n)
    check_len3("stats", "lo_bound", lo_bound.shape[0])
    check_len3("stats", "hi_bound", hi_bound.shape[0])
    check_len3("stats", "periodic", periodic.shape[0])
    if n == 0:
        return _blocked_stats(<Py_ssize_t> 0, <floating*> NULL, <floating*> NULL, <floating*> NULL, NULL, NULL,
                              NULL, lo_bound, hi_bound, periodic, threads, False, NULL, NULL, NULL, 0.0, 0.0,
                              False, None)
    # (cast: with correct=False nothing is written)
    return _blocked_stats(n, <floating*> &x[0, 0], <floating*> &v[0, 0], <floating*> &rho[0], &acc[0, 0],
                          &mass[0], &kind[0], lo_bound, hi_bound, periodic, threads, False, NULL, NULL, NULL,
                          0.0, 0.0, False, None)


cdef int _check_stage(str fn, const floating[:, ::1] x, const floating[:, ::1] v, const floating[:, ::1] acc,
                      const floating[:, ::1] v_n, const floating[::1] drho, const floating[::1] rho_n,
                      const int8_t[::1] kind, Py_ssize_t n, int threads) except -1:
    """The integrator stages' arrays against n rows ((n, 3) for the vectors) and their thread count: one
    check for symplectic_predict, symplectic_correct and correct_stats."""
    check_threads(fn, threads)
    check_shape2(fn, "x", x.shape[0], x.shape[1], n, 3)
    check_shape2(fn, "v", v.shape[0], v.shape[1], n, 3)
    check_shape2(fn, "acc", acc.shape[0], acc.shape[1], n, 3)
    check_shape2(fn, "v_n", v_n.shape[0], v_n.shape[1], n, 3)
    check_rows(fn, "drho", drho.shape[0], n)
    check_rows(fn, "rho_n", rho_n.shape[0], n)
    return check_rows(fn, "kind", kind.shape[0], n)


def correct_stats(x, v, rho, acc, drho, v_n, rho_n, kind, mass, lo_bound, hi_bound, box, periodic, dt, rho0,
                  wall_floor, threads):
    """symplectic_correct + wrap + stats in one pass: the step's end for `pec`, whose next step starts
    from these same rates (acc, drho), so its stats are those of the corrected state.
    IN/OUT x, v, rho as symplectic_correct; IN the others as stats() and symplectic_correct (box, periodic
    both required here).  OUT as stats(), of the state at t + dt."""
    if x is None:
        none_arg("correct_stats", "x")
    return _correct_stats(x, v, rho, acc, drho, v_n, rho_n, kind, mass, lo_bound, hi_bound, box, periodic, dt,
                          rho0, wall_floor, threads)


def _correct_stats(floating[:, ::1] x not None, floating[:, ::1] v not None, floating[::1] rho not None,
                   const floating[:, ::1] acc not None, const floating[::1] drho not None,
                   const floating[:, ::1] v_n not None, const floating[::1] rho_n not None,
                   const int8_t[::1] kind not None, const floating[::1] mass not None, double[::1] lo_bound not None,
                   double[::1] hi_bound not None, box, int[::1] periodic not None, double dt, double rho0,
                   bint wall_floor, int threads):
    """correct_stats()' fused kernel (correct_stats() turns None for x into a named error)."""
    cdef Py_ssize_t n = rho.shape[0]
    _check_stage("correct_stats", x, v, acc, v_n, drho, rho_n, kind, n, threads)
    check_rows("correct_stats", "mass", mass.shape[0], n)
    check_len3("correct_stats", "lo_bound", lo_bound.shape[0])
    check_len3("correct_stats", "hi_bound", hi_bound.shape[0])
    check_axes("correct_stats", "box", box)
    check_len3("correct_stats", "periodic", periodic.shape[0])
    if n == 0:
        return _stats(v, acc, rho, mass, x, kind, lo_bound, hi_bound, periodic, threads)
    return _blocked_stats(n, &x[0, 0], &v[0, 0], &rho[0], &acc[0, 0], &mass[0], &kind[0], lo_bound, hi_bound,
                          periodic, threads, True, &drho[0], &v_n[0, 0], &rho_n[0], dt, rho0, wall_floor, box)


def symplectic_predict(x, v, rho, acc, drho, v_n, rho_n, kind, dt, rho0, wall_floor, threads, box=None,
                       periodic=None, keys=None, inv_cs=None, ncell=None):
    """IN/OUT x, v (N, 3), rho (N,) at t -> predicted half step; IN acc (N, 3), drho, kind (N,); OUT v_n (N, 3),
    rho_n (N,) copies at t (for the corrector).
    box, periodic: when given (both), the periodic axes are wrapped in the same pass (wrap()).
    keys (N,) with inv_cs, ncell: OUT the cell key of every predicted position, as cells.cell_keys
    (DualSPHysics' position update computes the particles' cells the same way: the neighbour module
    then starts from them instead of reading the positions again); None: no keys."""
    if x is None:
        none_arg("symplectic_predict", "x")
    return _symplectic_predict(x, v, rho, acc, drho, v_n, rho_n, kind, dt, rho0, wall_floor, threads, box,
                               periodic, keys, inv_cs, ncell)


def _symplectic_predict(floating[:, ::1] x not None, floating[:, ::1] v not None, floating[::1] rho not None,
                        const floating[:, ::1] acc not None, const floating[::1] drho not None,
                        floating[:, ::1] v_n not None, floating[::1] rho_n not None, const int8_t[::1] kind not None,
                        double dt, double rho0, bint wall_floor, int threads, box=None, periodic=None,
                        int64_t[::1] keys=None, double[::1] inv_cs=None, int64_t[::1] ncell=None):
    """symplectic_predict()'s fused kernel (symplectic_predict() turns None for x into a named error)."""
    cdef Py_ssize_t n = rho.shape[0], i
    cdef int a
    cdef int per[3]
    cdef floating L[3]
    cdef floating hdt = <floating> (0.5 * dt), r0 = <floating> rho0
    cdef bint want_keys = keys is not None
    cdef int64_t* kp = NULL
    cdef const double* icp = NULL
    cdef const int64_t* ncp = NULL
    _check_stage("symplectic_predict", x, v, acc, v_n, drho, rho_n, kind, n, threads)
    if periodic is not None:
        check_axes("symplectic_predict", "box", box)
        check_axes("symplectic_predict", "periodic", periodic)
    if want_keys:
        if keys.shape[0] != n or inv_cs is None or ncell is None or inv_cs.shape[0] != 3 or ncell.shape[0] != 3:
            raise ValueError(f"predict: keys must have {n} rows, with inv_cs (3,) and ncell (3,)")
        if ncell[0] < 1 or ncell[1] < 1 or ncell[2] < 1:
            raise ValueError(f"symplectic_predict: ncell must be >= 1 on every axis, got "
                             f"({ncell[0]}, {ncell[1]}, {ncell[2]})")
        if n > 0:
            kp = &keys[0]
        icp = &inv_cs[0]
        ncp = &ncell[0]
    _periodic_axes(periodic, box, per, L)
    with nogil:
        for i in prange(n, schedule="static", num_threads=threads):
            rho_n[i] = rho[i]
            for a in range(3):
                v_n[i, a] = v[i, a]
                x[i, a] = x[i, a] + hdt * v[i, a]
                if per[a]:
                    x[i, a] = _wrap1(x[i, a], L[a])
                if kind[i] == 0:
                    v[i, a] = v[i, a] + hdt * acc[i, a]
            rho[i] = _wall_rho(rho[i] + hdt * drho[i], kind[i], r0, wall_floor)
            if want_keys:
                kp[i] = cell_key(x[i, 0], x[i, 1], x[i, 2], icp, ncp)


def symplectic_correct(x, v, rho, acc, drho, v_n, rho_n, kind, dt, rho0, wall_floor, threads, box=None,
                       periodic=None):
    """IN/OUT x, v (N, 3), rho (N,) at the half step -> t + dt, from the half-step rates acc (N, 3), drho (N,)
    and the start-of-step copies v_n (N, 3), rho_n (N,); kind (N,).
    box, periodic: when given (both), the periodic axes are wrapped in the same pass."""
    if x is None:
        none_arg("symplectic_correct", "x")
    return _symplectic_correct(x, v, rho, acc, drho, v_n, rho_n, kind, dt, rho0, wall_floor, threads, box,
                               periodic)


def _symplectic_correct(floating[:, ::1] x not None, floating[:, ::1] v not None, floating[::1] rho not None,
                        const floating[:, ::1] acc not None, const floating[::1] drho not None,
                        const floating[:, ::1] v_n not None, const floating[::1] rho_n not None,
                        const int8_t[::1] kind not None, double dt, double rho0, bint wall_floor, int threads,
                        box=None, periodic=None):
    """symplectic_correct()'s fused kernel (symplectic_correct() turns None for x into a named error)."""
    cdef Py_ssize_t n = rho.shape[0], i
    cdef int per[3]
    cdef floating L[3]
    cdef floating fdt = <floating> dt, hdt = <floating> (0.5 * dt), r0 = <floating> rho0
    _check_stage("symplectic_correct", x, v, acc, v_n, drho, rho_n, kind, n, threads)
    if periodic is not None:
        check_axes("symplectic_correct", "box", box)
        check_axes("symplectic_correct", "periodic", periodic)
    _periodic_axes(periodic, box, per, L)
    if n == 0:
        return
    cdef floating* xp = &x[0, 0]
    cdef floating* vp = &v[0, 0]
    cdef floating* rp = &rho[0]
    cdef const floating* ap = &acc[0, 0]
    cdef const floating* dp = &drho[0]
    cdef const floating* vnp = &v_n[0, 0]
    cdef const floating* rnp = &rho_n[0]
    cdef const int8_t* kp = &kind[0]
    with nogil:
        for i in prange(n, schedule="static", num_threads=threads):
            _correct_row(xp, vp, rp, ap, dp, vnp, rnp, kp, i, fdt, hdt, r0, wall_floor, per, L)


def wrap(x, box, periodic, threads):
    """IN/OUT x (N, 3): coordinates on periodic axes mapped back into [0, L).  box (3,) float64, periodic (3,)
    int32."""
    if x is None:
        none_arg("wrap", "x")
    return _wrap(x, box, periodic, threads)


def _wrap(floating[:, ::1] x not None, double[::1] box not None, int[::1] periodic not None, int threads):
    """wrap()'s fused kernel (wrap() turns None for x into a named error)."""
    cdef Py_ssize_t n = x.shape[0], i
    cdef int a
    check_threads("wrap", threads)
    check_shape2("wrap", "x", n, x.shape[1], n, 3)
    check_len3("wrap", "box", box.shape[0])
    check_len3("wrap", "periodic", periodic.shape[0])
    with nogil:
        for i in prange(n, schedule="static", num_threads=threads):
            for a in range(3):
                if periodic[a]:
                    x[i, a] = _wrap1(x[i, a], <floating> box[a])


def wall_contacts(x, kind, ustart, nbr, nnb, box, periodic, r_min, threads):
    """Fluid particles closer than r_min to a wall particle (wall penetration), from the cell list.
    IN x (N, 3), kind (N,); the cell list of M cells: ustart (M + 1,), nbr (M, 27), nnb (M,) (cells); box (3,)
    float64, periodic (3,) int32.  OUT flags (N,) uint8, 1 for a penetrating fluid particle.
    The cell list is checked in full (slots, counts, starts): this runs once per frame, not per step."""
    if x is None:
        none_arg("wall_contacts", "x")
    return _wall_contacts(x, kind, ustart, nbr, nnb, box, periodic, r_min, threads)


def _wall_contacts(const floating[:, ::1] x not None, const int8_t[::1] kind not None,
                   const int64_t[::1] ustart not None, const int32_t[:, ::1] nbr not None,
                   const int32_t[::1] nnb not None, double[::1] box not None, int[::1] periodic not None,
                   double r_min, int threads):
    """wall_contacts()' fused kernel (wall_contacts() turns None for x into a named error)."""
    cdef Py_ssize_t n = x.shape[0], m = nnb.shape[0], s, i, j, q, c
    check_threads("wall_contacts", threads)
    check_shape2("wall_contacts", "x", n, x.shape[1], n, 3)
    check_rows("wall_contacts", "kind", kind.shape[0], n)
    check_cells("wall_contacts", m, ustart, nbr, n)
    check_starts("wall_contacts", "ustart", ustart)
    check_cell_table("wall_contacts", nbr, nnb)
    check_len3("wall_contacts", "box", box.shape[0])
    check_len3("wall_contacts", "periodic", periodic.shape[0])
    cdef cnp.uint8_t[::1] flag = np.zeros(n, dtype=np.uint8)
    cdef double d, r2, lim2 = r_min * r_min
    cdef int a
    with nogil:
        for s in prange(m, schedule="guided", num_threads=threads):
            for i in range(ustart[s], ustart[s + 1]):
                if kind[i] != 0:
                    continue
                for q in range(nnb[s]):
                    c = nbr[s, q]
                    for j in range(ustart[c], ustart[c + 1]):
                        if kind[j] == 0:
                            continue
                        r2 = 0
                        for a in range(3):
                            d = _min_image1(x[i, a] - x[j, a], box[a], periodic[a])
                            r2 = r2 + d * d
                        if r2 < lim2:
                            flag[i] = 1
    return np.asarray(flag)


ctypedef struct WallSums:
    double w             # sum_f W_wf
    double p             # sum_f W_wf p_f
    double r             # sum_f W_wf rho_f (g - a_w) . r_wf


cdef inline WallSums _wall_add(WallSums acc, const floating* x, const floating* p, const floating* rho, Py_ssize_t i,
                               Py_ssize_t j, const double* ga, bint any_per, const double* box, const int* periodic,
                               double inv2h, double lim2) noexcept nogil:
    """acc plus fluid particle j's terms for wall i (nothing beyond 2h: a skin pair, a far candidate).  x is the
    raw (N, 3) block, ga wall i's three values of g - a_w.  The sums travel by value, a struct the caller
    assigns, so each thread keeps its own (an array declared outside the prange would be shared)."""
    cdef double d0 = x[3 * i] - x[3 * j], d1 = x[3 * i + 1] - x[3 * j + 1], d2 = x[3 * i + 2] - x[3 * j + 2]
    cdef double r2, w
    if any_per:
        d0 = _min_image1(d0, box[0], periodic[0])
        d1 = _min_image1(d1, box[1], periodic[1])
        d2 = _min_image1(d2, box[2], periodic[2])
    r2 = d0 * d0 + d1 * d1 + d2 * d2
    if r2 < lim2:
        w = wendland_w(sqrt(r2), inv2h, 1.0)
        acc.w = acc.w + w
        acc.p = acc.p + w * p[j]
        acc.r = acc.r + w * rho[j] * (ga[0] * d0 + ga[1] * d1 + ga[2] * d2)
    return acc


cdef inline void _set_wall(floating* rho, floating* p, floating* pr, floating* qm, const floating* mu, Py_ssize_t i,
                           WallSums acc, double b, double rho0, double inv_gamma, bint floor_on,
                           bint viscous) noexcept nogil:
    """Wall row i from its Shepard sums (sum W, sum W p_f, sum W rho_f (g - a_w) . r_wf): p, rho by the
    inverse Tait EOS, pr = p / rho^2 and (viscous) qm = mu / rho."""
    cdef double pw = (acc.p + acc.r) / acc.w if acc.w > 0 else 0.0
    cdef double ratio
    if floor_on and pw < 0:
        pw = 0
    ratio = 1 + pw / b
    if ratio < 1e-3:        # (no floor: tension down to ~ -B, where the inverse EOS ends)
        ratio = 1e-3
        pw = b * (ratio - 1)
    # (a dry wall, p = 0, is rho0 exactly, without a pow: most of a tank's walls are dry)
    rho[i] = <floating> (rho0 * pow(ratio, inv_gamma) if pw != 0 else rho0)
    p[i] = <floating> pw
    pr[i] = <floating> (pw / (rho[i] * <double> rho[i]))
    if viscous:
        qm[i] = mu[i] / rho[i]


cdef int _wall_common(str fn, Py_ssize_t n, Py_ssize_t nrho, Py_ssize_t np_, Py_ssize_t npr, Py_ssize_t nqm,
                      Py_ssize_t nmu, Py_ssize_t nkind, double[::1] box, int[::1] periodic, double[::1] g,
                      double h, double rho0, double c0, double gamma, int threads) except -1:
    """The checks both wall-pressure kernels make (O(1))."""
    check_threads(fn, threads)
    check_rows(fn, "rho", nrho, n)
    check_rows(fn, "p", np_, n)
    check_rows(fn, "pr", npr, n)
    check_rows(fn, "qm", nqm, n)
    check_rows(fn, "mu", nmu, n)
    check_rows(fn, "kind", nkind, n)
    check_len3(fn, "box", box.shape[0])
    check_len3(fn, "periodic", periodic.shape[0])
    check_len3(fn, "g", g.shape[0])
    if not (h > 0 and rho0 > 0 and c0 > 0 and gamma >= 1):
        raise ValueError(f"{fn}: h, rho0, c0 must be > 0 and gamma >= 1, got {h}, {rho0}, {c0}, {gamma}")
    return 0


cdef const double[:, :] _wall_gw(str fn, gw, double[::1] g, Py_ssize_t n) except *:
    """g - a_w per row: gw (N, 3) float64, or g on every row when None (no moving walls; a stride-0 view)."""
    cdef const double[:, :] v
    if gw is None:
        return np.broadcast_to(np.asarray(g), (max(n, 1), 3))
    v = gw
    check_shape2(fn, "gw", v.shape[0], v.shape[1], n, 3)
    if v.strides[1] != sizeof(double):      # (the kernels read a row's three values from its first)
        v = np.ascontiguousarray(gw)
    return v


def wall_pressure(x, rho, p, pr, qm, mu, kind, ustart, nbr, nnb, box, periodic, h, rho0, c0, gamma, floor_on,
                  viscous, g, gw, threads):
    """Adami, Hu & Adams (2012) wall pressure: each wall particle's pressure is the fluid's around it,
    Shepard-weighted, plus the hydrostatic head (and the wall's own acceleration) across the gap,
        p_w = (sum_f p_f W_wf + (g - a_w) . sum_f rho_f r_wf W_wf) / sum_f W_wf,   r_wf = x_w - x_f,
    0 with no fluid within 2h (a dry wall pushes nothing), >= 0 when `floor_on` (wall_rho_floor); its density
    from the inverse Tait EOS, so the pressure and viscous sums read it as any particle's.
    IN x (N, 3) local coordinates (the positions the cell list was built for, or within its skin); kind (N,);
    mu (N,); the fluid's rho and p (after eos); the cell list of M cells: ustart (M + 1,), nbr (M, 27),
    nnb (M,); box (3,) float64, periodic (3,) int32 (minimum image); h; rho0, c0, gamma (Eq. 5); g (3,) the
    body force; gw (N, 3) float64 g - a_w per particle, or None (g everywhere: no moving walls).
    OUT rho, p, pr = p / rho^2 and (when viscous) qm = mu / rho of the wall rows; fluid rows are not touched.
    Each wall row is written by the one thread that owns its cell.  O(1) checks (shapes): this runs at every
    evaluation of a scene that asks for it."""
    if x is None:
        none_arg("wall_pressure", "x")
    return _wall_pressure(x, rho, p, pr, qm, mu, kind, ustart, nbr, nnb, box, periodic, h, rho0, c0, gamma,
                          floor_on, viscous, g, gw, threads)


def _wall_pressure(const floating[:, ::1] x not None, floating[::1] rho not None, floating[::1] p not None,
                   floating[::1] pr not None, floating[::1] qm not None, const floating[::1] mu not None,
                   const int8_t[::1] kind not None, const int64_t[::1] ustart not None,
                   const int32_t[:, ::1] nbr not None, const int32_t[::1] nnb not None, double[::1] box not None,
                   int[::1] periodic not None, double h, double rho0, double c0, double gamma, bint floor_on,
                   bint viscous, double[::1] g not None, gw, int threads):
    """wall_pressure()'s fused kernel (wall_pressure() turns None for x into a named error)."""
    cdef Py_ssize_t n = x.shape[0], m = max(ustart.shape[0] - 1, 0), s, i, j, q, c
    check_shape2("wall_pressure", "x", n, x.shape[1], n, 3)
    _wall_common("wall_pressure", n, rho.shape[0], p.shape[0], pr.shape[0], qm.shape[0], mu.shape[0], kind.shape[0],
                 box, periodic, g, h, rho0, c0, gamma, threads)
    check_cells("wall_pressure", m, ustart, nbr, n)
    check_rows("wall_pressure", "nnb", nnb.shape[0], m)
    cdef const double[:, :] gwv = _wall_gw("wall_pressure", gw, g, n)
    cdef double inv2h = 0.5 / h, lim2 = 4.0 * h * h
    cdef double b = c0 * c0 * rho0 / gamma, inv_gamma = 1.0 / gamma
    cdef WallSums acc
    # the fluid of every cell: most of a tank's wall cells have none near them (dry, or deep in the wall),
    # and their candidates are all walls -- skipped by the cell, not tested one by one
    cdef int32_t[::1] nfl = np.zeros(max(m, 1), dtype=np.int32)
    cdef bint any_per = periodic[0] != 0 or periodic[1] != 0 or periodic[2] != 0
    cdef int32_t f
    if n == 0:
        return
    cdef const floating* xp = &x[0, 0]
    with nogil:
        for s in prange(m, schedule="static", num_threads=threads):
            f = 0
            for i in range(ustart[s], ustart[s + 1]):
                f = f + (kind[i] == 0)
            nfl[s] = f
    with nogil:
        for s in prange(m, schedule="guided", num_threads=threads):
            if nfl[s] == ustart[s + 1] - ustart[s]:
                continue            # (no wall in the cell)
            for i in range(ustart[s], ustart[s + 1]):
                if kind[i] == 0:
                    continue
                acc.w = 0
                acc.p = 0
                acc.r = 0
                for q in range(nnb[s]):
                    c = nbr[s, q]
                    # the minimum image counts each neighbour once: skip a cell listed again (with < 3
                    # cells on a periodic axis it comes twice, directly and across the face; entries are
                    # sorted by slot, so the copies are adjacent)
                    if (q > 0 and nbr[s, q - 1] == c) or nfl[c] == 0:
                        continue
                    for j in range(ustart[c], ustart[c + 1]):
                        if kind[j] == 0:
                            acc = _wall_add(acc, xp, &p[0], &rho[0], i, j, &gwv[i, 0], any_per, &box[0],
                                            &periodic[0], inv2h, lim2)
                _set_wall(&rho[0], &p[0], &pr[0], &qm[0], &mu[0], i, acc, b, rho0, inv_gamma, floor_on, viscous)


def wall_pressure_table(x, rho, p, pr, qm, mu, kind, off, pj, roff, rev, own, box, periodic, h, rho0, c0, gamma,
                        floor_on, viscous, g, gw, threads):
    """wall_pressure's sums over the reference table's pairs instead of the cell list (the reftable strategy
    has them: a wall's pairs are its fluid neighbours, within the list's reach, where the cell list's 27 cells
    offer about ten candidates a pair).  IN as wall_pressure, with the half list off (N + 1,), pj (P,) and
    the reference table roff (N + 1,), rev (P,), own (P,) of pairs.build_reftable in place of the cell list:
    wall i's pairs are k in off[i]..off[i+1] (partner pj[k]) and rev[e], e in roff[i]..roff[i+1] (partner
    own[rev[e]]).  OUT as wall_pressure (the same values to round-off: another summation order).  O(1)
    checks: the offsets' ends and lengths, not the partners (build_half_list's and build_reftable's)."""
    if x is None:
        none_arg("wall_pressure_table", "x")
    return _wall_pressure_table(x, rho, p, pr, qm, mu, kind, off, pj, roff, rev, own, box, periodic, h, rho0, c0,
                                gamma, floor_on, viscous, g, gw, threads)


def _wall_pressure_table(const floating[:, ::1] x not None, floating[::1] rho not None, floating[::1] p not None,
                         floating[::1] pr not None, floating[::1] qm not None, const floating[::1] mu not None,
                         const int8_t[::1] kind not None, const int64_t[::1] off not None,
                         const int32_t[::1] pj not None, const int64_t[::1] roff not None,
                         const int32_t[::1] rev not None, const int32_t[::1] own not None, double[::1] box not None,
                         int[::1] periodic not None, double h, double rho0, double c0, double gamma, bint floor_on,
                         bint viscous, double[::1] g not None, gw, int threads):
    """wall_pressure_table()'s fused kernel (wall_pressure_table() turns None for x into a named error)."""
    cdef Py_ssize_t n = x.shape[0], npairs = pj.shape[0], i, k, e
    cdef str fn = "wall_pressure_table"
    check_shape2(fn, "x", n, x.shape[1], n, 3)
    _wall_common(fn, n, rho.shape[0], p.shape[0], pr.shape[0], qm.shape[0], mu.shape[0], kind.shape[0], box,
                 periodic, g, h, rho0, c0, gamma, threads)
    check_offsets(fn, "off", off, n, npairs, "len(pj)", True)
    check_offsets(fn, "roff", roff, n, npairs, "len(pj)", True)
    check_rows(fn, "rev", rev.shape[0], npairs)
    check_rows(fn, "own", own.shape[0], npairs)
    cdef const double[:, :] gwv = _wall_gw(fn, gw, g, n)
    cdef bint any_per = periodic[0] != 0 or periodic[1] != 0 or periodic[2] != 0
    cdef double inv2h = 0.5 / h, lim2 = 4.0 * h * h
    cdef double b = c0 * c0 * rho0 / gamma, inv_gamma = 1.0 / gamma
    cdef WallSums acc
    if n == 0:
        return
    cdef const floating* xp = &x[0, 0]
    with nogil:
        for i in prange(n, schedule="guided", num_threads=threads):
            if kind[i] == 0:
                continue
            acc.w = 0
            acc.p = 0
            acc.r = 0
            for e in range(off[i], off[i + 1]):             # the pairs wall i owns ...
                if kind[pj[e]] == 0:
                    acc = _wall_add(acc, xp, &p[0], &rho[0], i, pj[e], &gwv[i, 0], any_per, &box[0], &periodic[0],
                                    inv2h, lim2)
            for e in range(roff[i], roff[i + 1]):           # ... and those it is the partner of
                k = own[rev[e]]
                if kind[k] == 0:
                    acc = _wall_add(acc, xp, &p[0], &rho[0], i, k, &gwv[i, 0], any_per, &box[0], &periodic[0],
                                    inv2h, lim2)
            _set_wall(&rho[0], &p[0], &pr[0], &qm[0], &mu[0], i, acc, b, rho0, inv_gamma, floor_on, viscous)


def max_displacement2(x, x_ref, box, periodic, threads):
    """Largest squared displacement since x_ref, minimum image on periodic axes (list-reuse test).
    IN x, x_ref (N, 3); box (3,) float64, periodic (3,) int32.
    Per-block maxima combined afterwards (a max() in a prange is not a reduction)."""
    if x is None:
        none_arg("max_displacement2", "x")
    return _max_displacement2(x, x_ref, box, periodic, threads)


def _max_displacement2(const floating[:, ::1] x not None, const floating[:, ::1] x_ref not None,
                       double[::1] box not None, int[::1] periodic not None, int threads):
    """max_displacement2()'s fused kernel (max_displacement2() turns None for x into a named error)."""
    cdef Py_ssize_t n = x.shape[0], i, blk, lo, hi
    cdef int a
    cdef double d, d2, best
    cdef double part[NBLOCK]
    check_threads("max_displacement2", threads)
    check_shape2("max_displacement2", "x", n, x.shape[1], n, 3)
    check_shape2("max_displacement2", "x_ref", x_ref.shape[0], x_ref.shape[1], n, 3)
    check_len3("max_displacement2", "box", box.shape[0])
    check_len3("max_displacement2", "periodic", periodic.shape[0])
    with nogil:
        for blk in prange(NBLOCK, schedule="static", num_threads=threads):
            lo = n * blk // NBLOCK
            hi = n * (blk + 1) // NBLOCK
            best = 0
            for i in range(lo, hi):
                d2 = 0
                for a in range(3):
                    d = _min_image1(x[i, a] - x_ref[i, a], box[a], periodic[a])
                    d2 = d2 + d * d
                if d2 > best:
                    best = d2
            part[blk] = best
    best = 0
    for blk in range(NBLOCK):
        if part[blk] > best:
            best = part[blk]
    return best
