"""Damping zones (Scene.damping, sphcore.Damping; DualSPHysics' damping plane): one step's velocities are the
undamped step's times the zone's factor, exactly; walls and the fluid outside are untouched; a scene without
a zone does no damping work; bad zones are refused by name; a wave tank's beach absorbs its waves (slow)."""
from __future__ import annotations

import json

import numpy as np
import pytest

import sphcore
from sphcore.scenes import from_arrays

DX = 0.02


def _moving_block(dim=2):
    """A fluid block moving at (1, 0.5) m/s over a row of wall particles, in a unit box: (scene, ids of wall)."""
    g = (np.arange(12) + 0.5) * DX + 0.2
    fl = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    wall = np.c_[(np.arange(14) + 0.5) * DX + 0.18, np.full(14, 0.19)]
    x = np.r_[fl, wall]
    v = np.r_[np.tile([1.0, 0.5], (len(fl), 1)), np.zeros((len(wall), 2))]
    if dim == 3:
        x, v = np.c_[x, np.full(len(x), 0.5)], np.c_[v, np.zeros(len(x))]
    kind = np.r_[np.zeros(len(fl)), np.ones(len(wall))].astype(int)
    return from_arrays(x, v=v, kind=kind, h=1.3 * DX, dx=DX, domain=([0] * dim, [1] * dim), c0=20.0,
                       viscosity=1e-3, gravity=[0.0, -9.81] + [0.0] * (dim - 2))


def _with(scene, *zones):
    return sphcore.Scene.model_validate({**json.loads(scene.model_dump_json()),
                                         "damping": [json.loads(z.model_dump_json()) for z in zones]})


def _by_id(sim):
    st = sim.state
    o = np.argsort(st.id)
    return st.x[o], st.v[o], st.kind[o]


def _expected_factor(x, kind, zone, dt, dim):
    """max(0, 1 - dt redumax f^2 factor), f = min(depth / L, 1), for fluid at 0 < depth <= L + overlimit."""
    s, e = np.asarray(zone.start, float), np.asarray(zone.end, float)
    L = np.linalg.norm(e - s)
    depth = (x - s) @ ((e - s) / L)
    reach = np.inf if zone.overlimit is None else L + zone.overlimit
    inside = (kind == 0) & (depth > 0) & (depth <= reach)
    f = np.minimum(depth / L, 1.0)
    fac = np.ones(dim) if zone.factor is None else np.asarray(zone.factor, float)
    out = np.ones_like(x)
    out[inside] = np.maximum(1.0 - (dt * zone.redumax * f[inside] ** 2)[:, None] * fac, 0.0)
    return out, inside


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
@pytest.mark.parametrize("zone", [
    sphcore.Damping(start=[0.3, 0.0], end=[0.4, 0.0], redumax=500.0),                       # through the block
    sphcore.Damping(start=[0.3, 0.3], end=[0.4, 0.4], redumax=80.0, overlimit=0.01),         # slanted, limited
    sphcore.Damping(start=[0.3, 0.0], end=[0.35, 0.0], redumax=3e4, factor=[0.0, 1.0]),      # y only, clamped at 0
])
def test_one_step_is_the_undamped_step_times_the_zones_factor(integrator, zone):
    plain = _moving_block().with_run(integrator=integrator)
    a = sphcore.Simulation(plain, threads=1)
    b = sphcore.Simulation(_with(plain, zone), threads=1)
    a.step(1)
    b.step(1)
    xa, va, kind = _by_id(a)
    xb, vb, _ = _by_id(b)
    assert a.dt == b.dt and np.array_equal(xa, xb)            # positions are the step's own
    want, inside = _expected_factor(xa, kind, zone, a.dt, 2)
    assert 10 < inside.sum() < (kind == 0).sum()             # (part of the block is in the zone)
    np.testing.assert_allclose(vb, va * want, rtol=1e-13, atol=1e-15)
    assert np.array_equal(vb[kind != 0], va[kind != 0])
    if zone.factor is not None:
        assert np.array_equal(vb[:, 0], va[:, 0]) and np.all(vb[inside & (xa[:, 0] > 0.35), 1] == 0)


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_the_next_step_sees_the_damped_speeds(integrator):
    """pec reuses its corrector's reduction of the state it left (speeds, for the step and the diagnostics):
    after damping that reduction is of the undamped velocities, so the next step reduces its own."""
    zone = sphcore.Damping(start=[0.0, 0.0], end=[0.01, 0.0], redumax=2000.0)    # the whole block, hard
    sim = sphcore.Simulation(_with(_moving_block().with_run(integrator=integrator), zone), threads=1)
    for k in range(3):
        sim.step(1)
        _, v, kind = _by_id(sim)
        vmax = float(np.sqrt((v[kind == 0] ** 2).sum(axis=1).max()))
        sim.step(1)
        assert sim.diagnostics.arrays()["vmax"][-1] == pytest.approx(vmax, rel=1e-12), k


def test_float32_damps_within_its_rounding():
    zone = sphcore.Damping(start=[0.3, 0.0], end=[0.4, 0.0], redumax=500.0)
    a = sphcore.Simulation(_moving_block(), threads=1, precision="float32")
    b = sphcore.Simulation(_with(_moving_block(), zone), threads=1, precision="float32")
    a.step(1)
    b.step(1)
    xa, va, kind = _by_id(a)
    _, vb, _ = _by_id(b)
    want, inside = _expected_factor(xa.astype(float), kind, zone, a.dt, 2)
    assert inside.sum() > 10
    np.testing.assert_allclose(vb, va * want, rtol=2e-6, atol=1e-7)


def test_3d_zone_damps_along_its_normal():
    zone = sphcore.Damping(start=[0.3, 0.0, 0.0], end=[0.4, 0.0, 0.0], redumax=500.0)
    a = sphcore.Simulation(_moving_block(3), threads=1)
    b = sphcore.Simulation(_with(_moving_block(3), zone), threads=1)
    a.step(1)
    b.step(1)
    xa, va, kind = _by_id(a)
    _, vb, _ = _by_id(b)
    want, inside = _expected_factor(xa, kind, zone, a.dt, 3)
    assert inside.sum() > 10
    np.testing.assert_allclose(vb, va * want, rtol=1e-13, atol=1e-15)


def test_no_zone_means_no_damping_work(monkeypatch):
    sim = sphcore.Simulation(_moving_block(), threads=1)
    monkeypatch.setattr(sphcore.Simulation, "_damp", lambda self, dt: pytest.fail("damped"))
    sim.step(3)


def test_a_damped_run_resumes_bit_for_bit(tmp_path):
    s = _with(_moving_block(), sphcore.Damping(start=[0.3, 0.0], end=[0.4, 0.0], redumax=50.0))
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    sphcore.Simulation(s, threads=1).run(t_end=0.02, every=0.005, output=str(a))
    sphcore.Simulation(s, threads=1).run(t_end=0.02, every=0.005, output=str(b), max_steps=11)
    sphcore.Simulation.resume(b, threads=1).run()
    ra, rb = sphcore.load(a), sphcore.load(b)
    assert ra.hashes == rb.hashes and ra.scene.damping == s.damping


@pytest.mark.parametrize("change,words", [
    ({"start": [0.3]}, r"damping\[0\].start must have 2 entries"),
    ({"end": [0.3, 0.0]}, r"damping\[0\]: end must differ from start"),
    ({"factor": [1.0, 2.0]}, r"damping\[0\].factor: each entry must lie in \[0, 1\]"),
    ({"factor": [1.0]}, r"damping\[0\].factor must have 2 entries"),
    ({"redumax": -1.0}, r"redumax"),
    ({"overlimit": -0.1}, r"overlimit"),
    ({"start": [True, 0.0]}, r"start\n.*not booleans"),
    ({"end": [float("nan"), 0.0]}, r"end"),
])
def test_a_bad_zone_is_refused_by_name(change, words):
    z = {"start": [0.3, 0.0], "end": [0.4, 0.0], **change}
    with pytest.raises(ValueError, match=words):
        sphcore.Scene.model_validate({**json.loads(_moving_block().model_dump_json()), "damping": [z]})


def test_the_wave_tank_ends_in_its_absorber_and_info_shows_it(tmp_path, capsys):
    from sphcore.cli import main

    s = sphcore.scenes.wave_tank(dim=2, n=8, length=1.0, absorber=0.4, redumax=5.0, t_end=0.01)
    assert s.damping == [sphcore.Damping(start=[0.6, 0.0], end=[1.0, 0.0], redumax=5.0)]
    assert sphcore.scenes.wave_tank(dim=3, n=8, length=1.0, absorber=0.4).damping[0].end == [1.0, 0.0, 0.0]
    assert sphcore.scenes.wave_tank(dim=2, n=8).damping == []          # (default: none, the far wall reflects)
    with pytest.raises(ValueError, match=r"absorber = 1 must be <= length - stroke = 0.96"):
        sphcore.scenes.wave_tank(dim=2, n=8, length=1.0, absorber=1.0)
    out = tmp_path / "w.h5"
    sphcore.Simulation(s, threads=1).run(output=str(out))
    main(["info", str(out)])
    text = capsys.readouterr().out
    assert "damping[0]: from [0.6, 0.0] to [1.0, 0.0] (0.4 m, full everywhere beyond), redumax 5 1/s" in text, text


def _reflection(absorber):
    """Healy's reflection coefficient (Hmax - Hmin) / (Hmax + Hmin) of the wave-height envelope over
    x = 0.3 .. 1.3 m (most of a wavelength, 1.21 m) in t = 5-7 s, in a 2 m tank (depth 0.2 m, T = 1 s,
    depth / dx = 16): the far wall's reflection is back at the gauges from t = 2.5 s on."""
    sim = sphcore.Simulation(sphcore.scenes.wave_tank(dim=2, n=16, length=2.0, absorber=absorber, t_end=7.0),
                             strategy="stencil")
    xs = list(np.arange(0.3, 1.3001, 0.05))
    rows = []
    while sim.time < 7.0:
        sim.run(t_end=min(7.0, sim.time + 0.02))
        if sim.time > 5.0:
            rows.append(sim.surface_height(xs))
    rows = np.array(rows)
    H = rows.max(axis=0) - rows.min(axis=0)
    return (H.max() - H.min()) / (H.max() + H.min())


@pytest.mark.slow
def test_the_wave_tanks_absorber_takes_out_most_of_the_reflection():
    """A reflecting far wall makes a partial standing wave (measured Kr 0.49-0.60 over t = 4-8 s); an
    absorber one wavelength long (1.2 m, redumax 10 1/s) brings it to 0.14-0.15.  Tolerances: Kr <= 0.22 with
    the absorber, >= 0.35 without, so the check fails if the zone does nothing (or the wall stops reflecting)."""
    wall, beach = _reflection(0.0), _reflection(1.2)
    assert wall >= 0.35 and beach <= 0.22, (wall, beach)
