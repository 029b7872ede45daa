"""Dam break: a water column of width a and height 2a collapsing in a tank (Martin & Moyce 1952;
Ritter's shallow-water front speed 2 sqrt(g H) bounds the surge).  2D or 3D."""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from . import register
from ._geometry import count_lattice, count_tank_walls, hydrostatic_density, lattice, tank_walls, wall_layers
from ._params import Dim, HOverDx, NonNegative, Positive

G = 9.81


def dam_break(dim: Dim = 2, dx: Positive = 0.0125, a: Positive = 0.25, column_height: Optional[Positive] = None,
              tank_length: Optional[Positive] = None, tank_height: Optional[Positive] = None,
              tank_width: Optional[Positive] = None, h_over_dx: HOverDx = 1.3, c0_factor: Positive = 10.0,
              viscosity: NonNegative = 0.0, t_end: Positive = 1.0, **run):
    """Water column [0, a] x [0, 2a] (x [0, tank_width] in 3D) at rest, released at t = 0 in an open tank
    [0, tank_length] x [0, tank_height] with dynamic boundary walls; the domain reaches 1.5 tank_height
    (DualSPHysics' margin above an open tank).  c0 = c0_factor sqrt(2 g H).
    The column starts at the Tait-consistent hydrostatic density of its depth below H, and so do the wall
    particles within a kernel support (2h) of it below H (the floor under it and 2h beyond, the left wall,
    in 3D the side walls beside it), as hydrostatic_tank's walls; the other walls start at rho0.  Every
    particle's mass is rho dx^dim.
    Defaults: column_height = 2a, tank_length = 4a, tank_height = 3a, tank_width = a (3D).
    The 'front' diagnostic is the largest x of the fluid."""
    from ..scene import Builder, Physics, Run, Scene

    H = 2 * a if column_height is None else column_height
    L = 4 * a if tank_length is None else tank_length
    top = 3 * a if tank_height is None else tank_height
    W = a if tank_width is None else tank_width
    if dim == 2 and W != a:     # (taken and ignored: a 2D tank has no width)
        raise ValueError(f"scene 'dam_break': tank_width = {W:g} is the tank's extent along y, which a 2D scene "
                         f"does not have (dim=2): leave it out")
    h = h_over_dx * dx
    layers = wall_layers(h, dx)
    t = layers * dx
    lo = [-t - 2 * dx] * dim
    # the domain reaches half the tank's height above its open top, as DualSPHysics' dam-break cases set
    # theirs (posmax z = "default + 50%"): the run-up on the far wall and the splash fall back in; fluid
    # beyond the domain is removed (run.max_out_fraction)
    sky = 1.5 * top
    hi = [L + t + 2 * dx, sky] if dim == 2 else [L + t + 2 * dx, W + t + 2 * dx, sky]
    if dim == 3:
        lo = [-t - 2 * dx, -t - 2 * dx, -t - 2 * dx]
    c0 = c0_factor * math.sqrt(2 * G * H)
    params = dict(dim=dim, dx=dx, a=a, column_height=H, tank_length=L, tank_height=top, tank_width=W,
                  h_over_dx=h_over_dx, c0_factor=c0_factor, viscosity=viscosity)
    grav = [0.0] * dim
    grav[-1] = -G
    return Scene(name="dam_break", dim=dim, domain_lo=lo, domain_hi=hi, h=h, dx=dx,
                 physics=Physics(rho0=1000.0, c0=c0, viscosity=viscosity, gravity=grav),
                 run=Run(t_end=t_end, **run), builder=Builder(name="dam_break", params=params),
                 diagnostics=["front"])


def _boxes(p):
    d = p["dim"]
    if d == 2:
        col = ([0.0, 0.0], [p["a"], p["column_height"]])
        tank = ([0.0, 0.0], [p["tank_length"], p["tank_height"]])
    else:
        col = ([0.0, 0.0, 0.0], [p["a"], p["tank_width"], p["column_height"]])
        tank = ([0.0, 0.0, 0.0], [p["tank_length"], p["tank_width"], p["tank_height"]])
    return col, tank


def particles(scene):
    p = scene.builder.params
    dx = p["dx"]
    (clo, chi), (tlo, thi) = _boxes(p)
    fluid = lattice(clo, chi, dx)
    walls = tank_walls(tlo, thi, dx, wall_layers(scene.h, dx), open_top=True)
    x = np.concatenate([fluid, walls])
    n_f = len(fluid)
    kind = np.zeros(len(x), np.int8)
    kind[n_f:] = 1
    ph = scene.physics
    # the hydrostatic density of the depth below the column's top H, for the fluid and for the walls the
    # column rests on and against: the wall particles within a kernel support (2h) of the column -- those its
    # particles see at t = 0 (the floor under x in [0, a] and a support beyond, the left wall, in 3D the side
    # walls beside it), below H.  Walls at rho0 (zero pressure) under the column pulled its bottom row into
    # the floor at 18 g at t = 0 and emptied the floor's pressure to 0.6 rho g H in 2 ms, before the free
    # face's release wave could arrive (a / (2 c0) = 4 ms): a start-up transient of the boundary, not the
    # flow.  The other walls (above H, or beyond the column's reach) start at rho0, as no fluid is on them.
    depth = np.maximum(p["column_height"] - x[:, -1], 0.0)
    wet = kind == 0
    wet[n_f:] = _box_distance(walls, clo, chi) < 2.0 * scene.h
    rho = np.full(len(x), ph.rho0)
    rho[wet] = hydrostatic_density(depth[wet], ph.rho0, ph.c0, ph.gamma, G)
    # each particle fills its lattice cell, m / rho = dx^dim, walls too (as hydrostatic_tank's); mass
    # rho0 dx^dim would make m / rho short by the compression
    mass = rho * dx ** scene.dim
    return {"x": x, "v": np.zeros_like(x), "rho": rho, "mass": mass, "kind": kind}


def _box_distance(x, lo, hi):
    """Euclidean distance of points (N, dim) to the box [lo, hi] (0 inside)."""
    below = np.maximum(np.asarray(lo) - x, 0.0)
    above = np.maximum(x - np.asarray(hi), 0.0)
    return np.sqrt(((below + above) ** 2).sum(axis=1))


def estimate(scene):
    p = scene.builder.params
    (clo, chi), (tlo, thi) = _boxes(p)
    return count_lattice(clo, chi, p["dx"]) + count_tank_walls(tlo, thi, p["dx"], wall_layers(scene.h, p["dx"]))


def check(p):
    """The column fits in the tank and holds at least one particle row along each side."""
    for name, limit in (("a", "tank_length"), ("column_height", "tank_height")):
        if p[name] > p[limit]:
            raise ValueError(f"builder.params: {name} = {p[name]:g} must be <= {limit} = {p[limit]:g} "
                             f"(the column must fit in the tank)")
    for name in ("a", "column_height") + (("tank_width",) if p["dim"] == 3 else ()):
        if p[name] < p["dx"]:
            raise ValueError(f"builder.params: {name} = {p[name]:g} must be >= dx = {p['dx']:g} (one particle row)")


register(dam_break, particles, estimate, check)
