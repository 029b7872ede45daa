"""Prescribed wall motion (Scene.motion, sphcore.Motion): the groups land exactly where the law puts them,
a resume continues bit for bit, bad motions are refused by name; the wave tank's piston makes Biesel's
wave (slow)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import sphcore
from sphcore.scenes import from_arrays

DX = 0.02


def _block_and_wall(dim=2):
    """A fluid block away from a row of wall particles (which the motion moves): (scene, wall start)."""
    g = (np.arange(8) + 0.5) * DX
    fl = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2) + 0.5
    wall = np.c_[(np.arange(10) + 0.5) * DX + 0.1, np.full(10, 0.2)]
    x = np.r_[fl, wall]
    if dim == 3:
        x = np.c_[x, np.full(len(x), 0.5)]
        wall = np.c_[wall, np.full(10, 0.5)]
    kind = np.r_[np.zeros(len(fl)), np.ones(len(wall))].astype(int)
    scene = from_arrays(x, kind=kind, h=1.3 * DX, dx=DX, domain=([0] * dim, [1] * dim), c0=20.0)
    return scene, wall


def _by_id(sim):
    st = sim.state      # (in cell order, with ids)
    o = np.argsort(st.id)
    return st.x[o], st.v[o], st.kind[o]


def _walls(sim):
    x, _, kind = _by_id(sim)
    return x[kind != 0]


def _with(scene, *motions):
    return sphcore.Scene.model_validate({**json.loads(scene.model_dump_json()),
                                         "motion": [json.loads(m.model_dump_json()) for m in motions]})


def _rotate(r, axis, th):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    return r * math.cos(th) + np.cross(k, r) * math.sin(th) + np.outer(r @ k, k) * (1 - math.cos(th))


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_a_translated_group_is_where_its_law_puts_it(integrator):
    scene, wall = _block_and_wall()
    m = sphcore.Motion(kind="translate", select_lo=[0.0, 0.15], select_hi=[0.4, 0.25], amplitude=0.05, period=0.5,
                       direction=[0.0, 2.0], start=0.02)
    sim = sphcore.Simulation(_with(scene.with_run(integrator=integrator), m), threads=1)
    for t_end in (0.01, 0.13, 0.3):
        sim.run(t_end=t_end)
        want = wall + [0.0, m.coordinate(sim.time)]
        assert np.abs(_walls(sim) - want).max() < 1e-12, (t_end, np.abs(_walls(sim) - want).max())
    assert m.coordinate(0.01) == 0.0                       # still before its start
    _, v, kind = _by_id(sim)     # the walls' velocity: the last step's chord
    v = v[kind != 0]
    chord = (m.coordinate(sim.time) - m.coordinate(sim.time - sim.dt)) / sim.dt
    assert np.allclose(v[:, 1], chord, rtol=1e-9, atol=1e-12) and np.all(v[:, 0] == 0)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_rotated_group_is_where_its_law_puts_it(dim):
    scene, wall = _block_and_wall(dim)
    c = [0.1, 0.2] + ([0.5] if dim == 3 else [])
    m = sphcore.Motion(kind="rotate", select_lo=[0.0, 0.15] + ([0.4] if dim == 3 else []),
                       select_hi=[0.4, 0.25] + ([0.6] if dim == 3 else []), amplitude=0.3, period=0.5,
                       phase=-math.pi / 2, center=c, axis=[0.0, 0.0, 2.0] if dim == 3 else None)
    sim = sphcore.Simulation(_with(scene, m), threads=1)
    sim.run(t_end=0.2)
    th = m.coordinate(sim.time)
    r = np.zeros((10, 3))
    r[:, :dim] = wall - c
    want = _rotate(r, [0, 0, 1], th)[:, :dim] + c
    assert th > 0.2 and np.abs(_walls(sim) - want).max() < 1e-12


def test_a_resumed_run_with_motion_is_the_uninterrupted_one(tmp_path):
    scene, _ = _block_and_wall()
    m = sphcore.Motion(select_lo=[0.0, 0.15], select_hi=[0.4, 0.25], amplitude=0.05, period=0.3,
                       direction=[1.0, 0.0])
    s = _with(scene, m)
    a = tmp_path / "a.h5"
    sphcore.Simulation(s, threads=1).run(t_end=0.1, every=0.02, output=str(a))
    b = tmp_path / "b.h5"
    sphcore.Simulation(s, threads=1).run(t_end=0.1, every=0.02, output=str(b), max_steps=37)
    sphcore.Simulation.resume(b, threads=1).run()
    ra, rb = sphcore.load(a), sphcore.load(b)
    assert ra.hashes == rb.hashes and len(ra) == 6
    assert ra.scene.motion == [m]        # the motion is part of the file's scene


def test_no_motion_means_no_motion_work(monkeypatch):
    """A scene without motion never calls the wall mover (models only what a scene requires)."""
    scene, wall = _block_and_wall()
    sim = sphcore.Simulation(scene, threads=1)
    monkeypatch.setattr(sphcore.Simulation, "_move_walls", lambda self, dt: pytest.fail("moved walls"))
    sim.step(3)
    assert np.array_equal(_walls(sim), wall)


@pytest.mark.parametrize("change,words", [
    ({"select_lo": [0.9, 0.9], "select_hi": [1.0, 1.0]}, r"motion\[0\]: no wall particle starts inside"),
    ({"select_lo": [0.0]}, r"motion\[0\].select_lo must have 2 entries"),
    ({"select_lo": [0.5, 0.5], "select_hi": [0.4, 0.6]}, r"select_lo must be <= select_hi"),
    ({"direction": None}, r"motion\[0\].direction: a translation needs a non-zero direction"),
    ({"direction": [0.0, 0.0]}, r"non-zero direction"),
    ({"kind": "rotate", "direction": None}, r"motion\[0\].center: a rotation needs its centre"),
    ({"kind": "rotate", "direction": None, "center": [0, 0], "axis": [0, 0, 1]}, r"a 2D rotation is about z"),
    ({"period": 0.0}, r"period"),
    ({"amplitude": float("nan")}, r"amplitude"),
    ({"start": -1.0}, r"start"),
])
def test_a_bad_motion_is_refused_by_name(change, words):
    scene, _ = _block_and_wall()
    m = {"kind": "translate", "select_lo": [0.0, 0.15], "select_hi": [0.4, 0.25], "amplitude": 0.05,
         "period": 0.5, "direction": [1.0, 0.0], **change}
    with pytest.raises(ValueError, match=words):
        sphcore.Simulation(sphcore.Scene.model_validate({**json.loads(scene.model_dump_json()), "motion": [m]}),
                           threads=1)


def test_two_groups_may_not_share_a_particle():
    scene, _ = _block_and_wall()
    m = sphcore.Motion(select_lo=[0.0, 0.15], select_hi=[0.4, 0.25], amplitude=0.05, period=0.5, direction=[1, 0])
    n = m.model_copy(update={"select_lo": [0.2, 0.15]})
    with pytest.raises(ValueError, match=r"motion\[1\]: wall particle \d+ at .* is in an earlier group too"):
        sphcore.Simulation(_with(scene, m, n), threads=1)


def test_a_fast_motion_is_in_the_compressibility_check():
    """The walls' peak speed counts as the flow's velocity scale: 0.05 m x 2 pi / 0.05 s = 6.3 m/s against
    c0 = 20 m/s warns (a fluid at rest did not)."""
    scene, _ = _block_and_wall()
    m = sphcore.Motion(select_lo=[0.0, 0.15], select_hi=[0.4, 0.25], amplitude=0.05, period=0.05, direction=[1, 0])
    with pytest.warns(sphcore.CompressibilityWarning, match=r"max \|v\| = 6.28 m/s, the moving walls' included"):
        sphcore.Simulation(_with(scene, m), threads=1)


def test_wave_number_and_the_wavemakers_limits():
    """The dispersion relation holds at the root, and Biesel's H / S tends to k d in shallow water and to 2 in
    deep water (Dean & Dalrymple, Fig. 6.4)."""
    from sphcore.reference import piston_wave_height, wave_number

    for period, depth in ((1.0, 0.2), (10.0, 1.0), (0.5, 5.0)):
        k = wave_number(period, depth)
        assert abs(9.81 * k * math.tanh(k * depth) - (2 * math.pi / period) ** 2) < 1e-10 * (2 * math.pi / period) ** 2
    kd = wave_number(100.0, 0.01) * 0.01
    assert piston_wave_height(1.0, 100.0, 0.01) == pytest.approx(kd, rel=1e-3)
    assert piston_wave_height(1.0, 0.3, 10.0) == pytest.approx(2.0, rel=1e-9)


def test_the_wave_tank_builds_its_piston():
    sc = sphcore.scenes.wave_tank(dim=2, n=10, length=1.0, t_end=0.05)
    (m,) = sc.motion
    sim = sphcore.Simulation(sc, threads=1)
    x0, _, kind = _by_id(sim)
    moving = (kind != 0) & (x0[:, 0] < 0) & (x0[:, 1] > 0)
    sim.run(t_end=0.05)
    x1, _, _ = _by_id(sim)
    assert moving.sum() == 3 * 15 and m.coordinate(sim.time) > 0      # 3 layers x 15 rows up to 1.5 depth
    assert np.allclose(x1[moving, 0] - x0[moving, 0], m.coordinate(sim.time), atol=1e-12)
    assert np.array_equal(x1[(kind != 0) & ~moving], x0[(kind != 0) & ~moving])   # the other walls stay
    with pytest.raises(ValueError, match="stroke"):
        sphcore.scenes.wave_tank(stroke=2.0, length=3.0)


@pytest.mark.slow
def test_the_piston_makes_biesels_wave():
    """2D wave tank, depth 0.2 m, period 1 s, stroke 0.04 m, dx = depth / 20 (7,098 particles, 4 s): the wave
    height 0.6 and 0.8 m from the piston over t = 2.5-4 s, before the far wall's reflection returns, is
    Biesel's 0.0406 m within 15 % (measured 0.897 and 0.896 of it; the SPH wave loses height along the
    tank, 0.78 of it at 1.4 m), and its zero-up-crossing period the piston's within 5 % (0.97-0.985 s)."""
    from sphcore.reference import piston_wave_height

    sim = sphcore.Simulation(sphcore.scenes.wave_tank(dim=2, n=20, t_end=4.0), strategy="stencil")
    xs = [0.6, 0.8]
    rows = []
    while sim.time < 4.0:
        sim.run(t_end=min(4.0, sim.time + 0.02))
        rows.append([sim.time, *sim.surface_height(xs)])
    rows = np.array(rows)
    t = rows[:, 0]
    late = t > 2.5
    H = piston_wave_height(0.04, 1.0, 0.2)
    for k in (1, 2):
        y = rows[late, k]
        assert abs((y.max() - y.min()) / H - 1) < 0.15, (xs[k - 1], (y.max() - y.min()) / H)
        z = y - y.mean()
        up = np.flatnonzero((z[:-1] < 0) & (z[1:] >= 0))
        tt = t[late]
        tc = tt[up] - z[up] * (tt[up + 1] - tt[up]) / (z[up + 1] - z[up])
        assert len(tc) >= 2 and abs(np.diff(tc).mean() - 1.0) < 0.05, np.diff(tc)


@pytest.mark.parametrize("change,words", [
    ({"amplitude": 0.5}, r"motion\[0\]: its walls reach y = -0.3, beyond the domain \[0, 1\] on axis 1"),
    ({"amplitude": 1e300}, r"amplitude"),
    ({"period": 1e-300}, r"period"),
    ({"direction": [True, False]}, r"direction\n.*not booleans"),
])
def test_a_motion_out_of_the_domain_or_out_of_range_is_refused_when_the_scene_is_made(change, words):
    """Checked by the Scene (a job service refuses it at submission; an empty box was refused only when the
    run started): a law leaving the domain on a non-periodic axis (the walls went on outside it, unchecked),
    an amplitude or period that overflowed the law (an OverflowError), booleans in a vector."""
    scene, _ = _block_and_wall()
    m = {"kind": "translate", "select_lo": [0.0, 0.15], "select_hi": [0.4, 0.25], "amplitude": 0.05,
         "period": 0.5, "direction": [0.0, 1.0], **change}
    with pytest.raises(ValueError, match=words):
        sphcore.Scene.model_validate({**json.loads(scene.model_dump_json()), "motion": [m]})


def test_an_empty_box_is_refused_when_the_scene_is_made():
    scene, _ = _block_and_wall()
    m = {"select_lo": [0.9, 0.9], "select_hi": [1.0, 1.0], "amplitude": 0.05, "period": 0.5, "direction": [1, 0]}
    with pytest.raises(ValueError, match=r"motion\[0\]: no wall particle starts inside"):
        sphcore.Scene.model_validate({**json.loads(scene.model_dump_json()), "motion": [m]})


@pytest.mark.parametrize("direction", [[1e200, 1e200], [1e-200, 0.0]])
def test_a_huge_or_tiny_direction_is_normalised(direction):
    """|direction| of 1e200 overflowed to inf (the group did not move), 1e-200 underflowed (NaN)."""
    scene, wall = _block_and_wall()
    m = sphcore.Motion(select_lo=[0.0, 0.15], select_hi=[0.4, 0.25], amplitude=0.05, period=0.5,
                       direction=direction)
    sim = sphcore.Simulation(_with(scene, m), threads=1)
    sim.run(t_end=0.05)
    u = np.array([1.0, 1.0]) / math.sqrt(2) if direction[1] else np.array([1.0, 0.0])
    assert np.abs(_walls(sim) - (wall + m.coordinate(sim.time) * u)).max() < 1e-12


def test_a_rotations_speed_in_the_compressibility_check_is_its_particles():
    """The farthest selected particle's distance from the axis (it was the selection box's far corner: a
    box around a whole tank made a pitching tank's walls 7x too fast)."""
    scene, wall = _block_and_wall()
    m = sphcore.Motion(kind="rotate", select_lo=[-5.0, -5.0], select_hi=[5.0, 5.0], amplitude=0.3, period=0.03,
                       center=[0.1, 0.2])
    r = np.linalg.norm(wall - [0.1, 0.2], axis=1).max()
    want = 0.3 * 2 * math.pi / 0.03 * r
    with pytest.warns(sphcore.CompressibilityWarning, match=rf"max \|v\| = {want:.3g} m/s"):
        sphcore.Simulation(_with(scene, m), threads=1)


def test_the_cli_sets_a_motions_field_and_refuses_to_remake_an_edited_one(tmp_path):
    """--set motion.0.amplitude=... reaches the list; a builder-made file whose motion was edited is not
    re-parameterised (its old-params motion was kept: a new period not run, a finer dx's wall rows not
    moved)."""
    from sphcore.cli import UsageError, load_scene, parse_sets

    d = json.loads(sphcore.scenes.wave_tank(n=10, length=1.0).model_dump_json())
    f = tmp_path / "w.json"
    f.write_text(json.dumps(d))
    got = load_scene(str(f), parse_sets(["motion.0.amplitude=0.01"]))
    assert got.motion[0].amplitude == 0.01 and got.motion[0].period == 1.0
    assert load_scene(str(f), parse_sets(["period=0.5"])).motion[0].period == 0.5     # an unedited file: remade
    d["motion"][0]["amplitude"] = 0.01
    f.write_text(json.dumps(d))
    with pytest.raises(UsageError, match=r"--set period: the scene's motion is not the one builder 'wave_tank' makes"):
        load_scene(str(f), parse_sets(["period=0.5"]))
    with pytest.raises(UsageError, match=r"'3' is not an index of its list \(0..0\)"):
        load_scene(str(f), parse_sets(["motion.3.amplitude=0.01"]))


@pytest.mark.parametrize("args,words", [((1.0, 0.0), "depth"), ((0.0, 0.2), "period"), ((1.0, -1.0), "depth")])
def test_the_wave_references_check_their_input(args, words):
    from sphcore.reference import piston_wave_height, wave_number

    with pytest.raises(ValueError, match=words):
        wave_number(*args)
    with pytest.raises(ValueError, match="stroke"):
        piston_wave_height(-1.0, 1.0, 0.2)


# ---- law 'table' (DualSPHysics' mvpredef): s interpolated linearly between (times, values) ----------------
def _table(**kw):
    base = {"kind": "translate", "select_lo": [0.0, 0.15], "select_hi": [0.4, 0.25], "law": "table",
            "direction": [1.0, 0.0]}
    return sphcore.Motion(**{**base, **kw})


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_a_tabled_group_lands_on_the_interpolated_table_and_stops_after_it(integrator):
    """Nodes fall inside steps (not on their ends): the chord over a step that holds a kink still lands on
    the piecewise-linear s(t); after the last time the group is held there, with zero velocity."""
    scene, wall = _block_and_wall()
    times, values = [0.0, 0.0337, 0.071, 0.1234], [0.0, 0.01, -0.004, 0.02]
    m = _table(times=times, values=values, start=0.005)
    sim = sphcore.Simulation(_with(scene.with_run(integrator=integrator), m), threads=1)
    for t_end in (0.004, 0.03, 0.05, 0.1, 0.16):
        sim.run(t_end=t_end)
        s = float(np.interp(sim.time - 0.005, times, values, left=0.0))   # (an independent interpolation)
        assert np.abs(_walls(sim) - (wall + [s, 0.0])).max() < 1e-12, (t_end, sim.time)
    assert sim.time > 0.1234 + 0.005 + sim.dt
    _, v, kind = _by_id(sim)
    assert np.all(v[kind != 0] == 0.0)            # held: the chord of a constant is zero
    assert m.coordinate(1e6) == 0.02 and m.coordinate(0.001) == 0.0


def test_a_tabled_ramp_moves_at_its_constant_speed():
    """A ramp of 0.5 m/s for 0.1 s: mid-ramp the walls' velocity is the slope, to round-off."""
    scene, wall = _block_and_wall()
    m = _table(times=[0.0, 0.1], values=[0.0, 0.05], direction=[0.0, -3.0])
    sim = sphcore.Simulation(_with(scene, m), threads=1)
    sim.run(t_end=0.05)
    _, v, kind = _by_id(sim)
    assert np.allclose(v[kind != 0], [0.0, -0.5], rtol=0, atol=1e-12)
    assert np.abs(_walls(sim) - (wall + [0.0, -0.5 * sim.time])).max() < 1e-12
    assert m.peak_rate() == pytest.approx(0.5) and m.extremes() == (0.0, 0.05)


def test_a_tabled_rotation_lands_on_its_angle():
    scene, wall = _block_and_wall()
    m = sphcore.Motion(kind="rotate", law="table", select_lo=[0.0, 0.15], select_hi=[0.4, 0.25],
                       center=[0.1, 0.2], times=[0.0, 0.05, 0.2], values=[0.0, 0.1, 0.25])
    sim = sphcore.Simulation(_with(scene, m), threads=1)
    sim.run(t_end=0.12)
    th = float(np.interp(sim.time, [0.0, 0.05, 0.2], [0.0, 0.1, 0.25]))
    r = np.c_[wall - [0.1, 0.2], np.zeros(10)]
    assert np.abs(_walls(sim) - (_rotate(r, [0, 0, 1], th)[:, :2] + [0.1, 0.2])).max() < 1e-12


def test_a_table_that_leaves_the_domain_is_refused_by_its_extremes():
    scene, _ = _block_and_wall()      # the walls span x = 0.11 .. 0.29 in a unit box
    with pytest.raises(ValueError, match=r"motion\[0\]: its walls reach x = 1\.0"):
        _with(scene, _table(times=[0.0, 1.0, 2.0], values=[0.0, 0.3, 0.72]))
    _with(scene, _table(times=[0.0, 1.0, 2.0], values=[0.0, 0.3, 0.7]))   # 0.99: inside


@pytest.mark.parametrize("change,words", [
    ({}, r"law 'table' needs times and values"),
    ({"times": [0.0, 1.0]}, r"law 'table' needs times and values"),
    ({"times": [0.0, 1.0], "values": [0.0, 1.0, 2.0]}, r"same length, got 2 and 3"),
    ({"times": [0.0, 1.0, 1.0], "values": [0.0, 0.1, 0.2]}, r"times must increase: times\[2\] = 1 after"),
    ({"times": [-1.0, 1.0], "values": [0.0, 0.1]}, r"times\[0\] must be >= 0"),
    ({"times": [0.0, 1.0], "values": [0.01, 0.1]}, r"values\[0\] must be 0"),
    ({"times": [0.0], "values": [0.0]}, r"^Motion: times: .*at least 2"),
    ({"times": [0.0, 1.0], "values": [0.0, float("inf")]}, r"values"),
    ({"times": [0.0, True], "values": [0.0, 0.1]}, r"^Motion: times: .*booleans"),
    ({"times": [0.0, 1.0], "values": [0.0, 0.1], "amplitude": 0.1}, r"amplitude is for law 'sine'"),
    ({"times": [0.0, 1.0], "values": [0.0, 0.1], "phase": 0.1}, r"phase is for law 'sine'"),
])
def test_a_bad_table_is_refused_by_name(change, words):
    with pytest.raises(ValueError, match=words):
        _table(**change)


def test_a_sine_law_needs_its_amplitude_and_period_and_no_table():
    with pytest.raises(ValueError, match=r"law 'sine' needs amplitude and period"):
        sphcore.Motion(select_lo=[0, 0], select_hi=[1, 1], direction=[1, 0])
    with pytest.raises(ValueError, match=r"times and values are for law 'table'"):
        sphcore.Motion(select_lo=[0, 0], select_hi=[1, 1], direction=[1, 0], amplitude=0.1, period=1.0,
                       times=[0.0, 1.0], values=[0.0, 0.1])


def test_sphcore_info_describes_a_tabled_motion(tmp_path, capsys):
    from sphcore.cli import main

    scene, _ = _block_and_wall()
    out = tmp_path / "t.h5"
    sphcore.Simulation(_with(scene, _table(times=[0.0, 0.1], values=[0.0, 0.05])), threads=1).run(
        t_end=0.01, output=str(out))
    main(["info", str(out)])
    text = capsys.readouterr().out
    assert "motion[0]: translate along [1.0, 0.0], table of 2 points over 0.1 s, s in [0, 0.05] m, peak rate 0.5 m/s" \
        in text, text


def test_the_step_resolves_a_fast_motion():
    """A piston of period 1e-4 s: the acoustic step (4e-4 s here) sampled it 0.24 times a period, so the
    chord velocities aliased; the adaptive step is now at most period / 20, and the group still lands on
    its law.  A table needs no such limit (its kinks are landed on exactly)."""
    scene, wall = _block_and_wall()
    m = sphcore.Motion(select_lo=[0.0, 0.15], select_hi=[0.4, 0.25], amplitude=1e-5, period=1e-4,
                       direction=[1.0, 0.0])
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sphcore.CompressibilityWarning)
        sim = sphcore.Simulation(_with(scene, m), threads=1)
        sim.step(40)
    assert sim.dt == pytest.approx(1e-4 / 20, rel=1e-12)
    assert np.abs(_walls(sim) - (wall + [m.coordinate(sim.time), 0.0])).max() < 1e-15
    free = sphcore.Simulation(scene, threads=1)
    free.step(1)
    assert free.dt > 5 * 1e-4 / 20          # (without the motion the step is the acoustic one)
    tab = sphcore.Simulation(_with(scene, _table(times=[0.0, 1e-4, 2e-4], values=[0.0, 1e-6, 0.0])), threads=1)
    tab.step(1)
    assert tab.dt == free.dt


def test_replace_remakes_a_builders_scene_from_new_params():
    """scene.replace({"builder.params.stroke": 0.08}) recorded the new stroke and ran the old one (the
    motion, the damping zone, c0 come from the params); now the builder makes the scene again, the
    scene's own edits kept, as the CLI's --set stroke=... does."""
    s = sphcore.scenes.wave_tank(dim=2, n=8, length=2.0).replace({"physics.viscosity": 0.5})
    r = s.replace({"builder.params.stroke": 0.08, "builder.params.absorber": 0.8,
                   "builder.params.c0_factor": 20.0})
    assert r.motion[0].amplitude == pytest.approx(0.04) and s.motion[0].amplitude == pytest.approx(0.02)
    assert r.damping == [sphcore.Damping(start=[1.2, 0.0], end=[2.0, 0.0])]
    assert r.physics.c0 == pytest.approx(2 * s.physics.c0)
    assert r.physics.viscosity == 0.5                                  # the scene's own edit kept
    assert r == sphcore.scenes.wave_tank(dim=2, n=8, length=2.0, stroke=0.08, absorber=0.8,
                                         c0_factor=20.0).replace({"physics.viscosity": 0.5})
    with pytest.raises(ValueError, match=r"replace: \['builder.params.strok'\]: not parameters of builder"):
        s.replace({"builder.params.strok": 0.08})


def test_a_default_the_builder_resolved_is_resolved_again_for_new_params():
    """A 3D wave tank's width defaults to 3n / 4 rows and its side walls to 1.5 depth: remade with a new
    depth, they follow it (they were kept at the old values: --set depth=0.3 failed on a tank_height the
    user never set)."""
    s = sphcore.scenes.wave_tank(dim=3, n=8)
    r = s.replace({"builder.params.depth": 0.4})
    assert r == sphcore.scenes.wave_tank(dim=3, n=8, depth=0.4)
    kept = sphcore.scenes.wave_tank(dim=3, n=8, width=0.3).replace({"builder.params.depth": 0.4})
    assert kept.builder.params["width"] == pytest.approx(0.3)          # a width the user gave stays
