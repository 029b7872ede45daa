"""Checkpoint/restart reproduces the continuous run bit for bit (issue 8)."""
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import h5py
import numpy as np
import pydantic
import pytest

import sphcore
from sphcore import io as sio

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

EVERY_STEP = 1e-6   # one frame per step (smaller than any dt here)
K = 6

SCENES = {
    "dam2d": lambda: sphcore.scenes.dam_break(dim=2, dx=0.05),                    # walls, gravity
    "dam3d": lambda: sphcore.scenes.dam_break(dim=3, dx=0.05, a=0.1),             # walls, 3D
    "box2d": lambda: sphcore.scenes.periodic_box(dim=2, n_side=12),               # periodic, viscous
    "box3d": lambda: sphcore.scenes.periodic_box(dim=3, n_side=8),                # periodic, 3D
}


def run_frames(scene, path, strategy, precision, threads, steps, **kw):
    sim = sphcore.Simulation(scene, strategy=strategy, precision=precision, threads=threads)
    sim.run(t_end=1e9, max_steps=steps, output=str(path), every=EVERY_STEP, **kw)
    return sim


def split_vs_continuous(tmp_path, scene, strategy, precision, t_before, t_after, k=K):
    a, b = tmp_path / "continuous.h5", tmp_path / "split.h5"
    cont = run_frames(scene, a, strategy, precision, t_before, 2 * k)
    run_frames(scene, b, strategy, precision, t_before, k, checkpoint_every=k)
    sim = sphcore.Simulation.resume(b, threads=t_after)
    assert sim.steps == k and sim.threads == sphcore.effective_threads(t_after)
    sim.run(t_end=1e9, max_steps=k, output=str(b), every=EVERY_STEP)
    ra, rb = sphcore.load(a), sphcore.load(b)
    assert list(ra.steps) == list(range(2 * k + 1))
    assert list(rb.steps) == list(ra.steps)
    assert rb.hashes == ra.hashes
    assert rb.verify() == []
    # the complete internal state agrees too, not only the written fields
    sa, ta = cont.checkpoint_state()
    sb, tb = sim.checkpoint_state()
    for name in sa:
        assert np.array_equal(sa[name], sb[name]), name
    assert (ta["time"], ta["steps"], ta["dt"], ta["evaluations"]) == (tb["time"], tb["steps"], tb["dt"], tb["evaluations"])
    # the diagnostics series of the appended file equals the continuous one
    for col, arr in ra.diagnostics.items():
        assert np.array_equal(rb.diagnostics[col], arr), col
    assert len(rb.resumes) == 1 and rb.resumes[0]["step"] == k
    return ra, rb


def _stats_reduction_bug() -> bool:
    """True while sphcore.update.stats (the per-step max/min reductions behind dt and the health checks)
    depends on the thread count: in the prange loop `vmax2 = max(vmax2, v2)` is a lastprivate
    assignment, not a reduction (Cython only reduces in-place operators), so with 2 threads it returns
    the value of one thread's chunk.  max_displacement2 has the same pattern."""
    from sphcore import update

    if sphcore.effective_threads(2) < 2:
        return False
    n = 1000
    v = np.zeros((n, 3))
    v[:, 0] = np.linspace(0.0, 1.0, n)
    v[10, 0] = 5.0
    z = np.zeros((n, 3))
    args = (z, np.full(n, 1000.0), np.ones(n), np.full((n, 3), 0.5), np.zeros(n, np.int8), np.zeros(3),
            np.ones(3), np.zeros(3, np.int32))
    return update.stats(v, *args, 1)["vmax2"] != update.stats(v, *args, 2)["vmax2"]


STATS_BUG = _stats_reduction_bug()

MATRIX = [(s, st, p, th) for s in SCENES for st in ("reftable", "gather") for p in ("float64", "float32")
          for th in ((1, 2), (2, 1), (1, 1), (2, 2))]
QUICK = {("dam2d", "reftable", "float64"), ("box3d", "gather", "float32"), ("dam3d", "reftable", "float32"),
         ("box2d", "gather", "float64")}


def _marks(m):
    return [] if m[:3] in QUICK else [pytest.mark.slow]


@pytest.mark.parametrize(
    "scene,strategy,precision,threads", [pytest.param(*m, marks=_marks(m)) for m in MATRIX],
    ids=[f"{s}-{st}-{p}-{a}to{b}" for s, st, p, (a, b) in MATRIX])
def test_restart_is_bitwise(tmp_path, scene, strategy, precision, threads):
    """k steps, checkpoint, resume (maybe with another thread count), k steps == 2k steps, bitwise."""
    split_vs_continuous(tmp_path, SCENES[scene](), strategy, precision, *threads)


def test_core_step_is_thread_count_independent():
    """The premise of restarting on another thread count: reftable/gather runs do not depend on it."""
    assert not STATS_BUG
    scene = SCENES["dam2d"]()
    a = sphcore.Simulation(scene, strategy="reftable", threads=1).step(3)
    b = sphcore.Simulation(scene, strategy="reftable", threads=2).step(3)
    assert a.dt == b.dt and np.array_equal(a.x, b.x)


OTHER_INTEGRATORS = [i for i in __import__("sphcore.scene").scene.INTEGRATORS if i != "symplectic"]


@pytest.mark.parametrize("variant", OTHER_INTEGRATORS + ["skin"])
def test_restart_is_bitwise_other_integrators_and_reused_lists(tmp_path, variant):
    # other integrators may carry rates across steps; a skin keeps the neighbour list across steps
    if variant != "skin":
        scene = sphcore.scenes.dam_break(dim=2, dx=0.05, integrator=variant)
    else:
        scene = sphcore.scenes.periodic_box(dim=2, n_side=12, skin=0.3)
    split_vs_continuous(tmp_path, scene, "reftable", "float64", 1, 1, k=7)


@pytest.mark.parametrize("skin", [0.0, 0.3])
def test_restart_is_bitwise_stencil(tmp_path, skin):
    # the stencil strategy orders particles by x inside cells and may keep its cell list across steps
    scene = sphcore.scenes.periodic_box(dim=3, n_side=8, skin=skin)
    split_vs_continuous(tmp_path, scene, "stencil", "float64", 1, 1, k=7)


def test_checkpoint_api_step_and_resume_full_state(tmp_path):
    scene = SCENES["box3d"]()
    ref = sphcore.Simulation(scene, strategy="gather", threads=1).step(2 * K)
    sim = sphcore.Simulation(scene, strategy="gather", threads=1).step(K)
    path = tmp_path / "ck.h5"
    sim.checkpoint(path)                       # creates a file holding only the checkpoint
    assert sphcore.load(path).status == "checkpoint" and len(sphcore.load(path)) == 0
    again = sphcore.Simulation.resume(path, threads=1).step(K)
    a, _ = ref.checkpoint_state()
    b, _ = again.checkpoint_state()
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    assert again.time == ref.time and again.steps == ref.steps


def test_resume_to_a_new_file_and_final_checkpoint(tmp_path):
    scene = SCENES["dam2d"]()
    b, c = tmp_path / "b.h5", tmp_path / "c.h5"
    run_frames(scene, b, "reftable", "float64", 1, K)        # no checkpoint_every: the clean end writes one
    assert [s for _, s, _ in sphcore.load(b).checkpoints] == [K]
    sim = sphcore.Simulation.resume(b, threads=1)
    sim.run(t_end=1e9, max_steps=K, output=str(c), every=EVERY_STEP)
    rb, rc = sphcore.load(b), sphcore.load(c)
    assert list(rc.steps) == list(range(K, 2 * K + 1))
    assert rc.hashes[0] == rb.hashes[-1]                      # the resumed state is the checkpointed one
    assert len(rb) == K + 1                                   # the source file is untouched
    assert [(r["step"], r["from"]) for r in rc.resumes] == [(K, str(b))]   # the new file says where it came from


def test_checkpoint_cadence_keeps_the_previous_one(tmp_path):
    path = tmp_path / "ck.h5"
    run_frames(SCENES["dam2d"](), path, "reftable", "float64", 1, 17, checkpoint_every=4)
    res = sphcore.load(path)
    # checkpoints at 4, 8, 12, 16 and the clean stop at 17; the newest KEEP_CHECKPOINTS are kept
    assert [s for _, s, _ in res.checkpoints] == [16, 17][-sio.KEEP_CHECKPOINTS:]
    scene_json, arrays, attrs = sio.read_checkpoint(path)
    assert attrs["steps"] == 17 and scene_json == res.attrs["scene_json"]


def _two_checkpoints(tmp_path):
    path = tmp_path / "two.h5"
    run_frames(SCENES["dam2d"](), path, "reftable", "float64", 1, 2 * K, checkpoint_every=K)
    assert [s for _, s, _ in sphcore.load(path).checkpoints] == [K, 2 * K]
    return path


def _corrupt_overwrite(g):
    x = g["x"][()]
    x[3, 0] += 1e-12
    g["x"][...] = x


def _corrupt_truncate(g):
    data = g["v"][()]
    del g["v"]
    g["v"] = data[:-1]


def _corrupt_incomplete(g):
    del g.attrs["sha256"]


def _corrupt_attr(g):
    g.attrs["time"] = g.attrs["time"] * (1 + 1e-15)


@pytest.mark.parametrize("corrupt", [_corrupt_overwrite, _corrupt_truncate, _corrupt_incomplete, _corrupt_attr],
                         ids=["overwritten", "truncated", "incomplete", "attr"])
def test_corrupt_last_checkpoint_falls_back_with_warning(tmp_path, corrupt):
    path = _two_checkpoints(tmp_path)
    ref = sphcore.load(path).hashes
    with h5py.File(path, "a") as f:
        corrupt(f["checkpoints/000001"])
    with pytest.warns(RuntimeWarning, match=r"checkpoint 000001: .* using checkpoint 000000"):
        _, _, attrs = sio.read_checkpoint(path)
    assert attrs["steps"] == K
    with pytest.warns(RuntimeWarning):
        sim = sphcore.Simulation.resume(path, threads=1)
    assert sim.steps == K
    sim.run(t_end=1e9, max_steps=K, output=str(path), every=EVERY_STEP)
    res = sphcore.load(path)
    assert list(res.steps) == list(range(2 * K + 1))
    assert res.hashes == ref                                   # recomputed frames are the same bits
    # the corrupt checkpoint was dropped on append; the new ones verify
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, attrs = sio.read_checkpoint(path)
    assert attrs["steps"] == 2 * K


def test_no_valid_checkpoint_is_a_clear_error(tmp_path):
    path = _two_checkpoints(tmp_path)
    with h5py.File(path, "a") as f:
        for n in ("000000", "000001"):
            _corrupt_overwrite(f[f"checkpoints/{n}"])
    with pytest.raises(sio.CheckpointError, match="no valid checkpoint"):
        sio.read_checkpoint(path)
    bare = tmp_path / "bare.h5"
    sim = sphcore.Simulation(SCENES["dam2d"](), threads=1)
    w = sio.ResultWriter(str(bare), sim, final_checkpoint=False)
    w.write_frame(sim)
    w.close(sim)
    with pytest.raises(sio.CheckpointError, match="no checkpoint"):
        sphcore.Simulation.resume(bare)
    with pytest.raises(FileNotFoundError):
        sio.read_checkpoint(tmp_path / "nope.h5")


def test_resume_refuses_physics_and_strategy_changes(tmp_path):
    path = _two_checkpoints(tmp_path)
    with pytest.raises(ValueError, match="only run settings"):
        sphcore.Simulation.resume(path, viscosity=1e-3)
    with pytest.raises(ValueError, match="strategy"):
        sphcore.Simulation.resume(path, strategy="gather")
    sim = sphcore.Simulation.resume(path, t_end=0.5, every=0.01)      # run settings may change
    assert sim.scene.run.t_end == 0.5 and sim.scene.run.every == 0.01
    # bad run settings and an unknown strategy, one line each naming the field (was pydantic's multi-line
    # text, and "differs from the checkpoint's" for a strategy that does not exist)
    for kw, words in ((dict(t_end=-1), "resume: t_end: Input should be greater than 0 (got -1)"),
                      (dict(t_end=float("nan")), "resume: t_end: Input should be a finite number"),
                      (dict(every=0), "resume: every: Input should be greater than 0 (got 0)"),
                      (dict(max_steps=-1), "resume: max_steps: Input should be greater than or equal to 1"),
                      (dict(strategy="bogus"), "resume: strategy must be one of ('reftable', 'atomic'")):
        with pytest.raises(ValueError) as e:
            sphcore.Simulation.resume(path, **kw)
        assert str(e.value).startswith(words) and "\n" not in str(e.value), str(e.value)
        assert not isinstance(e.value, pydantic.ValidationError)


def test_write_checkpoint_file_keeps_frames_and_rejects_foreign_files(tmp_path):
    path = tmp_path / "r.h5"
    sim = run_frames(SCENES["dam2d"](), path, "reftable", "float64", 1, 3)
    before = sphcore.load(path).hashes
    sim.step(2)
    sim.checkpoint(path)
    res = sphcore.load(path)
    assert res.hashes == before and res.checkpoints[-1][1] == 5
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["data"] = np.arange(3)
    with pytest.raises(sio.ResultsFileError):
        sim.checkpoint(foreign)


CHILD = textwrap.dedent("""
    import sys, time, sphcore
    scene = sphcore.scenes.dam_break(dim=2, dx=0.05)
    sim = sphcore.Simulation(scene, threads=1)
    def progress(info):
        print(info["step"], flush=True)
        time.sleep(0.01)
    sim.run(t_end=1e9, max_steps=10**7, output=sys.argv[1], every=1e-6, progress=progress, checkpoint_every=5)
""")


def test_sigkill_between_checkpoints_resumes_from_the_last_complete_one(tmp_path):
    out = tmp_path / "killed.h5"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    t0 = time.monotonic()
    while True:   # kill between checkpoints: after step 23 is reported (checkpoints at 5, 10, 15, 20)
        line = proc.stdout.readline()
        assert line and time.monotonic() - t0 < 120
        if int(line) >= 23:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    killed = sphcore.load(out)
    assert killed.status == "running" and killed.steps[-1] >= 23
    _, _, attrs = sio.read_checkpoint(out)
    last_ck = attrs["steps"]
    assert last_ck % 5 == 0 and 20 <= last_ck <= killed.steps[-1]
    total = 40
    sim = sphcore.Simulation.resume(out, threads=1)
    assert sim.steps == last_ck
    sim.run(t_end=1e9, max_steps=total - last_ck, output=str(out), every=EVERY_STEP)
    ref = tmp_path / "ref.h5"
    run_frames(sphcore.scenes.dam_break(dim=2, dx=0.05), ref, "reftable", "float64", 1, total)
    res, rr = sphcore.load(out), sphcore.load(ref)
    assert list(res.steps) == list(range(total + 1))
    assert res.hashes == rr.hashes
    assert res.status == "done"


def test_resume_keeps_the_output_cadence(tmp_path):
    scene = SCENES["dam2d"]()
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    sphcore.Simulation(scene, threads=1).run(t_end=0.1, output=str(a), every=0.005)
    sphcore.Simulation(scene, threads=1).run(t_end=0.05, output=str(b), every=0.005)
    sphcore.Simulation.resume(b, threads=1, t_end=0.1).run(output=str(b))
    assert list(sphcore.load(b).steps) == list(sphcore.load(a).steps)


KILL_AFTER_CHECKPOINT = textwrap.dedent("""
    import os, sys
    import sphcore
    from sphcore import io as sio

    orig = sio.ResultWriter.write_checkpoint

    def write_then_die(self, sim):     # SIGKILL's effect right after the checkpoint at step 30: no close
        name = orig(self, sim)
        if sim.steps == 30:
            os._exit(9)
        return name

    sio.ResultWriter.write_checkpoint = write_then_die
    s = sphcore.scenes.from_arrays(**eval(open(sys.argv[2]).read()))
    sim = sphcore.Simulation(s, threads=1)
    sim.run(t_end=float(sys.argv[3]), output=sys.argv[1], every=float(sys.argv[4]), checkpoint_every=10)
""")


def test_a_sigkill_after_a_checkpoint_keeps_the_series_and_the_excluded_rows(tmp_path):
    # frames every 40 steps, checkpoints every 10: a kill just after the checkpoint at step 30 left the
    # diagnostics rows of steps 1..29 and the particles excluded since the last frame unwritten; the resume
    # then lost those rows for good, or refused ("the checkpoint counts 2 excluded particles, the file's
    # /excluded holds 0")
    g = (np.arange(10) + 0.5) * 0.01
    X, Y = np.meshgrid(g, g, indexing="ij")
    x = np.r_[np.c_[X.ravel(), Y.ravel()], [[0.03, 0.285], [0.07, 0.29]]]
    v = np.r_[np.zeros((100, 2)), [[0.0, 4.0], [0.0, 3.0]]]
    args = dict(x=x.tolist(), v=v.tolist(), h=0.013, dx=0.01, domain=([0.0, 0.0], [0.1, 0.3]), periodic=(0,),
                c0=20.0, dt=2e-4)
    (tmp_path / "scene.txt").write_text(repr(args))
    (tmp_path / "child.py").write_text(KILL_AFTER_CHECKPOINT)
    t_end, every = 60 * 2e-4 * (1 - 1e-9), 40 * 2e-4
    out = tmp_path / "k.h5"
    r = subprocess.run([sys.executable, str(tmp_path / "child.py"), str(out), str(tmp_path / "scene.txt"),
                        repr(t_end), repr(every)],
                       env={**os.environ, "OMP_NUM_THREADS": "1",     # (the tree under test, not an installed one)
                            "PYTHONPATH": os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")])})
    assert r.returncode == 9
    ref = sphcore.Simulation(sphcore.scenes.from_arrays(**args), threads=1)
    ref.run(t_end=t_end, output=str(tmp_path / "ref.h5"), every=every)
    assert ref.n_excluded == 2 and max(ref.excluded["step"]) < 30      # both gone before the checkpoint
    sim = sphcore.Simulation.resume(out, threads=1)
    assert sim.steps == 30 and sim.n_excluded == 2
    sim.run(output=str(out))
    a, b = sphcore.load(out), sphcore.load(tmp_path / "ref.h5")
    assert a.hashes == b.hashes and a.status == "done"
    for col in ("step", "t", "ke", "rho_max"):
        assert np.array_equal(a.diagnostics[col], b.diagnostics[col]), col
    assert sorted(a.excluded["id"]) == sorted(b.excluded["id"]) == [100, 101]


def test_a_resumed_run_runs_again_into_its_file_as_the_continuous_run(tmp_path):
    # a resumed Simulation appends to its file on every run() (the refusal of a second run into a file a
    # Simulation wrote is for files it would truncate); its diagnostics rows went in twice before
    s = sphcore.scenes.periodic_box(dim=2, n_side=8).model_copy(update={"diagnostics": ["front"]})
    f, g = tmp_path / "r.h5", tmp_path / "ref.h5"
    sphcore.Simulation(s, threads=1).run(t_end=1e-3, output=str(f), every=2e-4, checkpoint_every=5)
    r = sphcore.Simulation.resume(f, t_end=2e-3)
    r.run(output=str(f))
    r.run(t_end=3e-3, output=str(f))
    sphcore.Simulation(s, threads=1).run(t_end=3e-3, output=str(g), every=2e-4)
    a, b = sphcore.load(f), sphcore.load(g)
    assert list(a.steps) == list(b.steps) and a.hashes == b.hashes and a.status == "done"
    assert set(a.diagnostics) == set(b.diagnostics)
    for col in b.diagnostics:
        assert np.array_equal(a.diagnostics[col], b.diagnostics[col]), col


def _series(path):
    with h5py.File(path, "r") as f:
        return {k: f["diagnostics"][k][()] for k in f["diagnostics"]}


def test_a_resumed_run_stopped_and_run_again_keeps_the_continuous_series(tmp_path):
    # a stop frame (max_steps off the grid) is dropped by the next append: its in-memory row went back into
    # the file (frame_step ... 13 ...); rows this Simulation wrote into another file are new to this one
    sc = sphcore.scenes.dam_break(dim=2, dx=0.05, a=0.25, t_end=0.02).with_run(every=0.002, checkpoint_every=5)
    ref = tmp_path / "ref.h5"
    sphcore.Simulation(sc, threads=1).run(output=str(ref))
    a = tmp_path / "a.h5"
    sphcore.Simulation(sc, threads=1).run(output=str(a), max_steps=7)
    r = sphcore.Simulation.resume(a, threads=1)
    r.run(output=str(a), max_steps=6)
    r.run(output=str(a))
    b, g = tmp_path / "b.h5", tmp_path / "g.h5"
    sphcore.Simulation(sc, threads=1).run(output=str(b), max_steps=10)
    q = sphcore.Simulation.resume(b, threads=1)
    q.run(output=str(g), max_steps=5)
    q.run(output=str(b))
    want = _series(ref)
    for path in (a, b):
        got = _series(path)
        assert set(got) == set(want), path
        for col in want:
            if path == b and col.startswith("frame_") or (path == b and col == "wall_penetrations"):
                continue      # b.h5 lacks the frames that went to g.h5: its per-frame rows are its own frames'
            assert np.array_equal(got[col], want[col], equal_nan=True), (path.name, col)
        assert sphcore.load(path).hashes[-1] == sphcore.load(ref).hashes[-1]
    assert list(_series(b)["frame_step"]) == list(sphcore.load(b).steps)     # one row per frame of b.h5
    # into its source, then another file, then its source again (the first part's rows were written twice)
    c, e = tmp_path / "c.h5", tmp_path / "e.h5"
    sphcore.Simulation(sc, threads=1).run(output=str(c), max_steps=10)
    w = sphcore.Simulation.resume(c, threads=1)
    w.run(output=str(c), max_steps=3)
    w.run(output=str(e), max_steps=3)
    w.run(output=str(c))
    got = _series(c)
    for col in want:
        if not (col.startswith("frame_") or col == "wall_penetrations"):
            assert np.array_equal(got[col], want[col], equal_nan=True), ("c.h5", col)
    assert list(got["frame_step"]) == list(sphcore.load(c).steps)
