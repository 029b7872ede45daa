"""Water at rest under gravity in an open walled tank: the check of pressure, wall repulsion and long-time
stillness (reference :func:`sphcore.reference.hydrostatic_pressure`).  2D or 3D."""
from __future__ import annotations

import math
from typing import Optional

from . import register
from ._geometry import count_still_water_in_open_tank, still_water_in_open_tank, wall_layers
from ._params import Count, Dim, HOverDx, NonNegative, Positive

G = 9.81


def hydrostatic_tank(dim: Dim = 2, n: Count = 20, H: Positive = 1.0, width: Optional[Positive] = None,
                     depth: Optional[Positive] = None, tank_height: Optional[Positive] = None,
                     rho0: Positive = 1000.0, g: Positive = G, h_over_dx: HOverDx = 1.5, c0_factor: Positive = 10.0,
                     nu: Optional[NonNegative] = None, t_end: Positive = 2.0, **run):
    """Fluid block [0, width] x [0, H] (x [0, depth] in 3D) at rest in an open tank with dynamic boundary
    walls (floor and side walls, ceil(2h/dx) particle rows), gravity -g along the last axis.

    Parameters:
      dim          2 or 3
      n            fluid particles over the depth H (dx = H / n)                                [20]
      H            fluid depth [m]                                                               [1.0]
      width        tank (and fluid) width along x [m], rounded to whole dx; None = H             [None]
      depth        tank width along y in 3D [m]; None = width                                    [None]
      tank_height  height of the side walls [m], rounded up to whole rows; None = 1.25 H         [None]
      rho0         reference density [kg/m^3]                                                    [1000]
      g            gravitational acceleration [m/s^2]                                            [9.81]
      h_over_dx    smoothing length / spacing.  The lattice sum of the pressure-gradient term,
                   sum_j V_j |F(r)| z^2 (continuum 1), is 0.974 (2D) / 0.979 (3D) at h/dx = 1.3 and
                   0.997 / 1.001 at 1.5: at 1.3 the settled pressure gradient is 2.7 % too steep   [1.5]
      c0_factor    c0 = c0_factor sqrt(g H)                                                      [10]
      nu           kinematic viscosity [m^2/s]; None = 0.05 h c0 (the damping that lets the
                   start-up pressure waves settle; it does not change the equilibrium)           [None]
      t_end        end time [s]                                                                  [2.0]
      **run        any sphcore.Run field

    Fluid and wall particles start on one lattice (the wall surfaces are half a spacing beyond the
    outermost fluid particles: x = 0, x = width, z = 0) with the Tait-consistent hydrostatic density
    of their depth below z = H (walls below the floor get the density of their depth too, so the start
    is in equilibrium up to the kernel's discretisation error), and mass rho dx^dim (each particle fills
    its cell; mass rho0 dx^dim would make m / rho short by the compression, 1 / c0_factor^2 at the
    floor, and steepen the settled pressure by that much).
    """
    from ..scene import Builder, Physics, Run, Scene

    W = H if width is None else float(width)
    D = W if depth is None else float(depth)
    if dim == 2 and D != W:     # (taken and ignored: a 2D tank has no depth along y)
        raise ValueError(f"scene 'hydrostatic_tank': depth = {D:g} is the tank's extent along y, which a 2D scene "
                         f"does not have (dim=2): leave it out")
    top = 1.25 * H if tank_height is None else float(tank_height)
    dx = H / int(n)
    top = dx * math.ceil(top / dx - 1e-9)  # whole lattice rows
    W = dx * max(1, round(W / dx))
    D = dx * max(1, round(D / dx))
    h = h_over_dx * dx
    c0 = c0_factor * math.sqrt(g * H)
    nu_ = 0.05 * h * c0 if nu is None else float(nu)
    t = wall_layers(h, dx) * dx
    if dim == 2:
        lo, hi = [-t - 2 * dx, -t - 2 * dx], [W + t + 2 * dx, top + 2 * dx]
        grav = [0.0, -g]
    else:
        lo, hi = [-t - 2 * dx, -t - 2 * dx, -t - 2 * dx], [W + t + 2 * dx, D + t + 2 * dx, top + 2 * dx]
        grav = [0.0, 0.0, -g]
    params = dict(dim=dim, n=int(n), H=H, width=W, depth=D, tank_height=top, rho0=rho0, g=g, h_over_dx=h_over_dx,
                  c0_factor=c0_factor, nu=nu_)
    return Scene(name="hydrostatic_tank", dim=dim, domain_lo=lo, domain_hi=hi, h=h, dx=dx,
                 physics=Physics(rho0=rho0, c0=c0, viscosity=rho0 * nu_, gravity=grav),
                 run=Run(t_end=t_end, **run), builder=Builder(name="hydrostatic_tank", params=params))


def _boxes(p):
    if p["dim"] == 2:
        return ([0.0, 0.0], [p["width"], p["H"]]), ([0.0, 0.0], [p["width"], p["tank_height"]])
    return (([0.0, 0.0, 0.0], [p["width"], p["depth"], p["H"]]),
            ([0.0, 0.0, 0.0], [p["width"], p["depth"], p["tank_height"]]))


def particles(scene):
    p = scene.builder.params
    # each particle fills its lattice cell: m / rho = dx^dim exactly (see the builder's docstring)
    return still_water_in_open_tank(*_boxes(p), p["H"] / p["n"], scene.h, scene.physics, p["H"], p["g"])


def estimate(scene):
    p = scene.builder.params
    return count_still_water_in_open_tank(*_boxes(p), p["H"] / p["n"], scene.h)


def check(p):
    """The fluid fits in the tank."""
    if p["tank_height"] < p["H"]:
        raise ValueError(f"builder.params: tank_height = {p['tank_height']:g} must be >= H = {p['H']:g} "
                         f"(the fluid must fit in the tank)")


register(hydrostatic_tank, particles, estimate, check)
