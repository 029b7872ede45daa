"""Results files: round trip, frame hashes, crash safety (SIGKILL), XDMF in a real reader, compression."""
import hashlib
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

import sphcore
from sphcore import io as sio

EVERY_STEP = 1e-6     # smaller than any dt of these scenes: one frame per step


def dam2(**kw):
    return sphcore.scenes.dam_break(dim=2, dx=0.05, **kw)


def box3(**kw):
    return sphcore.scenes.periodic_box(dim=3, n_side=6, **kw)


def run_capture(scene, path, precision="float64", steps=12, every=EVERY_STEP, **kw):
    """Run with output and capture, at every frame, what the simulation had (independently of the file)."""
    sim = sphcore.Simulation(scene, precision=precision, threads=1, **kw)
    captured = [(sim.time, sim.steps, sim.frame_fields())]

    def progress(info):
        captured.append((sim.time, sim.steps, sim.frame_fields()))

    sim.run(t_end=1e9, max_steps=steps, output=str(path), every=every, progress=progress)
    return sim, captured


def _independent_hash(fields, t, step):
    h = hashlib.sha256()
    h.update(np.float64(t).tobytes())
    h.update(np.int64(step).tobytes())
    for k in ("x", "v", "rho", "p", "kind", "id"):
        a = np.ascontiguousarray(fields[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_round_trip_every_field(tmp_path, precision):
    path = tmp_path / "out.h5"
    sim, captured = run_capture(dam2(), path, precision=precision)
    res = sphcore.load(path)
    # one frame per step, 0..12 (the progress callback runs after each emitted frame; the end-of-run
    # report duplicates the last one)
    assert list(res.steps) == list(range(13))
    assert len(res) == 13
    by_step = {s: (t, f) for t, s, f in captured}
    for k in range(len(res)):
        fr = res.frame(k)
        t, ref = by_step[fr.step]
        assert fr.time == t and res.times[k] == t
        for name in sio.FIELDS:
            got = getattr(fr, name)
            assert got.dtype == ref[name].dtype, name
            assert got.shape == ref[name].shape, name
            assert np.array_equal(got, ref[name]), name
        assert fr.hash == _independent_hash(ref, t, fr.step)
    f0 = res.frame(0)
    assert f0.x.dtype == np.float64 and f0.v.dtype == np.dtype(precision) and f0.rho.dtype == np.dtype(precision)
    assert f0.kind.dtype == np.int8 and f0.id.dtype == np.int64
    assert np.array_equal(f0.id, np.arange(sim.n))
    assert res.verify() == []
    # file-level metadata
    assert res.scene == sim.scene
    assert res.attrs["scene_json"] == sim.scene.model_dump_json()
    assert res.version == sphcore.__version__
    assert (res.strategy, res.precision, res.threads, res.dim, res.n_particles) == \
        (sim.strategy, sim.precision, sim.threads, 2, sim.n)
    assert res.status == "done" and res.reason.startswith("stopped at max_steps = 12 at t = "), res.reason
    prov = res.provenance
    assert prov["build"]["openmp"] == sphcore.build_info()["openmp"]
    assert prov["cpu"] and prov["platform"]
    # timings and diagnostics are the simulation's, exactly
    assert res.timings == {k: sim.timings[k] for k in sio.MODULES}
    assert sim.timings["output"] > 0
    diag = sim.diagnostics.arrays()
    assert set(res.diagnostics) == set(diag)
    assert "front" in res.diagnostics
    for k, a in diag.items():
        assert np.array_equal(res.diagnostics[k], a), k
    assert res.diagnostics["step"].dtype.kind == "i"


def test_tampered_frame_fails_verification(tmp_path):
    path = tmp_path / "out.h5"
    run_capture(dam2(), path, steps=3)
    with h5py.File(path, "a") as f:
        f["frames/000002/rho"][5] += 1e-9
    res = sphcore.load(path)
    assert res.verify() == [2]


def test_hashes_equal_for_identical_runs_and_differ_for_other_scene(tmp_path):
    a, b, c = (tmp_path / n for n in ("a.h5", "b.h5", "c.h5"))
    run_capture(dam2(), a, steps=8)
    run_capture(dam2(), b, steps=8)
    run_capture(dam2(c0_factor=12.0), c, steps=8)
    ha, hb, hc = (sphcore.load(p).hashes for p in (a, b, c))
    assert len(ha) == 9 and len(set(ha)) == 9
    assert ha == hb
    assert all(x != y for x, y in zip(ha, hc))


def test_diverged_run_marks_status_and_diagnostic_frame(tmp_path):
    path = tmp_path / "div.h5"
    sim = sphcore.Simulation(dam2(dt=0.004), threads=1)     # (10x the acoustic limit: diverges at step 7)
    with pytest.raises(sphcore.SimulationDiverged) as ei:
        sim.run(t_end=0.3, output=str(path))
    res = sphcore.load(path)
    assert res.status == "diverged"
    assert "density" in res.reason and res.reason == str(ei.value)
    assert res.frame(-1).diagnostic and not res.frame(0).diagnostic
    assert (tmp_path / "div.xmf").exists()


def test_close_after_unexpected_exception_is_failed_and_idempotent(tmp_path):
    path = tmp_path / "x.h5"
    sim = sphcore.Simulation(dam2(), threads=1)
    w = sio.ResultWriter.for_simulation(sim, str(path))
    w.write_frame(sim)
    try:
        raise OSError("disk on fire")
    except OSError:
        w.close(sim, status="done")
    w.close(sim, status="done")   # second close: no-op
    res = sphcore.load(path)
    assert res.status == "failed" and "disk on fire" in res.reason
    assert len(res) == 1 and res.verify() == []


def test_reader_is_lazy_and_does_not_hold_the_file(tmp_path):
    path = tmp_path / "out.h5"
    run_capture(dam2(), path, steps=3)
    res = sphcore.load(path)
    fr = res.frame(1)
    assert fr._cache == {}           # nothing read yet
    # the file is not held open: another writer can open it
    with h5py.File(path, "a") as f:
        f.attrs["touched"] = 1
    _ = fr.rho
    assert set(fr._cache) == {"rho"}
    with pytest.raises(IndexError):
        res.frame(len(res))
    assert res.frame(-1).step == res.steps[-1]
    with pytest.raises(FileNotFoundError):
        sphcore.load(tmp_path / "missing.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["a"] = 1
    with pytest.raises(sio.ResultsFileError, match="not a sphcore results file"):
        sphcore.load(tmp_path / "other.h5")


def test_lazy_reads_of_a_changed_or_damaged_file_raise_results_file_error(tmp_path):
    """A read after load() (frame fields, diagnostics, excluded rows) of a file that changed under the Result
    -- a frame group gone, the file cut short -- is a ResultsFileError that says so, not h5py's KeyError or
    OSError."""
    path = tmp_path / "out.h5"
    run_capture(dam2(), path, steps=3)
    res = sphcore.load(path)
    fr, fr_all = res.frame(1), res.frame(2)
    with h5py.File(path, "a") as f:
        del f[fr._group]
    with pytest.raises(sio.ResultsFileError, match="cannot be read .*damaged, or a run is writing it"):
        fr.rho
    with pytest.raises(sio.ResultsFileError, match="cannot be read"):
        res.frame(1).fields()
    assert np.isfinite(fr_all.x).all()           # the other frames still read
    size = os.path.getsize(path)
    with open(path, "r+b") as fh:                # cut the file to its first quarter
        fh.truncate(size // 4)
    for read in (lambda: fr_all.fields(), lambda: res.diagnostics, lambda: res.excluded):
        with pytest.raises(sio.ResultsFileError, match="cannot be read"):
            read()
    os.remove(path)
    with pytest.raises(FileNotFoundError):
        res.frame(0).rho


@pytest.mark.parametrize("how", ["keyword", "env"])
def test_compression(tmp_path, monkeypatch, how):
    sim = sphcore.Simulation(box3(), threads=1)
    path = tmp_path / "c.h5"
    if how == "env":
        monkeypatch.setenv(sio.COMPRESSION_ENV, "gzip:6")
        w = sio.ResultWriter.for_simulation(sim, str(path))
    else:
        w = sio.ResultWriter.for_simulation(sim, str(path), compression="gzip:6")
    ref = sim.frame_fields()
    w.write_frame(sim)
    w.close(sim)
    with h5py.File(path, "r") as f:
        assert f["frames/000000/x"].compression == "gzip"
        assert f["frames/000000/x"].compression_opts == 6
        assert f["checkpoints/000000/acc"].compression == "gzip"
    fr = sphcore.load(path).frame(0)
    for k in sio.FIELDS:
        assert np.array_equal(getattr(fr, k), ref[k])
    with pytest.raises(ValueError, match="compression"):
        sio.ResultWriter(str(tmp_path / "bad.h5"), sim, compression="zstd")
    # a resume appends with the file's compression (its frames were stored uncompressed)
    monkeypatch.delenv(sio.COMPRESSION_ENV, raising=False)
    sim = sphcore.Simulation.resume(path, threads=1)
    sim.run(max_steps=1, output=str(path), every=1e-9)
    with h5py.File(path, "r") as f:
        names = sorted(f["frames"])
        assert len(names) == 2 and f["frames"][names[-1]]["x"].compression == "gzip"
        assert f["frames"][names[-1]]["x"].compression_opts == 6


def test_run_takes_the_compression(tmp_path, monkeypatch):
    """Simulation.run(compression=...): the Python API had only the SPHCORE_COMPRESSION variable."""
    monkeypatch.delenv(sio.COMPRESSION_ENV, raising=False)
    sim = sphcore.Simulation(box3(), threads=1)
    for bad, words in (("zstd", "compression: expected 'gzip', 'gzip:N', 'lzf' or 'none', got 'zstd'"),
                       ("gzip:12", "compression: gzip level must be 0..9, got 12")):
        with pytest.raises(ValueError, match=re.escape(words)):
            sim.run(max_steps=1, output=str(tmp_path / "bad.h5"), compression=bad)
    with pytest.raises(ValueError, match="compression: compresses the results file; give output too"):
        sim.run(max_steps=1, compression="lzf")
    assert not (tmp_path / "bad.h5").exists() and sim.steps == 0       # refused before anything ran
    sim.run(max_steps=1, output=str(tmp_path / "g.h5"), every=1e-9, compression="gzip:3")
    with h5py.File(tmp_path / "g.h5", "r") as f:
        assert f.attrs["compression"] == "gzip:3"
        x = f["frames"][sorted(f["frames"])[-1]]["x"]
        assert (x.compression, x.compression_opts) == ("gzip", 3)


def test_a_resume_told_another_compression_records_it_for_the_next(tmp_path, monkeypatch):
    """A resume with --compress lzf wrote lzf frames but left the file's attribute at 'none', so the next
    plain resume went back to uncompressed frames: the attribute now follows the frames written last."""
    path = tmp_path / "r.h5"
    monkeypatch.delenv(sio.COMPRESSION_ENV, raising=False)
    sphcore.Simulation(box3(), threads=1).run(max_steps=2, output=str(path), every=1e-9, checkpoint_every=1)

    def last():
        with h5py.File(path, "r") as f:
            return f.attrs["compression"], f["frames"][sorted(f["frames"])[-1]]["x"].compression

    assert last() == ("none", None)
    monkeypatch.setenv(sio.COMPRESSION_ENV, "lzf")              # what `sphcore run --resume --compress lzf` sets
    sphcore.Simulation.resume(path, threads=1).run(max_steps=1, output=str(path), every=1e-9)
    assert last() == ("lzf", "lzf")
    monkeypatch.delenv(sio.COMPRESSION_ENV)
    sphcore.Simulation.resume(path, threads=1).run(max_steps=1, output=str(path), every=1e-9)
    assert last() == ("lzf", "lzf")                              # kept (was 'none' again)


def test_a_bad_compression_variable_is_one_line_before_the_run(tmp_path, monkeypatch, capsys):
    """SPHCORE_COMPRESSION=bogus was a traceback from the writer after the run was set up (exit 1)."""
    from sphcore import cli

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(sio.COMPRESSION_ENV, "bogus")
    assert cli.main(["run", "periodic_box", "--set", "dim=2", "-o", "x.h5", "-q"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "SPHCORE_COMPRESSION: compression: expected 'gzip'" in err, err
    assert not (tmp_path / "x.h5").exists()
    assert cli.main(["run", "periodic_box", "--set", "dim=2", "-o", "x.h5", "-q", "--max-steps", "1",
                     "--compress", "lzf"]) == 0      # --compress is the one taken


CHILD = textwrap.dedent("""
    import sys, sphcore
    scene = sphcore.scenes.dam_break(dim=2, dx=0.05)
    sim = sphcore.Simulation(scene, threads=1)
    def progress(info):
        print(info["step"], flush=True)
    sim.run(t_end=1e9, max_steps=10**7, output=sys.argv[1], every=1e-6, progress=progress,
            checkpoint_every=int(sys.argv[2]) if len(sys.argv) > 2 else None)
""")


def start_child(tmp_path, out, *extra):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    return subprocess.Popen([sys.executable, str(script), str(out), *map(str, extra)], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def kill_after(proc, n_lines, timeout=60):
    """SIGKILL the child once it has reported n_lines frames; return the last reported step."""
    t0 = time.monotonic()
    last = None
    for _ in range(n_lines):
        line = proc.stdout.readline()
        assert line, "child ended early"
        last = int(line)
        assert time.monotonic() - t0 < timeout
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    return last


def test_sigkill_mid_run_leaves_a_readable_file(tmp_path):
    out = tmp_path / "killed.h5"
    proc = start_child(tmp_path, out)
    last = kill_after(proc, 40)
    # truly reopens: plain h5py read and append, and our reader
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == sio.FORMAT
    with h5py.File(out, "a"):
        pass
    res = sphcore.load(out)
    assert res.status == "running"            # never finalised
    # every completed frame is there: frame 0 plus one per reported step (maybe one more written
    # before the kill but not yet reported)
    assert len(res) >= last + 1
    assert list(res.steps) == list(range(len(res)))
    assert res.verify() == []
    assert len(res.diagnostics["t"]) >= last
    # the sidecar can be made afterwards
    xmf = sio.write_xdmf(out)
    import meshio

    with meshio.xdmf.TimeSeriesReader(str(xmf)) as r:
        assert r.num_steps == len(res)


def test_a_file_name_with_a_colon_gets_no_sidecar_readers_cannot_open(tmp_path):
    """XDMF refers to a dataset as 'file:path' and its readers split at the first ':' (meshio raises, ParaView
    opens a file named by the part before it): a run into 'a:b.h5' keeps its results, warns, and writes no
    broken .xmf; `sphcore info --xdmf` says why in one line."""
    path = tmp_path / "run:1.h5"
    with pytest.warns(RuntimeWarning, match="XDMF sidecar not written: .*rename the file without ':'"):
        run_capture(dam2(), path, steps=2)
    assert sphcore.load(path).status == "done" and len(sphcore.load(path)) == 3
    assert not (tmp_path / "run:1.xmf").exists()
    r = subprocess.run([sys.executable, "-m", "sphcore.cli", "info", path.name, "--xdmf"], cwd=tmp_path,
                       capture_output=True, text=True)
    assert r.returncode == 2 and "rename the file without ':'" in r.stderr and "Traceback" not in r.stderr


def test_check_writable_leaves_fifos_links_and_other_files_alone(tmp_path):
    """The trial open is only of a new file (created with O_EXCL, then removed) or an existing regular one: a
    FIFO is not opened (that blocked, or ended its reader's input), a dangling link is not followed (that
    created its target and removed the link)."""
    fifo = tmp_path / "f.json"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="--o f.h5|not a regular file"):     # HDF5 needs a file it can seek
        sio.check_writable(fifo, "-o")
    assert sio.check_writable(fifo, "--json", special=True) == str(fifo)     # a stream: returns at once
    link = tmp_path / "l.json"
    os.symlink(tmp_path / "target.json", link)
    sio.check_writable(link, "--json")
    assert os.path.islink(link) and not (tmp_path / "target.json").exists()
    new = tmp_path / "new.h5"
    sio.check_writable(new)
    assert not new.exists()
    old = tmp_path / "old.h5"
    old.write_bytes(b"data")
    sio.check_writable(old)
    assert old.read_bytes() == b"data"
    with pytest.raises(ValueError, match="cannot be written"):
        sio.check_writable("/proc/x.h5", "-o")


def _geometry(reader, k):
    grid = reader.collection[k]
    geo = [c for c in grid if c.tag == "Geometry"][0]
    return reader._read_data_item(list(geo)[0])


@pytest.mark.parametrize("scene", [dam2(), box3()], ids=["dam2d", "box3d"])
def test_xdmf_loads_in_meshio(tmp_path, scene):
    import meshio

    path = tmp_path / "out.h5"
    sim, _ = run_capture(scene, path, steps=4)
    res = sphcore.load(path)
    xmf = tmp_path / "out.xmf"
    assert xmf.exists()
    with meshio.xdmf.TimeSeriesReader(str(xmf)) as reader:
        points, cells = reader.read_points_cells()
        assert points.shape == (sim.n, sim.dim)
        assert len(cells) == 1 and cells[0].type == "vertex" and len(cells[0].data) == sim.n
        assert reader.num_steps == len(res) == 5
        for k in range(reader.num_steps):
            t, point_data, _cell_data = reader.read_data(k)
            fr = res.frame(k)
            assert t == fr.time
            assert set(point_data) == {"v", "rho", "p", "kind", "id"}
            for name, a in point_data.items():
                assert np.array_equal(a, getattr(fr, name)), name
            assert np.array_equal(_geometry(reader, k), fr.x)
        assert np.array_equal(points, res.frame(0).x)


def test_ctrl_c_inside_write_frame_is_deferred_until_the_frame_is_complete(tmp_path, monkeypatch, sigint_handler):
    sigint_handler(signal.default_int_handler)
    sim = sphcore.Simulation(dam2(), threads=1)
    path = tmp_path / "int.h5"
    w = sio.ResultWriter.for_simulation(sim, str(path))
    real = sio.frame_hash

    def interrupted_hash(*a):
        os.kill(os.getpid(), signal.SIGINT)      # Ctrl-C in the middle of writing the frame
        return real(*a)

    monkeypatch.setattr(sio, "frame_hash", interrupted_hash)
    with pytest.raises(KeyboardInterrupt):
        w.write_frame(sim)
    monkeypatch.setattr(sio, "frame_hash", real)
    assert w.frames_written == 1
    sim.step(1)
    w.write_frame(sim)
    w.close(sim, status="cancelled")
    res = sphcore.load(path)
    assert list(res.steps) == [0, 1] and res.verify() == [] and res.status == "cancelled"


def test_an_ignored_sigint_stays_ignored_by_write_frame(tmp_path, monkeypatch, sigint_handler):
    sigint_handler(signal.SIG_IGN)
    sim = sphcore.Simulation(dam2(), threads=1)
    w = sio.ResultWriter.for_simulation(sim, str(tmp_path / "ign.h5"))
    real = sio.frame_hash

    def interrupted_hash(*a):
        os.kill(os.getpid(), signal.SIGINT)
        return real(*a)

    monkeypatch.setattr(sio, "frame_hash", interrupted_hash)
    w.write_frame(sim)                           # no KeyboardInterrupt: the process ignores SIGINT
    monkeypatch.setattr(sio, "frame_hash", real)
    assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    w.close(sim, status="completed")
    res = sphcore.load(str(tmp_path / "ign.h5"))
    assert list(res.steps) == [0] and res.verify() == []


def _tiny_sim(**kw):
    return sphcore.Simulation(sphcore.scenes.build("periodic_box", dim=2, n_side=12, t_end=0.01), **kw)


@pytest.mark.parametrize("kwargs, words", [
    ({"t_end": "x"}, ["t_end", "finite number > 0"]),
    ({"t_end": float("inf")}, ["t_end", "finite number > 0"]),
    ({"every": float("nan")}, ["every", "finite number > 0"]),
    ({"every": float("inf")}, ["every", "finite number > 0"]),
    ({"max_steps": -1}, ["max_steps", "whole number >= 0"]),
    ({"max_steps": 1.5}, ["max_steps", "whole number >= 0"]),
    ({"max_steps": "3"}, ["max_steps", "whole number >= 0"]),
    ({"checkpoint_every": -2}, ["checkpoint_every", "whole number >= 0"]),
    ({"progress": 3}, ["progress", "callable"]),
    ({"cancel": "yes"}, ["cancel", "callable"]),
])
def test_bad_run_arguments_are_refused_by_name_before_the_output_is_touched(tmp_path, kwargs, words):
    out = tmp_path / "keep.h5"
    out.write_bytes(b"an earlier run's results")
    sim = _tiny_sim()
    with pytest.raises(ValueError) as exc:
        sim.run(output=str(out), **kwargs)
    for w in words:
        assert w in str(exc.value), (w, str(exc.value))
    assert sim.steps == 0 and sim.time == 0.0
    assert out.read_bytes() == b"an earlier run's results"      # not truncated


def test_checkpoints_without_a_results_file_are_refused():
    # they go into the results file: without one they were silently not written
    with pytest.raises(ValueError, match="checkpoint_every: the checkpoints go into the results file"):
        _tiny_sim().run(checkpoint_every=5)


def test_an_output_that_cannot_be_created_is_refused_by_name_before_any_step(tmp_path):
    sim = _tiny_sim()
    for output, words in [(tmp_path / "missing" / "x.h5", ["output", "does not exist"]),
                          (tmp_path, ["output", "is a directory"]),
                          (3, ["output", "file path"])]:
        with pytest.raises(ValueError) as exc:
            sim.run(output=output)
        for w in words:
            assert w in str(exc.value), (w, str(exc.value))
    assert sim.steps == 0
    assert not (tmp_path / "missing").exists()
    with pytest.raises(sio.ResultsFileError, match="is a directory"):
        sphcore.load(tmp_path)
    with pytest.raises(ValueError, match="checkpoint path .*missing.*does not exist"):
        sim.checkpoint(tmp_path / "missing" / "c.h5")
    # 0 means none: no step / no checkpoint (what a resumed service job passes)
    sim.run(output=tmp_path / "ok.h5", max_steps=0, checkpoint_every=0)
    assert sim.steps == 0 and len(sphcore.load(tmp_path / "ok.h5")) >= 1


@pytest.mark.parametrize("threads", [0, -1, 1.5, "2", True])
def test_bad_thread_counts_and_step_counts_are_refused_by_name(threads):
    with pytest.raises(ValueError, match="threads must be a whole number >= 1"):
        _tiny_sim(threads=threads)
    sim = _tiny_sim(threads=np.int64(1))
    for n in (-1, 1.5, "x"):
        with pytest.raises(ValueError, match="n must be a whole number >= 0"):
            sim.step(n)
    assert sim.step(np.int32(2)).steps == 2


def test_frames_are_indexed_like_a_sequence(tmp_path):
    out = tmp_path / "r.h5"
    _tiny_sim().run(output=out, every=0.002)
    res = sphcore.load(out)
    n = len(res)
    assert n >= 5
    steps = [fr.step for fr in res]
    assert steps == sorted(steps) and len(set(steps)) == n
    assert res[-1].step == steps[-1] and res[np.int64(1)].step == steps[1]
    assert [fr.step for fr in res[1:4]] == steps[1:4]
    assert [fr.step for fr in res[::-2]] == steps[::-2]
    assert res[n:] == []
    with pytest.raises(IndexError, match=f"frame {n} out of range: the file has {n} frames"):
        res[n]
    for bad in ("x", 1.0, None):
        with pytest.raises(TypeError, match="frame index must be an int"):
            res[bad]


def _cli(*args, cwd):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))    # (the tree under test)
    return subprocess.run([sys.executable, "-m", "sphcore.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "OMP_NUM_THREADS": "1",
                                        "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])},
                          timeout=120)


@pytest.fixture
def small_file(tmp_path):
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.run(t_end=0.05, output=str(tmp_path / "s.h5"), every=0.005, checkpoint_every=20)
    return tmp_path / "s.h5"


def test_group_names_sort_as_numbers():
    class G(dict):
        pass
    g = G({k: None for k in ("999999", "1000000", "000002", "000010")})
    assert sio._sorted_groups(g) == ["000002", "000010", "999999", "1000000"]   # (was text order)


def test_a_resume_into_a_file_with_a_frame_gap_refuses_before_deleting_anything(small_file):
    with h5py.File(small_file, "a") as f:
        del f["frames/000002"]
        n_before = len(f["frames"])
    r = _cli("run", "--resume", small_file.name, "--t-end", "0.1", "--no-plot", cwd=small_file.parent)
    assert r.returncode == 2 and "frame numbering has gaps (frames/000002 missing)" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    with h5py.File(small_file, "r") as f:
        assert len(f["frames"]) == n_before          # (was: the newer frames deleted, then the traceback)


def test_damaged_files_and_unwritable_outputs_are_one_line_in_the_cli(small_file):
    d = small_file.parent
    import shutil

    shutil.copy(small_file, d / "nox.h5")
    with h5py.File(d / "nox.h5", "a") as f:
        del f[f"frames/{sorted(f['frames'])[-1]}/x"]
    shutil.copy(small_file, d / "noscene.h5")
    with h5py.File(d / "noscene.h5", "a") as f:
        del f.attrs["scene_json"]
    for args, code, words in ((("plot", "nox.h5", "-o", "p.png"), 2, "nox.h5: cannot be read (KeyError"),
                              (("probe", "nox.h5", "--at", "0.1,0.05"), 2, "nox.h5: cannot be read"),
                              (("probe", "noscene.h5", "--at", "0.1,0.05"), 2, "attribute 'scene_json' missing"),
                              (("plot", "s.h5", "-o", "/proc/p.png"), 2, "-o /proc/p.png: cannot be written"),
                              (("plot", "s.h5", "-o", "p.txt"), 2, "-o p.txt: the picture's format comes from its suffix"),
                              (("plot", "s.h5", "-o", "noext"), 2, "-o noext: the picture's format")):
        r = _cli(*args, cwd=d)
        assert r.returncode == code and words in r.stderr, (args, r.returncode, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (d / "p.txt").exists() and not (d / "noext").exists() and not (d / "noext.png").exists()


def test_an_output_another_process_writes_is_refused_by_name(small_file):
    d = small_file.parent
    with h5py.File(d / "held.h5", "w"):       # held open for writing (a run still going): HDF5's file lock
        r = _cli("run", "dam_break", "--set", "dim=2", "--set", "dx=0.05", "--t-end", "0.01", "-o", "held.h5",
                 "--no-plot", cwd=d)
    assert r.returncode == 2 and "-o: held.h5: open in another process that writes it" in r.stderr, r.stderr


def test_a_run_refused_over_a_file_another_process_writes_leaves_it_intact(small_file):
    """HDF5's mode "w" truncates before it finds the lock taken: the refused run emptied the file that the
    running run then could not finish (0 bytes, 'bad global heap collection signature' ever after)."""
    d = small_file.parent
    with h5py.File(d / "held.h5", "w") as f:
        f["data"] = np.arange(1000.0)
        f.flush()
        size = os.path.getsize(d / "held.h5")
        r = _cli("run", "dam_break", "--set", "dim=2", "--set", "dx=0.05", "--t-end", "0.01", "-o", "held.h5",
                 "--no-plot", cwd=d)
        assert r.returncode == 2 and "open in another process that writes it" in r.stderr, r.stderr
        assert os.path.getsize(d / "held.h5") == size
    with h5py.File(d / "held.h5", "r") as f:
        assert np.array_equal(f["data"][()], np.arange(1000.0))
    # a file nobody holds is not replaced either when it is not a results file (it was: HDF5 or not)
    (d / "junk.h5").write_bytes(b"not hdf5")
    for name, what in (("held.h5", "an HDF5 file without sphcore's format attribute"), ("junk.h5", "not an HDF5 file")):
        r = _cli("run", "dam_break", "--set", "dim=2", "--set", "dx=0.05", "--t-end", "0.01", "-o", name,
                 "--no-plot", cwd=d)
        assert r.returncode == 2 and f"exists and is not a sphcore results file ({what})" in r.stderr, r.stderr
    assert (d / "junk.h5").read_bytes() == b"not hdf5"
    with h5py.File(d / "held.h5", "r") as f:
        assert np.array_equal(f["data"][()], np.arange(1000.0))


def test_a_checkpoint_into_another_runs_file_is_refused(small_file):
    """The file's scene (less the run settings a resume may change) and strategy must be the checkpointing
    run's: another run's checkpoint was taken, and a resume then mixed the two runs' frames, status "done"."""
    before = sio.load(small_file)
    n_frames, steps = len(before), list(before.steps)
    for sim, words in ((sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05, c0_factor=20), threads=1),
                        "the scenes differ in builder, physics"),
                       (sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), strategy="stencil", threads=1),
                        "strategy reftable, this simulation's stencil")):
        sim.step(2)
        with pytest.raises(sio.ResultsFileError, match=f"holds a different run \\({words}\\)"):
            sim.checkpoint(small_file)
    after = sio.load(small_file)
    assert len(after) == n_frames and list(after.steps) == steps
    # the same run, its run settings changed (a resume's t_end), is taken
    sim = sphcore.Simulation.resume(small_file, t_end=0.08)
    sim.step(3)
    sim.checkpoint(small_file)
    assert sphcore.Simulation.resume(small_file).steps == sim.steps


def test_results_named_xmf_or_a_directory_are_refused_and_load_takes_bytes(tmp_path):
    sim = _tiny_sim()
    with pytest.raises(ValueError, match=r"output .*r\.xmf: the suffix \.xmf is the XDMF sidecar's"):
        sim.run(t_end=0.002, output=str(tmp_path / "r.xmf"))
    with pytest.raises(ValueError, match=r"checkpoint path .*c\.XMF: the suffix \.xmf"):
        sim.checkpoint(tmp_path / "c.XMF")
    for p in (f"{tmp_path}/new/", f"{tmp_path}/k.h5/"):   # (was IsADirectoryError from HDF5, a traceback)
        with pytest.raises(ValueError, match="names a directory \\(trailing '/'\\)"):
            sim.run(t_end=0.002, output=p)
        with pytest.raises(ValueError, match="names a directory"):
            sim.checkpoint(p)
    assert sorted(os.listdir(tmp_path)) == []
    sim.run(t_end=0.002, output=str(tmp_path / "r.h5"))
    assert len(sphcore.load(os.fsencode(tmp_path / "r.h5"))) >= 2     # (bytes: was "no such file")


def test_a_plot_of_non_finite_values_warns(small_file, capsys):
    with h5py.File(small_file, "a") as f:
        f[f"frames/{sorted(f['frames'])[-1]}/p"][...] = np.nan
    from sphcore.plot import plot_frame

    with pytest.warns(RuntimeWarning, match="fluid particles have a non-finite p; they are not drawn"):
        plot_frame(str(small_file), out=str(small_file.with_suffix(".png")))


def test_a_file_killed_while_closing_is_finalised_by_a_resume(small_file):
    # the final checkpoint at the last step is written, then the writer dies before status 'done': the
    # resume has no step to make (was: "--t-end: the run is already at t ... >= t_end", for good)
    steps, diag = list(sphcore.load(small_file).steps), len(sphcore.load(small_file).diagnostics["t"])
    with h5py.File(small_file, "a") as f:
        f.attrs["status"] = "running"
    r = _cli("run", "--resume", small_file.name, "--no-plot", cwd=small_file.parent)
    assert r.returncode == 0 and "was not finalised" in r.stderr, r.stderr
    res = sphcore.load(small_file)
    assert res.status == "done" and list(res.steps) == steps and len(res.diagnostics["t"]) == diag
    assert len({c[1] for c in res.checkpoints}) == len(res.checkpoints)      # no second final checkpoint
    r = _cli("run", "--resume", small_file.name, "--no-plot", cwd=small_file.parent)   # a finalised one: refused
    assert r.returncode == 2 and "already at t" in r.stderr


def test_a_broken_state_is_written_only_as_the_diagnostic_frame(tmp_path):
    # a fixed dt far too large: step 2 lands on the output grid and on a checkpoint step with densities of
    # -6.6e4 .. 1.9e5 (was: written as a regular frame and as a checkpoint, which a resume then loaded)
    s = sphcore.scenes.dam_break(dim=2, dx=0.025).with_run(dt=1e-2)
    sim = sphcore.Simulation(s, threads=1)
    with pytest.raises(sphcore.SimulationDiverged, match="at step 2.*the fixed run.dt"):
        sim.run(t_end=0.4, output=str(tmp_path / "dv.h5"), every=0.02, checkpoint_every=2)
    res = sphcore.load(tmp_path / "dv.h5")
    assert res.status == "diverged" and res.checkpoints == []
    regular = [res[k] for k in range(len(res)) if not res[k].diagnostic]
    assert [f.step for f in regular] == [0] and res[-1].diagnostic and res[-1].step == 2
    assert all(500 <= f.rho.min() and f.rho.max() <= 1500 for f in regular)


def test_a_frame_read_after_its_file_was_rewritten_is_refused(tmp_path):
    """A Result opened before another run rewrote its file served the new run's fields under the old
    frame's time (518 particles became 218 at t = 0.15, with no word): the frame's hash is compared."""
    path = str(tmp_path / "rw.h5")
    sphcore.Simulation(dam2(), threads=1).run(t_end=0.02, output=path, every=0.005)
    res = sphcore.load(path)
    kept, later = res[1], res[2]
    n0 = kept.x.shape[0]                                       # read before: cached, still the old run's
    sphcore.Simulation(box3(), threads=1).run(max_steps=3, output=path, every=1e-9)
    assert kept.x.shape[0] == n0
    for read in (lambda: later.x, later.fields, lambda: kept.rho):
        with pytest.raises(sio.ResultsFileError, match=r"frame \d .*changed on disk since the file was opened"):
            read()
    assert sphcore.load(path)[2].x.shape == (6 ** 3, 3)       # opened again: the new run's


def test_damaged_attributes_are_a_results_file_error(tmp_path, capsys):
    """A damaged scene_json was pydantic's multi-line error (also from `sphcore probe`), a damaged provenance
    a JSONDecodeError (`sphcore info` a traceback), a file without 'dim' a TypeError in `excluded`."""
    import shutil

    from sphcore import cli

    good = tmp_path / "good.h5"
    sphcore.Simulation(dam2(), threads=1).run(t_end=0.01, output=str(good), every=0.005)
    cases = (("scene_json", '{"name": "dam_br', lambda r: r.scene, "not a valid scene"),
             ("provenance", '{"cpu": ', lambda r: r.provenance, "attribute 'provenance' is not valid JSON"),
             ("resumes", "[{", lambda r: r.resumes, "attribute 'resumes' is not valid JSON"),
             ("dim", None, lambda r: r.excluded, "attribute 'dim' is None, not 2 or 3"))
    for i, (attr, value, read, words) in enumerate(cases):
        bad = tmp_path / f"bad{i}.h5"
        shutil.copy(good, bad)
        with h5py.File(bad, "r+") as f:
            if value is None:
                del f.attrs[attr]
            else:
                f.attrs[attr] = value
        with pytest.raises(sio.ResultsFileError, match=re.escape(words)):
            read(sphcore.load(bad))
        cmd = ["probe", str(bad), "--at", "0.1,0.05"] if attr == "scene_json" else ["info", str(bad)]
        assert cli.main(cmd) == cli.EXIT_USAGE, cmd
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err and "Traceback" not in err, err


def test_a_cancelled_runs_stop_frame_is_marked_and_the_reader_is_reachable(tmp_path):
    """The off-grid frame a cancel writes carried attrs['stop'] that Frame did not expose; sphcore.io and
    ResultsFileError were not reachable after `import sphcore` alone."""
    path = str(tmp_path / "c.h5")
    sim = sphcore.Simulation(dam2(), threads=1)
    with pytest.raises(sphcore.Cancelled):
        sim.run(t_end=0.05, output=path, every=0.02, cancel=lambda: sim.steps >= 7)
    res = sphcore.load(path)
    assert [fr.stop for fr in res] == [False] * (len(res) - 1) + [True], [repr(fr) for fr in res]
    assert res[-1].step == 7 and "stop" in repr(res[-1]) and not res[-1].diagnostic
    out = subprocess.run([sys.executable, "-c", "import sphcore; print(sphcore.io.load is sphcore.io.load, "
                          "issubclass(sphcore.ResultsFileError, ValueError), callable(sphcore.plot.plot_frame))"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.split() == ["True"] * 3, out.stderr


@pytest.mark.parametrize("make, words", [
    (lambda p: p.write_text("a,b\n1,2\n"), "not an HDF5 file"),
    (lambda p: h5py.File(p, "w").close(), "an HDF5 file without sphcore's format attribute"),
])
def test_a_run_does_not_replace_a_file_that_is_not_its_own(tmp_path, make, words):
    """run(output="notes.csv") made the user's CSV an HDF5 file (a .py or one's own HDF5 likewise), and
    wrote notes.xmf over whatever was there; the file and its neighbour are kept now."""
    s = sphcore.scenes.dam_break(dim=2, dx=0.05)
    target = tmp_path / "mine.h5"
    make(target)
    before = target.read_bytes()
    with pytest.raises(ValueError, match=rf"output .*mine.h5: .*mine.h5 exists and is not a sphcore results file "
                                         rf"\({words}\)"):
        sphcore.Simulation(s, threads=1).run(t_end=0.001, output=str(target))
    assert target.read_bytes() == before and not (tmp_path / "mine.xmf").exists()
    (tmp_path / "user.xmf").write_text("<my data/>")
    with pytest.raises(ValueError, match=r"user.xmf exists and is not a sphcore XDMF sidecar"):
        sphcore.Simulation(s, threads=1).run(t_end=0.001, output=str(tmp_path / "user.h5"))
    assert (tmp_path / "user.xmf").read_text() == "<my data/>" and not (tmp_path / "user.h5").exists()
    own = tmp_path / "own.h5"                       # a results file (and its sidecar) is replaced, as before
    for _ in range(2):
        sphcore.Simulation(s, threads=1).run(t_end=0.001, output=str(own))
    (tmp_path / "empty.h5").write_bytes(b"")          # an empty file holds nothing to lose
    sphcore.Simulation(s, threads=1).run(t_end=0.001, output=str(tmp_path / "empty.h5"))
    assert sphcore.load(own).status == "done" and sphcore.load(tmp_path / "empty.h5").status == "done"


def test_a_file_held_open_in_this_process_is_refused_by_name(tmp_path):
    """Two Simulations in two threads writing one file got h5py's raw 'unable to truncate a file which is
    already open'; an h5py handle holding it is the same case."""
    path = tmp_path / "held.h5"
    s = sphcore.scenes.dam_break(dim=2, dx=0.05)
    sphcore.Simulation(s, threads=1).run(t_end=0.001, output=str(path))
    with h5py.File(path, "r"):
        with pytest.raises(sphcore.ResultsFileError, match=r"held.h5: open in this process"):
            sphcore.Simulation(s, threads=1).run(t_end=0.001, output=str(path))


def test_an_unknown_frame_attribute_says_what_a_frame_has(tmp_path):
    path = tmp_path / "st.h5"
    s = sphcore.scenes.dam_break(dim=2, dx=0.05)
    sphcore.Simulation(s, threads=1).run(t_end=0.02, every=0.0025, output=str(path))
    res = sphcore.load(path)
    sphcore.Simulation(s, threads=1).run(t_end=0.005, every=0.0025, output=str(path))    # a shorter run
    with pytest.raises(sphcore.ResultsFileError, match=r"cannot be read"):
        res[7].x                # (gone: as a damaged file's)
    with pytest.raises(AttributeError, match=r"Frame has no attribute 't': a frame has the fields x, v, rho, p, "
                                             r"kind, id .* time \[s\]"):
        res[0].t
    assert not hasattr(res[0], "mass")
