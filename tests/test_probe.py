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
    with pytest.raises(ValueError, match=f"frames: index {n} out of range, the file has {n} frames"):
        res.probe(pts[:1], frames=n)
    with pytest.raises(TypeError, match="frames: a frame index must be an int"):   # as Result.frame("a")
        res.probe(pts[:1], frames="a")


@pytest.mark.parametrize("call,msg", [
    (lambda s: s.probe([0.1]), "points must be a (2,) point or a (P, 2) array"),
    (lambda s: s.probe([[0.1, 5.0]]), "points[0] = [0.1, 5.0] is outside the domain on axis 1"),
    (lambda s: s.probe([[0.1, 0.1], [np.nan, 0.1]]), "points[1] must be finite"),
    (lambda s: s.probe([]), "points must be"),
    (lambda s: s.probe("ab"), "points must be numbers"),
    (lambda s: s.probe([0.1, 0.1], fields="T"), "fields: 'T' is not a gauge field"),
    (lambda s: s.probe([0.1, 0.1], fields=()), "fields: at least one field is needed; choose from ['p', 'rho', 'v']"),
    (lambda s: s.probe([0.1, 0.1], fields=None), "fields: at least one field is needed; choose from ['p', 'rho', 'v']"),
    (lambda s: s.probe(None), "points is required: a (2,) point or a (P, 2) array"),
    (lambda s: s.probe([[0.1, None]]), "points must be numbers"),
    (lambda s: s.probe([["0.1", "0.1"]]), "points must be numbers"),
    (lambda s: s.surface_height(None), "at is required: the height gauges' horizontal location"),
    (lambda s: s.surface_height([0.1, None]), "at must be numbers"),
    (lambda s: s.surface_height(True), "at must be numbers"),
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


# -- a stray particle far away (P1) ----------------------------------------------------------------------
@pytest.mark.parametrize("dim,periodic", [(2, ()), (2, (0,)), (3, (1,))])
@pytest.mark.parametrize("far", [[-1e6], [-1e10], [-1e13], [-1e15], [1e15], [1e300], [-1.7e308, 1.7e308]])
def test_particles_far_from_every_gauge_change_nothing(dim, periodic, far):
    """Particles beyond 2h of every gauge take no part in the sum, wherever they are.  Some particles are moved
    far along the last axis (never periodic here), one each, to the given coordinates (a diverged run's strays;
    the pair at +-1.7e308 spans more than the largest float).  The readings must equal the brute-force sum over
    the particles without them, to round-off (1e-12 relative).  (The KD-tree's origin used to follow the
    smallest particle coordinate: at -1e13 every gauge's pressure was 2 % off, at -1e15 the kernel sum 2.5.)"""
    rng = np.random.default_rng(11 + dim)
    L = np.array([1.0, 0.8, 0.6][:dim])
    h = 0.05
    x = rng.random((700 if dim == 2 else 1500, dim)) * L
    vol = rng.uniform(0.5, 1.5, len(x)) * 1e-3
    f = rng.normal(size=len(x))
    pts = 0.2 * L + rng.random((12, dim)) * 0.6 * L
    moved = np.flatnonzero(np.linalg.norm(x - 0.5 * L, axis=1) > 0.45)[:len(far)]   # away from the gauges
    keep = np.ones(len(x), bool)
    keep[moved] = False
    stray = x.copy()
    stray[moved, dim - 1] = far
    kw = dict(h=h, domain_lo=[0] * dim, domain_hi=L, periodic=periodic)
    got = probe.interpolate(stray, vol, {"f": f}, pts, **kw)
    ref, sup = _brute(x[keep], vol[keep], f[keep], pts, h, dim, L, periodic)
    assert (sup > 0).all()
    assert np.allclose(got["support"], sup, rtol=1e-12, atol=0)
    assert np.allclose(got["f"], ref, rtol=1e-12, atol=1e-12)


def test_a_stray_particle_leaves_the_dam_break_gauges_alone():
    """The QA case: one fluid particle of the dam break at rest moved far off along x; the pressure and the
    kernel sum at gauges nowhere near it equal the readings without that particle (1e-12 relative)."""
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.02), threads=1)
    sc, st = sim.scene, sim.state
    fl = st.kind == 0
    x, vol, p = st.x[fl], (st.mass / st.rho)[fl], st.p[fl]
    a = sc.builder.params["a"]
    pts = np.array([[0.4 * a, 0.05], [0.9 * a, 0.02], [0.2 * a, 0.3]])
    k = int(np.argmax(np.linalg.norm(x - pts[0], axis=1)))
    assert np.linalg.norm(x[k] - pts, axis=1).min() > 2 * sc.h
    kw = dict(h=sc.h, domain_lo=sc.domain_lo, domain_hi=sc.domain_hi)
    rest = np.arange(len(x)) != k
    base = probe.interpolate(x[rest], vol[rest], {"p": p[rest]}, pts, **kw)
    assert (base["support"] > 0.4).all()
    for far in (-1e13, -1e15, np.inf):
        x2 = x.copy()
        x2[k, 0] = far
        got = probe.interpolate(x2, vol, {"p": p}, pts, **kw)
        for key in ("p", "support"):
            assert np.allclose(got[key], base[key], rtol=1e-12, atol=0), (far, key)


def test_a_gauge_must_have_a_finite_position():
    with pytest.raises(ValueError, match=r"points\[1\] must be finite"):
        probe.interpolate(np.zeros((3, 2)), np.ones(3), {}, [[0.1, 0.1], [np.nan, 0.1]], h=0.1,
                          domain_lo=[0, 0], domain_hi=[1, 1])


# -- Result.probe's frames (P2) ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tank_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("probe") / "t.h5"
    sphcore.Simulation(sphcore.scenes.hydrostatic_tank(dim=2, n=10, c0_factor=20), threads=1).run(
        t_end=0.02, output=str(path), every=0.005)
    return sphcore.load(path)


@pytest.mark.parametrize("bad", [2.9, 1.0, np.float64(1.0), True, np.True_, "1", b"1", [1.0], [0, True],
                                 np.array([1.0, 2.0]), np.array([True, False]), slice(0.5, None)])
def test_frames_are_ints_as_result_frame_takes_them(tank_file, bad):
    """A float, a bool or a string is not a frame index: Result.frame and result[k] refuse them (TypeError),
    and so must frames= (they were truncated: 2.9 read frame 2, True frame 1, "1" frame 1)."""
    res = tank_file
    assert len(res) >= 4
    with pytest.raises(TypeError, match="frames"):
        res.probe([[0.5, 0.3]], frames=bad)
    with pytest.raises(TypeError, match="frames"):
        res.probe(None, heights=[0.5], frames=bad)
    if not np.iterable(bad) and not isinstance(bad, slice):     # the same refusal as Result.frame's
        with pytest.raises(TypeError):
            res.frame(bad)
        with pytest.raises(TypeError):
            res[bad]


def test_frames_that_are_ints_still_read(tank_file):
    res = tank_file
    n = len(res)
    every = res.probe([[0.5, 0.3]])
    for frames, want in ((np.int64(2), [2]), (np.int32(-1), [n - 1]), (np.array([0, 2]), [0, 2]), (range(1, 3), [1, 2]),
                         ((np.int8(1),), [1]), (slice(np.int64(1), None), list(range(1, n)))):
        got = res.probe([[0.5, 0.3]], frames=frames)
        assert np.array_equal(got["t"], res.times[want]), frames
        assert np.array_equal(got["p"], every["p"][want]), frames


@pytest.mark.parametrize("points,fields,heights", [([[0.5, 0.3], [0.2, 0.1]], ("p", "v", "rho"), None),
                                                   (None, ("p",), [0.5, 0.1, 0.7]),
                                                   ([[0.5, 0.3]], ("v",), [0.5])])
@pytest.mark.parametrize("empty", [[], slice(0, 0), slice(None, None, -1)])
def test_no_frames_give_the_same_keys_with_no_rows(tank_file, points, fields, heights, empty):
    """frames=[] (or an empty slice): the keys and the per-frame shapes of a one-frame reading, with F = 0
    (it gave {"t": []} alone, and callers indexing s["p"] met a KeyError)."""
    res = tank_file
    one = res.probe(points, fields, heights=heights, frames=[0])
    if isinstance(empty, slice) and empty.step == -1:
        empty = slice(0, 0, -1)
    none = res.probe(points, fields, heights=heights, frames=empty)
    assert list(none) == list(one)
    for k in one:
        assert none[k].shape == (0,) + one[k].shape[1:], k
        assert none[k].dtype == np.float64, k


def test_a_frame_with_ids_beyond_the_scene_is_a_results_file_error(tmp_path):
    """A damaged frame whose ids exceed the scene's particles was an IndexError (the service's gauges a 500,
    `sphcore probe` a traceback)."""
    import h5py

    path = tmp_path / "bad_id.h5"
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.run(t_end=0.01, output=str(path), every=0.005)
    with h5py.File(path, "r+") as f:
        ids = f["frames/000001/id"]
        bad = ids[()]
        bad[0] = 10 ** 12
        ids[...] = bad
    with pytest.raises(sphcore.io.ResultsFileError, match=r"frame 1 holds particle id 1000000000000 outside the "
                                                          r"scene's 0\.\.\d+ \(a damaged file\)"):
        sphcore.load(path).probe([[0.1, 0.05]], ("p",))


@pytest.mark.parametrize("dim", [2, 3])
def test_a_height_is_measured_against_gravity_whichever_way_it_points(dim):
    """A fluid block lying against the low end of the vertical axis under gravity along -axis, and its
    mirror image against the high end under gravity along +axis: the surfaces are mirror images, to
    rounding (with gravity along +axis the gauge read the block's far face, the wall side, instead)."""
    dx, L, H = 0.02, 0.4, 0.1
    n = int(round(H / dx))
    side = np.arange(0.5, int(round(0.2 / dx))) * dx
    depth = (np.arange(n) + 0.5) * dx
    ax = dim - 1
    heights = []
    for sign in (-1, 1):
        z = depth if sign < 0 else L - depth
        grids = np.meshgrid(*([side] * (dim - 1)), z, indexing="ij")
        x = np.stack([g.ravel() for g in grids], axis=1)
        g = [0.0] * dim
        g[ax] = 9.81 * sign
        lo, hi = [0.0] * dim, [0.2] * (dim - 1) + [L]
        scene = sphcore.scenes.from_arrays(x, h=1.3 * dx, dx=dx, domain=(lo, hi), gravity=g, c0=10.0,
                                           periodic=list(range(dim - 1)))
        sim = sphcore.Simulation(scene, threads=1)
        at = [[0.1] * (dim - 1)]
        heights.append((sim.surface_height(at)[0], sim.surface_height(at, axis=ax)[0]))
    (low, low_ax), (high, high_ax) = heights
    assert low == low_ax and high == high_ax
    assert abs(low - H) < 0.5 * dx, low                 # the surface, half a spacing above the top row
    assert abs((L - high) - low) < 1e-9, (low, high)    # the mirror image


def test_a_bad_heights_argument_is_named_heights(tank_file):
    """Result.probe(heights=...) with points' shape: the message names `heights` (it said `at`, the name
    surface_height uses)."""
    res = tank_file
    with pytest.raises(ValueError, match=r"^heights must give 1 coordinate"):
        res.probe(heights=[[0.1, 0.1]])
    with pytest.raises(ValueError, match=r"^heights\[0\] must be finite"):
        res.probe(heights=[float("nan")])
