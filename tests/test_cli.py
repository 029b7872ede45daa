"""The `sphcore` command: run (subprocess, as users call it), errors, scenes, info, plot, resume, signals."""
import json
import os
import signal
import struct
import subprocess
import sys
import time
import types
import warnings

import numpy as np
import pytest

import sphcore
import sphcore.io  # (sphcore imports it lazily; the fixtures use it directly)
from sphcore import cli

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
TINY = ["dam_break", "--set", "dim=2", "--set", "dx=0.05"]


def sphcore_cmd(*args, cwd=None, timeout=120):
    """Run the installed console script (falls back to `python -m sphcore.cli`)."""
    exe = [sys.executable, "-m", "sphcore.cli"]
    return subprocess.run(exe + [str(a) for a in args], capture_output=True, text=True, cwd=cwd, env=ENV,
                          timeout=timeout)


def png_size(path):
    with open(path, "rb") as fh:
        head = fh.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def test_console_script_is_installed():
    import shutil

    exe = shutil.which("sphcore")
    assert exe is not None
    r = subprocess.run([exe, "--version"], capture_output=True, text=True, env=ENV, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"sphcore {sphcore.__version__}"


def test_run_tiny_dam_break_end_to_end(tmp_path):
    r = sphcore_cmd("run", *TINY, "--t-end", "0.05", "-o", "tmp.h5", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    h5, xmf, png = tmp_path / "tmp.h5", tmp_path / "tmp.xmf", tmp_path / "tmp.png"
    assert h5.exists() and xmf.exists() and png.exists()
    assert "picture: tmp.png" in r.stdout
    for module in ("neighbour", "interaction", "update", "output"):
        assert module in r.stdout
    assert "Traceback" not in r.stderr
    res = sphcore.load(h5)
    assert res.status == "done"
    assert res.times[0] == 0.0 and 0.05 <= res.times[-1] < 0.05 + 0.001
    assert len(res) == 21                                   # every t_end / 20 from t = 0
    assert res.scene.dim == 2 and res.scene.dx == 0.05
    assert res.verify() == []
    # non-TTY: plain log lines, no progress bar escape codes
    assert "step" in r.stderr and "\r" not in r.stderr


@pytest.mark.parametrize("strategy", ["reftable", "stencil", "gather"])
def test_summary_counts_pairs_only_where_there_is_a_list(strategy):
    sim = sphcore.Simulation(sphcore.scenes.periodic_box(dim=2, n_side=12), strategy=strategy, threads=1)
    sim.step(2)
    text = cli._summary(sim, None, 0.1, 0, "done")
    if strategy == "reftable":
        assert sim.n_pairs > 0 and f"{sim.n_pairs} pairs" in text
    else:                                   # (it said "0 pairs")
        assert "pairs" not in text.replace("no pair list", "").replace("finds the pairs", "") and "no pair list" in text


def test_run_scene_json_with_overrides(tmp_path):
    scene = sphcore.scenes.periodic_box(dim=2, n_side=8)
    (tmp_path / "box.json").write_text(scene.model_dump_json())
    r = sphcore_cmd("run", "box.json", "--set", "cfl=0.1", "--set", "physics.viscosity=0.002", "--max-steps", "5",
                    "--strategy", "gather", "--precision", "float32", "--threads", "1", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    res = sphcore.load(tmp_path / "periodic_box.h5")
    assert res.scene.run.cfl == 0.1 and res.scene.physics.viscosity == 0.002
    assert (res.strategy, res.precision, res.threads) == ("gather", "float32", 1)
    assert res.steps[-1] == 5
    assert not (tmp_path / "periodic_box.png").exists()


@pytest.fixture(scope="module")
def inputs_dir(tmp_path_factory):
    import h5py

    d = tmp_path_factory.mktemp("inputs")
    (d / "bad.json").write_text("{not json")
    (d / "box.json").write_text(sphcore.scenes.periodic_box(dim=2, n_side=10).model_dump_json())
    (d / "incomplete.json").write_text(json.dumps(
        {"dim": 2, "domain_lo": [0, 0], "h": 0.013, "dx": 0.01, "physics": {"c0": 10},
         "builder": {"name": "dam_break"}}))
    with h5py.File(d / "notresults.h5", "w") as f:
        f["x"] = 1
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    w = sphcore.io.ResultWriter(str(d / "nockpt.h5"), sim, final_checkpoint=False)
    w.write_frame(sim)
    w.close(sim)
    sim.run(t_end=0.005, output=str(d / "ok.h5"))
    return d


@pytest.mark.parametrize("args,field", [
    (["run", "nosuchscene"], "nosuchscene"),
    (["run", "dam_break", "--set", "bogus=1"], "bogus"),
    (["run", "dam_break", "--set", "dx=-1"], "dx"),
    (["run", "dam_break", "--set", "dim=4"], "dim"),
    (["run", "dam_break", "--set", "physics.c0=-3"], "physics.c0: Input should be greater than 0 (got -3)"),
    (["run", "dam_break", "--set", "run.cfl=5"], "run.cfl: Input should be less than or equal to 2 (got 5)"),
    (["run", "dam_break", "--set", "physics.gamma=x"], "(got 'x')"),
    (["run", "dam_break", "--set", "physics.gravity=[0,nan]"], "physics.gravity.1: Input should be a finite number"),
    (["run", "dam_break", "--set", "physics.gravity=[-inf, 0]"], "physics.gravity.0: Input should be a finite number"),
    (["run", "dam_break", "--set", 'diagnostics=["enrgy"]'], "diagnostics.0: Input should be 'front' or 'energy'"),
    (["run", "dam_break", "--set", "novalue"], "novalue"),
    (["run", "bad.json"], "bad.json"),
    (["run", "incomplete.json"], "domain_hi"),
    (["run", "dam_break", "--strategy", "fastest"], "--strategy"),
    (["run", "dam_break", "--t-end", "-1"], "--t-end"),
    (["run", "dam_break", "--threads", "0"], "--threads"),
    (["run", "--resume", "missing.h5"], "--resume"),
    (["run", "--resume", "nockpt.h5"], "checkpoint"),
    (["run", "--resume", "ok.h5", "--set", "run.t_end=1"], "have their own options: --t-end, --every"),
    (["plot", "missing.h5"], "missing.h5"),
    (["plot", "ok.h5", "--field", "temperature"], "field"),
    (["plot", "ok.h5", "--size", "big"], "size"),
    (["plot", "ok.h5", "--frame", "99"], "--frame"),
    (["plot", "ok.h5", "--series", "--field", "rho"], "--field: --series draws the diagnostics"),
    (["plot", "ok.h5", "--series", "--frame", "0"], "--frame: --series draws the diagnostics over all frames"),
    (["info", "notresults.h5"], "not a sphcore results file"),
    (["run", *TINY, "-o", "nodir/out.h5"], "-o nodir/out.h5: directory"),   # refused before the run
    (["run", *TINY, "-o", "."], "-o .: is a directory"),
    (["plot", "ok.h5", "-o", "nodir/ok.png"], "-o nodir/ok.png: directory"),
    (["probe", "ok.h5"], "give at least one gauge"),
    (["probe", "ok.h5", "--at", "0.1"], "--at 0.1: a 2D scene needs 2 coordinates"),
    (["probe", "ok.h5", "--at", "0.1,x"], "--at 0.1,x: expected comma-separated numbers"),
    (["probe", "ok.h5", "--at", "-0.01,0.1"], "needs the = form, e.g. --at=-0.01,0.1"),
    (["probe", "ok.h5", "--at", "0.1,9"], "--at[0] = [0.1, 9.0] is outside the domain on axis 1"),
    (["probe", "ok.h5", "--height", "9"], "--height[0] = [9.0] is outside the domain on axis 0"),
    (["probe", "ok.h5", "--at", "0.1,0.1", "--field", "T"], "--field"),
    (["probe", "missing.h5", "--at", "0.1,0.1"], "missing.h5"),
    (["probe", "ok.h5", "--at", "0.1,0.1", "-o", "nodir/g.csv"], "-o nodir/g.csv: directory"),
    (["probe", "ok.h5", "--at", "0.1,0.1", "--plot", "nodir/g.png"], "--plot nodir/g.png: directory"),
    # checked before the CSV is written (it was written, then matplotlib raised)
    (["probe", "ok.h5", "--at", "0.1,0.1", "-o", "g.csv", "--plot", "g.txt"], "--plot g.txt: the picture's format"),
    (["run", "."], "scene: '.' is a directory"),
    (["run", "box.json", "-o", "box.json"], "-o box.json: is the scene file itself"),
    # each of these replaced a file (the results by their sidecar, or the input by the CSV / picture) or
    # ended in a traceback (the trailing '/')
    (["run", *TINY, "-o", "res.xmf"], "-o res.xmf: the suffix .xmf is the XDMF sidecar's"),
    (["run", *TINY, "-o", "new/"], "-o new/: names a directory (trailing '/')"),
    (["run", *TINY, "-o", ""], "-o: empty path"),
    (["probe", "ok.h5", "--at", "0.1,0.1", "-o", "ok.h5"], "-o ok.h5: is the file this command reads"),
    (["probe", "ok.h5", "--at", "0.1,0.1", "--plot", "ok.h5"], "--plot ok.h5: is the file this command reads"),
    (["plot", "ok.h5", "-o", "ok.h5"], "-o ok.h5: is the file this command reads"),
    (["run", "dam_break", "--set", "builder.params.dx=0.02"], "dx = 0.0125 differs from what builder 'dam_break'"),
    (["run", "poiseuille", "--set", "F=0"], "c0: the flow has no velocity scale (F = 0)"),
])
def test_bad_input_exits_2_naming_the_field(inputs_dir, args, field):
    before = sorted(p.name for p in inputs_dir.iterdir())
    r = sphcore_cmd(*args, cwd=inputs_dir)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert sorted(p.name for p in inputs_dir.iterdir()) == before      # nothing written, nothing replaced
    err = r.stderr.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("sphcore: error:")
    assert field in err


def test_a_default_picture_path_that_cannot_be_written_is_named_as_the_picture(tmp_path):
    """<out>.png is a directory: the run succeeds and the message names the picture and --no-plot (it named
    `out`, a parameter the command line's user never set)."""
    (tmp_path / "x.png").mkdir()
    r = sphcore_cmd("run", *TINY, "--t-end", "0.01", "-o", "x.h5", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "no picture: picture x.png: is a directory; --no-plot skips it" in r.stderr, r.stderr


def test_results_named_like_the_picture_keep_the_results(tmp_path):
    """`-o pic.png`: the run's picture, <out>.png, is the results file itself; it is skipped with a message
    (it was drawn over the results, which could not be read again)."""
    r = sphcore_cmd("run", *TINY, "--t-end", "0.01", "-o", "pic.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "no picture: picture pic.png: is the results file the picture is drawn from" in r.stderr, r.stderr
    res = sphcore.load(tmp_path / "pic.png")
    assert res.status == "done" and len(res) >= 2 and res.verify() == []
    from sphcore.plot import plot_frame, plot_series

    for draw in (plot_frame, lambda f: plot_series(f, out=f)):
        with pytest.raises(ValueError, match="is the results file the picture is drawn from"):
            draw(str(tmp_path / "pic.png"))
    assert sphcore.load(tmp_path / "pic.png").verify() == []


def test_probe_writes_the_gauge_series_as_csv(inputs_dir, tmp_path):
    """`sphcore probe` gives, frame by frame, what Result.probe gives (every value to the last bit)."""
    r = sphcore_cmd("probe", str(inputs_dir / "ok.h5"), "--at", "0.1,0.05", "--at", "0.2,0.1", "--field", "p",
                    "--field", "v", "--height", "0.1", "-o", "g.csv", "--plot", "g.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "g.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import csv

    with open(tmp_path / "g.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "p@(0.1;0.05)", "p@(0.2;0.1)", "v_x@(0.1;0.05)", "v_y@(0.1;0.05)", "v_x@(0.2;0.1)",
                       "v_y@(0.2;0.1)", "support@(0.1;0.05)", "support@(0.2;0.1)", "height@(0.1)", "diagnostic", "stop"]
    got = np.array(rows[1:], dtype=float)
    res = sphcore.load(inputs_dir / "ok.h5")
    s = res.probe([[0.1, 0.05], [0.2, 0.1]], ("p", "v"), heights=[0.1])
    assert got.shape == (len(res), 12)
    want = np.column_stack([s["t"], s["p"], s["v"].reshape(len(res), -1), s["support"], s["height"],
                            [fr.diagnostic for fr in res], [fr.stop for fr in res]])
    assert np.array_equal(got, want, equal_nan=True)


def test_set_diagnostics_records_the_energy_budget(tmp_path):
    r = sphcore_cmd("run", *TINY, "--set", 'diagnostics=["front", "energy"]', "--t-end", "0.02", "-o", "e.h5",
                    "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    res = sphcore.load(tmp_path / "e.h5")
    d = res.diagnostics
    assert res.scene.diagnostics == ["front", "energy"]
    assert len(d["e_total"]) == len(d["ke"]) == len(d["front"]) > 0
    assert np.allclose(d["e_total"], d["ke"] + d["e_internal"] + d["e_potential"], rtol=1e-12)


def test_divergence_exits_3_with_the_reason(tmp_path):
    # (a fixed step 10x the acoustic limit: rho_band = 0.001 was the trigger, and its start is now refused)
    r = sphcore_cmd("run", *TINY, "--set", "run.dt=0.004", "--t-end", "0.3", "-o", "div.h5", cwd=tmp_path)
    assert r.returncode == 3
    assert "diverged" in r.stderr and "density left the band" in r.stderr
    assert "Traceback" not in r.stderr
    res = sphcore.load(tmp_path / "div.h5")
    assert res.status == "diverged" and res.frame(-1).diagnostic


def test_ctrl_c_stops_cleanly_and_finalises(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "sphcore.cli", "run", *TINY, "--t-end", "100", "--every", "0.01",
                             "-o", "int.h5", "--no-plot", "--threads", "1"], cwd=tmp_path, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while True:   # wait for the first progress line (the file is open and frames flow)
        line = proc.stderr.readline()
        assert line and time.monotonic() - t0 < 60
        if line.startswith("step"):
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume int.h5" in err
    assert "stopping after this step (again to abort)" in err          # the CLI's handler, not the library's
    assert "Traceback" not in err
    res = sphcore.load(tmp_path / "int.h5")
    assert res.status == "cancelled"
    assert res.checkpoints and res.checkpoints[-1][1] == res.steps[-1]      # a checkpoint at the stop
    assert (tmp_path / "int.xmf").exists()
    assert res.verify() == []
    info = sphcore_cmd("info", "int.h5", cwd=tmp_path).stdout
    assert "status: cancelled\n" in info, info          # (was "cancelled -- cancelled")
    # the stop happened at a step boundary: resuming continues the uninterrupted run bit for bit
    stopped = int(res.steps[-1])
    r = sphcore_cmd("run", "--resume", "int.h5", "--max-steps", "5", "--threads", "1", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    ref = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    ref.run(t_end=1e9, max_steps=stopped + 5, output=str(tmp_path / "ref.h5"), every=1.0)
    a, b = sphcore.load(tmp_path / "int.h5"), sphcore.load(tmp_path / "ref.h5")
    assert a.steps[-1] == b.steps[-1] == stopped + 5
    assert a.hashes[-1] == b.hashes[-1]


def test_resume_keeps_the_runs_t_end_every_and_checkpoints(tmp_path):
    # a run cut short (max_steps) and resumed with no options ends where the run was going, with the
    # frames and checkpoints of the uninterrupted run (they used to fall back to the scene's t_end = 1
    # and every = t_end / 20)
    opts = ["--t-end", "0.03", "--every", "0.003", "--checkpoint-every", "7", "--no-plot", "--threads", "1"]
    r = sphcore_cmd("run", *TINY, *opts, "--max-steps", "10", "-o", "cut.h5", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    # (the summary said "done", the progress bar at 100 %)
    assert r.stdout.startswith("stopped at max_steps = 10: dam_break"), r.stdout
    assert "  short of t_end = 0.03 s; continue with: sphcore run --resume cut.h5" in r.stdout, r.stdout
    r = sphcore_cmd("run", "--resume", "cut.h5", "--no-plot", "--threads", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = sphcore_cmd("run", *TINY, *opts, "-o", "ref.h5", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("done: dam_break") and "short of t_end" not in r.stdout, r.stdout
    cut, ref = sphcore.load(tmp_path / "cut.h5"), sphcore.load(tmp_path / "ref.h5")
    assert cut.times[-1] == ref.times[-1] and 0.03 <= ref.times[-1] < 0.031
    assert [h for h in cut.hashes] == [h for h in ref.hashes]      # the same frames (no extra stop frame)
    assert [c[1] for c in cut.checkpoints] == [c[1] for c in ref.checkpoints]
    assert cut.scene.run.t_end == 0.03 and cut.scene.run.every == 0.003


def test_resume_continues_appending_to_the_same_file(tmp_path):
    r = sphcore_cmd("run", *TINY, "--t-end", "0.02", "-o", "a.h5", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    first = sphcore.load(tmp_path / "a.h5")
    r = sphcore_cmd("run", "--resume", "a.h5", "--t-end", "0.04", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = sphcore_cmd("run", *TINY, "--t-end", "0.04", "-o", "ref.h5", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    res, ref = sphcore.load(tmp_path / "a.h5"), sphcore.load(tmp_path / "ref.h5")
    n = len(first)
    assert len(res) > n and res.hashes[:n] == first.hashes            # old frames untouched
    assert np.all(np.diff(res.steps) > 0) and res.times[-1] >= 0.04
    assert res.status == "done" and res.resumes[0]["step"] == first.steps[-1]
    assert res.hashes[-1] == ref.hashes[-1]                             # same end state, bit for bit
    assert res.steps[-1] == ref.steps[-1]
    # physics cannot change on resume
    r = sphcore_cmd("run", "dam_break", "--resume", "a.h5", cwd=tmp_path)
    assert r.returncode == 2 and "--resume" in r.stderr


def test_scenes_lists_builders_with_defaults():
    r = sphcore_cmd("scenes")
    assert r.returncode == 0
    for name, entry in sphcore.scenes.BUILDERS.items():
        assert f"\n{name}\n" in f"\n{r.stdout}"
        for k, v in entry.params.items():
            assert f"--set {k}={json.dumps(v)}" in r.stdout
    r = sphcore_cmd("scenes", "--json")
    data = json.loads(r.stdout)
    assert set(data) == set(sphcore.scenes.BUILDERS)
    assert data["dam_break"]["params"]["dx"] == sphcore.scenes.BUILDERS["dam_break"].params["dx"]


def test_info(tmp_path):
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.run(t_end=0.01, output=str(tmp_path / "o.h5"), every=0.005, checkpoint_every=10)
    r = sphcore_cmd("info", "o.h5", cwd=tmp_path)
    assert r.returncode == 0
    res = sphcore.load(tmp_path / "o.h5")
    assert f"frames: {len(res)}" in r.stdout and "status: done" in r.stdout
    for k, v in res.timings.items():
        assert f"{k} {v:.3f} s" in r.stdout
    r = sphcore_cmd("info", "o.h5", "--json", cwd=tmp_path)
    s = json.loads(r.stdout)
    assert s["frames"] == len(res) and s["n_particles"] == sim.n and s["timings"] == res.timings
    r = sphcore_cmd("info")
    assert r.returncode == 0
    assert json.loads(r.stdout)["openmp"] == sphcore.build_info()["openmp"]
    assert json.loads(r.stdout)["simd_env_error"] is None


def test_info_with_a_bad_simd_variable_prints_the_build_and_exits_2():
    """`sphcore info` under SPHCORE_SIMD_ROWS=<unknown>: the build info still on stdout, the variable and
    its allowed values on stderr, exit 2, as a run would refuse it."""
    r = subprocess.run([sys.executable, "-m", "sphcore.cli", "info"], capture_output=True, text=True,
                       env={**ENV, "SPHCORE_SIMD_ROWS": "sse9"}, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "SPHCORE_SIMD_ROWS must be one of" in json.loads(r.stdout)["simd_env_error"]
    assert "SPHCORE_SIMD_ROWS must be one of" in r.stderr and "'sse9'" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_lazy_read_that_fails_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    """A frame or the excluded rows read after load() from a file that changed (or that a run is writing)
    raise ResultsFileError: the CLI prints it in one line, exit 2 (an input it cannot read), no traceback."""
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.run(t_end=0.005, output=str(tmp_path / "o.h5"), every=0.005)

    def gone(path):
        raise sphcore.io._unreadable(path, KeyError("frames"))

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sphcore.io, "_reading", gone)     # every read after load()
    for cmd in (["plot", "o.h5", "-o", "x.png"], ["info", "o.h5"], ["probe", "o.h5", "--at", "0.1,0.05"]):
        assert cli.main(cmd) == cli.EXIT_USAGE, cmd
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "o.h5: cannot be read" in err and "Traceback" not in err, err


@pytest.mark.parametrize("dim", [2, 3])
def test_plot_writes_png_of_the_requested_size(tmp_path, dim, capsys, monkeypatch):
    scene = (sphcore.scenes.dam_break(dim=2, dx=0.05) if dim == 2 else
             sphcore.scenes.dam_break(dim=3, dx=0.05, a=0.1))
    sphcore.Simulation(scene, threads=1).run(t_end=0.01, output=str(tmp_path / "o.h5"))
    monkeypatch.chdir(tmp_path)
    images = {}
    for field in ("p", "rho", "v"):
        out = tmp_path / f"{field}.png"
        assert cli.main(["plot", "o.h5", "--frame", "-1", "--field", field, "-o", out.name, "--size", "640x480"]) == 0
        assert capsys.readouterr().out.strip() == out.name
        assert png_size(out) == (640, 480)
        images[field] = out.read_bytes()
    assert images["p"] != images["rho"]                    # the colouring follows the field
    assert cli.main(["plot", "o.h5", "--frame", "0", "-o", "f0.png"]) == 0
    assert png_size(tmp_path / "f0.png") == (1200, 800)
    # the console script itself, once
    r = sphcore_cmd("plot", "o.h5", "--series", "-o", "series.png", "--size", "800x1000", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert png_size(tmp_path / "series.png") == (800, 1000)
    assert (tmp_path / "series.png").stat().st_size > 10_000


def test_plot_pixels_show_fluid_and_grey_walls(tmp_path):
    from matplotlib.image import imread

    from sphcore.plot import plot_frame

    sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1).run(t_end=0.005,
                                                                               output=str(tmp_path / "o.h5"))
    png = plot_frame(tmp_path / "o.h5", out=tmp_path / "f.png", size=(600, 400))
    img = imread(png)[..., :3]
    assert img.shape == (400, 600, 3)
    grey = np.all(np.abs(img - 0.6) < 0.02, axis=-1)
    coloured = (img.max(-1) - img.min(-1)) > 0.2
    assert grey.sum() > 1000 and coloured.sum() > 1000


def test_serve_calls_the_service(monkeypatch, tmp_path):
    calls = []
    fake = types.ModuleType("service.main")
    fake.serve = lambda **kw: calls.append(kw)
    fake.ServiceConfigError = type("ServiceConfigError", (ValueError,), {})
    pkg = types.ModuleType("service")
    pkg.main = fake
    monkeypatch.setitem(sys.modules, "service", pkg)
    monkeypatch.setitem(sys.modules, "service.main", fake)
    assert cli.main(["serve", "--port", "8123", "--data-dir", str(tmp_path)]) == 0
    assert calls == [{"host": "127.0.0.1", "port": 8123, "data_dir": str(tmp_path)}]


def test_bench_forwards_the_remaining_arguments(monkeypatch, tmp_path):
    script = tmp_path / "bench.py"
    script.write_text("import sys, json\nopen(sys.argv[-1], 'w').write(json.dumps(sys.argv[1:-1]))\n"
                      "sys.exit(7 if '--fail' in sys.argv else 0)\n")
    monkeypatch.setenv("SPHCORE_BENCH_SCRIPT", str(script))
    out = tmp_path / "args.json"
    assert cli.main(["bench", "--json", "x.json", "--threads", "1", str(out)]) == 0
    assert json.loads(out.read_text()) == ["--json", "x.json", "--threads", "1"]
    assert cli.main(["bench", "--fail", str(out)]) == 7
    monkeypatch.setenv("SPHCORE_BENCH_SCRIPT", str(tmp_path / "none.py"))
    assert cli.main(["bench"]) == 2


def test_bench_messages_name_the_command_it_was_called_by():
    r = sphcore_cmd("bench", "--steps", "0")
    assert r.returncode == 2 and "--steps 0: must be >= 1 (see sphcore bench --help)" in r.stderr
    assert r.stdout == ""
    r = subprocess.run([sys.executable, "bench/bench.py", "--steps", "0"], capture_output=True, text=True,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), env=ENV)
    assert r.returncode == 2 and "(see bench.py --help)" in r.stderr


def test_set_values_are_json_literals():
    assert cli.parse_sets(["dim=2", "dx=0.01", "name=abc", "gravity=[0, -9.81]", "skin=null"]) == \
        {"dim": 2, "dx": 0.01, "name": "abc", "gravity": [0, -9.81], "skin": None}
    scene = cli.load_scene("dam_break", cli.parse_sets(["dim=2", "dx=0.05", "run.cfl=0.1", "t_end=0.3"]))
    assert scene == sphcore.scenes.dam_break(dim=2, dx=0.05, cfl=0.1, t_end=0.3)


def test_a_run_field_by_its_dotted_path_goes_through_the_builder():
    # couette makes its fixed step for the integrator it is given; --set run.integrator=pec applied after the
    # builder kept the symplectic step (1.74x pec's viscous limit: the run diverged within 33 steps)
    scene = cli.load_scene("couette", cli.parse_sets(["run.integrator=pec", "run.cfl=0.1"]))
    want = sphcore.scenes.couette(integrator="pec", cfl=0.1)
    assert scene == want and scene.run.dt == pytest.approx(0.5 * sphcore.scenes.couette().run.dt)
    with warnings.catch_warnings():
        warnings.simplefilter("error", sphcore.TimeStepWarning)
        sphcore.Simulation(scene, threads=1)
    # a given step is kept, through the builder as before
    assert cli.load_scene("dam_break", cli.parse_sets(["dim=2", "run.dt=1e-5"])).run.dt == 1e-5
    assert cli.load_scene("couette", cli.parse_sets(["run.dt=1e-5"])).run.dt == 1e-5


def test_progress_bar_on_a_tty_and_log_lines_otherwise():
    import io as _io

    info = {"step": 10, "time": 0.25, "t_end": 1.0, "fraction": 0.25, "dt": 1e-3, "elapsed": 1.0, "eta": 3.0,
            "timings": {}, "steps_per_s": 10.0}
    buf = _io.StringIO()
    bar = cli._Progress(1.0, tty=True, stream=buf)
    bar(info)
    bar(dict(info, step=20, time=0.5, steps_per_s=20.0))
    bar.close()
    text = buf.getvalue()
    assert "t=0.5/1 s" in text and "step 20, 20.0 steps/s" in text and "\r" in text
    buf = _io.StringIO()
    log = cli._Progress(1.0, tty=False, stream=buf)
    log(info)
    log(info)                                   # the same step is not logged twice
    assert buf.getvalue() == "step 10  t = 0.25 / 1 s  (25.0%)  10.0 steps/s  ETA 3.0 s\n"


def test_bench_float32_speedup_pairs_each_float32_record_with_its_float64_twin():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "bench", "bench.py")
    spec = importlib.util.spec_from_file_location("sphcore_bench_script", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def rec(prec, strategy, n, threads, t):
        return {"scene": "periodic_box", "dim": 3, "n_particles": n, "strategy": strategy, "threads": threads,
                "precision": prec, "interaction_s": t}

    recs = [rec("float64", "reftable", 1000, 2, 3.0), rec("float32", "reftable", 1000, 2, 2.0),
            rec("float32", "stencil", 1000, 2, 1.0),                      # no float64 twin
            rec("float64", "reftable", 1000, 1, 9.0), rec("float32", "reftable", 1000, 1, 4.5)]
    bench.add_precision_speedup(recs)
    assert recs[1]["float32_speedup_interaction"] == pytest.approx(1.5)
    assert recs[4]["float32_speedup_interaction"] == pytest.approx(2.0)   # matched on the thread count
    assert "float32_speedup_interaction" not in recs[2]
    assert "float32_speedup_interaction" not in recs[0]


def test_bench_runs_precisions_and_thread_counts_of_a_configuration_side_by_side():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "bench", "bench.py")
    spec = importlib.util.spec_from_file_location("sphcore_bench_script2", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    sc = bench.make_scene("periodic_box", 3, 1000, integrator="pec")
    # --repeat's two batches only, so every record's pairs (counted at its best batch) are of step 2 or 3; a
    # small box otherwise runs up to MAX_BATCHES, and the box relaxes (2 % fewer pairs over 150 steps)
    bench.MIN_TIMED_S = 0.0
    recs = bench.run_config(sc, "reftable", ["float64", "float32"], [1, 2], steps=1, warmup=1, repeat=2)
    assert [(r["precision"], r["threads"]) for r in recs] == [("float64", 1), ("float64", 2),
                                                              ("float32", 1), ("float32", 2)]
    for r in recs:
        assert r["n_particles"] == 1000 and r["steps"] == 1 and r["interaction_s"] > 0
        # the same lattice in both precisions (float32 may round a pair at the cutoff either way)
        assert abs(r["n_pairs"] - recs[0]["n_pairs"]) <= 1e-3 * recs[0]["n_pairs"]
    # each configuration's RSS is measured with it alone (tests/test_bench_qa.py: independent of the others;
    # it was the group's RSS shared out in proportion to the tracemalloc peaks)
    assert all(r["rss_peak_bytes_per_particle"] > 0 for r in recs)
    single = bench.run_config(sc, "reftable", "float32", 1, steps=1)
    assert isinstance(single, dict) and single["precision"] == "float32"


def _bench_module(name):
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "bench", "bench.py")
    spec = importlib.util.spec_from_file_location(name, path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


@pytest.mark.parametrize("args, words", [
    (["--n", "0"], ["--n 0", "1..20000000"]),
    (["--n", "2e7,3e7"], ["--n 3e7", "1..20000000"]),
    (["--n", "abc"], ["--n 'abc'", "not a number"]),
    (["--n", "1.5"], ["--n 1.5", "whole number"]),
    (["--scene", "dam_break", "--n", "1"], ["--n 1", "--n >= 128"]),   # too small a scene, named with the option
    (["--threads", "0"], ["--threads 0", "threads available"]),
    (["--threads", "1,999"], ["--threads 999", "threads available"]),
    (["--strategies", "reftable,foo"], ["--strategies 'foo'", "stencil"]),
    (["--precision", "float16"], ["--precision 'float16'", "float32"]),
    (["--dim", "4"], ["--dim 4", "2..3"]),
    (["--scene", "box"], ["--scene 'box'", "dam_break"]),
    (["--steps", "0"], ["--steps 0", ">= 1"]),
    (["--sweep-rounds", "0"], ["--sweep-rounds 0", ">= 1"]),
    (["--integrator", "rk4"], ["--integrator 'rk4'", "symplectic"]),
    (["--json", "/nonexistent-dir/x.json"], ["--json /nonexistent-dir/x.json", "does not exist"]),
    (["--yardstick", "/nonexistent/ys"], ["--yardstick /nonexistent/ys", "not an executable"]),
])
def test_bench_bad_option_is_one_line_naming_it_before_anything_runs(args, words, capsys, monkeypatch):
    bench = _bench_module("sphcore_bench_script3")
    ran = []
    monkeypatch.setattr(bench, "run_config", lambda *a, **k: ran.append(a))
    with pytest.raises(SystemExit) as exc:
        bench.main(args)
    assert exc.value.code == 2 and ran == []
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("bench: error:"), err
    for w in words:
        assert w in err, (w, err)


def test_bench_keeps_the_other_configurations_when_one_fails_and_on_ctrl_c(capsys, monkeypatch, tmp_path):
    bench = _bench_module("sphcore_bench_script4")
    real = bench.run_config
    base = ["--quick", "--threads", "1", "--precision", "float64", "--steps", "1", "--repeat", "1"]

    def failing(scene, strategy, *a, **k):
        if strategy == "atomic":
            raise MemoryError("pair list: 3000000000 pairs exceed the int32 index limit")
        return real(scene, strategy, *a, **k)

    monkeypatch.setattr(bench, "run_config", failing)
    out = tmp_path / "failed.json"
    code = bench.main(base + ["--strategies", "reftable,atomic,stencil", "--sweep-rounds", "2", "--json", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert "periodic_box 3D N=2000 atomic: MemoryError: pair list" in err and err.count("bench: error:") == 1
    d = json.loads(out.read_text())
    assert sorted(r["strategy"] for r in d["records"]) == ["reftable", "stencil"]
    assert all(r["rounds"] == 2 for r in d["records"])
    assert d["failed"] == [{"scene": "periodic_box", "dim": 3, "n": 2000, "strategy": "atomic",
                            "error": "MemoryError: pair list: 3000000000 pairs exceed the int32 index limit"}]

    calls = []

    def interrupted(scene, strategy, *a, **k):
        calls.append(strategy)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(scene, strategy, *a, **k)

    monkeypatch.setattr(bench, "run_config", interrupted)
    out = tmp_path / "interrupted.json"
    code = bench.main(base + ["--strategies", "reftable,stencil", "--json", str(out)])
    assert code == 130 and "interrupted" in capsys.readouterr().err
    d = json.loads(out.read_text())
    assert d["interrupted"] is True
    assert [(r["strategy"], r["rounds"]) for r in d["records"]] == [("reftable", 1)]


def test_bench_a_failing_yardstick_is_one_line_with_its_exit_code(capsys, tmp_path):
    bench = _bench_module("sphcore_bench_script5")
    ys = tmp_path / "ys"
    ys.write_text("#!/bin/sh\necho 'lattice too small' >&2\nexit 3\n")
    ys.chmod(0o755)
    assert bench.main(["--yardstick", str(ys), "--threads", "1", "--precision", "float64"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"bench: error: --yardstick {ys}: exited with code 3: lattice too small"


def test_probe_repeated_field_is_one_column(inputs_dir, tmp_path):
    r = sphcore_cmd("probe", str(inputs_dir / "ok.h5"), "--at", "0.1,0.05", "--field", "p", "--field", "p",
                    "-o", "g.csv", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "g.csv").read_text().splitlines()[0] == "t,p@(0.1;0.05),support@(0.1;0.05),diagnostic,stop"


def test_ctrl_c_outside_a_runs_own_handler_is_one_line_and_exit_130(monkeypatch, capsys):
    """A Ctrl-C before `run` installs its handler (scene building, the first evaluation) was a traceback."""
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_scenes", interrupted)
    assert cli.main(["scenes"]) == cli.EXIT_INTERRUPTED == 130
    err = capsys.readouterr().err
    assert err.strip() == "sphcore: interrupted (SIGINT)" and "Traceback" not in err


def test_a_builder_made_scene_file_takes_its_builders_parameters(tmp_path):
    """--set dx=... (or builder.params.dx=...) on a builder-made Scene JSON: the builder makes the scene again
    from the new parameters and the file's own edits stay (both were refused: 'differs from what builder
    dam_break makes of its params').  The result equals the builder's scene with the same edits."""
    import json

    from sphcore.cli import load_scene, parse_sets

    base = sphcore.scenes.dam_break(dim=2, dx=0.05)
    d = json.loads(base.model_dump_json())
    d["physics"]["viscosity"] = 1e-3
    d["run"]["cfl"] = 0.15
    f = tmp_path / "db.json"
    f.write_text(json.dumps(d))
    for sets in (["dx=0.03"], ["builder.params.dx=0.03"], ["dx=0.03", "run.t_end=0.3"]):
        got = load_scene(str(f), parse_sets(sets))
        want = sphcore.scenes.dam_break(dim=2, dx=0.03)
        want = want.model_copy(update={"physics": want.physics.model_copy(update={"viscosity": 1e-3}),
                                       "run": want.run.model_copy(update={"cfl": 0.15, **(
                                           {"t_end": 0.3} if "run.t_end=0.3" in sets else {})})})
        assert json.loads(got.model_dump_json()) == json.loads(want.model_dump_json()), sets
    # a parameter that changes the physics the builder derives (c0 from the column height) changes it
    tall = load_scene(str(f), parse_sets(["column_height=0.3"]))
    assert tall.physics.c0 == sphcore.scenes.dam_break(dim=2, dx=0.05, column_height=0.3).physics.c0 != base.physics.c0
    r = sphcore_cmd("run", str(f), "--set", "dx=0.04", "--t-end", "0.005", "-o", "x.h5", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert sphcore.load(tmp_path / "x.h5").scene.dx == 0.04
    r = sphcore_cmd("run", str(f), "--set", "builder.params.bogus=1", cwd=tmp_path)
    assert r.returncode == 2 and "unknown parameter(s) ['bogus']" in r.stderr, r.stderr


def test_plot_slab_and_kinds_options(tmp_path):
    """`sphcore plot --slab LO,HI --kinds fluid` reach plot_frame; a bad slab, a 2D file's slab and either
    option with --series are refused by name (exit 2)."""
    r = sphcore_cmd("run", "periodic_box", "--set", "n_side=6", "--t-end", "0.001", "-o", "b.h5", "--no-plot",
                    cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = sphcore_cmd("plot", "b.h5", "--slab", "0.01,0.03", "--kinds", "fluid", "-o", "s.png", cwd=tmp_path)
    assert r.returncode == 0 and (tmp_path / "s.png").is_file(), r.stderr
    r = sphcore_cmd("run", *TINY, "--t-end", "0.005", "-o", "d.h5", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for args, words in ((["b.h5", "--slab", "1"], "--slab: expected LO,HI"),
                        (["b.h5", "--slab", "0.3,0.1"], "slab must be finite with lo < hi"),
                        (["d.h5", "--slab", "0,1"], "slab: a depth range is for a 3D frame"),
                        (["d.h5", "--series", "--kinds", "fluid"], "--kinds: --series draws"),
                        (["d.h5", "--kinds", "walls"], "--kinds")):
        r = sphcore_cmd("plot", *args, cwd=tmp_path)
        assert r.returncode == 2 and words in r.stderr, (args, r.stderr)


def test_info_shows_a_scenes_motion(tmp_path):
    r = sphcore_cmd("run", "wave_tank", "--set", "n=5", "--set", "length=0.5", "--t-end", "0.01", "-o", "w.h5",
                    "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = sphcore_cmd("info", "w.h5", cwd=tmp_path)
    assert r.returncode == 0 and "motion[0]: translate along [1.0, 0.0], amplitude 0.02 m, period 1 s" in r.stdout, \
        r.stdout
