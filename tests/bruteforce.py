"""O(N^2) numpy references for the tests: pair sets and the paper's Eq. 2-5 evaluated directly."""
import math

import numpy as np


def min_image(d, box, periodic):
    d = d.copy()
    for a in periodic:
        L = box[a]
        d[..., a] -= L * np.round(d[..., a] / L)
    return d


def pair_set(x, cutoff, box, periodic, kind=None):
    """All unordered pairs (i, j), i < j, |r_ij| < cutoff (input indices), wall-wall excluded."""
    n = len(x)
    out = set()
    for i in range(n):
        d = min_image(x[i] - x[i + 1:], box, periodic)
        r2 = (d * d).sum(1)
        for j in np.flatnonzero(r2 < cutoff * cutoff) + i + 1:
            if kind is not None and kind[i] != 0 and kind[j] != 0:
                continue
            out.add((i, int(j)))
    return out


def adami_wall_pressure(x, rho, p, kind, h, g, gw, box, periodic, floor):
    """Adami's wall pressure, every wall from scratch: p_w = (sum_f p_f W + sum_f rho_f (g - a_w) . (x_w - x_f)
    W) / sum_f W over the fluid within 2h (gw: each row's g - a_w, or None for g everywhere), 0 if dry, >= 0
    with the floor.  {wall row: p_w}."""
    out = {}
    fl = np.flatnonzero(kind == 0)
    for w in np.flatnonzero(kind != 0):
        d = min_image(x[w] - x[fl], box, periodic)
        q = np.sqrt((d * d).sum(1)) / h
        sel = q < 2
        W = (1 - q[sel] / 2) ** 4 * (2 * q[sel] + 1)
        ga = g if gw is None else gw[w]
        pw = (W @ p[fl][sel] + (W * rho[fl][sel]) @ (d[sel] @ ga)) / W.sum() if W.sum() > 0 else 0.0
        out[w] = max(pw, 0.0) if floor else pw
    return out


def adami_wall_rho(x, rho, kind, *, h, dim, rho0, c0, gamma, gravity=None, box=None, periodic=(), floor=True):
    """The walls' density under physics.wall_model = "adami" (walls at rest): adami_wall_pressure, then the
    inverse Tait equation; the fluid's rho is returned unchanged."""
    box = np.ones(dim) if box is None else np.asarray(box)
    B = c0**2 * rho0 / gamma
    p = B * ((rho / rho0) ** gamma - 1)
    g = np.zeros(dim) if gravity is None else np.asarray(gravity, dtype=float)
    out = rho.astype(np.float64).copy()
    for w, pw in adami_wall_pressure(x, rho, p, kind, h, g, None, box, periodic, floor).items():
        out[w] = rho0 * (1 + pw / B) ** (1 / gamma)
    return out


def rates(x, v, rho, mass, mu, kind, *, h, dim, rho0, c0, gamma, xi, eta_over_h=0.01, gravity=None,
          box=None, periodic=(), delta=0.0, wall_model="dynamic"):
    """dv/dt, drho/dt by the paper's equations, every ordered pair from i's side (float64). wall_model =
    "adami": the walls' density from adami_wall_rho first, and their drho/dt 0 (it is set, not integrated)."""
    n = len(x)
    if wall_model == "adami":
        rho = adami_wall_rho(x, rho, kind, h=h, dim=dim, rho0=rho0, c0=c0, gamma=gamma, gravity=gravity, box=box,
                             periodic=periodic)
    norm = 21 / (16 * math.pi * h**3) if dim == 3 else 7 / (4 * math.pi * h**2)
    gradc = 5 * norm / h**2
    eta2 = (eta_over_h * h) ** 2
    p = c0**2 * rho0 / gamma * ((rho / rho0) ** gamma - 1)
    acc = np.zeros((n, dim))
    drho = np.zeros(n)
    box = np.ones(dim) if box is None else np.asarray(box)
    for i in range(n):
        d = min_image(x[i] - x, box, periodic)
        r2 = (d * d).sum(1)
        r = np.sqrt(r2)
        m = (r < 2 * h) & (np.arange(n) != i)
        if kind[i] != 0:
            m &= kind == 0
        j = np.flatnonzero(m)
        gw = gradc * (r[j] / (2 * h) - 1) ** 3
        grad = gw[:, None] * d[j]
        vij = v[i] - v[j]
        vr = (vij * d[j]).sum(1)
        s = -(p[j] / rho[j] ** 2 + p[i] / rho[i] ** 2)
        musum = mu[i] + mu[j]
        with np.errstate(divide="ignore", invalid="ignore"):
            visc = np.where(musum > 0, xi / (rho[i] * rho[j]) * 4 * mu[i] * mu[j] / musum * vr / (r2[j] + eta2), 0.0)
        acc[i] = (mass[j][:, None] * (s + visc)[:, None] * grad).sum(0)
        drho[i] = (mass[j] * (vij * grad).sum(1)).sum()
        if delta > 0 and kind[i] == 0:
            # Molteni & Colagrossi: 2 delta h c0 sum_j m_j/rho_j (rho_j - rho_i) (r_ji . grad_i W) / r^2
            f = kind[j] == 0
            psi = 2 * (rho[j] - rho[i]) * (-(d[j] * grad).sum(1)) / (r2[j] + eta2)
            drho[i] += delta * h * c0 * (mass[j] / rho[j] * psi * f).sum()
        if gravity is not None and kind[i] == 0:
            acc[i] += gravity
    if wall_model == "adami":
        drho[kind != 0] = 0.0
    return acc, drho
