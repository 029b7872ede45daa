# Wendland C2 kernel (paper Eq. 1-2) and the shared pair geometry, inlined into every kernel module.
#
#   W(r)      = norm (1 - r/2h)^4 (2r/h + 1),            0 <= r <= 2h
#   grad_i W  = (5 norm / h^2) (r/2h - 1)^3 r_ij           (= 105/(16 pi h^5) ... in 3D)
#   norm      = 21/(16 pi h^3) in 3D,  7/(4 pi h^2) in 2D
#
# Positions are stored as (N, 3) in every dimension (z = 0 in 2D), so one code path serves both.
# `pair_delta` applies the minimum image on the periodic axes (positions are wrapped into [0, L)).

from libc.math cimport sqrt
from libc.stdint cimport int64_t
from cython cimport floating


cdef inline Py_ssize_t lower_bound(const int64_t* a, Py_ssize_t n, int64_t key) noexcept nogil:
    """The first i in [0, n) with a[i] >= key, n if there is none (a ascending; np.searchsorted's left side)."""
    cdef Py_ssize_t lo = 0, hi = n, mid
    while lo < hi:
        mid = (lo + hi) // 2
        if a[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return lo

ctypedef struct Geometry:
    double box[3]        # domain lengths
    double half[3]       # half lengths (minimum image threshold)
    int periodic[3]      # 1 on periodic axes
    double pbox[3]       # box length on periodic axes, 0 elsewhere (branch-free minimum image)
    int any_periodic
    double cut2          # (list cutoff)^2 = (2h (1 + skin))^2


ctypedef struct MinImage:
    # a by-value copy of the minimum-image constants, kept in a local of the hot loop
    double L[3]          # periodic box length, 0 on non-periodic axes
    double half[3]
    int any


ctypedef struct PairConst:
    double inv2h         # 1 / 2h
    double gradc         # 5 norm / h^2: grad_i W = gradc (r/2h - 1)^3 r_ij
    double eta2          # (eta h)^2
    double xi4           # 4 xi (Eq. 3 viscous prefactor with the harmonic-mean 4)
    int viscous          # 0 skips the viscous term entirely
    int gravity          # 0 adds no body force
    int diffusion        # delta-SPH density diffusion (Molteni & Colagrossi 2009) on fluid-fluid pairs
    double delta2hc0     # 2 delta h c0
    double g[3]          # body force per unit mass


cdef inline floating wendland_w(floating r, floating inv2h, floating norm) noexcept nogil:
    cdef floating q = r * inv2h
    cdef floating t
    if q >= 1:
        return 0
    t = 1 - q
    return norm * t * t * t * t * (4 * q + 1)


cdef inline floating grad_factor(floating r2, floating inv2h, floating gradc) noexcept nogil:
    """grad_i W_ij = grad_factor * r_ij; zero outside the support (so skin pairs add nothing)."""
    cdef floating t = sqrt(r2) * inv2h - 1
    if t > 0:
        t = 0
    return gradc * t * t * t


cdef inline floating pair_delta(const floating* x, Py_ssize_t i, Py_ssize_t j, const Geometry* geo,
                                floating* dx, floating* dy, floating* dz) noexcept nogil:
    """(dx, dy, dz) = x_i - x_j with the minimum image on periodic axes; returns |x_i - x_j|^2.
    x is the raw (N, 3) row-major block: hot helpers take pointers, never memoryview slices (a
    slice argument is a 200-byte struct, copied per call unless the compiler inlines it).
    Outputs are scalars, not a C array: arrays declared outside a prange are shared between threads."""
    cdef floating a = x[3 * i] - x[3 * j]
    cdef floating b = x[3 * i + 1] - x[3 * j + 1]
    cdef floating c = x[3 * i + 2] - x[3 * j + 2]
    if geo.any_periodic:
        # branch-free minimum image: near a periodic face the crossing pairs are too frequent and too
        # irregular for branch prediction (a small periodic box was 1.6x slower per pair with branches)
        a = a - (<floating> geo.pbox[0]) * ((a > geo.half[0]) - (a < -geo.half[0]))
        b = b - (<floating> geo.pbox[1]) * ((b > geo.half[1]) - (b < -geo.half[1]))
        c = c - (<floating> geo.pbox[2]) * ((c > geo.half[2]) - (c < -geo.half[2]))
    dx[0] = a
    dy[0] = b
    dz[0] = c
    return a * a + b * b + c * c


cdef inline floating delta_s(floating xi, floating yi, floating zi, const floating* x, Py_ssize_t j,
                             const MinImage* mi, floating* dx, floating* dy, floating* dz) noexcept nogil:
    """pair_delta with particle i's coordinates already in registers (loaded once per row: the
    compiler cannot keep them across the loop itself, since the pair-buffer stores might alias --
    Python extensions build with -fno-strict-aliasing).  mi: the minimum-image constants, copied by
    the caller into a local struct for the same reason.  Branch-free: near a periodic face crossing
    pairs are too frequent and irregular for branch prediction."""
    cdef floating a = xi - x[3 * j]
    cdef floating b = yi - x[3 * j + 1]
    cdef floating c = zi - x[3 * j + 2]
    if mi.any:
        # selects, no int->float conversion (cvtsi2sd's false dependency made the arithmetic form slow)
        a = a - <floating> mi.L[0] if a > mi.half[0] else a
        a = a + <floating> mi.L[0] if a < -mi.half[0] else a
        b = b - <floating> mi.L[1] if b > mi.half[1] else b
        b = b + <floating> mi.L[1] if b < -mi.half[1] else b
        c = c - <floating> mi.L[2] if c > mi.half[2] else c
        c = c + <floating> mi.L[2] if c < -mi.half[2] else c
    dx[0] = a
    dy[0] = b
    dz[0] = c
    return a * a + b * b + c * c


cdef inline MinImage min_image(const Geometry* geo) noexcept nogil:
    cdef MinImage m
    cdef int a
    m.any = geo.any_periodic
    for a in range(3):
        m.L[a] = geo.pbox[a]
        m.half[a] = geo.half[a]
    return m


cdef inline Geometry make_geometry(box, periodic, double cutoff):
    cdef Geometry g
    cdef int a
    g.any_periodic = 0
    for a in range(3):
        g.box[a] = box[a]
        g.half[a] = 0.5 * box[a]
        g.periodic[a] = 1 if periodic[a] else 0
        g.pbox[a] = box[a] if periodic[a] else 0.0
        g.any_periodic = g.any_periodic or g.periodic[a]
    g.cut2 = cutoff * cutoff
    return g


cdef inline int64_t clamp_cell(double coord, double inv_cs, int64_t n) noexcept nogil:
    # the cell index along one axis, clamped into [0, n): truncation is floor for f >= 0 (baseline
    # x86-64 has no inline floor); `not f >= 0` also sends a NaN coordinate to cell 0 instead of an
    # out-of-range key
    cdef double f = coord * inv_cs
    if not f >= 0:
        return 0
    if f >= n:
        return n - 1
    return <int64_t> f


cdef inline int64_t cell_key(double x, double y, double z, const double* inv_cs, const int64_t* ncell) noexcept nogil:
    """x-fastest linear cell index of a position (local coordinates), clamped into the grid."""
    return ((clamp_cell(z, inv_cs[2], ncell[2]) * ncell[1] + clamp_cell(y, inv_cs[1], ncell[1])) * ncell[0]
            + clamp_cell(x, inv_cs[0], ncell[0]))
