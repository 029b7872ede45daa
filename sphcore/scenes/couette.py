"""Start-up Couette flow between two plates (Morris, Fox & Zhu 1997): the upper plate moves at V0 from
t = 0, the lower one is at rest; periodic along the flow (x) and, in 3D, across it (z).  The reference
the paper calibrates xi = 4.96333 against (:func:`sphcore.reference.couette_velocity`).

The plate scenes (this one and :mod:`sphcore.scenes.poiseuille`) share the geometry helpers here."""
from __future__ import annotations

import math
from typing import Annotated, Literal, Optional

import numpy as np
from pydantic import Field

from . import register
from ._geometry import channel, count_channel, lattice_wall_offset, lattice_xi
from ._params import Count, Dim, HOverDx, Intervals, Positive

#: the viscous constant: a number, 'lattice' or None (see couette)
Xi = Positive | Literal["lattice"] | None
#: the first wall row's distance beyond the plate surface in dx, in [-1, 1] -- the surface within one
#: spacing of the first wall row, either side: past 1 a fluid row would be inside the wall (y < 0), past -1
#: a second wall row inside the gap (y > 0) -- or 'auto'.  (The lower bound was -0.5, the surface no
#: further behind the first wall row than midway to the second; but dynamic boundary particles put the
#: no-slip plane lattice_wall_offset beyond the first row, past midway from h/dx = 3.9 (2D) / 3.8 (3D):
#: 0.529 / 0.557 dx at h/dx = 4, so 'auto' -- stored as the number it resolves to -- failed its own bound
#: there.  Clamping it to -0.5 would have put the effective walls 0.03 / 0.06 dx off the exact solution's
#: (2D Couette at h/dx = 4, n = 20: errors 4.4 / 0.87 / 0.28 % at t = 0.02 / 0.1 / 0.5 instead of
#: 3.8 / 0.54 / 0.18 %).)
WallGap = Annotated[float, Field(ge=-1.0, le=1.0)] | Literal["auto"]

#: fixed-step coefficient of the viscous limit dt = VISCOUS_DT (4 / xi) h^2 / nu (symplectic integrator;
#: half of it for pec).  For dv/dt = -lambda v the symplectic scheme is stable for lambda dt <= 2, pec (the
#: previous midpoint rates in the predictor) for lambda dt <= 1; the SPH viscous operator (Eq. 3,
#: Wendland, h = 1.3 dx, Fourier analysis on the lattice) has lambda_max h^2 / nu = 17.4 (2D, xi = 4) /
#: 17.9 (3D, xi = 4.96333), growing in proportion to xi: symplectic dt <= 0.115 (4 / xi) h^2 / nu.  Measured:
#: 2D Couette n = 20, xi = 4: diverges at dt = 0.125 h^2/nu, stable at 0.107.  A fixed step keeps these
#: viscosity-dominated runs at 87 % of the limit (the core's adaptive factor is a general-purpose 0.04).  The
#: limit itself, 0.115, is sphcore.simulation.VISCOUS_DT_STABLE, which a fixed run.dt is warned of above.
VISCOUS_DT = 0.1


def sound_speed(V, L, nu, F=0.0, c0_factor=10.0, scale="V0"):
    """Morris' rule (1997, Eq. 23) c0^2 >= max(V^2, nu V / L, F L) / delta with delta = 1 / c0_factor^2
    (the relative density variation allowed)."""
    c = c0_factor * math.sqrt(max(V * V, nu * abs(V) / L, abs(F) * L))
    if not c > 0:
        raise ValueError(f"c0: the flow has no velocity scale ({scale} = 0) to derive the sound speed from "
                         f"(Morris' rule); give c0")
    return c


def viscous_dt(h, nu, c0, xi, cfl=0.2, integrator="symplectic"):
    """Fixed time step min(VISCOUS_DT (4 / xi) h^2 / nu, cfl h / c0); the viscous part halved for pec."""
    f = VISCOUS_DT * (0.5 if integrator == "pec" else 1.0)
    return min(f * (4.0 / max(xi, 4.0)) * h * h / nu, cfl * h / c0)


def resolve_xi(xi, dim, h_over_dx):
    """Builder xi parameter -> Physics.xi: None keeps the Scene default, 'lattice' -> lattice_xi."""
    if xi is None:
        return None
    if isinstance(xi, str):
        if xi != "lattice":
            raise ValueError(f"xi must be a number, None or 'lattice', got {xi!r}")
        return lattice_xi(dim, h_over_dx)
    return float(xi)


def resolve_wall_gap(wall_gap, dim, h_over_dx, layers):
    if isinstance(wall_gap, str):
        if wall_gap != "auto":
            raise ValueError(f"wall_gap must be a number or 'auto', got {wall_gap!r}")
        return -lattice_wall_offset(dim, h_over_dx, layers)
    return float(wall_gap)


def channel_scene(name, *, dim, n, L, nu, rho0, h_over_dx, periodic_cells, c0, xi, layers, wall_gap, t_end,
                  gravity, extra, run):
    """Scene of a periodic channel between plates at y = 0 and y = L (couette, poiseuille)."""
    from ..scene import Builder, Physics, Run, Scene

    nl = int(math.ceil(2.0 * h_over_dx - 1e-9)) if layers is None else int(layers)
    gap = resolve_wall_gap(wall_gap, dim, h_over_dx, nl)
    dx = L / (int(n) - 2.0 * gap)
    h = h_over_dx * dx
    # (h / dx, not h_over_dx: the ratio Scene.xi takes the 2D default at, so that xi=None in 2D is 'lattice'
    # to the last bit, its time step and its run too)
    xi_value = resolve_xi(xi, dim, h / dx)
    run = dict(run)
    if periodic_cells is None:
        periodic_cells = int(math.ceil(4.0 * h_over_dx - 1e-9)) + 1
    length = periodic_cells * dx
    t = (nl + max(gap, 0.0)) * dx
    lo = [0.0, -t - 2 * dx] + ([0.0] if dim == 3 else [])
    hi = [length, L + t + 2 * dx] + ([length] if dim == 3 else [])
    params = dict(dim=dim, n=int(n), L=L, nu=nu, rho0=rho0, h_over_dx=h_over_dx, periodic_cells=int(periodic_cells),
                  c0=c0, xi=xi, layers=nl, wall_gap=gap, **extra)
    scene = Scene(name=name, dim=dim, domain_lo=lo, domain_hi=hi, periodic=[0] if dim == 2 else [0, 2],
                  h=h, dx=dx, physics=Physics(rho0=rho0, c0=c0, viscosity=rho0 * nu, xi=xi_value, gravity=gravity),
                  run=Run(t_end=t_end, **run), builder=Builder(name=name, params=params))
    if "dt" in run:
        return scene
    # the fixed step from the xi the run will use: the Scene's (xi=None keeps its default, the paper's
    # 4.96333 in 3D and the lattice value in 2D).  (Was 4 for None in 2D: 0.1 h^2 / nu against the limit
    # 0.115 (4 / 4.947) = 0.093 h^2 / nu at h/dx = 1.3, and the runs diverged at t = 0.06-0.12 s.)
    return scene.with_run(dt=viscous_dt(h, nu, c0, scene.xi, scene.run.cfl, scene.run.integrator))


def plate_particles(scene, upper_velocity):
    """Fluid + two plates of wall particles, the upper one moving at upper_velocity along x."""
    p = scene.builder.params
    d = p["dim"]
    dx = scene.dx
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


def channel_estimate(scene):
    p = scene.builder.params
    length = p["periodic_cells"] * scene.dx
    return count_channel(length, length, p["L"], scene.dx, p["layers"], p["dim"], p["wall_gap"])


def couette(dim: Dim = 2, n: Intervals = 20, L: Positive = 1e-3, V0: float = 1.25e-5, nu: Positive = 1e-6,
            rho0: Positive = 1000.0, h_over_dx: HOverDx = 1.3, periodic_cells: Optional[Count] = None,
            c0: Optional[Positive] = None, c0_factor: Positive = 10.0, xi: Xi = "lattice",
            layers: Optional[Count] = None, wall_gap: WallGap = "auto", t_end: Positive = 0.5, **run):
    """Plate-driven start-up Couette flow.

    Parameters (defaults: Morris et al. 1997, Re = V0 L / nu = 0.0125):
      dim             2 or 3
      n               lattice intervals between the two first wall rows (n - 1 fluid rows;
                      dx = L / (n - 2 wall_gap))                                               [20]
      L               gap width [m]: the plate surfaces, where the exact solution has its walls,
                      are y = 0 and y = L                                                      [1e-3]
      V0              upper plate speed along x from t = 0 [m/s]                               [1.25e-5]
      nu              kinematic viscosity [m^2/s] (mu = rho0 nu)                               [1e-6]
      rho0            reference density [kg/m^3]                                               [1000]
      h_over_dx       smoothing length / spacing                                               [1.3]
      periodic_cells  fluid columns along x (and z in 3D); periodic length = this x dx;
                      None = ceil(4 h / dx) + 1 (a periodic axis needs >= 4h)                  [None]
      c0              sound speed [m/s]; None = c0_factor sqrt(max(V0^2, nu V0 / L)) (Morris'
                      rule, density variation 1 / c0_factor^2)                                 [None]
      c0_factor       see c0                                                                   [10]
      xi              viscous constant of Eq. 3; 'lattice' = lattice_xi(dim, h_over_dx), the value
                      that makes the viscous term exact for shear on the initial lattice (the
                      paper's calibration against Couette flow, done analytically: 4.947 2D /
                      5.756 3D at h/dx = 1.3); None = the Scene default: in 3D the paper's
                      4.96333, which on the h/dx = 1.3 lattice gives nu_eff = 0.86 nu and
                      transient errors of 6 % (the continuum 4 would give 0.81 nu and 9 % in 2D),
                      in 2D the lattice value, as 'lattice'; or a number                      ['lattice']
      layers          wall particle rows per plate; None = ceil(2h/dx) (full kernel support)  [None]
      wall_gap        distance of the first wall row beyond the plate surface, in dx, in [-1, 1]
                      (negative = inside the gap; 0 = on the surface; 0.5 = surface midway between
                      fluid and wall rows); 'auto' = -lattice_wall_offset(dim, h_over_dx, layers),
                      between -0.56 and 0 over the supported h/dx range [1, 4]                ['auto']
      t_end           end time [s]                                                             [0.5]
      **run           any sphcore.Run field (integrator, strategy, ...); dt defaults to the fixed
                      step viscous_dt = min(0.1 (4/xi) h^2 / nu, 0.2 h / c0) (0.05 for pec), xi the
                      one the run uses (Scene.xi: with None, the Scene default)

    Wall placement: dynamic boundary particles (velocity prescribed, never integrated) enforce no-slip
    not midway between fluid and wall rows but slightly beyond the first wall row: the steady discrete
    Couette problem puts it lattice_wall_offset = 0.011 dx (h/dx = 1.3), 0.065 (1.7), 0.115 (2.0),
    0.31 (3.0), 0.53 (4.0) dx beyond (2D; 3D within 0.03 dx of that: 0.557 at 4.0), and SPH runs
    reproduce this (2D, n = 20: 0.011 / 0.066 / 0.118 / 0.323).  With the surface midway
    (wall_gap = 0.5) the steady profile is 2.4 % off at h/dx = 1.3; 'auto' moves the first wall rows
    inside by that offset so the effective walls are at y = 0 and y = L.  Upper wall particles carry
    v = (V0, 0[, 0]).
    """
    c0 = sound_speed(V0, L, nu, c0_factor=c0_factor) if c0 is None else float(c0)
    return channel_scene("couette", dim=dim, n=n, L=L, nu=nu, rho0=rho0, h_over_dx=h_over_dx,
                         periodic_cells=periodic_cells, c0=c0, xi=xi, layers=layers, wall_gap=wall_gap,
                         t_end=t_end, gravity=None, extra=dict(V0=V0, c0_factor=c0_factor), run=run)


def particles(scene):
    return plate_particles(scene, scene.builder.params["V0"])


register(couette, particles, channel_estimate)
