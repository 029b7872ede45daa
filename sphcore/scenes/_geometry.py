"""Lattice helpers shared by the scene builders."""
from __future__ import annotations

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


def hydrostatic_density(depth, rho0, c0, gamma, g):
    """Tait-consistent density at a depth below a free surface: p = rho0 g depth."""
    b = c0 * c0 * rho0 / gamma
    return rho0 * (1.0 + rho0 * g * np.maximum(depth, 0.0) / b) ** (1.0 / gamma)


def wall_layers(h, dx):
    """Layers of boundary particles so a fluid particle at the wall sees a full support (2h)."""
    return int(np.ceil(2.0 * h / dx))


def channel(length, width, L, dx, layers, dim):
    """Plane channel between plates normal to y (axis 1): fluid on the cell-centred lattice filling
    [0, length) x [0, L) (x [0, width) along z in 3D), and `layers` rows of wall particles below y = 0 and
    above y = L at the same spacing, so the lattice is continuous across each wall and the plates'
    effective surfaces lie at y = 0 and y = L, half a spacing beyond the last fluid row.
    Returns (fluid (Nf, dim), lower wall, upper wall)."""
    t = layers * dx
    if dim == 2:
        fluid = lattice([0.0, 0.0], [length, L], dx)
        lower = lattice([0.0, -t], [length, 0.0], dx)
        upper = lattice([0.0, L], [length, L + t], dx)
    else:
        fluid = lattice([0.0, 0.0, 0.0], [length, L, width], dx)
        lower = lattice([0.0, -t, 0.0], [length, 0.0, width], dx)
        upper = lattice([0.0, L, 0.0], [length, L + t, width], dx)
    return fluid, lower, upper


def count_channel(length, width, L, dx, layers, dim):
    t = layers * dx
    if dim == 2:
        return count_lattice([0, 0], [length, L], dx) + 2 * count_lattice([0, 0], [length, t], dx)
    return count_lattice([0, 0, 0], [length, L, width], dx) + 2 * count_lattice([0, 0, 0], [length, t, width], dx)
