"""Body-force-driven start-up Poiseuille flow between fixed plates (Morris, Fox & Zhu 1997): fluid at rest
at t = 0, a body force F along x (the physics' gravity vector), periodic along the flow (and across it in
3D).  Reference: :func:`sphcore.reference.poiseuille_velocity`."""
from __future__ import annotations

import math

from . import register
from ._geometry import wall_layers
from ._geometry import count_channel
from .couette import plate_particles, resolve_xi, sound_speed, viscous_dt


def poiseuille(dim: int = 2, n: int = 20, L: float = 1e-3, F: float = 2e-4, nu: float = 1e-6,
               rho0: float = 1000.0, h_over_dx: float = 1.3, periodic_cells: int | None = None, c0: float | None = None,
               c0_factor: float = 10.0, xi: float | str | None = None, layers: int | None = None,
               wall_gap: float = 0.0, t_end: float = 0.5, **run):
    """Body-force-driven start-up flow between fixed plates.

    Parameters (defaults: Morris et al. 1997; peak velocity F L^2 / (8 nu) = 2.5e-5 m/s, Re = 0.025):
      dim             2 or 3
      n               fluid particles across the gap (dx = L / n)                              [20]
      L               gap width [m]; the plates' effective surfaces are y = 0 and y = L       [1e-3]
      F               body force per unit mass along x [m/s^2] (physics.gravity = (F, 0[, 0]))  [2e-4]
      nu              kinematic viscosity [m^2/s] (mu = rho0 nu)                               [1e-6]
      rho0            reference density [kg/m^3]                                               [1000]
      h_over_dx       smoothing length / spacing                                               [1.3]
      periodic_cells  fluid columns along x (and z in 3D); None = ceil(4 h / dx) + 1           [None]
      c0              sound speed [m/s]; None = c0_factor sqrt(max(V^2, nu V / L, F L)),
                      V = F L^2 / (8 nu) (Morris' rule, density variation 1 / c0_factor^2)    [None]
      xi              viscous constant; None = Scene default (4.96333 3D, 4 2D); "lattice" =
                      lattice_xi(dim, h_over_dx) (see couette)                                 [None]
      layers          wall rows per plate; None = ceil(2h/dx)                                  [None]
      wall_gap        distance of the first wall row beyond the plate surface, in dx (see couette) [0]
      t_end           end time [s]                                                             [0.5]
      **run           any sphcore.Run field; dt defaults to viscous_dt(h, nu, c0) (see couette)

    Geometry as :func:`sphcore.scenes.couette` (by default the first wall rows on the plate surfaces
    y = 0 and y = L, n - 1 fluid rows between); both walls at rest.
    """
    from ..scene import Builder, Physics, Run, Scene

    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if int(n) < 2:
        raise ValueError(f"n must be >= 2 (fluid particles across the gap), got {n}")
    dx = L / int(n)
    h = h_over_dx * dx
    nl = wall_layers(h, dx) if layers is None else int(layers)
    V = F * L * L / (8.0 * nu)
    c0 = sound_speed(V, L, nu, F=F, c0_factor=c0_factor) if c0 is None else float(c0)
    if periodic_cells is None:
        periodic_cells = int(math.ceil(4.0 * h_over_dx - 1e-9)) + 1
    length = periodic_cells * dx
    t = (nl + wall_gap) * dx
    lo = [0.0, -t - 2 * dx] + ([0.0] if dim == 3 else [])
    hi = [length, L + t + 2 * dx] + ([length] if dim == 3 else [])
    grav = [float(F), 0.0] + ([0.0] if dim == 3 else [])
    xi_value = resolve_xi(xi, dim, h_over_dx)
    xi_eff = xi_value if xi_value is not None else (4.96333 if dim == 3 else 4.0)
    run.setdefault("dt", viscous_dt(h, nu, c0, xi_eff, run.get("cfl", 0.2)))
    params = dict(dim=dim, n=int(n), L=L, F=F, nu=nu, rho0=rho0, h_over_dx=h_over_dx,
                  periodic_cells=int(periodic_cells), c0=c0, xi=xi, layers=nl, wall_gap=wall_gap)
    return Scene(name="poiseuille", dim=dim, domain_lo=lo, domain_hi=hi, periodic=[0] if dim == 2 else [0, 2],
                 h=h, dx=dx, physics=Physics(rho0=rho0, c0=c0, viscosity=rho0 * nu, xi=xi_value, gravity=grav),
                 run=Run(t_end=t_end, **run), builder=Builder(name="poiseuille", params=params))


def particles(scene):
    return plate_particles(scene, 0.0)


def estimate(scene):
    p = scene.builder.params
    dx = p["L"] / p["n"]
    length = p["periodic_cells"] * dx
    return count_channel(length, length, p["L"], dx, p["layers"], p["dim"], p["wall_gap"])


register(poiseuille, particles, estimate)
