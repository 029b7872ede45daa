"""Lattice helpers shared by the scene builders."""
from __future__ import annotations

import math

import numpy as np


def lattice(lo, hi, dx):
    """Cell-centred lattice points filling the box [lo, hi) with spacing dx: (N, dim)."""
    axes = []
    for a, b in zip(lo, hi):
        n = int(round((b - a) / dx))
        axes.append(a + (np.arange(max(n, 0)) + 0.5) * dx)
    grids = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1) if axes else np.zeros((0, 0))


def count_lattice(lo, hi, dx):
    n = 1
    for a, b in zip(lo, hi):
        n *= max(int(round((b - a) / dx)), 0)
    return n


def tank_walls(inner_lo, inner_hi, dx, layers, open_top=True, axis_up=None):
    """Wall particles (layers thick) around a box interior, floor and side walls; lid if not open_top."""
    dim = len(inner_lo)
    up = dim - 1 if axis_up is None else axis_up
    t = layers * dx
    outer_lo = [a - t for a in inner_lo]
    outer_hi = [b + t for b in inner_hi]
    if open_top:
        outer_hi[up] = inner_hi[up]
    pts = lattice(outer_lo, outer_hi, dx)
    inside = np.all((pts > np.asarray(inner_lo)) & (pts < np.asarray(inner_hi)), axis=1)
    return pts[~inside]


def count_tank_walls(inner_lo, inner_hi, dx, layers, open_top=True):
    dim = len(inner_lo)
    t = layers * dx
    outer_lo = [a - t for a in inner_lo]
    outer_hi = [b + t for b in inner_hi]
    if open_top:
        outer_hi[dim - 1] = inner_hi[dim - 1]
    return count_lattice(outer_lo, outer_hi, dx) - count_lattice(inner_lo, inner_hi, dx)


def _positive(**values):
    """Each value a finite number > 0, or a ValueError naming it (public helpers: wall_layers(h=-1) was -200)."""
    for name, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (
                math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def hydrostatic_density(depth, rho0, c0, gamma, g):
    """Tait-consistent density at a depth [m] below a free surface: p = rho0 g depth.  ``depth`` may be an
    array; a point above the surface (depth < 0) gets rho0.  rho0 and c0 must be > 0, gamma >= 1, g >= 0."""
    _positive(rho0=rho0, c0=c0, gamma=gamma)
    if gamma < 1:
        raise ValueError(f"gamma must be >= 1 (Tait; the paper's 7), got {gamma!r}")
    if g != 0:
        _positive(g=g)
    if not np.all(np.isfinite(depth)):
        raise ValueError("depth must be finite")
    b = c0 * c0 * rho0 / gamma
    return rho0 * (1.0 + rho0 * g * np.maximum(depth, 0.0) / b) ** (1.0 / gamma)


def still_water_in_open_tank(fluid_box, tank_box, dx, h, physics, depth, g):
    """Fluid filling ``fluid_box`` at rest in an open tank with ``tank_box`` inside its walls (ceil(2h/dx)
    rows): every particle at the Tait-consistent hydrostatic density of its depth below ``depth`` (walls
    below the floor too), mass rho dx^dim (each fills its lattice cell).  The arrays of a builder's
    ``particles`` (hydrostatic_tank, wave_tank)."""
    (flo, fhi), (tlo, thi) = fluid_box, tank_box
    fluid = lattice(flo, fhi, dx)
    walls = tank_walls(tlo, thi, dx, wall_layers(h, dx), open_top=True)
    x = np.concatenate([fluid, walls])
    kind = np.zeros(len(x), np.int8)
    kind[len(fluid):] = 1
    rho = hydrostatic_density(depth - x[:, -1], physics.rho0, physics.c0, physics.gamma, g)
    return {"x": x, "v": np.zeros_like(x), "rho": rho, "mass": rho * dx ** len(flo), "kind": kind}


def count_still_water_in_open_tank(fluid_box, tank_box, dx, h):
    """The particle count of :func:`still_water_in_open_tank`, without making them."""
    (flo, fhi), (tlo, thi) = fluid_box, tank_box
    return count_lattice(flo, fhi, dx) + count_tank_walls(tlo, thi, dx, wall_layers(h, dx))


def gravity_column(x, fluid, gravity, periodic=(), dx=0.0):
    """(|g|, H): gravity's magnitude and the fluid's height H along it (the extent of the fluid particles
    ``x[fluid]`` projected on g, plus ``dx``: each particle fills its lattice cell, so a column of n rows
    is n dx high, not (n - 1) dx -- a 1 m tank at 6 rows read 0.83 m), with g's components along periodic
    axes left out (a channel's driving force makes no column).  (0, 0) without gravity or fluid."""
    if gravity is None or not np.any(fluid):
        return 0.0, 0.0
    g = np.array(gravity, dtype=np.float64)
    g[list(periodic)] = 0.0
    gn = float(np.sqrt(g @ g))
    if gn == 0.0 or not np.isfinite(gn):
        return 0.0, 0.0
    z = np.asarray(x, dtype=np.float64)[np.asarray(fluid)] @ (g / gn)
    return gn, float(z.max() - z.min()) + float(dx or 0.0)


def wall_layers(h, dx):
    """Layers of boundary particles so a fluid particle at the wall sees a full support (2h): ceil(2h / dx),
    for h and dx finite and > 0."""
    _positive(h=h, dx=dx)
    return int(np.ceil(2.0 * h / dx))



def _channel_rows(L, dx, layers, wall_gap):
    """y of the fluid rows and of the lower / upper wall rows (see channel)."""
    m = int(round((L + 2 * wall_gap * dx) / dx))
    y0 = -wall_gap * dx
    fluid = y0 + dx * np.arange(1, m)
    lower = y0 - dx * np.arange(layers)
    upper = y0 + m * dx + dx * np.arange(layers)
    return fluid, lower, upper


def _extrude(rows, length, width, dx, dim):
    nx = int(round(length / dx))
    xs = (np.arange(nx) + 0.5) * dx
    if dim == 2:
        X, Y = np.meshgrid(xs, rows, indexing="ij")
        return np.stack([X.ravel(), Y.ravel()], axis=1)
    nz = int(round(width / dx))
    zs = (np.arange(nz) + 0.5) * dx
    X, Y, Z = np.meshgrid(xs, rows, zs, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)


def channel(length, width, L, dx, layers, dim, wall_gap=0.0):
    """Plane channel between plates normal to y (axis 1) whose surfaces are y = 0 and y = L, on one
    lattice of spacing dx (L + 2 wall_gap dx must be a multiple of dx): `layers` rows of wall particles
    per plate, the first at distance wall_gap dx beyond the surface (y = -wall_gap dx and
    L + wall_gap dx, then outwards every dx; negative = inside the gap), and fluid rows every dx in
    between.  wall_gap = 0: wall particles on the surface; 0.5: surface midway between the last fluid and
    the first wall row.  Along x (and z in 3D) cell-centred columns over [0, length) ([0, width)).
    Returns (fluid, lower wall, upper wall) as (N, dim) arrays."""
    f, lo, up = _channel_rows(L, dx, layers, wall_gap)
    return tuple(_extrude(rows, length, width, dx, dim) for rows in (f, lo, up))


def count_channel(length, width, L, dx, layers, dim, wall_gap=0.0):
    f, lo, up = _channel_rows(L, dx, layers, wall_gap)
    per_row = int(round(length / dx)) * (1 if dim == 2 else int(round(width / dx)))
    return per_row * (len(f) + len(lo) + len(up))


def lattice_shear_factor(dim, h_over_dx):
    """nu_eff / nu of the SPH viscous term (Eq. 3, Wendland kernel, support 2h) for a shear flow on the
    square / cubic lattice of spacing dx with xi = 1:  sum_j V_j |F(r)| x^2 y^2 / r^2, where
    grad W = F(r) r_ij.  The continuum (integral) value is 1/(dim + 2), hence the textbook xi = dim + 2;
    on a lattice with h/dx = 1.3 the sum is 19 % (2D) / 13 % (3D) smaller."""
    import itertools
    import math

    h = float(h_over_dx)
    norm = 21.0 / (16.0 * math.pi * h**3) if dim == 3 else 7.0 / (4.0 * math.pi * h**2)
    gradc = 5.0 * norm / h**2
    R = int(math.ceil(2 * h))
    o = np.array(list(itertools.product(range(-R, R + 1), repeat=dim)), dtype=float)
    r = np.sqrt((o**2).sum(1))
    o, r = o[(r > 0) & (r < 2 * h)], r[(r > 0) & (r < 2 * h)]
    F = gradc * (r / (2 * h) - 1) ** 3
    return float(np.sum(-F * o[:, 0] ** 2 * o[:, 1] ** 2 / r**2))


def lattice_xi(dim, h_over_dx):
    """xi that makes the viscous term exact for shear on the initial lattice (the calibration the paper
    does against Couette flow, done analytically): 1 / lattice_shear_factor.  h/dx = 1.3: 4.947 (2D),
    5.756 (3D); tends to 4 / 5 as h/dx grows."""
    return 1.0 / lattice_shear_factor(dim, h_over_dx)


def _row_coefficients(dim, h_over_dx):
    """c[k], k = 0..R: shear coupling sum_{offsets with y-offset k} |F(r)| x^2 / r^2 (units dx = 1)."""
    import itertools
    import math

    h = float(h_over_dx)
    norm = 21.0 / (16.0 * math.pi * h**3) if dim == 3 else 7.0 / (4.0 * math.pi * h**2)
    gradc = 5.0 * norm / h**2
    R = int(math.ceil(2 * h))
    o = np.array(list(itertools.product(range(-R, R + 1), repeat=dim)), dtype=float)
    r = np.sqrt((o**2).sum(1))
    keep = (r > 0) & (r < 2 * h)
    o, r = o[keep], r[keep]
    w = -gradc * (r / (2 * h) - 1) ** 3 * o[:, 0] ** 2 / r**2
    c = np.zeros(R + 1)
    np.add.at(c, np.abs(o[:, 1]).astype(int), w)
    return c


def lattice_wall_offset(dim, h_over_dx, layers=None, rows=200):
    """Where dynamic boundary particles put the no-slip wall for shear flow, in dx beyond the first wall
    row: the steady discrete Couette problem (fluid rows 1..rows-1 between wall rows <= 0 at rest and
    >= rows moving, the SPH viscous term summed over the lattice) solved exactly, its linear interior
    profile extrapolated to zero velocity.  Independent of xi; 0.011 (2D) at h/dx = 1.3, growing with h."""
    c = _row_coefficients(dim, h_over_dx)
    R = len(c) - 1
    nl = int(np.ceil(2.0 * h_over_dx)) if layers is None else int(layers)
    nf = rows - 1
    A = np.zeros((nf, nf))
    b = np.zeros(nf)
    for i in range(1, rows):
        for k in range(-R, R + 1):
            if k == 0:
                continue
            j = i + k
            ck = c[abs(k)]
            A[i - 1, i - 1] += ck
            if 1 <= j <= rows - 1:
                A[i - 1, j - 1] -= ck
            elif rows <= j <= rows + nl - 1:
                b[i - 1] += ck  # moving wall rows at velocity 1
            # lower wall rows (velocity 0) and rows beyond the wall layers add nothing to b
    u = np.linalg.solve(A, b)
    y = np.arange(1, rows, dtype=float)
    mid = slice(rows // 4, 3 * rows // 4)
    slope, icpt = np.polyfit(y[mid], u[mid], 1)
    return float(icpt / slope)   # zero crossing is at y = -icpt/slope; offset beyond row 0 = icpt/slope
