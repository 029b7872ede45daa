"""A piston wavemaker at one end of a flat-bottomed tank: regular waves, checked against Biesel's linear
wavemaker theory (:func:`sphcore.reference.piston_wave_height`).  2D or 3D (a flume of some width).

The piston is the tank's x = 0 wall, moved by a :class:`sphcore.Motion` ('translate' along x, phase -pi/2:
it starts at rest, s = stroke / 2 (1 - cos 2 pi t / period), so it sweeps [0, stroke] and never leaves the
floor).  Viscosity defaults to the laminar equivalent of an artificial viscosity alpha = 0.01, nu = alpha h
c0 / (2 (dim + 2)) (Monaghan 2005, section 4.1): the dissipation DualSPHysics' wave cases run with, enough
to keep the dynamic boundary quiet and a tenth of what would damp the waves within a wavelength.
"""
from __future__ import annotations

import math
from typing import Optional

from . import register
from ._geometry import count_still_water_in_open_tank, still_water_in_open_tank, wall_layers
from ._params import Count, Dim, HOverDx, NonNegative, Positive

G = 9.81


def wave_tank(dim: Dim = 2, depth: Positive = 0.2, n: Count = 20, length: Positive = 3.0,
              width: Optional[Positive] = None, tank_height: Optional[Positive] = None, period: Positive = 1.0,
              stroke: Positive = 0.04, rho0: Positive = 1000.0, g: Positive = G, h_over_dx: HOverDx = 1.3,
              c0_factor: Positive = 10.0, alpha: NonNegative = 0.01, absorber: NonNegative = 0.0,
              redumax: NonNegative = 10.0, t_end: Positive = 4.0, **run):
    """Water of depth ``depth`` in a tank [0, length] (by [0, width] along y in 3D) with a piston wavemaker at
    x = 0.

    Parameters:
      dim          2 or 3
      depth        still-water depth [m]                                                      [0.2]
      n            fluid particles over the depth (dx = depth / n)                             [20]
      length       tank length from the piston's rest position to the far wall [m], whole dx   [3.0]
      width        flume width along y in 3D [m], whole dx; None = 0.75 depth (3n / 4 rows)    [None]
                   (the dynamic boundary's side walls slow the wave: 2 rows at n = 8 gave 0.42 of Biesel's
                   height, 6 rows 0.95; with physics.wall_model = "adami" 2 rows at n = 10 gave 0.67 against
                   the dynamic boundary's 0.27: README, Validation)
      tank_height  side walls' height [m], whole rows; None = 1.5 depth                        [None]
      period       wave (piston) period [s]                                                    [1.0]
      stroke       piston stroke, peak to peak [m]                                             [0.04]
      rho0         reference density [kg/m^3]                                                  [1000]
      g            gravitational acceleration [m/s^2]                                          [9.81]
      h_over_dx    smoothing length / spacing                                                  [1.3]
      c0_factor    c0 = c0_factor sqrt(g depth)                                                [10]
      alpha        the viscosity as an artificial-viscosity alpha: nu = alpha h c0 / (2 (dim + 2)) [0.01]
      absorber     length of a damping zone (sphcore.Damping, a numerical beach) ending at the far wall
                   [m]; 0 = none, the far wall reflects.  One to two wavelengths absorb most of a wave     [0]
      redumax      the damping zone's largest velocity reduction rate [1/s]                      [10]
      t_end        end time [s]                                                                [4.0]
      **run        any sphcore.Run field

    The waves' height along the tank comes from ``surface_height`` (or ``sphcore probe --height X``).  Until
    the first wave reflected by the far wall returns (about 2 length / group speed), the far field is
    Biesel's progressive wave: H = stroke * 2 (cosh 2kd - 1) / (sinh 2kd + 2kd), with k from the dispersion
    relation (2 pi / period)^2 = g k tanh(k d).  With an ``absorber`` the reflection stays small after that
    (sphcore.reference.wave_number gives the wavelength 2 pi / k to size it).
    """
    from ..scene import Builder, Damping, Motion, Physics, Run, Scene

    dx = depth / int(n)
    L = dx * max(1, round(length / dx))
    W = dx * max(1, round((0.75 * depth if width is None else float(width)) / dx))
    # (taken and ignored: a 2D flume has no width; 0.25 depth was the default of files written before 0.1.0's
    # side-wall finding, which stored it)
    if dim == 2 and W not in (dx * max(1, round(f * depth / dx)) for f in (0.75, 0.25)):
        raise ValueError(f"scene 'wave_tank': width = {W:g} is the flume's extent along y, which a 2D scene does "
                         f"not have (dim=2): leave it out")
    top = dx * math.ceil((1.5 * depth if tank_height is None else float(tank_height)) / dx - 1e-9)
    h = h_over_dx * dx
    c0 = c0_factor * math.sqrt(g * depth)
    nu = alpha * h * c0 / (2.0 * (dim + 2))
    t = wall_layers(h, dx) * dx
    if dim == 2:
        lo, hi = [-t - 2 * dx, -t - 2 * dx], [L + t + 2 * dx, top + 2 * dx]
        grav = [0.0, -g]
        sel_lo, sel_hi = [-t - 0.5 * dx, 0.0], [0.0, top]
        direction = [1.0, 0.0]
    else:
        lo, hi = [-t - 2 * dx, -t - 2 * dx, -t - 2 * dx], [L + t + 2 * dx, W + t + 2 * dx, top + 2 * dx]
        grav = [0.0, 0.0, -g]
        sel_lo, sel_hi = [-t - 0.5 * dx, 0.0, 0.0], [0.0, W, top]
        direction = [1.0, 0.0, 0.0]
    piston = Motion(kind="translate", select_lo=sel_lo, select_hi=sel_hi, amplitude=0.5 * stroke, period=period,
                    phase=-0.5 * math.pi, direction=direction)
    zero = [0.0] * (dim - 1)
    damping = [Damping(start=[L - float(absorber)] + zero, end=[L] + zero, redumax=redumax)] if absorber > 0 else []
    params = dict(dim=dim, depth=depth, n=int(n), length=L, width=W, tank_height=top, period=period, stroke=stroke,
                  rho0=rho0, g=g, h_over_dx=h_over_dx, c0_factor=c0_factor, alpha=alpha, absorber=absorber,
                  redumax=redumax)
    return Scene(name="wave_tank", dim=dim, domain_lo=lo, domain_hi=hi, h=h, dx=dx,
                 physics=Physics(rho0=rho0, c0=c0, viscosity=rho0 * nu, gravity=grav),
                 run=Run(t_end=t_end, **run), motion=[piston], damping=damping,
                 builder=Builder(name="wave_tank", params=params))


def _boxes(p):
    if p["dim"] == 2:
        return ([0.0, 0.0], [p["length"], p["depth"]]), ([0.0, 0.0], [p["length"], p["tank_height"]])
    return (([0.0, 0.0, 0.0], [p["length"], p["width"], p["depth"]]),
            ([0.0, 0.0, 0.0], [p["length"], p["width"], p["tank_height"]]))


def particles(scene):
    p = scene.builder.params
    return still_water_in_open_tank(*_boxes(p), p["depth"] / p["n"], scene.h, scene.physics, p["depth"], p["g"])


def estimate(scene):
    p = scene.builder.params
    return count_still_water_in_open_tank(*_boxes(p), p["depth"] / p["n"], scene.h)


def check(p):
    """The water fits in the tank, and the piston's stroke in front of it."""
    if p["tank_height"] <= p["depth"]:
        raise ValueError(f"builder.params: tank_height = {p['tank_height']:g} must be > depth = {p['depth']:g}")
    if p["stroke"] >= 0.5 * p["length"]:
        raise ValueError(f"builder.params: stroke = {p['stroke']:g} must be < length / 2 = {0.5 * p['length']:g}")
    if p.get("absorber", 0.0) > p["length"] - p["stroke"]:
        raise ValueError(f"builder.params: absorber = {p['absorber']:g} must be <= length - stroke = "
                         f"{p['length'] - p['stroke']:g} (the zone would reach the piston)")


register(wave_tank, particles, estimate, check)
