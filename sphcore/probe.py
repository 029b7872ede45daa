"""Gauges: field values at chosen points, and free-surface heights, read from the particles.

Why it is built this way
------------------------
A gauge reads the SPH interpolant the solver itself is built on, with the paper's Wendland kernel (Eq. 1-2)
and the run's h, normalised by the kernel sum (Shepard):

    f(r) = sum_j V_j f_j W(r - r_j, h) / S(r),      S(r) = sum_j V_j W(r - r_j, h),      V_j = m_j / rho_j

as PySPH's Interpolator (method='shepard') and ParaView's SPH interpolators (with their Shepard sum) offer it;
DualSPHysics' MeasureTool is the same kind of tool.  The normalisation reads a constant field back
exactly and keeps a gauge near a free surface or a wall from being biased low by its missing neighbours.
The kernel sum S itself is ~1 inside the fluid, ~1/2 on a free surface and 0 in air.  It is returned with
every reading (``support``), so a gauge that is in air can be recognised: its values are NaN where S = 0,
and a caller may mask them below any threshold.  The same sum defines a free surface's height: the
highest point on a vertical line where S >= 1/2 (the half-kernel level, where a flat lattice's surface
sits half a spacing above its top particle row), interpolated linearly between samples dx/4 apart.

Height gauges near a wall read low.  S counts the fluid only, and within about 2h of a wall the wall's side
of the kernel holds no fluid (wall particles, and the dynamic boundary's gap in front of them), so S falls to
1/2 below the surface there.  Measured in the 2D ``hydrostatic_tank`` at rest (H = 1 m, dx = 0.05 m,
h = 1.5 dx, the wall surface half a spacing from the first fluid column; the reading is the same from t = 0
to 0.3 s), the height reads low by, at a distance d from the wall surface: 1.0 dx at d = 0.1 dx, 0.72 dx
at 0.2 dx, 0.41 dx at 0.4 dx, 0.16 dx at 0.8 dx, 0.10 dx at 1 dx, 0.04 dx at 1.3 dx (0.87 h), 0.01 dx at
1.6 dx (1.07 h), and < 0.005 dx from 2 dx (1.33 h) on, 0.003 dx in mid-tank.  So a run-up gauge at a
wall reads up to a spacing low: read it about h or more from the wall, or correct it by the figures above.
(Counting the wall particles in S is no cure: they stand above the water too, so the column's S there
would stay >= 1/2 up to the wall's top.)

Only fluid particles are read by default.  Dynamic-boundary wall particles carry a pressure and a density
of their own (DualSPHysics' walls, and ours, keep rho >= rho0), which a pressure sensor on the wall is not
meant to average in; ``kinds="all"`` reads them too.  The dynamic boundary also keeps the fluid about h off
the wall particles, so a gauge on the wall surface reads that gap (S ~ 0.3): read a wall sensor 1.5 h in
front of the wall, where S ~ 1, as the far-wall pressure validation does.

Units are the scene's, SI: t [s]; p [Pa], the Tait equation's pressure, relative to the reference state (0 at
rho = rho0: a gauge pressure, 0 on a free surface, negative under tension); rho [kg/m^3]; v [m/s], one
component per axis; support, the kernel sum, is a pure number (1 in the fluid); height [m], the surface's
coordinate on the vertical axis (in the domain's coordinates, not a depth above the floor); gauge locations [m].
``sphcore probe``'s CSV columns (t, p@(x;y), rho@..., v_x@..., support@..., height@(x), then diagnostic and
stop, 1 on a diverged run's last frame and on a cancel's stop frame) are the same quantities; its values are
written as the shortest text that reads back as the same float64.

The neighbour search is scipy's cKDTree: one sparse distance matrix between the gauges and the particles,
with the periodic axes as its toroidal box (a non-periodic axis gets a box six kernel supports wider than
the span of the gauges, so nothing wraps, and only the particles within a kernel support of that span go into the
tree, so a stray one far away changes nothing).  It is post-processing, off the step's path, where a well-kept
library serves better than the kernels' cell lists, which are built for the particles' own pairs.
"""
from __future__ import annotations

import math
from typing import Iterable, Optional, Sequence

import numpy as np

#: fields a gauge can read (v is a vector: one column per axis)
PROBE_FIELDS = ("p", "rho", "v")
#: the kernel-sum level that marks a free surface
SURFACE_SUPPORT = 0.5


def _kernel_norm(dim: int, h: float) -> float:
    return 21.0 / (16.0 * math.pi * h**3) if dim == 3 else 7.0 / (4.0 * math.pi * h**2)


def wendland(r, h: float, dim: int):
    """The paper's Wendland C2 kernel W(r, h) (Eq. 1-2): norm (1 - q)^4 (4q + 1), q = r / 2h < 1."""
    q = np.asarray(r, dtype=np.float64) / (2.0 * h)
    t = np.clip(1.0 - q, 0.0, None)
    return _kernel_norm(dim, h) * t**4 * (4.0 * q + 1.0)


def _numbers(value, name: str, what: str) -> np.ndarray:
    """``value`` as a float64 array, or a ValueError naming ``name``: it is required (None) or must be
    numbers (a string, a bool, a None inside: numpy read those as numbers or NaN, and the complaint was then
    about a NaN the caller never gave)."""
    if value is None:
        raise ValueError(f"{name} is required: {what}")
    if isinstance(value, np.ndarray) and value.dtype.kind in "iuf":   # (the usual case, without the scan)
        return value.astype(np.float64)
    try:
        items = np.array(value, dtype=object).reshape(-1)
        if any(v is None or isinstance(v, (str, bytes, bool, np.bool_)) for v in items):
            raise TypeError
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers: {what}, got {_short(value)}") from None


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def check_points(points, dim: int, domain_lo, domain_hi, periodic=(), name: str = "points") -> np.ndarray:
    """Gauge positions as a (P, dim) float64 array inside the domain (periodic axes wrapped into it), or a
    ValueError naming the entry, its value and the limit."""
    pts = _numbers(points, name, f"a ({dim},) point or a (P, {dim}) array")
    if pts.ndim == 1 and pts.shape[0] == dim:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != dim:
        raise ValueError(f"{name} must be a ({dim},) point or a (P, {dim}) array for a {dim}D scene, "
                         f"got shape {tuple(np.shape(pts))}")
    if pts.shape[0] == 0:
        raise ValueError(f"{name}: at least one point is needed")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}[{k}] must be finite, got {pts[k].tolist()}")
    lo = np.asarray(domain_lo, dtype=np.float64)
    hi = np.asarray(domain_hi, dtype=np.float64)
    for a in range(dim):
        if a in periodic:
            pts[:, a] = lo[a] + np.mod(pts[:, a] - lo[a], hi[a] - lo[a])
            continue
        out = (pts[:, a] < lo[a]) | (pts[:, a] > hi[a])
        if out.any():
            k = int(np.flatnonzero(out)[0])
            raise ValueError(f"{name}[{k}] = {pts[k].tolist()} is outside the domain on axis {a}: "
                             f"[{lo[a]:g}, {hi[a]:g}]")
    return pts


def check_fields(fields) -> tuple:
    """The fields a gauge reads as a tuple (a single name will do), or a ValueError naming the valid ones."""
    if isinstance(fields, str):
        fields = (fields,)
    try:
        fields = tuple(fields) if fields is not None else ()
    except TypeError:
        raise ValueError(f"fields: expected a field name or a sequence of them from {list(PROBE_FIELDS)}, "
                         f"got {_short(fields)}") from None
    if not fields:   # (was: "fields: 'none' is not a gauge field")
        raise ValueError(f"fields: at least one field is needed; choose from {list(PROBE_FIELDS)}")
    unknown = [f for f in fields if not isinstance(f, str) or f not in PROBE_FIELDS]
    if unknown:
        raise ValueError(f"fields: {unknown[0]!r} is not a gauge field; choose from {list(PROBE_FIELDS)}")
    return fields


def check_kinds(kinds) -> str:
    if kinds not in ("fluid", "all"):
        raise ValueError(f"kinds must be 'fluid' or 'all', got {kinds!r}")
    return kinds


def _pairs(x, pts, h, domain_lo, domain_hi, periodic):
    """(gauge index, particle index, distance) of every particle within 2h of a gauge.

    Only particles that can be within 2h of a gauge go into the tree: finite positions that lie, on every
    non-periodic axis, within 2h of the gauges' extent.  The tree's coordinates are then taken relative to
    that window (periodic axes: to the domain's lower corner), so a stray particle far away -- a diverged
    run's, at 1e15 -- neither takes part nor costs the others their precision (it was: the tree's origin
    moved to the smallest particle coordinate, and the readings at every gauge drifted, then went wrong)."""
    from scipy.spatial import cKDTree

    x = np.asarray(x, dtype=np.float64)
    pts = np.asarray(pts, dtype=np.float64)
    dim = pts.shape[1]
    lo = np.asarray(domain_lo, dtype=np.float64)
    hi = np.asarray(domain_hi, dtype=np.float64)
    support = 2.0 * h
    near = np.isfinite(x).all(axis=1)
    shift = np.empty(dim)
    box = np.empty(dim)
    for a in range(dim):
        if a in periodic:
            shift[a], box[a] = lo[a], hi[a] - lo[a]
        else:   # the gauges' extent and a support either side; a wrap-around gap wider than the support
            g_lo, g_hi = float(pts[:, a].min()), float(pts[:, a].max())
            near &= (x[:, a] >= g_lo - support) & (x[:, a] <= g_hi + support)
            shift[a] = g_lo - 2.0 * support
            box[a] = (g_hi - g_lo) + 6.0 * support
    idx = np.flatnonzero(near)
    if len(idx) == 0:
        z = np.zeros(0, np.int64)
        return z, z.copy(), np.zeros(0)

    def local(y):
        u = y - shift
        for a in periodic:
            u[:, a] = np.mod(u[:, a], box[a])
            u[:, a] = np.where(u[:, a] >= box[a], 0.0, u[:, a])   # mod can round up to the box length
        return u

    tp = cKDTree(local(pts), boxsize=box)
    tx = cKDTree(local(x[idx]), boxsize=box)
    m = tp.sparse_distance_matrix(tx, support, output_type="ndarray")
    keep = m["v"] < support
    return m["i"][keep].astype(np.int64), idx[m["j"][keep]].astype(np.int64), m["v"][keep]


def interpolate(x, volume, values: dict, points, *, h: float, domain_lo, domain_hi, periodic=()) -> dict:
    """The Shepard-normalised SPH interpolant of each array in ``values`` at ``points``.

    x (N, dim) particle positions; volume (N,) m / rho; values {name: (N,) or (N, k)}; points (P, dim),
    already checked (see check_points).  Returns {name: (P,) or (P, k)} and ``support`` (P,), the kernel
    sum S; values are NaN where S = 0 (no particle within 2h)."""
    x = np.asarray(x, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    dim = pts.shape[1]
    n_p = pts.shape[0]
    periodic = tuple(periodic)
    if not np.isfinite(pts).all():   # (a NaN gauge made the tree's box NaN)
        k = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise ValueError(f"points[{k}] must be finite, got {pts[k].tolist()}")
    # (a diverged run's last frame: particles without a finite position are nowhere near a gauge, and
    # _pairs leaves them out with the ones beyond every gauge's reach)
    if len(x) == 0 or n_p == 0:
        gi = gj = np.zeros(0, np.int64)
        r = np.zeros(0)
    else:
        gi, gj, r = _pairs(x, pts, h, domain_lo, domain_hi, periodic)
    w = np.asarray(volume, dtype=np.float64)[gj] * wendland(r, h, dim)
    support = np.bincount(gi, weights=w, minlength=n_p)
    out = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        for name, arr in values.items():
            arr = np.asarray(arr, dtype=np.float64)
            if arr.ndim == 1:
                s = np.bincount(gi, weights=w * arr[gj], minlength=n_p)
                out[name] = np.where(support > 0, s / support, np.nan)
            else:
                cols = [np.bincount(gi, weights=w * arr[gj, c], minlength=n_p) for c in range(arr.shape[1])]
                s = np.stack(cols, axis=1)
                out[name] = np.where(support[:, None] > 0, s / support[:, None], np.nan)
    out["support"] = support
    return out


def vertical_axis(scene) -> int:
    """The axis a height is measured along: gravity's largest component (a tie: the first such axis), else
    the last axis."""
    g = scene.physics.gravity
    if g is not None and any(c != 0 for c in g):
        return int(np.argmax(np.abs(g)))
    return scene.dim - 1


def up_sign(scene, axis: int) -> int:
    """+1 where "up" (against gravity) is the axis' positive direction, -1 where gravity points along +axis;
    +1 when gravity has no component on the axis.  A surface is the highest wet point going up (was: always
    the largest coordinate, so with gravity along +x the gauge read the wetted wall face, not the surface)."""
    g = scene.physics.gravity
    return -1 if g is not None and g[axis] > 0 else 1


def _column_points(scene, at, axis: int, name: str):
    """Sample points dx/4 apart along the vertical line through each gauge location ``at``."""
    d = scene.dim
    others = [a for a in range(d) if a != axis]
    loc = _numbers(at, name, f"the height gauges' horizontal location{'s' if d > 2 else ''}, "
                             f"{d - 1} coordinate{'s' if d > 2 else ''} (axes {others}) per gauge")
    if d == 2 and loc.ndim == 0:
        loc = loc.reshape(1, 1)
    elif loc.ndim == 1 and (d == 2 or loc.shape[0] == d - 1):
        loc = loc.reshape(-1, 1) if d == 2 else loc[None, :]
    if loc.ndim != 2 or loc.shape[1] != d - 1:
        raise ValueError(f"{name} must give {d - 1} coordinate{'s' if d > 2 else ''} (axes {others}) per gauge, "
                         f"got shape {tuple(np.shape(at))}")
    lo, hi = scene.domain_lo[axis], scene.domain_hi[axis]
    for k in range(loc.shape[0]):
        if not np.isfinite(loc[k]).all():
            raise ValueError(f"{name}[{k}] must be finite, got {loc[k].tolist()}")
    for c, a in enumerate(others):
        a_lo, a_hi = scene.domain_lo[a], scene.domain_hi[a]
        if a in scene.periodic:
            loc[:, c] = a_lo + np.mod(loc[:, c] - a_lo, a_hi - a_lo)
            continue
        out = np.flatnonzero((loc[:, c] < a_lo) | (loc[:, c] > a_hi))
        if len(out):
            k = int(out[0])
            raise ValueError(f"{name}[{k}] = {loc[k].tolist()} is outside the domain on axis {a}: [{a_lo:g}, {a_hi:g}]")
    dz = scene.dx / 4.0
    z = lo + dz * (0.5 + np.arange(max(2, int(math.ceil((hi - lo) / dz)))))
    z = z[z <= hi]
    pts = np.empty((loc.shape[0] * len(z), d))
    for k, a in enumerate(others):
        pts[:, a] = np.repeat(loc[:, k], len(z))
    pts[:, axis] = np.tile(z, loc.shape[0])
    return pts, z, loc


def _surface(support: np.ndarray, z: np.ndarray, up: int = 1) -> float:
    """Highest crossing of S = 1/2 from below along one column, "highest" going ``up`` (+1: larger z; -1:
    gravity along +axis, the surface is the smallest such z); NaN if the column holds no fluid."""
    if up < 0:
        return _surface(support[::-1], z[::-1])
    wet = np.flatnonzero(support >= SURFACE_SUPPORT)
    if len(wet) == 0:
        return float("nan")
    k = int(wet[-1])
    if k + 1 >= len(z):
        return float(z[k])
    s0, s1 = support[k], support[k + 1]
    return float(z[k] + (s0 - SURFACE_SUPPORT) / (s0 - s1) * (z[k + 1] - z[k]))


class Gauges:
    """Gauge readings from particle arrays of one scene (the shared engine of Simulation.probe, Result.probe
    and ``sphcore probe``)."""

    def __init__(self, scene):
        self.scene = scene

    def read(self, x, rho, p, v, mass, kind, points, fields=("p",), kinds="fluid") -> dict:
        sc = self.scene
        fields = check_fields(fields)
        kinds = check_kinds(kinds)
        pts = check_points(points, sc.dim, sc.domain_lo, sc.domain_hi, sc.periodic)
        sel = slice(None) if kinds == "all" else (np.asarray(kind) == 0)
        arrays = {"p": p, "rho": rho, "v": v}
        vals = {f: np.asarray(arrays[f])[sel] for f in fields}
        return interpolate(np.asarray(x)[sel], (np.asarray(mass) / np.asarray(rho))[sel], vals, pts,
                           h=sc.h, domain_lo=sc.domain_lo, domain_hi=sc.domain_hi, periodic=sc.periodic)

    def height_axis(self, axis: Optional[int] = None) -> int:
        """The axis heights are measured along (default: against gravity), or a ValueError."""
        sc = self.scene
        axis = vertical_axis(sc) if axis is None else axis
        if isinstance(axis, bool) or not isinstance(axis, (int, np.integer)) or not 0 <= axis < sc.dim:
            raise ValueError(f"axis must be an axis index in [0, {sc.dim - 1}], got {axis!r}")
        return int(axis)

    def heights(self, x, rho, mass, kind, at, axis: Optional[int] = None, name: str = "at") -> np.ndarray:
        """The free surface's height [m] above each location ``at``: the highest point where the fluid's kernel
        sum is >= 1/2 (NaN where dry).  Within about 2h of a wall it reads low, by up to a spacing at the wall
        (the fluid-only sum misses the wall's side: figures in the module docstring)."""
        sc = self.scene
        axis = self.height_axis(axis)
        up = up_sign(sc, axis)
        pts, z, loc = _column_points(sc, at, axis, name)
        fl = np.asarray(kind) == 0
        s = interpolate(np.asarray(x)[fl], (np.asarray(mass) / np.asarray(rho))[fl], {}, pts, h=sc.h,
                        domain_lo=sc.domain_lo, domain_hi=sc.domain_hi, periodic=sc.periodic)["support"]
        s = s.reshape(loc.shape[0], len(z))
        return np.array([_surface(s[k], z, up) for k in range(loc.shape[0])])


def _frame_indices(frames, n: int):
    """The frames a series reads: all (None), a slice, an index or a sequence of indices (negative ones from
    the end).  An index must be an int, as Result.frame takes it: a float, a bool or a string is a TypeError
    (they were truncated: frames=2.9 read frame 2, True frame 1, "1" frame 1); out of range a ValueError."""
    if frames is None:
        return range(n)
    if isinstance(frames, slice):
        try:
            return range(*frames.indices(n))
        except TypeError:
            raise TypeError(f"frames: a slice's start, stop and step must be ints or None, got {frames!r}") from None
        except ValueError as exc:   # a zero step
            raise ValueError(f"frames: {exc}, got {frames!r}") from None
    single = isinstance(frames, (str, bytes)) or not np.iterable(frames)
    items = [frames] if single else list(frames)
    for k in items:
        if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
            raise TypeError(f"frames: a frame index must be an int (frames takes an int, a slice or a sequence of "
                            f"ints), got {type(k).__name__} {_short(k)}")
    idx = [int(k) for k in items]
    bad = [k for k in idx if not -n <= k < n]
    if bad:
        raise ValueError(f"frames: index {bad[0]} out of range, the file has {n} frames")
    return idx


def series(result, points=None, fields=("p",), *, kinds="fluid", heights=None, axis=None,
           frames: Optional[Iterable[int]] = None) -> dict:
    """Gauge time series from a results file: {"t": (F,) [s], field: (F, P[, dim]) (p [Pa], rho [kg/m^3],
    v [m/s]), "support": (F, P) (the kernel sum, a pure number), "height": (F, G) [m]} over the frames: all
    by default (diagnostic frames of a diverged run included), or an index, a slice or a sequence of indices
    (negative ones count from the end); an index is an int, as Result.frame takes it.  No frames
    (``frames=[]``, an empty slice or file): the same keys, with F = 0."""
    sc = result.scene
    g = Gauges(sc)
    idx = _frame_indices(frames, len(result))
    if points is None and heights is None:
        raise ValueError("points or heights: give at least one gauge")
    out: dict = {"t": []}
    empty: dict = {"t": np.zeros(0)}
    if points is not None:   # checked once, before any frame is read
        fields = check_fields(fields)
        check_kinds(kinds)
        n_p = len(check_points(points, sc.dim, sc.domain_lo, sc.domain_hi, sc.periodic))
        for f in dict.fromkeys(fields):
            empty[f] = np.zeros((0, n_p, sc.dim) if f == "v" else (0, n_p))
        empty["support"] = np.zeros((0, n_p))
    if heights is not None:
        n_h = len(_column_points(sc, heights, g.height_axis(axis), "heights")[2])
        empty["height"] = np.zeros((0, n_h))
    if len(idx) == 0:
        return empty
    mass = result.initial_mass()
    for k in idx:
        fr = result.frame(k)
        f = fr.fields()
        ids = np.asarray(f["id"])
        bad = ids[(ids < 0) | (ids >= len(mass))]
        if bad.size:   # (an IndexError: the service's gauges a 500)
            from .io import ResultsFileError

            raise ResultsFileError(f"{result.path}: frame {k} holds particle id {int(bad[0])} outside the "
                                   f"scene's 0..{len(mass) - 1} (a damaged file)")
        m = mass[ids]
        out["t"].append(fr.time)
        if points is not None:
            r = g.read(f["x"], f["rho"], f["p"], f["v"], m, f["kind"], points, fields, kinds)
            for name, val in r.items():
                out.setdefault(name, []).append(val)
        if heights is not None:
            out.setdefault("height", []).append(g.heights(f["x"], f["rho"], m, f["kind"], heights, axis,
                                                             "heights"))
    return {k: np.asarray(v) for k, v in out.items()}


def _coord(c: float) -> str:
    """A gauge coordinate as the shortest text that reads back as the same float64 (repr; "1" for 1.0): the
    name gives back the location the caller gave (``:g`` kept 6 digits, so gauges at 0.1234567 and 0.1234568
    had one name)."""
    text = repr(float(c))
    return text[:-2] if text.endswith(".0") else text


def column_names(dim: int, points=None, fields: Sequence[str] = ("p",), heights=None, sep: str = ",") -> list:
    """Column headings of a gauge table (``p@(0.5,0.1)``, ``v_x@(...)``, ``height@(0.2)``): the quantity, ``@``
    and the gauge's location, its coordinates in m as the shortest text that reads back exactly, joined by
    ``sep``.  ``sphcore probe``'s CSV takes ``sep=";"`` (``p@(0.5;0.1)``): a comma inside a name split it in
    two for numpy.genfromtxt(names=True), which does not read quoted fields."""
    def at(q):
        return "(" + sep.join(_coord(c) for c in np.atleast_1d(q)) + ")"

    names = []
    if points is not None:
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        for f in fields:
            for q in pts:
                if f == "v":
                    names += [f"v_{'xyz'[c]}@{at(q)}" for c in range(dim)]
                else:
                    names.append(f"{f}@{at(q)}")
        names += [f"support@{at(q)}" for q in pts]
    if heights is not None:
        hs = np.asarray(heights, dtype=np.float64)
        hs = hs.reshape(-1, 1) if dim == 2 else np.atleast_2d(hs)
        names += [f"height@{at(q)}" for q in hs]
    return names


def table(s: dict, dim: int, fields: Sequence[str] = ("p",), has_points=True, has_heights=False) -> np.ndarray:
    """The series as one (F, columns) array in column_names' order, t first."""
    cols = [s["t"][:, None]]
    if has_points:
        for f in fields:
            a = s[f]
            if f == "v":   # (F, P, dim) -> for each point its dim columns
                cols.append(a.reshape(a.shape[0], -1))
            else:
                cols.append(a)
        cols.append(s["support"])
    if has_heights:
        cols.append(s["height"])
    return np.concatenate(cols, axis=1)


__all__ = ["Gauges", "PROBE_FIELDS", "SURFACE_SUPPORT", "check_fields", "check_kinds", "check_points", "column_names",
           "interpolate", "series", "table", "up_sign", "vertical_axis", "wendland"]
