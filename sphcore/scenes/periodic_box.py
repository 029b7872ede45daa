"""Periodic box: a jittered lattice of fluid with random velocities and densities in a fully periodic
cube (square in 2D).  The benchmark's input (the yardstick's set-up); no walls, no gravity."""
from __future__ import annotations

import math

import numpy as np

from . import register
from ._geometry import count_lattice, lattice
from ._params import Count, Dim, Fraction, HOverDx, NonNegative, Positive, Seed


def periodic_box(dim: Dim = 3, n_side: Count = 20, dx: Positive = 0.01, h_over_dx: HOverDx = 1.3,
                 jitter: Fraction = 0.1, v_scale: NonNegative = 0.1, rho_jitter: Fraction = 0.01,
                 viscosity: NonNegative = 1e-3, c0: Positive = 10.0, seed: Seed = 1, t_end: Positive = 0.01, **run):
    """n_side^dim particles on a lattice of spacing dx, jittered by +-jitter/2 dx, velocities uniform in
    +-v_scale, densities rho0 (1 +- rho_jitter), viscosity mu (0 turns the viscous term off)."""
    from ..scene import Builder, Physics, Run, Scene

    L = n_side * dx
    skin = float(run.get("skin", Run.model_fields["skin"].default) or 0.0)
    need = math.ceil(4.0 * h_over_dx * (1.0 + skin) - 1e-9)    # the box's side >= 4h (1 + skin)
    if n_side < need:
        raise ValueError(f"scene 'periodic_box': n_side = {n_side}: the periodic box's side, n_side dx, must be at least 4h (1 + skin) "
                         f"= {4.0 * h_over_dx * (1.0 + skin):.4g} dx at h/dx = {h_over_dx:g}, skin = {skin:g}: "
                         f"n_side >= {need}")
    params = dict(dim=dim, n_side=n_side, dx=dx, h_over_dx=h_over_dx, jitter=jitter, v_scale=v_scale,
                  rho_jitter=rho_jitter, viscosity=viscosity, c0=c0, seed=seed)
    return Scene(name="periodic_box", dim=dim, domain_lo=[0.0] * dim, domain_hi=[L] * dim,
                 periodic=list(range(dim)), h=h_over_dx * dx, dx=dx,
                 physics=Physics(rho0=1000.0, c0=c0, viscosity=viscosity),
                 run=Run(t_end=t_end, **run), builder=Builder(name="periodic_box", params=params))


def particles(scene):
    p = scene.builder.params
    d, dx = p["dim"], p["dx"]
    L = p["n_side"] * dx
    rng = np.random.default_rng(p["seed"])
    x = lattice([0.0] * d, [L] * d, dx)
    x = (x + p["jitter"] * dx * (rng.random(x.shape) - 0.5)) % L
    v = p["v_scale"] * (2 * rng.random(x.shape) - 1)
    rho = 1000.0 * (1 + p["rho_jitter"] * (2 * rng.random(len(x)) - 1))
    mass = np.full(len(x), 1000.0 * dx**d)
    return {"x": x, "v": v, "rho": rho, "mass": mass, "kind": np.zeros(len(x), np.int8)}


def estimate(scene):
    p = scene.builder.params
    return count_lattice([0.0] * p["dim"], [p["n_side"] * p["dx"]] * p["dim"], p["dx"])


register(periodic_box, particles, estimate)
