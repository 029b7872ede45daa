"""2D Taylor-Green vortex in a fully periodic square, decaying by viscosity
(reference :func:`sphcore.reference.taylor_green_kinetic_energy`)."""
from __future__ import annotations

from typing import Literal

import numpy as np

from . import register
from ._geometry import count_lattice, lattice
from ._params import Count, HOverDx, NonNegative, Positive


def taylor_green(dim: Literal[2] = 2, Re: Positive = 100.0, n: Count = 40, L: Positive = 1.0, U: Positive = 1.0,
                 rho0: Positive = 1000.0, h_over_dx: HOverDx = 3.0, c0_factor: Positive = 10.0,
                 background: NonNegative = 0.0, t_end: Positive = 0.25, **run):
    """Periodic box [0, L)^2 with u = -U cos(kx) sin(ky), v = U sin(kx) cos(ky), k = 2 pi / L, and the
    matching pressure -rho0 U^2/4 (cos 2kx + cos 2ky) as Tait density; viscosity nu = U L / Re.

    Parameters:
      dim        2 (the only supported value; the vortex is two-dimensional)
      Re         Reynolds number U L / nu                                             [100]
      n          particles per side (dx = L / n)                                      [40]
      L          box side [m]                                                         [1.0]
      U          velocity amplitude [m/s]                                             [1.0]
      rho0       reference density [kg/m^3]                                           [1000]
      h_over_dx  smoothing length / spacing (large: see the limitation below)        [3.0]
      c0_factor  c0 = c0_factor U                                                     [10]
      background background pressure p_b / (rho0 U^2), set through the initial density (masses
                 rho dx^2, so the mean density and pressure stay raised; the vortex' own pressure
                 lies in +-rho0 U^2 / 2).  It does not cure the lattice breakdown described below
                 (measured n = 30, h/dx = 2: KE at t = 0.5 is 14.6 % of KE0 without, 13.8 % with
                 p_b = rho0 U^2; exact 45 %)                                                       [0]
      t_end      end time [s]                                                         [0.25]
      **run      any sphcore.Run field
    Kinetic energy decays as exp(-4 nu k^2 t) = exp(-16 pi^2 t U / (L Re)).

    Limitation (of the plain WCSPH scheme, no particle shifting): the hyperbolic stagnation points
    stretch the initial lattice (strain rate k U), and once it is too anisotropic for the kernel sums
    the density near the stagnation points drifts and the kinetic energy collapses.  With
    h/dx = 1.3 that happens at t U / L ~ 0.1, with h/dx = 2 at ~ 0.15, with h/dx = 3 at ~ 0.25
    (inviscid and Re = 100 alike); before it the decay rate is within 2 % of exact at h/dx = 3
    (+1.8 % fitted over t in [0.02, 0.25], within 0.1 % before t = 0.1).
    """
    from ..scene import Builder, Physics, Run, Scene

    dx = L / int(n)
    nu = U * L / Re
    c0 = c0_factor * U
    params = dict(dim=2, Re=Re, n=int(n), L=L, U=U, rho0=rho0, h_over_dx=h_over_dx, c0_factor=c0_factor,
                  background=background)
    return Scene(name="taylor_green", dim=2, domain_lo=[0.0, 0.0], domain_hi=[L, L], periodic=[0, 1],
                 h=h_over_dx * dx, dx=dx, physics=Physics(rho0=rho0, c0=c0, viscosity=rho0 * nu),
                 run=Run(t_end=t_end, **run), builder=Builder(name="taylor_green", params=params))


def particles(scene):
    from ..reference import taylor_green_pressure, taylor_green_velocity

    p = scene.builder.params
    L, U = p["L"], p["U"]
    dx = L / p["n"]
    x = lattice([0.0, 0.0], [L, L], dx)
    nu = U * L / p["Re"]
    u, v = taylor_green_velocity(x[:, 0], x[:, 1], 0.0, U=U, L=L, nu=nu)
    ph = scene.physics
    pr = taylor_green_pressure(x[:, 0], x[:, 1], 0.0, U=U, L=L, nu=nu, rho0=ph.rho0)
    b = ph.c0**2 * ph.rho0 / ph.gamma
    pr = pr + p["background"] * ph.rho0 * U * U
    rho = ph.rho0 * (1.0 + pr / b) ** (1.0 / ph.gamma)
    mass = rho * dx * dx  # m / rho = dx^2: the lattice is the initial volume partition
    return {"x": x, "v": np.stack([u, v], axis=1), "rho": rho, "mass": mass, "kind": np.zeros(len(x), np.int8)}


def estimate(scene):
    p = scene.builder.params
    return count_lattice([0.0, 0.0], [p["L"], p["L"]], p["L"] / p["n"])


register(taylor_green, particles, estimate)
