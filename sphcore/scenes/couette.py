"""Start-up Couette flow between two plates (Morris, Fox & Zhu 1997): the upper plate moves at V0 from
t = 0, the lower one is at rest; periodic along the flow (x) and, in 3D, across it (z).  The reference
the paper calibrates xi = 4.96333 against (:func:`sphcore.reference.couette_velocity`)."""
from __future__ import annotations

import math

import numpy as np

from . import register
from ._geometry import channel, count_channel, wall_layers  # noqa: F401

#: density variation allowed by the sound-speed rule (Morris et al. 1997, Eq. 23): c0^2 >= U^2/delta
DELTA = 0.01


def sound_speed(V, L, nu, F=0.0, c0_factor=10.0):
    """Morris' rule c0^2 >= max(V^2, nu V / L, F L) / delta with delta = 1 / c0_factor^2."""
    return c0_factor * math.sqrt(max(V * V, nu * V / L, abs(F) * L))


def couette(dim: int = 2, n: int = 20, L: float = 1e-3, V0: float = 1.25e-5, nu: float = 1e-6,
            rho0: float = 1000.0, h_over_dx: float = 1.3, periodic_cells: int = 6, c0: float | None = None,
            c0_factor: float = 10.0, xi: float | None = None, layers: int | None = None,
            wall_offset: float = 0.0, t_end: float = 0.5, **run):
    """Plate-driven start-up Couette flow.

    Parameters (defaults: Morris et al. 1997, Re = V0 L / nu = 0.0125):
      dim             2 or 3
      n               fluid particles across the gap (dx = L / n)                              [20]
      L               gap width [m]; the plates' effective surfaces are y = 0 and y = L       [1e-3]
      V0              upper plate speed along x from t = 0 [m/s]                               [1.25e-5]
      nu              kinematic viscosity [m^2/s] (mu = rho0 nu)                               [1e-6]
      rho0            reference density [kg/m^3]                                               [1000]
      h_over_dx       smoothing length / spacing                                               [1.3]
      periodic_cells  fluid columns along x (and z in 3D), the periodic length is this x dx    [6]
      c0              sound speed [m/s]; None = c0_factor sqrt(max(V0^2, nu V0 / L))           [None]
      xi              viscous constant of Eq. 3; None = the scene default (4.96333 3D, 4 2D)    [None]
      layers          wall particle rows per plate; None = ceil(2h/dx) (full kernel support)  [None]
      wall_offset     shift of both wall lattices away from the fluid, in units of dx          [0]
      t_end           end time [s]                                                             [0.5]
      **run           any sphcore.Run field (cfl, dt, integrator, strategy, ...)

    Geometry: fluid on the cell-centred lattice y = (j + 1/2) dx, j = 0..n-1; the wall rows continue the
    lattice, y = -(k + 1/2) dx and L + (k + 1/2) dx (k = 0..layers-1), so a plate's surface -- where the
    exact solution puts the no-slip wall -- is half a spacing beyond the last fluid row, midway between
    fluid and wall particles.  Upper wall particles carry v = (V0, 0[, 0]); they are dynamic boundary
    particles, which move with their prescribed velocity and are never integrated.
    """
    from ..scene import Builder, Physics, Run, Scene

    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if int(n) < 2:
        raise ValueError(f"n must be >= 2 (fluid particles across the gap), got {n}")
    dx = L / int(n)
    h = h_over_dx * dx
    nl = wall_layers(h, dx) if layers is None else int(layers)
    c0 = sound_speed(V0, L, nu, c0_factor=c0_factor) if c0 is None else float(c0)
    length = periodic_cells * dx
    t = (nl + abs(wall_offset)) * dx
    lo = [0.0, -t - 2 * dx] + ([0.0] if dim == 3 else [])
    hi = [length, L + t + 2 * dx] + ([length] if dim == 3 else [])
    params = dict(dim=dim, n=int(n), L=L, V0=V0, nu=nu, rho0=rho0, h_over_dx=h_over_dx,
                  periodic_cells=int(periodic_cells), c0=c0, xi=xi, layers=nl, wall_offset=wall_offset)
    return Scene(name="couette", dim=dim, domain_lo=lo, domain_hi=hi, periodic=[0] if dim == 2 else [0, 2],
                 h=h, dx=dx, physics=Physics(rho0=rho0, c0=c0, viscosity=rho0 * nu, xi=xi),
                 run=Run(t_end=t_end, **run), builder=Builder(name="couette", params=params))


def plate_particles(scene, upper_velocity, name):
    """Shared by couette and poiseuille: fluid + two walls, the upper one moving at upper_velocity."""
    p = scene.builder.params
    d = p["dim"]
    dx = p["L"] / p["n"]
    length = p["periodic_cells"] * dx
    fluid, lower, upper = channel(length, length, p["L"], dx, p["layers"], d)
    off = p.get("wall_offset", 0.0) * dx
    lower[:, 1] -= off
    upper[:, 1] += off
    x = np.concatenate([fluid, lower, upper])
    nf, nlw = len(fluid), len(lower)
    kind = np.zeros(len(x), np.int8)
    kind[nf:] = 1
    v = np.zeros_like(x)
    v[nf + nlw:, 0] = upper_velocity
    rho0 = scene.physics.rho0
    return {"x": x, "v": v, "rho": np.full(len(x), rho0), "mass": np.full(len(x), rho0 * dx**d), "kind": kind}


def particles(scene):
    return plate_particles(scene, scene.builder.params["V0"], "couette")


def estimate(scene):
    p = scene.builder.params
    dx = p["L"] / p["n"]
    length = p["periodic_cells"] * dx
    return count_channel(length, length, p["L"], dx, p["layers"], p["dim"])


register(couette, particles, estimate)
