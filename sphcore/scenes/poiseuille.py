"""Body-force-driven start-up Poiseuille flow between fixed plates (Morris, Fox & Zhu 1997): fluid at rest
at t = 0, a body force F along x (the physics' gravity vector), periodic along the flow (and across it in
3D).  Reference: :func:`sphcore.reference.poiseuille_velocity`."""
from __future__ import annotations

from typing import Optional

from . import register
from ._params import Count, Dim, HOverDx, Intervals, Positive
from .couette import WallGap, Xi, channel_estimate, channel_scene, plate_particles, sound_speed


def poiseuille(dim: Dim = 2, n: Intervals = 20, L: Positive = 1e-3, F: float = 2e-4, nu: Positive = 1e-6,
               rho0: Positive = 1000.0, h_over_dx: HOverDx = 1.3, periodic_cells: Optional[Count] = None,
               c0: Optional[Positive] = None, c0_factor: Positive = 10.0, xi: Xi = "lattice",
               layers: Optional[Count] = None, wall_gap: WallGap = "auto", t_end: Positive = 0.5, **run):
    """Body-force-driven start-up flow between fixed plates.

    Parameters (defaults: Morris et al. 1997; peak velocity F L^2 / (8 nu) = 2.5e-5 m/s, Re = 0.025):
      dim             2 or 3
      n               lattice intervals between the two first wall rows (n - 1 fluid rows)    [20]
      L               gap width [m]; plate surfaces at y = 0 and y = L                         [1e-3]
      F               body force per unit mass along x [m/s^2] (physics.gravity = (F, 0[, 0]))  [2e-4]
      nu              kinematic viscosity [m^2/s] (mu = rho0 nu)                               [1e-6]
      rho0            reference density [kg/m^3]                                               [1000]
      h_over_dx       smoothing length / spacing                                               [1.3]
      periodic_cells  fluid columns along x (and z in 3D); None = ceil(4 h / dx) + 1           [None]
      c0              sound speed [m/s]; None = c0_factor sqrt(max(V^2, nu V / L, F L)),
                      V = F L^2 / (8 nu) (Morris' rule)                                        [None]
      c0_factor       see c0                                                                   [10]
      xi              viscous constant; 'lattice' = lattice_xi(dim, h_over_dx) (see couette);
                      None = the Scene default: in 3D the paper's 4.96333 (nu_eff = 0.86 nu on
                      the h/dx = 1.3 lattice: the steady profile 16 % too fast, 15 % measured
                      at n = 8), in 2D the lattice value, as 'lattice'; or a number            ['lattice']
      layers          wall rows per plate; None = ceil(2h/dx)                                  [None]
      wall_gap        first wall row beyond the plate surface, in dx; 'auto' = the effective
                      no-slip offset of dynamic boundary particles (see couette)               ['auto']
      t_end           end time [s]                                                             [0.5]
      **run           any sphcore.Run field; dt defaults to viscous_dt (see couette)

    Geometry as :func:`sphcore.scenes.couette`; both walls at rest.  The steady amplitude is
    proportional to 1 / nu_eff, so unlike Couette flow it shows the viscous term's lattice error
    directly: with the continuum xi = 4 (2D) at h/dx = 1.3 the SPH viscosity is 0.81 nu -> 24 % too fast.
    """
    V = F * L * L / (8.0 * nu)
    c0 = sound_speed(V, L, nu, F=F, c0_factor=c0_factor, scale="F") if c0 is None else float(c0)
    grav = [float(F), 0.0] + ([0.0] if dim == 3 else [])
    return channel_scene("poiseuille", dim=dim, n=n, L=L, nu=nu, rho0=rho0, h_over_dx=h_over_dx,
                         periodic_cells=periodic_cells, c0=c0, xi=xi, layers=layers, wall_gap=wall_gap,
                         t_end=t_end, gravity=grav, extra=dict(F=F, c0_factor=c0_factor), run=run)


def particles(scene):
    return plate_particles(scene, 0.0)


register(poiseuille, particles, channel_estimate)
