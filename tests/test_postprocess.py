"""Post-processing (QA report on HDF5, XDMF, load, probe, plot, resume): LZF's readers, height gauges near a wall,
a Result whose file was rewritten, the front column's time, units, `info --xdmf` on a live file, the probe CSV,
resuming into a new file, the message after a second Ctrl-C, and the Result API (with, lists, at)."""
import math
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

import sphcore
from sphcore import cli, probe
from sphcore import io as sio

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def dam2(diagnostics=None, **kw):
    scene = sphcore.scenes.dam_break(dim=2, dx=0.05, **kw)
    return scene if diagnostics is None else scene.model_copy(update={"diagnostics": diagnostics})


def _cli(*args, cwd):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return subprocess.run([sys.executable, "-m", "sphcore.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={**ENV, "PYTHONPATH": os.pathsep.join([root, ENV.get("PYTHONPATH", "")])},
                          timeout=120)


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    """A 2D dam break with front and energy, a checkpoint every 20 steps, frames every 0.005 s."""
    path = tmp_path_factory.mktemp("pp") / "d.h5"
    sim = sphcore.Simulation(dam2(diagnostics=["front", "energy"]), threads=1)
    sim.run(t_end=0.05, output=str(path), every=0.005, checkpoint_every=20)
    return path


# -- 1. LZF ---------------------------------------------------------------------------------------------------
def test_lzf_is_said_to_be_h5py_only_where_the_sidecar_is_pointed_at(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SPHCORE_COMPRESSION", "")     # (--compress sets it for the process: restored after)
    assert cli.main(["run", "dam_break", "--set", "dim=2", "--set", "dx=0.05", "--t-end", "0.01", "-q", "--no-plot",
                     "--threads", "1", "--compress", "lzf", "-o", str(tmp_path / "l.h5")]) == 0
    out = capsys.readouterr().out
    assert "(ParaView:" not in out and "LZF-compressed: readable with h5py (sphcore.load) only" in out, out
    assert cli.main(["info", str(tmp_path / "l.h5")]) == 0
    info = capsys.readouterr().out
    assert "compression: lzf (readable with h5py (sphcore.load) only: not by ParaView" in info, info
    assert cli.main(["info", "--json", str(tmp_path / "l.h5")]) == 0
    import json

    assert json.loads(capsys.readouterr().out)["compression"] == "lzf"
    with h5py.File(tmp_path / "l.h5") as f:          # (what the note is about: the datasets are LZF)
        assert f["frames/000000/x"].compression == "lzf"
    helptext = cli.build_parser()._subparsers._group_actions[0].choices["run"].format_help()
    assert "h5py (sphcore.load) only" in " ".join(helptext.split())
    assert "h5py" in sio.LZF_NOTE and "ParaView" in sio.LZF_NOTE


# -- 2. height gauges near a wall -------------------------------------------------------------------------------
def test_height_gauges_near_a_wall_read_low_by_the_documented_amounts():
    """The 2D tank at rest (H = 1 m, dx = 0.05 m): the figures probe.py and the README give, measured again."""
    sim = sphcore.Simulation(sphcore.scenes.hydrostatic_tank(dim=2, n=20), threads=1)
    dx = sim.scene.dx
    xs = [0.005, 0.01, 0.02, 0.05, 0.08, 0.1, 0.5]     # from the wall surface x = 0
    low = (1.0 - np.asarray(sim.surface_height(xs))) / dx
    want = [1.0, 0.72, 0.41, 0.10, 0.01, 0.004, 0.003]
    assert np.allclose(low, want, rtol=0, atol=0.008), low.round(4)
    doc = " ".join(probe.__doc__.split())
    for words in ("Height gauges near a wall read low", "0.41 dx at 0.4 dx", "1.0 dx at d = 0.1 dx",
                  "0.01 dx at 1.6 dx"):
        assert words in doc, words
    assert "within about 2h of a wall it reads low" in " ".join(probe.Gauges.heights.__doc__.split()).lower()


# -- 3. a Result whose file another run rewrote ----------------------------------------------------------------
def test_diagnostics_and_excluded_of_a_rewritten_file_are_refused(tmp_path):
    path = str(tmp_path / "rw.h5")
    sphcore.Simulation(dam2(), threads=1).run(t_end=0.02, output=path, every=0.005)
    res, read_before = sphcore.load(path), sphcore.load(path)
    t_old = read_before.diagnostics["t"].copy()
    sphcore.Simulation(dam2(c0_factor=12.0), threads=1).run(t_end=0.01, output=path, every=0.005)
    for read in (lambda: res.diagnostics, lambda: res.excluded, res.summary):
        with pytest.raises(sio.ResultsFileError, match="changed on disk since the file was opened"):
            read()
    assert np.array_equal(read_before.diagnostics["t"], t_old)      # read before: kept, still the old run's
    new = sphcore.load(path)
    assert new.diagnostics["t"][-1] < t_old[-1] and len(new.excluded["id"]) == 0


def test_a_resume_appending_to_the_file_is_not_a_change(run_file, tmp_path):
    import shutil

    path = tmp_path / "a.h5"
    shutil.copy(run_file, path)
    res = sphcore.load(path)
    n_rows = len(sphcore.load(path).diagnostics["t"])
    sphcore.Simulation.resume(str(path), threads=1).run(t_end=0.06)
    assert len(res.diagnostics["t"]) > n_rows and len(res.excluded["id"]) == 0


# -- 4., 5. the front column's time, units ---------------------------------------------------------------------
def test_front_is_the_state_after_its_rows_step_and_says_so(tmp_path):
    path = tmp_path / "f.h5"
    sim = sphcore.Simulation(dam2(diagnostics=["front"]), threads=1)
    sim.run(t_end=1e9, max_steps=12, output=str(path), every=1e-6)          # one frame per step
    res = sphcore.load(path)
    d = res.diagnostics
    fronts = {fr.step: fr.x[(fr.kind == 0), 0].max() for fr in res}
    m = sphcore.Simulation(dam2(), threads=1).mass    # (ke: the row's own state, the frame of its step)
    for k, step in enumerate(d["step"]):
        assert d["front"][k] == fronts[step + 1]                    # one step on: t + dt
        fr = res[int(step)]
        fl = fr.kind == 0
        ke = 0.5 * np.sum(m[fr.id][fl] * np.sum(fr.v[fl] ** 2, axis=1))
        assert math.isclose(d["ke"][k], ke, rel_tol=1e-12) and d["t"][k] == fr.time
    with h5py.File(path) as f:
        assert f["diagnostics/front"].attrs["time"] == "t + dt"
        assert "t + dt" in f["diagnostics/front"].attrs["about"]
    assert "front, recorded after that step: the state at t + dt" in " ".join(sio.__doc__.split())


@pytest.mark.parametrize("dim,energy", [(2, "J/m"), (3, "J")])
def test_datasets_carry_their_si_units(tmp_path, dim, energy):
    path = tmp_path / "u.h5"
    scene = (dam2(diagnostics=["front", "energy"]) if dim == 2
             else sphcore.scenes.periodic_box(dim=3, n_side=6).model_copy(update={"diagnostics": ["energy"]}))
    sphcore.Simulation(scene, threads=1).run(t_end=1e9, max_steps=3, output=str(path), every=1e-6)
    want = {"x": "m", "v": "m/s", "rho": "kg/m^3", "p": "Pa"}
    with h5py.File(path) as f:
        for name in f["frames"]:
            g = f["frames"][name]
            assert {k: g[k].attrs.get("units") for k in sio.FIELDS} == {**want, "kind": None, "id": None}
        dg = f["diagnostics"]
        series = {"t": "s", "dt": "s", "ke": energy, "vmax": "m/s", "rho_min": "kg/m^3", "rho_max": "kg/m^3",
                  "e_internal": energy, "e_potential": energy, "e_total": energy, "frame_t": "s",
                  "step": None, "frame_step": None, "wall_penetrations": None}
        if dim == 2:
            series["front"] = "m"
        assert {k: dg[k].attrs.get("units") for k in dg} == series
    doc = " ".join(sio.__doc__.split())
    assert "J/m in 2D" in doc and "e_potential is measured from the domain's lower corner" in doc


def test_a_2d_series_plot_labels_energies_per_metre_of_depth(run_file, tmp_path, monkeypatch):
    from matplotlib.axes import Axes

    from sphcore import plot

    labels = []
    real = Axes.set_ylabel
    monkeypatch.setattr(Axes, "set_ylabel",
                        lambda self, text, *a, **k: labels.append(text) or real(self, text, *a, **k))
    plot.plot_series(run_file, out=tmp_path / "s.png", size=(400, 600))
    assert "kinetic energy [J/m]" in labels and "energy [J/m]" in labels, labels
    assert not any("[J]" in lab for lab in labels)


def test_excluded_rows_carry_units(tmp_path):
    """Two particles shot up out of a box periodic along x (tests/test_excluded.py's scene)."""
    from test_excluded import _scene

    scene = _scene()
    path = tmp_path / "ex.h5"
    sim = sphcore.Simulation(scene, threads=1)
    sim.run(t_end=0.01, output=str(path), every=0.001)
    assert sim.n_excluded == 2
    with h5py.File(path) as f:
        eg = f["excluded"]
        assert {k: eg[k].attrs.get("units") for k in eg} == {"id": None, "step": None, "t": "s", "x": "m", "v": "m/s"}


# -- 6. info --xdmf on a file a run holds open ------------------------------------------------------------------
def test_info_xdmf_reads_a_file_another_process_writes(run_file, tmp_path):
    import shutil

    path = tmp_path / "live.h5"
    shutil.copy(run_file, path)
    n = len(sphcore.load(path))
    with h5py.File(path, "a") as f:       # held for writing, as a run holds it: HDF5's lock
        g = f.create_group(f"frames/{n:06d}")           # and a frame cut off mid-write: no hash yet
        g["x"] = np.zeros((3, 2))
        f.flush()
        r = _cli("info", "--xdmf", path.name, cwd=tmp_path)
        assert r.returncode == 0 and "wrote live.xmf" in r.stdout, r.stderr
    text = (tmp_path / "live.xmf").read_text()
    assert text.count("<Time ") == n and f"frame_{n:06d}" not in text
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


# -- 7. the probe CSV -------------------------------------------------------------------------------------------
def test_probe_csv_reads_in_numpy_with_exact_values_names_and_flags(tmp_path):
    path = tmp_path / "c.h5"
    sim = sphcore.Simulation(dam2(), threads=1)
    with pytest.raises(sphcore.Cancelled):
        sim.run(t_end=0.05, output=str(path), every=0.01, cancel=lambda: sim.steps >= 30)
    pts = [[0.1234567, 0.0512345], [0.1234568, 0.0512345]]
    assert cli.main(["probe", str(path), "--at", "0.1234567,0.0512345", "--at", "0.1234568,0.0512345",
                     "--field", "p", "--field", "v", "--height", "0.1", "-o", str(tmp_path / "g.csv")]) == 0
    a = np.genfromtxt(tmp_path / "g.csv", delimiter=",", names=True, deletechars="")
    names = a.dtype.names
    assert names[:3] == ("t", "p@(0.1234567;0.0512345)", "p@(0.1234568;0.0512345)"), names
    assert names[-2:] == ("diagnostic", "stop") and len(names) == 1 + 2 + 4 + 2 + 1 + 2
    loc = [tuple(float(c) for c in n.partition("@")[2].strip("()").split(";")) for n in names[1:3]]
    assert loc == [tuple(p) for p in pts]                           # the names give the locations back
    res = sphcore.load(path)
    s = res.probe(pts, ("p", "v"), heights=[0.1])
    assert np.array_equal(a["t"], s["t"])
    assert np.array_equal(a[names[1]], s["p"][:, 0], equal_nan=True)          # float64, to the last bit
    assert np.array_equal(a["v_y@(0.1234568;0.0512345)"], s["v"][:, 1, 1], equal_nan=True)
    assert np.array_equal(a["height@(0.1)"], s["height"][:, 0], equal_nan=True)
    assert list(a["stop"]) == [0] * (len(res) - 1) + [1] and not a["diagnostic"].any()
    b = np.genfromtxt(tmp_path / "g.csv", delimiter=",", names=True)        # numpy's defaults: no error
    assert len(b.dtype.names) == len(names) and b.shape == (len(res),)


def test_probe_csv_flags_a_diverged_runs_diagnostic_frame(tmp_path, capsys):
    path = tmp_path / "div.h5"
    with pytest.raises(sphcore.SimulationDiverged):
        sphcore.Simulation(dam2(dt=0.004), threads=1).run(t_end=0.3, output=str(path))
    assert cli.main(["probe", str(path), "--at", "0.1,0.05"]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows[0] == "t,p@(0.1;0.05),support@(0.1;0.05),diagnostic,stop"
    assert [r.split(",")[-2:] for r in rows[1:]] == [["0", "0"]] * (len(rows) - 2) + [["1", "0"]]


def test_gauge_names_keep_the_locations_given():
    assert probe.column_names(2, [[0.1234567, 1.0]], ("p",)) == ["p@(0.1234567,1)", "support@(0.1234567,1)"]
    assert probe.column_names(2, [[0.1, -0.05]], ("p",), sep=";")[0] == "p@(0.1;-0.05)"


# -- 8. resuming into a new file --------------------------------------------------------------------------------
def test_a_resume_into_a_new_file_flags_its_first_frame_and_records_the_source(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sim = sphcore.Simulation(dam2(), threads=1)
    with pytest.raises(sphcore.Cancelled):
        sim.run(t_end=0.05, output="a.h5", every=0.01, cancel=lambda: sim.steps >= 30)
    sphcore.Simulation.resume("a.h5", threads=1).run(output="b.h5")
    sphcore.Simulation(dam2(), threads=1).run(t_end=0.05, output="ref.h5", every=0.01)
    a, b, ref = (sphcore.load(p) for p in ("a.h5", "b.h5", "ref.h5"))
    assert a[-1].stop and b.hashes[0] == a.hashes[-1]
    assert [fr.resume_start for fr in b] == [True] + [False] * (len(b) - 1) and not b[0].stop
    assert "resume_start" in repr(b[0])
    assert b.resumes[0]["from"] == str(tmp_path / "a.h5")
    assert cli.main(["info", "b.h5"]) == 0
    assert f"resumed at steps: {b.resumes[0]['step']} (from {tmp_path / 'a.h5'}: frame 0, flagged resume_start" in \
        capsys.readouterr().out
    # joined as the README says: the source's frames without its stop frame, the new file's without its first
    start = b.resumes[0]["step"]
    joined = ([h for fr, h in zip(a, a.hashes) if fr.step <= start and not fr.stop]
              + [h for fr, h in zip(b, b.hashes) if not fr.resume_start])
    assert joined == ref.hashes
    # a later resume of the new file into itself keeps the flag
    sphcore.Simulation.resume("b.h5", threads=1).run(t_end=0.06)
    assert [fr.resume_start for fr in sphcore.load("b.h5")][:2] == [True, False]


# -- 9. a second Ctrl-C ------------------------------------------------------------------------------------------
def test_a_second_interrupt_that_skips_the_final_checkpoint_is_said(tmp_path, capsys, monkeypatch):
    """The second Ctrl-C lands while the stop is being written (after the frame, before the checkpoint): the
    message said "finalised (continue with ...)", as if a checkpoint of the stop had been written."""
    real_frame, real_ck = sio.ResultWriter.write_frame, sio.ResultWriter.write_checkpoint
    hit = []

    def write_frame(self, sim, *a, **k):
        name = real_frame(self, sim, *a, **k)
        if sim.steps >= 50 and not hit:
            hit.append(sim.steps)
            raise KeyboardInterrupt("interrupted twice")
        return name

    def write_checkpoint(self, sim):
        if hit:
            raise KeyboardInterrupt("interrupted twice")
        return real_ck(self, sim)

    monkeypatch.setattr(sio.ResultWriter, "write_frame", write_frame)
    monkeypatch.setattr(sio.ResultWriter, "write_checkpoint", write_checkpoint)
    out = str(tmp_path / "di.h5")
    code = cli.main(["run", "dam_break", "--set", "dim=2", "--set", "dx=0.05", "--t-end", "1", "--every", "0.001",
                     "--checkpoint-every", "20", "--threads", "1", "-q", "--no-plot", "-o", out])
    err = capsys.readouterr().err
    assert code == cli.EXIT_INTERRUPTED
    stopped = hit[0]
    newest = stopped // 20 * 20                                  # the last periodic checkpoint
    res = sphcore.load(out)
    assert res.checkpoints[-1][1] == newest < stopped and res.steps[-1] == stopped
    assert f"interrupted at step {stopped}" in err
    assert "finalised, but its final checkpoint was skipped (a second interrupt came before it was written)" in err
    assert f"newest checkpoint is at step {newest}," in err and f"--resume {out}" in err, err


def test_a_single_interrupt_says_the_checkpoint_is_at_the_stop(tmp_path, capsys, monkeypatch):
    real_frame = sio.ResultWriter.write_frame

    def write_frame(self, sim, *a, **k):
        name = real_frame(self, sim, *a, **k)
        if sim.steps >= 30:
            raise sphcore.Cancelled("cancelled")
        return name

    monkeypatch.setattr(sio.ResultWriter, "write_frame", write_frame)
    out = str(tmp_path / "c.h5")
    assert cli.main(["run", "dam_break", "--set", "dim=2", "--set", "dx=0.05", "--t-end", "1", "--every", "0.001",
                     "--threads", "1", "-q", "--no-plot", "-o", out]) == cli.EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert "finalised with a checkpoint at this step" in err and "skipped" not in err, err


# -- 10. info, the Result API ---------------------------------------------------------------------------------------
def test_info_shows_the_runs_numbers(run_file, capsys):
    assert cli.main(["info", str(run_file)]) == 0
    out = capsys.readouterr().out
    sc = sphcore.load(run_file).scene
    n_fluid = int(np.count_nonzero(np.asarray(sc.make_particles()["kind"]) == 0))
    assert ", 1 thread, sphcore" in out and "1 threads" not in out
    assert f"{len(sc.make_particles()['kind'])} particles, {n_fluid} fluid)" in out, out
    assert f"h = {sc.h:.6g} m, dx = {sc.dx:.6g} m, c0 = {sc.physics.c0:.6g} m/s" in out
    assert "symplectic integrator; a frame every 0.005 s to t_end = 0.05 s" in out
    assert "compression: none" in out


def test_result_is_a_context_manager_with_close(run_file):
    with sphcore.load(run_file) as res:
        assert len(res) > 0
    res.close()
    assert res[0].x.shape[1] == 2                  # nothing was held open: still readable


def test_result_takes_lists_and_integer_arrays_of_frame_indices(run_file):
    res = sphcore.load(run_file)
    for idx in ([1, 2], (0, -1), np.array([3, 0]), np.array([2], dtype=np.int32), []):
        got = res[idx]
        assert isinstance(got, list) and [fr.index for fr in got] == [k % len(res) for k in list(idx)]
        assert [fr.hash for fr in got] == [res.hashes[k] for k in list(idx)]
    for bad in ([1.0], [True, False], np.array([True, False]), ["1"]):
        with pytest.raises(TypeError, match="frame indices must be ints"):
            res[bad]
    with pytest.raises(IndexError, match="out of range"):
        res[[0, len(res)]]


def test_result_at_gives_the_frame_nearest_a_time(run_file):
    res = sphcore.load(run_file)
    t = res.times
    assert res.at(0.0).index == 0 and res.at(t[-1]).index == len(res) - 1
    for k in range(1, len(res) - 1):
        assert res.at(t[k]).index == k
        assert res.at(t[k] + 0.4 * (t[k + 1] - t[k])).index == k
        assert res.at(t[k] - 0.4 * (t[k] - t[k - 1])).index == k
    assert res.at(0.01).index == int(np.argmin(np.abs(t - 0.01)))            # off the grid: 0.0100xx
    for bad in (-1.0, t[-1] + 1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match=r"outside the file's frames: t = 0 \.\. "):
            res.at(bad)
    with pytest.raises(ValueError, match="t must be a time in s"):
        res.at("0.1")
