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
    dam_break_wall_pressure_experiment(source)
                                            measured pressure on the far wall of a tank 5.366 H long, column
                                             2 H x H: Buchner (2002) at y = 0.2 H, Lobovsky et al. (2014) at
                                             0.1 H and 0.267 H; T = t sqrt(g / H), P = p / (rho g H)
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
    "ritter_front", "dam_break_front_experiment", "DAM_BREAK_EXPERIMENTS", "dam_break_wall_pressure_experiment",
    "DAM_BREAK_WALL_PRESSURE_EXPERIMENTS", "DAM_BREAK_WALL_GEOMETRY", "relative_l2", "wave_number",
    "piston_wave_height",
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


def wave_number(period, depth, g=9.81):
    """k [1/m] of linear water waves of ``period`` [s] on ``depth`` [m]: the root of the dispersion relation
    (2 pi / period)^2 = g k tanh(k depth), by Newton's method from the deep-water guess."""
    for name, value in (("period", period), ("depth", depth), ("g", g)):
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    w2 = (2.0 * math.pi / period) ** 2
    k = max(w2 / g, math.sqrt(w2 / (g * depth)))
    for _ in range(100):
        th = math.tanh(k * depth)
        f = g * k * th - w2
        df = g * th + g * k * depth * (1.0 - th * th)
        step = f / df
        k -= step
        if abs(step) < 1e-15 * k:
            break
    return k


def piston_wave_height(stroke, period, depth, g=9.81):
    """Height H [m] of the progressive wave a piston wavemaker of ``stroke`` (peak to peak) makes: Biesel's
    linear transfer function H / S = 2 (cosh 2kd - 1) / (sinh 2kd + 2kd) (Dean & Dalrymple, Water Wave
    Mechanics, section 6.2), k from :func:`wave_number`."""
    if not (isinstance(stroke, (int, float)) and not isinstance(stroke, bool) and math.isfinite(stroke)
            and stroke >= 0):
        raise ValueError(f"stroke must be a finite number >= 0, got {stroke!r}")
    x = 2.0 * wave_number(period, depth, g) * depth
    e = math.exp(-x)      # (cosh x - 1) / (sinh x + x), scaled by 2 e^-x: no overflow in deep water
    return stroke * 2.0 * (1.0 - e) ** 2 / (1.0 - e * e + 2.0 * x * e)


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
#: on; the two Martin & Moyce columns differ from each other by up to 4.4 % in Z over T = 0.8-3.4 and 8.6 %
#: over their whole overlap (a scale effect).  The larger column's point at T = 4.034 is likely misread (Z
#: about 5 % low: it implies a surge faster than Ritter's bound between its neighbours); it is kept as
#: published, outside every window the tests and the trade study read.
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


#: Measured wall pressure of a dam break in a tank of length 5.366 H with a column of width 2 H and height H
#: against the far wall (the SPHERIC / Colagrossi & Landrini geometry), as (T, P) pairs with T = t sqrt(g / H)
#: and P = p / (rho g H), at the sensor height y / H given with each series, on the far wall (x = 5.366 H).
#: Buchner, "Green water on ship-type offshore structures", PhD thesis, TU Delft (2002), H = 0.6 m, sensor at
#: y = 0.2 H; and Lobovsky, Botia-Vera, Castellana, Mas-Soler & Souto-Iglesias, "Experimental investigation of
#: dynamic pressure loads during dam break", J. Fluids Struct. 48 (2014) 407-434, H = 0.3 m, sensors 3 and 4
#: at y = 30 and 80 mm (0.1 H and 0.267 H; the tank is 0.15 m wide, a quasi-2D flow).  Values read off the
#: published plots (the digitisation PySPH's examples ship, pysph/examples/db_exp_data.py, where the time
#: axis is labelled t sqrt(2 g / H): the first arrival at T = 2.5 shows it is t sqrt(g / H) -- in
#: t sqrt(2 g / H) the surge would cover the 3.366 H to the wall at 95 % of Ritter's frictionless speed from
#: rest).  Buchner's series is a digitised noisy record, so its points are not strictly ordered in time.
DAM_BREAK_WALL_PRESSURE_EXPERIMENTS = {
    "buchner_2002": (0.2, (
        (0.055, 0.394, 0.466, 0.506, 0.553, 0.675, 0.674, 0.765, 0.844, 0.994, 1.055, 1.113, 1.156, 1.295, 1.323,
         1.525, 1.594, 1.835, 1.864, 2.084, 2.095, 2.285, 2.244, 2.455, 2.494, 2.514, 2.493, 2.512, 2.611, 2.590,
         2.599, 2.628, 2.678, 2.728, 2.738, 2.828, 2.868, 2.968, 2.988, 3.109, 3.249, 3.519, 3.649, 3.909, 4.009,
         4.189, 4.339, 4.509, 4.669, 4.869, 5.149, 5.319, 5.399, 5.499, 5.648, 5.708, 5.697, 5.767, 5.777, 5.806,
         5.836, 5.917, 5.918, 5.928, 5.989, 6.089, 6.199, 6.219, 6.308, 6.339, 6.349, 6.370, 6.460, 6.550, 6.699,
         6.749, 6.769, 6.800, 6.860, 6.970, 7.020, 7.059, 7.100, 7.160, 7.210, 7.360),
        (0.000, 0.0280, -0.134, -0.162, 0.1629, -0.078, 0.0505, -0.050, 0.0505, 0.0786, -0.067, 0.1292, -0.134,
         -0.078, 0.1011, -0.056, 0.0280, -0.044, 0.0168, 0.0112, -0.033, -0.028, 0.0112, -0.028, 0.0168, 0.0786,
         0.1516, 0.258, 0.359, 0.455, 0.550, 0.601, 0.662, 0.617, 0.691, 0.662, 0.601, 0.651, 0.606, 0.573, 0.544,
         0.539, 0.539, 0.550, 0.556, 0.550, 0.556, 0.550, 0.528, 0.522, 0.511, 0.539, 0.561, 0.589, 0.617, 0.662,
         0.724, 0.747, 0.780, 0.853, 0.887, 0.735, 0.685, 0.646, 0.589, 0.556, 0.561, 0.595, 0.640, 0.589, 0.533,
         0.488, 0.477, 0.488, 0.522, 0.561, 0.511, 0.460, 0.415, 0.432, 0.477, 0.505, 0.466, 0.455, 0.415,
         0.449))),
    "lobovsky_2014_sensor3": (0.1, (
        (0.098, 0.200, 0.303, 0.405, 0.508, 0.610, 0.713, 0.816, 0.918, 1.021, 1.123, 1.226, 1.328, 1.431, 1.534,
         1.636, 1.739, 1.841, 1.944, 2.046, 2.149, 2.251, 2.354, 2.461, 2.516, 2.524, 2.531, 2.538, 2.545, 2.547,
         2.559, 2.564, 2.573, 2.583, 2.592, 2.599, 2.610, 2.624, 2.671, 2.774, 2.848, 2.890, 2.937, 2.988, 3.039,
         3.086, 3.119, 3.151, 3.193, 3.254, 3.342, 3.445, 3.548, 3.650, 3.753, 3.858, 3.900, 3.933, 3.954, 4.008,
         4.060, 4.133, 4.162, 4.200, 4.250, 4.275, 4.296, 4.358, 4.405, 4.450, 4.491, 4.509, 4.533, 4.566, 4.611,
         4.650, 4.666, 4.713, 4.775, 4.816, 4.866, 4.918, 5.021, 5.123, 5.226, 5.329, 5.431, 5.534, 5.636, 5.739,
         5.824, 5.884, 5.900, 5.932, 5.953, 5.975, 6.025, 6.083, 6.134, 6.158, 6.229, 6.258, 6.275, 6.300, 6.336,
         6.391, 6.440, 6.508, 6.538, 6.558, 6.608, 6.650, 6.684, 6.747, 6.774, 6.814, 6.844, 6.916, 6.966),
        (0.006, 0.007, 0.007, 0.007, 0.006, 0.007, 0.007, 0.007, 0.007, 0.007, 0.007, 0.007, 0.007, 0.007, 0.007,
         0.007, 0.007, 0.007, 0.007, 0.007, 0.007, 0.007, 0.007, 0.006, 0.083, 0.201, 0.286, 0.395, 0.495, 0.568,
         0.668, 0.778, 0.891, 0.995, 1.092, 1.193, 1.291, 1.372, 1.495, 1.518, 1.480, 1.395, 1.306, 1.219, 1.131,
         1.051, 0.962, 0.872, 0.779, 0.693, 0.625, 0.616, 0.572, 0.572, 0.592, 0.577, 0.538, 0.642, 0.599, 0.564,
         0.540, 0.507, 0.606, 0.512, 0.564, 0.681, 0.618, 0.597, 0.581, 0.603, 0.551, 0.605, 0.655, 0.649, 0.642,
         0.623, 0.597, 0.568, 0.558, 0.571, 0.590, 0.611, 0.591, 0.597, 0.571, 0.576, 0.592, 0.600, 0.623, 0.644,
         0.687, 0.776, 0.824, 0.874, 0.927, 0.863, 0.796, 0.831, 0.853, 0.896, 0.869, 0.902, 0.850, 0.805, 0.837,
         0.811, 0.803, 0.798, 0.762, 0.727, 0.696, 0.759, 0.710, 0.647, 0.806, 0.710, 0.626, 0.636, 0.649))),
    "lobovsky_2014_sensor4": (80.0 / 300.0, (
        (0.086, 0.252, 0.418, 0.584, 0.749, 0.915, 1.081, 1.247, 1.413, 1.579, 1.745, 1.911, 2.077, 2.243, 2.408,
         2.574, 2.666, 2.726, 2.774, 2.845, 2.919, 2.949, 3.049, 3.216, 3.383, 3.549, 3.715, 3.805, 3.880, 4.047,
         4.213, 4.379, 4.464, 4.543, 4.609, 4.709, 4.875, 5.041, 5.206, 5.372, 5.538, 5.704, 5.848, 5.911, 5.921,
         5.973, 5.989, 6.050, 6.162, 6.231, 6.326, 6.393, 6.491, 6.563, 6.656, 6.732, 6.823, 6.941),
        (0.003, 0.002, 0.002, 0.002, 0.002, 0.003, 0.003, 0.002, 0.002, 0.002, 0.002, 0.002, 0.002, 0.002, 0.002,
         0.013, 0.000, 0.042, 0.117, 0.192, 0.312, 0.382, 0.447, 0.519, 0.544, 0.577, 0.577, 0.537, 0.534, 0.562,
         0.567, 0.576, 0.555, 0.509, 0.481, 0.482, 0.485, 0.481, 0.464, 0.465, 0.461, 0.476, 0.521, 0.574, 0.660,
         0.723, 0.827, 0.704, 0.709, 0.716, 0.693, 0.697, 0.639, 0.635, 0.556, 0.530, 0.519, 0.475))),
}
#: the geometry of those experiments, in units of the column height H
DAM_BREAK_WALL_GEOMETRY = {"tank_length": 5.366, "column_width": 2.0}


def dam_break_wall_pressure_experiment(source: str = "buchner_2002"):
    """(y / H, T, P) of a measured far-wall pressure (see DAM_BREAK_WALL_PRESSURE_EXPERIMENTS): the sensor's
    height and the series, sorted by T = t sqrt(g / H), with P = p / (rho g H)."""
    try:
        y, (t, p) = DAM_BREAK_WALL_PRESSURE_EXPERIMENTS[source]
    except KeyError:
        raise ValueError(f"source must be one of {sorted(DAM_BREAK_WALL_PRESSURE_EXPERIMENTS)}, got {source!r}") from None
    t, p = np.array(t), np.array(p)
    order = np.argsort(t, kind="stable")
    return y, t[order], p[order]


def relative_l2(numeric, exact):
    """||numeric - exact||_2 / ||exact||_2."""
    numeric = np.asarray(numeric, dtype=float)
    exact = np.asarray(exact, dtype=float)
    den = float(np.sqrt(np.sum(exact**2)))
    if den == 0.0:
        raise ValueError("relative_l2: the exact solution is identically zero")
    return float(np.sqrt(np.sum((numeric - exact) ** 2)) / den)
