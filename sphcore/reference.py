"""Exact solutions and published bounds the scenes are validated against (tests and benchmark).

    couette_velocity(y, t, L, V0, nu)       plate-driven start-up Couette flow (Morris, Fox & Zhu 1997,
                                             J. Comput. Phys. 136, 214-226, Eq. 21): fluid between a plate at
                                             y = 0 at rest and a plate at y = L moving at V0 from t = 0
    poiseuille_velocity(y, t, L, F, nu)     body-force-driven start-up flow between fixed plates at y = 0 and
                                             y = L (Morris et al. 1997, Eq. 22, sign written so v > 0 along F)
    taylor_green_*                          2D periodic Taylor-Green vortex: velocity ~ exp(-2 nu k^2 t),
                                             kinetic energy ~ exp(-4 nu k^2 t)
    hydrostatic_pressure(z, H, rho0, g)     p = rho0 g (H - z) below a free surface at z = H
    ritter_front(t, a, H, g)                Ritter's (1892) dam-break front a + 2 sqrt(g H) t: the frictionless
                                             shallow-water front, an upper bound for the real surge
    dam_break_front_experiment(source)      measured surge fronts of a column of height 2a (n^2 = 2) on a dry
                                             bed, (T, Z) with T = t sqrt(2 g / a), Z = x_front / a: Martin &
                                             Moyce (1952) for two column sizes, Koshizuka & Oka (1996)
    relative_l2(numeric, exact)             the error measure of the tests

All functions are vectorised over y (or z, t) with numpy broadcasting.  The series are summed until the
next term is below ``tol`` relative to the scale of the solution (or ``n_terms`` terms); at t = 0 the
series converge slowly (Gibbs), so use ``n_terms`` large there or t > 0.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "couette_velocity", "couette_steady", "poiseuille_velocity", "poiseuille_steady", "taylor_green_velocity",
    "taylor_green_pressure", "taylor_green_kinetic_energy", "taylor_green_decay_rate", "hydrostatic_pressure",
    "ritter_front", "dam_break_front_experiment", "DAM_BREAK_EXPERIMENTS", "relative_l2",
]


def _terms_needed(nu, t, L, tol, n_terms):
    """Number of series terms so that exp(-n^2 pi^2 nu t / L^2) < tol for the first omitted term."""
    if n_terms is not None:
        return int(n_terms)
    tau = nu * float(np.min(np.atleast_1d(t))) / L**2
    if tau <= 0:
        return 20000
    n = math.sqrt(max(-math.log(tol), 1.0) / (math.pi**2 * tau))
    return int(min(max(math.ceil(n) + 2, 8), 20000))


def couette_steady(y, L, V0):
    """Steady Couette profile V0 y / L."""
    return V0 * np.asarray(y, dtype=float) / L


def couette_velocity(y, t, L=1e-3, V0=1.25e-5, nu=1e-6, n_terms=None, tol=1e-14):
    """v_x(y, t) = V0 y/L + sum_n 2 V0/(n pi) (-1)^n sin(n pi y/L) exp(-nu n^2 pi^2 t / L^2)  (Morris Eq. 21).
    y in [0, L]; t >= 0 (scalar or broadcastable with y)."""
    y = np.asarray(y, dtype=float)
    t = np.asarray(t, dtype=float)
    N = _terms_needed(nu, t, L, tol, n_terms)
    n = np.arange(1, N + 1, dtype=float)
    shape = np.broadcast(y, t).shape
    yb = np.broadcast_to(y, shape)[..., None]
    tb = np.broadcast_to(t, shape)[..., None]
    terms = 2.0 * V0 / (n * math.pi) * (-1.0) ** n * np.sin(n * math.pi * yb / L) * np.exp(
        -nu * n**2 * math.pi**2 * tb / L**2)
    return V0 * y / L + terms.sum(axis=-1)


def poiseuille_steady(y, L, F, nu):
    """Steady plane Poiseuille profile F/(2 nu) y (L - y); maximum F L^2 / (8 nu) at mid-channel."""
    y = np.asarray(y, dtype=float)
    return F / (2.0 * nu) * y * (L - y)


def poiseuille_velocity(y, t, L=1e-3, F=2e-4, nu=1e-6, n_terms=None, tol=1e-14):
    """v_x(y, t) = F/(2 nu) y (L - y) - sum_{n>=0} 4 F L^2 / (nu pi^3 (2n+1)^3) sin((2n+1) pi y / L)
    exp(-(2n+1)^2 pi^2 nu t / L^2)  (Morris Eq. 22; F = body force per unit mass along x)."""
    y = np.asarray(y, dtype=float)
    t = np.asarray(t, dtype=float)
    N = _terms_needed(nu, t, L, tol, n_terms)
    m = 2.0 * np.arange(N, dtype=float) + 1.0
    shape = np.broadcast(y, t).shape
    yb = np.broadcast_to(y, shape)[..., None]
    tb = np.broadcast_to(t, shape)[..., None]
    terms = 4.0 * F * L**2 / (nu * math.pi**3 * m**3) * np.sin(m * math.pi * yb / L) * np.exp(
        -(m**2) * math.pi**2 * nu * tb / L**2)
    return poiseuille_steady(y, L, F, nu) - terms.sum(axis=-1)


# ---------------------------------------------------------------------------------- Taylor-Green
def taylor_green_velocity(x, y, t, U=1.0, L=1.0, nu=0.01):
    """2D Taylor-Green vortex in the periodic box [0, L)^2, k = 2 pi / L:
    u = -U cos(kx) sin(ky) e^{-2 nu k^2 t},  v = U sin(kx) cos(ky) e^{-2 nu k^2 t}.  Returns (u, v)."""
    k = 2.0 * math.pi / L
    f = U * np.exp(-2.0 * nu * k * k * np.asarray(t, dtype=float))
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    return -f * np.cos(k * x) * np.sin(k * y), f * np.sin(k * x) * np.cos(k * y)


def taylor_green_pressure(x, y, t, U=1.0, L=1.0, nu=0.01, rho0=1000.0):
    """p = -rho0 U^2/4 (cos 2kx + cos 2ky) e^{-4 nu k^2 t} (mean zero)."""
    k = 2.0 * math.pi / L
    f = rho0 * U * U / 4.0 * np.exp(-4.0 * nu * k * k * np.asarray(t, dtype=float))
    return -f * (np.cos(2 * k * np.asarray(x, dtype=float)) + np.cos(2 * k * np.asarray(y, dtype=float)))


def taylor_green_decay_rate(L=1.0, nu=0.01):
    """Decay rate of the kinetic energy, 4 nu k^2 (KE(t) = KE(0) e^{-rate t})."""
    k = 2.0 * math.pi / L
    return 4.0 * nu * k * k


def taylor_green_kinetic_energy(t, U=1.0, L=1.0, nu=0.01, rho0=1000.0):
    """Kinetic energy per unit depth: rho0 U^2 L^2 / 4 e^{-4 nu k^2 t}."""
    return rho0 * U * U * L * L / 4.0 * np.exp(-taylor_green_decay_rate(L, nu) * np.asarray(t, dtype=float))


# ---------------------------------------------------------------------------------- statics, dam break
def hydrostatic_pressure(z, H, rho0=1000.0, g=9.81):
    """p = rho0 g (H - z): pressure at height z below a free surface at z = H (zero above it)."""
    return rho0 * g * np.maximum(H - np.asarray(z, dtype=float), 0.0)


def ritter_front(t, a, H, g=9.81):
    """Ritter's dam-break front x_front(t) = a + 2 sqrt(g H) t (column [0, a] of height H on a dry bed)."""
    return a + 2.0 * math.sqrt(g * H) * np.asarray(t, dtype=float)


#: Measured surge-front positions of a collapsing water column of width a and height 2a (n^2 = 2) on a dry
#: horizontal bed, as (T, Z) pairs with T = t sqrt(2 g / a) and Z = x_front / a (x from the column's back
#: wall).  Martin & Moyce, "An experimental study of the collapse of liquid columns on a rigid horizontal
#: plane", Phil. Trans. R. Soc. Lond. A 244 (1952) 312-324, Fig. 3, for a = 2.25 in and a = 1.125 in; and
#: the experiment of Koshizuka & Oka, "Moving-particle semi-implicit method for fragmentation of
#: incompressible fluid", Nucl. Sci. Eng. 123 (1996) 421-434 (a = 0.146 m).  The values are read off the
#: published plots (the digitisation PySPH's examples ship, pysph/examples/db_exp_data.py), so each
#: carries a few per cent of reading error.  In all three the gate takes a finite time to open and the
#: bed has friction, so the measured surge lags a frictionless, instantly released model, more so early
#: on; the two Martin & Moyce columns differ from each other by up to 13 % (a scale effect).
DAM_BREAK_EXPERIMENTS = {
    "martin_moyce_2.25in": (
        (0.832, 1.219, 1.997, 2.547, 3.345, 4.034, 4.418, 5.091, 5.685, 6.306, 6.822, 7.439, 8.031, 8.633, 9.237),
        (1.217, 1.474, 2.292, 2.995, 4.134, 4.944, 5.881, 6.980, 7.945, 8.966, 9.986, 10.963, 11.977, 13.005,
         13.970)),
    "martin_moyce_1.125in": (
        (0.849, 1.212, 1.602, 2.283, 2.950, 3.598, 3.905, 4.592, 4.961, 5.316),
        (1.245, 1.443, 1.884, 2.689, 3.728, 4.528, 4.999, 5.841, 6.271, 6.717)),
    "koshizuka_oka": (
        (0.0, 0.381, 0.769, 1.153, 1.537, 1.935, 2.323, 2.719, 3.096),
        (1.000, 1.111, 1.252, 1.505, 1.892, 2.241, 2.615, 3.003, 3.624)),
}


def dam_break_front_experiment(source: str = "martin_moyce_2.25in"):
    """(T, Z) arrays of a measured dam-break surge front (see DAM_BREAK_EXPERIMENTS): T = t sqrt(2 g / a),
    Z = x_front / a, for a column of width a and height 2a."""
    try:
        t, z = DAM_BREAK_EXPERIMENTS[source]
    except KeyError:
        raise ValueError(f"source must be one of {sorted(DAM_BREAK_EXPERIMENTS)}, got {source!r}") from None
    return np.array(t), np.array(z)


def relative_l2(numeric, exact):
    """||numeric - exact||_2 / ||exact||_2."""
    numeric = np.asarray(numeric, dtype=float)
    exact = np.asarray(exact, dtype=float)
    den = float(np.sqrt(np.sum(exact**2)))
    if den == 0.0:
        raise ValueError("relative_l2: the exact solution is identically zero")
    return float(np.sqrt(np.sum((numeric - exact) ** 2)) / den)
