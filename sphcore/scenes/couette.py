"""Start-up Couette flow between two plates (Morris, Fox & Zhu 1997): the upper plate moves at V0 from
t = 0, the lower one is at rest; periodic along the flow (x) and, in 3D, across it (z).  The reference
the paper calibrates xi = 4.96333 against (:func:`sphcore.reference.couette_velocity`)."""
from __future__ import annotations

import math

import numpy as np

from . import register
from ._geometry import channel, count_channel, lattice_xi, wall_layers

#: fixed-step coefficient of the viscous limit dt = VISCOUS_DT h^2 / nu.  The explicit symplectic scheme
#: is stable for dt <= 2 / lambda_max of the SPH viscous operator (Eq. 3, Wendland, h = 1.3 dx):
#: lambda_max h^2 / nu = 17.4 (2D) / 17.9 (3D), i.e. dt <= 0.115 / 0.112 h^2 / nu -- the core's adaptive
#: 0.125 h^2 / nu is above that (a 2D Couette run at 0.125 diverges at t ~ 0.1 s), so these scenes fix dt.
#: lambda_max grows in proportion to xi, so the step is scaled by 4 / xi for xi > 4.
VISCOUS_DT = 0.1
#: density variation allowed by the sound-speed rule (Morris et al. 1997, Eq. 23): c0^2 >= U^2/delta
DELTA = 0.01


def sound_speed(V, L, nu, F=0.0, c0_factor=10.0):
    """Morris' rule c0^2 >= max(V^2, nu V / L, F L) / delta with delta = 1 / c0_factor^2."""
    return c0_factor * math.sqrt(max(V * V, nu * V / L, abs(F) * L))


def couette(dim: int = 2, n: int = 20, L: float = 1e-3, V0: float = 1.25e-5, nu: float = 1e-6,
            rho0: float = 1000.0, h_over_dx: float = 1.3, periodic_cells: int | None = None, c0: float | None = None,
            c0_factor: float = 10.0, xi: float | str | None = None, layers: int | None = None,
            wall_gap: float = 0.0, t_end: float = 0.5, **run):
    """Plate-driven start-up Couette flow.

    Parameters (defaults: Morris et al. 1997, Re = V0 L / nu = 0.0125):
      dim             2 or 3
      n               fluid particles across the gap (dx = L / n)                              [20]
      L               gap width [m]; the plates' effective surfaces are y = 0 and y = L       [1e-3]
      V0              upper plate speed along x from t = 0 [m/s]                               [1.25e-5]
      nu              kinematic viscosity [m^2/s] (mu = rho0 nu)                               [1e-6]
      rho0            reference density [kg/m^3]                                               [1000]
      h_over_dx       smoothing length / spacing                                               [1.3]
      periodic_cells  fluid columns along x (and z in 3D), the periodic length is this x dx;
                      None = ceil(4 h / dx) + 1 (the minimum a periodic axis needs, plus one)   [None]
      c0              sound speed [m/s]; None = c0_factor sqrt(max(V0^2, nu V0 / L))           [None]
      xi              viscous constant of Eq. 3; None = the Scene default (4.96333 3D, 4 2D);
                      "lattice" = lattice_xi(dim, h_over_dx), the value that makes the viscous
                      term exact for shear on the lattice (4.947 2D / 5.756 3D at h/dx = 1.3)  [None]
      layers          wall particle rows per plate; None = ceil(2h/dx) (full kernel support)  [None]
      wall_gap        distance of the first wall row beyond the plate surface, in dx: 0 puts the
                      wall particles' first row on y = 0 and y = L (n - 1 fluid rows between), 0.5
                      puts the surface midway between fluid and wall rows (n fluid rows)       [0]
      t_end           end time [s]                                                             [0.5]
      **run           any sphcore.Run field (cfl, integrator, strategy, ...); dt defaults to the fixed
                      step viscous_dt(h, nu, c0) = min(0.1 h^2 / nu, 0.2 h / c0)

    Geometry: one lattice of spacing dx across the channel: wall rows y = -(wall_gap + k) dx and
    L + (wall_gap + k) dx (k = 0..layers-1), fluid rows every dx in between.  The default wall_gap = 0
    is where the dynamic boundary particles' no-slip really acts: measured at n = 20 with the surface
    midway (wall_gap = 0.5), the steady SPH profile extrapolates to zero velocity 0.51 dx below the
    midway surface, i.e. on the first wall row (relative L2 error 2.4 % at steady state instead of
    < 0.5 %).  Upper wall particles carry v = (V0, 0[, 0]); dynamic boundary particles move with their
    prescribed velocity and are never integrated.  Periodic along x (and z in 3D).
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
    if periodic_cells is None:
        periodic_cells = int(math.ceil(4.0 * h_over_dx - 1e-9)) + 1
    length = periodic_cells * dx
    t = (nl + wall_gap) * dx
    lo = [0.0, -t - 2 * dx] + ([0.0] if dim == 3 else [])
    hi = [length, L + t + 2 * dx] + ([length] if dim == 3 else [])
    xi_value = resolve_xi(xi, dim, h_over_dx)
    xi_eff = xi_value if xi_value is not None else (4.96333 if dim == 3 else 4.0)
    run.setdefault("dt", viscous_dt(h, nu, c0, xi_eff, run.get("cfl", 0.2)))
    params = dict(dim=dim, n=int(n), L=L, V0=V0, nu=nu, rho0=rho0, h_over_dx=h_over_dx,
                  periodic_cells=int(periodic_cells), c0=c0, xi=xi, layers=nl, wall_gap=wall_gap)
    return Scene(name="couette", dim=dim, domain_lo=lo, domain_hi=hi, periodic=[0] if dim == 2 else [0, 2],
                 h=h, dx=dx, physics=Physics(rho0=rho0, c0=c0, viscosity=rho0 * nu, xi=xi_value),
                 run=Run(t_end=t_end, **run), builder=Builder(name="couette", params=params))


def plate_particles(scene, upper_velocity):
    """Shared by couette and poiseuille: fluid + two plates of wall particles, the upper one moving at
    upper_velocity along x."""
    p = scene.builder.params
    d = p["dim"]
    dx = p["L"] / p["n"]
    length = p["periodic_cells"] * dx
    fluid, lower, upper = channel(length, length, p["L"], dx, p["layers"], d, p["wall_gap"])
    x = np.concatenate([fluid, lower, upper])
    nf, nlw = len(fluid), len(lower)
    kind = np.zeros(len(x), np.int8)
    kind[nf:] = 1
    v = np.zeros_like(x)
    v[nf + nlw:, 0] = upper_velocity
    rho0 = scene.physics.rho0
    return {"x": x, "v": v, "rho": np.full(len(x), rho0), "mass": np.full(len(x), rho0 * dx**d), "kind": kind}


def viscous_dt(h, nu, c0, xi=None, cfl=0.2, dim=2):
    """Fixed time step min(VISCOUS_DT (4 / xi) h^2 / nu, cfl h / c0): the viscous eigenvalue grows with xi."""
    xi = 4.0 if xi is None else xi
    return min(VISCOUS_DT * (4.0 / max(xi, 4.0)) * h * h / nu, cfl * h / c0)


def resolve_xi(xi, dim, h_over_dx):
    """Builder xi parameter -> Physics.xi (None keeps the Scene default)."""
    if xi is None:
        return None
    if isinstance(xi, str):
        if xi != "lattice":
            raise ValueError(f"xi must be a number, None or 'lattice', got {xi!r}")
        return lattice_xi(dim, h_over_dx)
    return float(xi)


def particles(scene):
    return plate_particles(scene, scene.builder.params["V0"])


def estimate(scene):
    p = scene.builder.params
    dx = p["L"] / p["n"]
    length = p["periodic_cells"] * dx
    return count_channel(length, length, p["L"], dx, p["layers"], p["dim"], p["wall_gap"])


register(couette, particles, estimate)
