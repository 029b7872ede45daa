"""Gauges (sphcore.probe): the SPH interpolant against a brute-force sum, exact readings where the lattice
makes them exact, the known start of the dam break and the tank, and the same readings live and from a file."""
import math

import numpy as np
import pytest

import sphcore
import sphcore.io
from sphcore import probe, reference
from bruteforce import min_image


def _w(r, h, dim):
    """Wendland C2 (paper Eq. 1-2), written out independently of sphcore.probe.wendland."""
    q = r / (2 * h)
    norm = 21 / (16 * math.pi * h**3) if dim == 3 else 7 / (4 * math.pi * h**2)
    return np.where(q < 1, norm * (1 - q) ** 4 * (4 * q + 1), 0.0)


def _brute(x, vol, f, pts, h, dim, box, periodic):
    """O(N P) Shepard interpolant with the minimum image on the periodic axes."""
    out, sup = [], []
    for q in pts:
        d = min_image(q - x, box, periodic)
        w = vol * _w(np.sqrt((d * d).sum(1)), h, dim)
        s = w.sum()
        sup.append(s)
        out.append((w @ f) / s if s > 0 else np.nan)
    return np.array(out), np.array(sup)


@pytest.mark.parametrize("dim,periodic", [(2, ()), (2, (0,)), (3, (0, 2)), (3, (0, 1, 2))])
def test_gauges_match_a_brute_force_interpolation(dim, periodic):
    """Random particles, volumes and values; random gauges, some within 2h of a periodic face and some in
    empty space.  Tolerance 1e-12 relative: the same sum in another order."""
    rng = np.random.default_rng(7 + dim + len(periodic))
    L = np.array([1.0, 0.8, 0.6][:dim])
    n, h = 600 if dim == 2 else 1500, 0.05
    x = rng.random((n, dim)) * L
    x = x[x[:, dim - 1] < 0.6 * L[dim - 1]]          # an empty upper part: gauges there read NaN
    vol = rng.uniform(0.5, 1.5, len(x)) * 1e-3
    f = rng.normal(size=len(x))
    pts = rng.random((40, dim)) * L
    pts[:5, 0] = rng.uniform(0, 0.5 * h, 5)              # near the x = 0 face (periodic: images across it)
    pts[5:8, dim - 1] = 0.8 * L[dim - 1]                  # in empty space, beyond 2h of it across a periodic face too
    got = probe.interpolate(x, vol, {"f": f}, pts, h=h, domain_lo=[0] * dim, domain_hi=L, periodic=periodic)
    ref, sup = _brute(x, vol, f, pts, h, dim, L, periodic)
    assert np.allclose(got["support"], sup, rtol=1e-12, atol=1e-15)
    wet = sup > 0
    assert (~wet).sum() >= 3 and np.isnan(got["f"][~wet]).all()
    assert np.allclose(got["f"][wet], ref[wet], rtol=1e-12, atol=1e-12)
    # a vector field reads column by column as the scalars do
    v = rng.normal(size=(len(x), dim))
    gv = probe.interpolate(x, vol, {"v": v}, pts, h=h, domain_lo=[0] * dim, domain_hi=L, periodic=periodic)["v"]
    for c in range(dim):
        assert np.allclose(gv[wet, c], _brute(x, vol, v[:, c], pts, h, dim, L, periodic)[0][wet], rtol=1e-12,
                           atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_constant_and_linear_fields_read_back_exactly_where_the_lattice_is_symmetric(dim):
    """On a regular lattice, Shepard reads a constant exactly everywhere and a linear field exactly at points
    the lattice is symmetric about (particle sites, cell corners) -- the first moment of W vanishes there.
    The kernel sum is within 1.5 % of 1 inside (h/dx = 1.3; measured up to 1.05 %).  Tolerances: round-off (1e-12 relative)."""
    n, dx, h = 12, 0.1, 0.13
    g = (np.arange(n) + 0.5) * dx
    x = np.stack(np.meshgrid(*([g] * dim), indexing="ij"), -1).reshape(-1, dim)
    vol = np.full(len(x), dx**dim)
    a = np.arange(1.0, dim + 1.0)
    rng = np.random.default_rng(3)
    inner = 0.3 + rng.random((20, dim)) * (n * dx - 0.6)
    sym = np.array([[0.6] * dim, [0.65] * dim, [0.4, 0.75, 0.5][:dim], [0.85, 0.45, 0.7][:dim]])
    r = probe.interpolate(x, vol, {"c": np.full(len(x), 3.25), "lin": x @ a}, np.vstack([inner, sym]), h=h,
                          domain_lo=[0] * dim, domain_hi=[n * dx] * dim)
    assert np.allclose(r["c"], 3.25, rtol=1e-12)
    assert np.allclose(r["lin"][len(inner):], sym @ a, rtol=1e-12)
    assert np.abs(r["support"] - 1).max() < 0.015


def test_periodic_images_read_the_same():
    sim = sphcore.Simulation(sphcore.scenes.periodic_box(dim=2, n_side=16, jitter=0.2, seed=2), threads=1)
    sim.step(2)
    L = np.subtract(sim.scene.domain_hi, sim.scene.domain_lo)
    q = np.array([[0.01 * L[0], 0.5 * L[1]], [0.3 * L[0], 0.999 * L[1]]]) + sim.scene.domain_lo
    a = sim.probe(q, fields=("p", "v"))
    b = sim.probe(q + L * np.array([[1, 0], [-2, 3]]), fields=("p", "v"))
    for k in ("p", "v", "support"):
        assert np.allclose(a[k], b[k], rtol=1e-12, atol=1e-12)


def test_dam_break_start_reads_its_column_height_and_hydrostatic_pressure():
    """At t = 0 the 2D dam break is a column of height 2a = 0.5 m in hydrostatic equilibrium.  Height gauges
    over the column read 2a within dx/10 (the half-kernel level of a flat lattice sits on its surface to a
    lattice discretisation error, measured 5e-5 m at dx = 0.01); gauges over the dry bed read NaN.  Pressure
    gauges inside the column read rho0 g (2a - z) within 1 % of rho0 g 2a (Shepard's linear error away from
    the lattice's symmetric points)."""
    dx = 0.01
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=dx), threads=1)
    a = sim.scene.builder.params["a"]
    H = sim.scene.builder.params["column_height"]
    hts = sim.surface_height([0.3 * a, 0.5 * a, 0.77 * a, 2 * a, 3.5 * a])
    assert np.all(np.abs(hts[:3] - H) < dx / 10), hts
    assert np.isnan(hts[3:]).all()
    z = np.array([0.13, 0.2, 0.267, 0.35, 0.41]) * H / 0.5
    pts = np.stack([np.full_like(z, 0.43 * a), z], 1)
    r = sim.probe(pts, fields=("p", "rho"))
    ph = sim.scene.physics
    exact = reference.hydrostatic_pressure(z, H, ph.rho0, abs(ph.gravity[1]))
    assert np.abs(r["p"] - exact).max() < 0.01 * ph.rho0 * abs(ph.gravity[1]) * H
    assert np.all(np.abs(r["support"] - 1) < 0.02)


def test_tank_3d_surface_height():
    sim = sphcore.Simulation(sphcore.scenes.hydrostatic_tank(dim=3, n=10), threads=1)
    H, dx = 1.0, 0.1
    hts = sim.surface_height([[0.5, 0.5], [0.2, 0.73]])
    assert np.all(np.abs(hts - H) < dx / 10), hts
    assert sphcore.probe.vertical_axis(sim.scene) == 2


def test_gauges_from_a_results_file_equal_the_live_simulation(tmp_path):
    """The file stores no masses: Result.probe takes them from the scene by particle id.  A wrong mapping
    (or the file's order against the simulation's sorted order) would show here; tolerance 1e-12."""
    sim = sphcore.Simulation(sphcore.scenes.hydrostatic_tank(dim=2, n=12, c0_factor=20), threads=1)
    sim.run(t_end=0.02, output=str(tmp_path / "t.h5"), every=0.01)
    res = sphcore.load(tmp_path / "t.h5")
    pts = [[0.21, 0.3], [0.5, 0.05], [0.83, 0.76], [0.5, 1.24]]
    live = sim.probe(pts, fields=("p", "rho", "v"))
    s = res.probe(pts, ("p", "rho", "v"), heights=[0.5, 0.1])
    assert s["p"].shape == (len(res), 4) and s["v"].shape == (len(res), 4, 2) and s["height"].shape == (len(res), 2)
    assert np.allclose(s["t"], res.times)
    for k in ("p", "rho", "v", "support"):
        assert np.allclose(s[k][-1], live[k], rtol=1e-12, atol=1e-12, equal_nan=True), k
    assert np.isnan(s["p"][:, 3]).all()                      # above the water
    assert np.allclose(s["height"][-1], sim.surface_height([0.5, 0.1]), rtol=1e-12)
    m = res.initial_mass()
    st = sim.state
    assert np.array_equal(m[st.id], st.mass)
    # frames: an index, a slice, a sequence (negative from the end); a bad one refused by name
    n = len(res)
    for frames, want in ((1, [1]), (slice(0, None, 2), list(range(0, n, 2))), ([-1, 0], [n - 1, 0])):
        got = res.probe(pts[:1], ("p",), frames=frames)
        assert np.array_equal(got["t"], res.times[want]), frames
        assert np.allclose(got["p"], s["p"][want, :1], equal_nan=True)
    for bad, msg in ((n, f"frames: index {n} out of range, the file has {n} frames"), ("a", "frames: expected")):
        with pytest.raises(ValueError, match=msg):
            res.probe(pts[:1], frames=bad)


@pytest.mark.parametrize("call,msg", [
    (lambda s: s.probe([0.1]), "points must be a (2,) point or a (P, 2) array"),
    (lambda s: s.probe([[0.1, 5.0]]), "points[0] = [0.1, 5.0] is outside the domain on axis 1"),
    (lambda s: s.probe([[0.1, 0.1], [np.nan, 0.1]]), "points[1] must be finite"),
    (lambda s: s.probe([]), "points must be"),
    (lambda s: s.probe("ab"), "points must be numbers"),
    (lambda s: s.probe([0.1, 0.1], fields="T"), "fields: 'T' is not a gauge field"),
    (lambda s: s.probe([0.1, 0.1], fields=()), "fields: 'none'"),
    (lambda s: s.probe([0.1, 0.1], kinds="wall"), "kinds must be 'fluid' or 'all'"),
    (lambda s: s.surface_height([0.1, 9.0]), "at[1] = [9.0] is outside the domain on axis 0"),
    (lambda s: s.surface_height([[0.1, 0.2]]), "at must give 1 coordinate"),
    (lambda s: s.surface_height([0.1], axis=2), "axis must be an axis index in [0, 1]"),
])
def test_bad_gauges_are_refused_by_name(call, msg):
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    with pytest.raises(ValueError) as e:
        call(sim)
    assert msg in str(e.value)


def test_wall_particles_are_read_only_when_asked():
    """A gauge on the floor: the fluid's reading is the interpolant of the fluid alone; kinds='all' takes the
    walls' pressure in as well (the walls' rho >= rho0 floor makes them differ)."""
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.02), threads=1)
    q = [[0.1, 0.0]]
    st = sim.state
    box = np.subtract(sim.scene.domain_hi, sim.scene.domain_lo)
    for kinds, sel in (("fluid", st.kind == 0), ("all", np.ones(st.n, bool))):
        got = sim.probe(q, kinds=kinds)["p"]
        ref, _ = _brute(st.x[sel], (st.mass / st.rho)[sel], st.p[sel], np.array(q), sim.scene.h, 2, box, ())
        assert np.allclose(got, ref, rtol=1e-12)
    assert sim.probe(q, kinds="all")["support"][0] > 1.5 * sim.probe(q)["support"][0]


def test_particles_without_a_finite_position_are_left_out():
    # a diverged run's last frame holds NaN / inf positions (scipy's KD-tree refused the whole frame): the
    # gauges read the other particles, exactly as if those were absent
    rng = np.random.default_rng(3)
    x = rng.random((300, 2)) * 0.5
    vol = np.full(300, 1e-3)
    f = rng.normal(size=300)
    pts = rng.random((10, 2)) * 0.5
    bad = x.copy()
    bad[[4, 50, 77]] = [[np.nan, 0.1], [np.inf, np.inf], [0.2, -np.inf]]
    kw = dict(h=0.05, domain_lo=[0, 0], domain_hi=[0.5, 0.5])
    got = probe.interpolate(bad, vol, {"f": f}, pts, **kw)
    keep = np.ones(300, bool)
    keep[[4, 50, 77]] = False
    ref = probe.interpolate(x[keep], vol[keep], {"f": f[keep]}, pts, **kw)
    assert np.array_equal(got["f"], ref["f"]) and np.array_equal(got["support"], ref["support"])
