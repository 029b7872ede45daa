"""Fluid that leaves the domain (a splash over an open tank's wall): removed from the run as DualSPHysics
excludes it, up to run.max_out_fraction of the fluid; beyond that the run stops as diverged."""
import h5py
import numpy as np
import pytest

import sphcore

DX = 0.01
H = 1.3 * DX


def _scene(flyers=True, **run):
    """A 2D fluid block in a box periodic along x, shearing (v_x = 0.1 sin), and, with `flyers`, two
    particles far above it shooting up and out through the top face (y = 0.3) within a few dozen steps."""
    g = (np.arange(10) + 0.5) * DX
    X, Y = np.meshgrid(g, g, indexing="ij")
    x = np.c_[X.ravel(), Y.ravel()]
    v = np.c_[0.1 * np.sin(2 * np.pi * x[:, 1] / 0.1), np.zeros(len(x))]
    if flyers:
        x = np.r_[x, [[0.03, 0.285], [0.07, 0.29]]]
        v = np.r_[v, [[0.0, 4.0], [0.0, 3.0]]]
    return sphcore.scenes.from_arrays(x, v=v, h=H, dx=DX, domain=([0.0, 0.0], [0.1, 0.3]), periodic=(0,),
                                      c0=20.0, t_end=1.0, **run)


def test_particles_leaving_the_domain_are_removed_and_the_rest_runs_on(tmp_path):
    out = tmp_path / "ex.h5"
    sim = sphcore.Simulation(_scene(), threads=2)
    sim.run(t_end=0.01, output=str(out), every=0.001)
    assert sim.n_excluded == 2 and sim.n == 100 and sim.n_initial == 102
    assert sorted(sim.excluded["id"]) == [100, 101]
    assert all(x[1] > 0.3 for x in sim.excluded["x"])               # removed once beyond the top face
    # the file: frames shrink to 100 particles, every particle is in the last frame or in /excluded
    res = sphcore.load(out)
    assert res.status == "done" and res.n_particles == 102
    sizes = [len(f.id) for f in res]
    assert sizes[0] == 102 and sizes[-1] == 100 and set(sizes) <= {100, 101, 102}
    ex = res.excluded
    assert sorted(ex["id"]) == [100, 101] and ex["x"].shape == (2, 2) and (ex["t"] > 0).all()
    assert sorted(np.r_[res[-1].id, ex["id"]]) == list(range(102))
    assert res.summary()["excluded"] == 2
    # the sidecar's topology of each frame has the frame's size (connectivity_<n> after exclusions)
    from sphcore import io as sio

    sio.write_xdmf(out)
    import meshio

    with meshio.xdmf.TimeSeriesReader(str(out.with_suffix(".xmf"))) as r:
        points, _ = r.read_points_cells()
        assert points.shape[0] == 102
        for k in range(r.num_steps):
            _, pdata, _ = r.read_data(k)
            assert len(pdata["rho"]) == sizes[k]


def test_the_block_is_unaffected_by_the_removed_particles():
    # the flyers are more than 2h from the block: the block's trajectory equals the run without them
    # (same time-step sequence forced with a fixed dt), to rounding
    sim = sphcore.Simulation(_scene(dt=2e-5), threads=2)
    ref = sphcore.Simulation(_scene(flyers=False, dt=2e-5), threads=2)
    sim.step(400)
    ref.step(400)
    assert sim.n_excluded == 2
    a, b = sim.state.by_id(), ref.state.by_id()
    assert np.array_equal(a.id, b.id)
    assert np.abs(a.x - b.x).max() < 1e-12 and np.abs(a.v - b.v).max() < 1e-12
    assert np.abs(a.rho - b.rho).max() < 1e-9


def test_more_than_max_out_fraction_stops_the_run_with_the_face_and_the_limit(tmp_path):
    out = tmp_path / "stop.h5"
    sim = sphcore.Simulation(_scene(max_out_fraction=0.0), threads=2)
    with pytest.raises(sphcore.SimulationDiverged, match=r"1 fluid particle left the domain \(through y max\)"
                                                         r".*run.max_out_fraction = 0 of the 102 fluid") as e:
        sim.run(t_end=0.01, output=str(out), every=0.001)
    assert list(e.value.ids) == [101] and e.value.values[0] > 0.3
    res = sphcore.load(out)
    assert res.status == "diverged" and len(res) >= 2 and res.summary()["excluded"] == 0
    # one allowed (1 % of 102 particles), the second stops it
    sim = sphcore.Simulation(_scene(max_out_fraction=0.01), threads=2)
    with pytest.raises(sphcore.SimulationDiverged, match="with the 1 removed before"):
        sim.run(t_end=0.01)
    assert sim.n_excluded == 1


def test_max_out_fraction_is_checked():
    with pytest.raises(ValueError, match="max_out_fraction"):
        _scene(max_out_fraction=1.5)


@pytest.mark.parametrize("strategy,cut", [("reftable", 33), ("stencil", 33), ("reftable", 31)])
def test_resume_across_an_exclusion_is_bitwise_the_continuous_run(tmp_path, strategy, cut):
    # the flyers leave in steps 31 and 35: cut between them, and at 31 (the resumed run removes it again)
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    scene = _scene()
    cont = sphcore.Simulation(scene, strategy=strategy, threads=2)
    cont.run(t_end=1.0, max_steps=70, output=str(a), every=1e-6)
    assert list(cont.excluded["step"]) == [31, 35]
    first = sphcore.Simulation(scene, strategy=strategy, threads=2)
    first.run(t_end=1.0, max_steps=cut, output=str(b), every=1e-6, checkpoint_every=cut)
    assert first.n_excluded == (1 if cut > 31 else 0)
    # reftable is bitwise at any thread count, stencil at the same one (README)
    sim = sphcore.Simulation.resume(b, threads=1 if strategy == "reftable" else 2)
    assert sim.n == 102 - first.n_excluded
    assert sim.excluded["id"] == ([101] if cut > 31 else []) == first.excluded["id"]   # read back from the file
    sim.run(t_end=1.0, max_steps=70 - cut, output=str(b), every=1e-6)
    ra, rb = sphcore.load(a), sphcore.load(b)
    assert rb.hashes == ra.hashes and rb.verify() == []
    for col in ("id", "step", "t", "x", "v"):
        assert np.array_equal(ra.excluded[col], rb.excluded[col]), col
    sa, ta = cont.checkpoint_state()
    sb, tb = sim.checkpoint_state()
    for name in sa:
        assert np.array_equal(sa[name], sb[name]), name
    assert ta["n_excluded"] == tb["n_excluded"] == 2


def test_a_particle_on_a_face_is_inside_in_float32_too():
    # the scene check accepts x = domain_hi; shifted to the local origin and rounded to float32 it read
    # 0.3000000029802322 > 0.3: removed (or, with max_out_fraction 0, a divergence) at step 0
    x = np.array([[0.3, 0.12], [0.2, 0.12], [0.25, 0.12]])
    s = sphcore.scenes.from_arrays(x, h=H, dx=DX, domain=([0.1, 0.1], [0.3, 0.15]), c0=20.0, max_out_fraction=0.0)
    for precision in ("float64", "float32"):
        sim = sphcore.Simulation(s, precision=precision, threads=1)
        sim.step(1)
        assert sim.n_excluded == 0 and sim.n == 3, precision


def test_front_and_density_diagnostics_ignore_fluid_that_has_left():
    # the front reads only fluid inside the domain (what has crossed a face is excluded at the next
    # step), and with every fluid particle gone (max_out_fraction = 1) the density range is NaN, not
    # the reduction's +-1e300 start values
    g = np.array([[0.05, 0.15], [0.06, 0.16]])
    s = sphcore.scenes.from_arrays(g, v=[[5.0, 0.0], [5.0, 0.0]], h=H, dx=DX, domain=([0.0, 0.0], [0.1, 0.3]),
                                   c0=20.0, t_end=1.0, dt=1e-3, max_out_fraction=1.0)
    s = s.model_copy(update={"diagnostics": ["front"]})
    sim = sphcore.Simulation(s, threads=1)
    sim.run(t_end=0.02)
    assert sim.n == 0 and sim.n_excluded == 2
    d = sim.diagnostics.arrays()
    front = d["front"]
    assert np.isnan(front[-1]) and np.nanmax(front) <= 0.1 + 1e-12
    assert np.isnan(d["rho_min"][-1]) and np.isnan(d["rho_max"][-1])
    assert np.isfinite(d["rho_min"][0]) and d["rho_min"][0] == pytest.approx(1000.0)


def test_cli_run_and_info_show_the_initial_and_the_remaining_particle_counts(tmp_path):
    import subprocess
    import sys

    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))     # (the tree under test)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    (tmp_path / "fly.json").write_text(_scene().model_dump_json())
    r = subprocess.run([sys.executable, "-m", "sphcore.cli", "run", "fly.json", "--t-end", "0.01", "-o", "f.h5"],
                       capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert "102 particles, 100 at the end" in r.stdout and "excluded: 2 fluid particles" in r.stdout
    r = subprocess.run([sys.executable, "-m", "sphcore.cli", "info", "f.h5"], capture_output=True, text=True,
                       cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert "102 particles, 100 in the last frame" in r.stdout
