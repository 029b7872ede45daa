"""The Simulation object as a user drives it by hand: interrupting step(), evaluate() between pec steps,
one Simulation seen from two threads, copies, a step cut off half-way, a resume on another instruction set.
Each compares against an uninterrupted run, bit for bit."""
import copy
import os
import pickle
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings

import numpy as np
import pytest

import sphcore


def dam(**run):
    return sphcore.scenes.dam_break(dim=2, dx=0.05, **run)


def by_id(sim, name):
    st = sim.state
    return getattr(st, name)[np.argsort(st.id)]


def same_state(a, b):
    return all(np.array_equal(by_id(a, k), by_id(b, k)) for k in ("x", "v", "rho")) and a.steps == b.steps


CHILD = textwrap.dedent("""
    import signal, sys, numpy as np, sphcore
    signal.signal(signal.SIGINT, signal.default_int_handler)   # as a terminal's Ctrl-C: a shell's background
                                                               # job would start with SIGINT ignored
    sc = sphcore.scenes.dam_break(dim=2, dx=0.02)
    sim = sphcore.Simulation(sc, threads=1)
    sim.step(2)
    print("ready", flush=True)
    try:
        sim.step(10**7)
    except KeyboardInterrupt as e:
        n = sim.steps
        ref = sphcore.Simulation(sc, threads=1).step(n)
        st, rs = sim.state, ref.state
        same = all(np.array_equal(getattr(st, k)[np.argsort(st.id)], getattr(rs, k)[np.argsort(rs.id)])
                   for k in ("x", "v", "rho"))
        sim.step(3)
        ref.step(3)
        st, rs = sim.state, ref.state
        after = all(np.array_equal(getattr(st, k)[np.argsort(st.id)], getattr(rs, k)[np.argsort(rs.id)])
                    for k in ("x", "v", "rho"))
        print("interrupted", n, same, after, "|", e, flush=True)
""")


@pytest.mark.parametrize("delay", [0.3, 0.7, 1.1])
def test_ctrl_c_in_step_stops_at_a_step_boundary_and_the_run_goes_on_exactly(tmp_path, delay):
    """(Was: a Ctrl-C between the predictor and the corrector left positions moved and the step count not,
    and the run went on from that state: 7 of 10 trials differed from a clean run.)"""
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=tmp_path)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    words = out.split()
    assert words[:1] == ["interrupted"], (out, err)
    assert words[2:4] == ["True", "True"], out            # the state of a whole number of steps, then on
    assert "interrupted (SIGINT) after step" in out


@pytest.mark.parametrize("skin", [0.0, 0.2])
def test_evaluate_between_pec_steps_leaves_the_run_unchanged(skin):
    """pec's predictor reuses the last midpoint's rates: evaluate() keeps them (was: it put the current
    state's in their place, and after 2000 steps the positions were 0.11 dx off)."""
    a = sphcore.Simulation(dam(integrator="pec", skin=skin), threads=1).step(20)
    b = sphcore.Simulation(dam(integrator="pec", skin=skin), threads=1).step(20)
    # the rates evaluate() returns: the current state's, computed independently on a copy, by id
    c = copy.deepcopy(a)
    c._evaluate_rates({k: 0.0 for k in sphcore.simulation.MODULES})
    acc_c, drho_c = c.acc[:, :2].astype(np.float64), c.drho.astype(np.float64)
    dv, drho = a.evaluate()
    where = np.argsort(c.id)
    np.testing.assert_array_equal(dv[np.argsort(a.state.id)], acc_c[where])
    np.testing.assert_array_equal(drho[np.argsort(a.state.id)], drho_c[where])
    a.step(30)
    b.step(30)
    assert same_state(a, b)


def test_one_simulation_from_two_threads_is_refused_not_a_crash(monkeypatch):
    """The kernels share the Simulation's buffers: two threads in them crashed the process (exit 139)."""
    monkeypatch.setattr(sphcore.Simulation, "lock_wait", 0.05)
    sim = sphcore.Simulation(dam(), threads=1)
    stop = threading.Event()
    errors = []

    def runner():
        try:
            sim.run(t_end=1e9, cancel=stop.is_set)
        except sphcore.Cancelled:
            pass
        except Exception as exc:       # pragma: no cover - reported below
            errors.append(exc)

    t = threading.Thread(target=runner)
    t.start()
    try:
        deadline = time.time() + 60
        while sim.steps < 2 and time.time() < deadline:
            time.sleep(0.01)
        for call in (lambda: sim.step(1), sim.evaluate, sim.check):
            with pytest.raises(RuntimeError, match="another thread is stepping or evaluating this Simulation"):
                call()
    finally:
        stop.set()
        t.join(60)
    assert not errors, errors
    n = sim.steps
    sim.step(2)                          # free again once the other thread is done
    assert sim.steps == n + 2


def test_copies_deep_copies_and_pickles():
    sim = sphcore.Simulation(dam(), threads=1).step(5)
    with pytest.raises(TypeError, match=r"copy.copy\(Simulation\) would share its particle arrays"):
        copy.copy(sim)
    for twin in (copy.deepcopy(sim), pickle.loads(pickle.dumps(sim))):
        twin.step(5)
        assert sim.steps == 5 and same_state(twin, sphcore.Simulation(dam(), threads=1).step(10))
    assert repr(sim) == ("<sphcore.Simulation 'dam_break' 2D, %d particles, reftable/float64, 1 thread, "
                         "symplectic, step 5, t = %.6g s>" % (sim.n, sim.time))


def test_a_step_cut_off_half_way_is_refused_until_a_checkpoint_is_restored(tmp_path):
    sim = sphcore.Simulation(dam(), threads=1).step(3)
    saved = sim.checkpoint_state()
    real = sim._interaction
    calls = []

    def fails_at_the_midpoint():
        calls.append(1)
        if len(calls) == 2:              # the step's second evaluation: after the predictor moved x
            raise MemoryError("boom")
        real()

    sim._interaction = fails_at_the_midpoint
    with pytest.raises(MemoryError):
        sim.step(1)
    sim._interaction = real
    for call in (lambda: sim.step(1), sim.evaluate, sim.check, lambda: sim.run(t_end=1.0),
                 lambda: sim.checkpoint(str(tmp_path / "c.h5"))):
        with pytest.raises(RuntimeError, match="step 4 was cut off half-way .* continue from a checkpoint"):
            call()
    assert sim.state.x.shape[0] == sim.n       # the state can still be looked at
    sim.restore_state(*saved)
    sim.step(2)
    assert same_state(sim, sphcore.Simulation(dam(), threads=1).step(5))


def test_a_resume_on_another_instruction_set_is_warned_of(tmp_path, monkeypatch):
    path = str(tmp_path / "r.h5")
    sim = sphcore.Simulation(dam(), threads=1)
    sim.run(t_end=0.01, output=path, checkpoint_every=5)
    isa = sim._simd_used()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sphcore.Simulation.resume(path)                      # same kernels: no word
    other = "generic" if isa != "generic" else "avx2"
    monkeypatch.setattr(sphcore.Simulation, "_simd_used", lambda self: other)
    with pytest.warns(RuntimeWarning, match=f"written with the {isa} kernels and this run uses {other}.*not bit "
                                            f"for bit"):
        sphcore.Simulation.resume(path)


def test_a_resume_whose_reftable_rows_differ_is_warned_of(tmp_path, monkeypatch):
    import h5py

    path = str(tmp_path / "r.h5")
    sim = sphcore.Simulation(dam(), strategy="reftable", threads=1)
    sim.run(t_end=0.01, output=path, checkpoint_every=5)
    rows = sim._row_simd_used()
    with h5py.File(path, "r") as f:
        cps = f["checkpoints"]
        assert all(cps[k].attrs["simd_rows"] == rows for k in cps)
    other = "generic" if rows != "generic" else "avx2"
    monkeypatch.setattr(sphcore.Simulation, "_row_simd_used", lambda self: other)
    with pytest.warns(RuntimeWarning, match=f"reftable rows ran the {rows} kernels and this run's rows run "
                                            f"{other}.*SPHCORE_SIMD_ROWS={rows}"):
        sphcore.Simulation.resume(path)
    # both differ (a resume onto another CPU): one warning that names both variables
    isa = sim._simd_used()
    monkeypatch.setattr(sphcore.Simulation, "_simd_used", lambda self: "generic" if isa != "generic" else "avx2")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sphcore.Simulation.resume(path)
    said = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(said) == 1, said
    assert f"SPHCORE_SIMD={isa} SPHCORE_SIMD_ROWS={rows}" in said[0] and "written with the" in said[0], said[0]


def test_a_stencil_resume_on_another_thread_count_is_warned_of(tmp_path, monkeypatch):
    """stencil is bitwise reproducible at one thread count only (README): a resume on another count went on
    without a word, unlike a resume on another instruction set.  The checkpoint records threads_used."""
    import h5py

    path = str(tmp_path / "s.h5")
    sim = sphcore.Simulation(dam(), strategy="stencil", threads=1)
    sim.run(t_end=0.01, output=path, checkpoint_every=5)
    with h5py.File(path, "r") as f:
        assert all(g.attrs["threads_used"] == 1 for g in f["checkpoints"].values())
    reft = str(tmp_path / "r.h5")                                # reftable sums the same at any count
    sphcore.Simulation(dam(), strategy="reftable", threads=1).run(t_end=0.01, output=reft, checkpoint_every=5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sphcore.Simulation.resume(path, threads=1)             # the same count: no word
        monkeypatch.setattr(sphcore.Simulation, "threads_used", property(lambda self: 2))
        sphcore.Simulation.resume(reft, threads=1)
    with pytest.warns(RuntimeWarning, match=r"stencil sums ran on 1 thread\(s\) and this run's on 2: it continues, "
                                            r"but not bit for bit .*thread count \(threads=1 restores the match\)"):
        sphcore.Simulation.resume(path, threads=1)


def test_instruction_set_settings_are_refused_by_name_when_set():
    """sim.row_isa = 'foo' (README: names the rows' own set) was taken, and failed at the next step."""
    sim = sphcore.Simulation(dam(), threads=1)
    for name in ("stencil_isa", "row_isa"):
        for bad in ("foo", "AVX2", 2, True):
            with pytest.raises(ValueError, match=rf"{name} must be None or one of \('generic', 'avx2', 'avx512'\), "
                                                 rf"got {re.escape(repr(bad))}"):
                setattr(sim, name, bad)
        assert getattr(sim, name) is None                   # unchanged
        setattr(sim, name, "generic")
        assert getattr(sim, name) == "generic"
    assert sim.info()["simd"] == "generic" and sim.info()["simd_rows"] == "generic"
    sim.step(1)


def test_a_simulation_owns_a_validated_copy_of_its_scene():
    """with_run's copy shared physics with the original (a c0 study's edit doubled both), a Simulation read
    its scene's physics live for the EOS but not for the kernel constants (after an edit it matched neither
    physics), and a Scene made by model_copy(update=...) ran unchecked (eta_over_h = 0 wrote a file no
    reader would open; h/dx = 0.5 was a ZeroDivisionError)."""
    sc = dam()
    c0 = sc.physics.c0
    v = sc.with_run(t_end=2.0)
    v.physics.c0 *= 2
    assert sc.physics.c0 == c0 and v.physics.c0 == 2 * c0
    sim = sphcore.Simulation(sc, threads=1)
    sc.physics.c0 = 3 * c0                                   # edited after the Simulation was made
    sim.step(20)
    sc.physics.c0 = c0
    assert sim.scene.physics.c0 == c0
    assert same_state(sim, sphcore.Simulation(dam(), threads=1).step(20))
    # explicit particles are checked again but not copied (their lists cost ~390 B a particle)
    ex = sphcore.scenes.from_arrays([[0.1, 0.1], [0.2, 0.1], [0.1, 0.2]], h=0.013, dx=0.01, domain=((0, 0), (1, 1)))
    sim = sphcore.Simulation(ex, threads=1)
    assert sim.scene.particles is ex.particles and sim.scene.physics is not ex.physics and sim.scene == ex
    coincident = ex.model_copy(update={"particles": ex.particles.model_copy(update={"x": [[0.1, 0.1]] * 2 + [[0.1, 0.2]]})})
    with pytest.raises(ValueError, match=r"scene: particles.x: particles 0 and 1 lie at the same position"):
        sphcore.Simulation(coincident, threads=1)
    for update, words in (({"physics": sc.physics.model_copy(update={"eta_over_h": 0.0})},
                           "scene: physics.eta_over_h: Input should be greater than 0"),
                          ({"h": 0.5 * sc.dx}, "scene: h/dx = 0.5 is outside the supported range"),
                          ({"periodic": [5]}, "scene: periodic")):
        with pytest.raises(ValueError, match=re.escape(words)):
            sphcore.Simulation(sc.model_copy(update=update), threads=1)


def test_the_diagnostics_take_8_bytes_a_value():
    """(Were Python lists of floats, 32 bytes a value: ~250 bytes a step, 0.25 GB per million steps.)"""
    sim = sphcore.Simulation(dam(), threads=1).step(40)
    cols = sim.diagnostics.cols
    assert set(cols) >= {"t", "dt", "step", "ke", "vmax", "rho_min", "rho_max"}
    for k, c in cols.items():
        assert c.itemsize == 8 and len(c) == 40, k
    d = sim.diagnostics.arrays()
    assert d["step"].dtype == np.int64 and list(d["step"]) == list(range(40))
    assert np.all(np.diff(d["t"]) > 0)
    sim.step(1)               # while `d` is held: copies, not views (a view pinned the array: BufferError)
    assert len(sim.diagnostics.cols["t"]) == 41 and len(d["t"]) == 40
    kept = []
    sim.run(t_end=sim.time + 0.005, every=0.001, progress=lambda info: kept.append(sim.diagnostics.arrays()))
    assert len(kept) >= 5


def test_a_progress_callback_that_raises_leaves_a_resumable_file(tmp_path):
    """An error between steps leaves a whole state: the file is "failed" but holds a checkpoint of it, and the
    resumed run ends as the uninterrupted one (was: no checkpoint, nothing to resume from)."""
    path = str(tmp_path / "p.h5")
    calls = []

    def progress(info):
        calls.append(1)
        if len(calls) == 3:
            raise ZeroDivisionError("a bug in the callback")

    sim = sphcore.Simulation(dam(), threads=1)
    with pytest.raises(ZeroDivisionError):
        sim.run(t_end=0.02, output=path, every=0.002, progress=progress)
    res = sphcore.load(path)
    assert res.status == "failed" and "ZeroDivisionError" in res.reason and res.checkpoints
    again = sphcore.Simulation.resume(path)
    assert again.steps == sim.steps
    again.run()
    whole = sphcore.Simulation(dam(), threads=1)
    whole.run(t_end=0.02)
    assert same_state(again, whole)


def test_the_final_check_is_counted_in_evaluations_and_timings():
    sim = sphcore.Simulation(dam(), threads=1).step(4)
    e, t = sim.evaluations, dict(sim.timings)
    sim.check()                                  # symplectic: the rates of the state it left are evaluated
    assert sim.evaluations == e + 1 and sim.timings["interaction"] > t["interaction"]


def test_sigterm_finalises_a_run_s_file_with_a_checkpoint(tmp_path):
    """A batch scheduler's SIGTERM (the default handling: the process dies) stops run() at the step boundary:
    the file is finalised "cancelled", with a checkpoint and its .xmf, and resumes (was: "running", no
    sidecar, frames only)."""
    out = tmp_path / "t.h5"
    code = textwrap.dedent(f"""
        import sphcore
        sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.02), threads=1)
        sim.run(t_end=100.0, output={str(out)!r}, every=0.001, progress=lambda info: print("frame", flush=True))
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(5):
        assert proc.stdout.readline().strip() == "frame"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0 and "Cancelled: interrupted (SIGTERM)" in err, err
    res = sphcore.load(out)
    assert res.status == "cancelled" and res.checkpoints and res.verify() == []
    assert (tmp_path / "t.xmf").exists()
    sim = sphcore.Simulation.resume(out)
    assert sim.steps == res.checkpoints[-1][1]


def test_a_step_cut_off_inside_a_progress_callback_is_not_checkpointed(tmp_path):
    """run()'s Cancelled / KeyboardInterrupt path checkpoints only a whole state: a step cut off half-way (a
    second Ctrl-C) must not go into the file (was: checkpointed, and the resume went on from it, 5.5e-4 dx
    off).  The callback arms the cut for the run's next step (a step of its own is refused now)."""
    path = str(tmp_path / "n.h5")
    sim = sphcore.Simulation(dam(), threads=1)
    real = sim._interaction
    calls = []

    def cut():
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real()

    def progress(info):
        if sim.steps >= 4 and not calls:
            sim._interaction = cut

    with pytest.raises(KeyboardInterrupt):
        sim.run(t_end=0.02, output=path, every=0.0005, progress=progress)
    res = sphcore.load(path)
    assert res.status == "cancelled" and res.checkpoints == []


def test_every_method_and_view_is_refused_from_another_thread_while_one_runs(monkeypatch):
    monkeypatch.setattr(sphcore.Simulation, "lock_wait", 0.05)
    sim = sphcore.Simulation(dam(), threads=1)
    stop, started = threading.Event(), threading.Event()

    def runner():
        try:
            sim.run(t_end=1e9, cancel=lambda: started.set() or stop.is_set())
        except sphcore.Cancelled:
            pass

    t = threading.Thread(target=runner)
    t.start()
    try:
        assert started.wait(60)
        calls = {"pairs": sim.pairs, "state": lambda: sim.state, "probe": lambda: sim.probe([[0.1, 0.05]]),
                 "energy": sim.energy, "front": sim.front, "wall_penetrations": sim.wall_penetrations,
                 "frame_fields": sim.frame_fields, "checkpoint_state": sim.checkpoint_state,
                 "surface_height": lambda: sim.surface_height([0.1])}
        for name, call in calls.items():      # (each names itself: probe and surface_height said "state")
            with pytest.raises(RuntimeError, match=rf"Simulation\.{name}: another thread is stepping"):
                call()
        with pytest.raises(RuntimeError, match=r"Simulation\.\w+: another thread is stepping"):
            copy.deepcopy(sim)
    finally:
        stop.set()
        t.join(60)
    assert sim.state.x.shape == (sim.n, 2)          # and free again afterwards


def test_a_stop_request_after_the_last_look_is_raised_once_the_file_is_final(tmp_path, sigint_handler):
    """Ctrl-C during the run's last report (after its loop last looked) is not lost: run() finalises the file
    and then raises it (was: dropped with the handler, the run returned "done" and a scheduler's stop was
    ignored)."""
    sigint_handler(signal.default_int_handler)
    path = str(tmp_path / "s.h5")
    sim = sphcore.Simulation(dam(), threads=1)
    t_end = 0.004

    sent = []

    def progress(info):        # (the last frame's report: the loop does not look again after it)
        if sim.time >= t_end:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        sim.run(t_end=t_end, output=path, every=0.001, progress=progress)
        time.sleep(1)            # (not reached: the redelivered signal raises first)
    assert sphcore.load(path).status == "done" and sent == [1]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_two_threads_reading_an_idle_simulation_take_turns():
    """The views wait for each other (a reader holds the Simulation for a moment); only a thread that steps or
    runs it holds it long enough to be refused (was: two readers collided within 3000 calls)."""
    sim = sphcore.Simulation(dam(), threads=1).step(2)
    errors = []

    def read(view):
        try:
            for _ in range(1500):
                view()
        except Exception as exc:
            errors.append(exc)

    ts = [threading.Thread(target=read, args=(v,)) for v in (lambda: sim.state, sim.energy, sim.front)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(120)
    assert not errors, errors[:1]


def test_a_stop_request_before_a_divergence_is_not_lost(tmp_path, sigint_handler):
    """A Ctrl-C noted during the step that then diverges: run() writes the diverged file, then raises the
    signal (was: dropped, and a sweep that catches SimulationDiverged went on)."""
    sigint_handler(signal.default_int_handler)
    path = str(tmp_path / "d.h5")
    sim = sphcore.Simulation(dam(), threads=1)
    real = sim._check_health

    def health(st, dt):
        real(st, dt)
        if sim.steps == 6:
            os.kill(os.getpid(), signal.SIGINT)          # noted by run()'s handler, not raised
            raise sphcore.SimulationDiverged(sim.steps, sim.time, "a test divergence")

    sim._check_health = health
    with pytest.raises(KeyboardInterrupt):
        sim.run(t_end=0.05, output=path, every=0.001)
    res = sphcore.load(path)
    assert res.status == "diverged" and "a test divergence" in res.reason


def test_a_resumed_simulation_writes_into_its_file_by_default(tmp_path):
    """Simulation.resume(path).run() goes on in path (was: it computed to t_end and kept nothing, the file
    still "cancelled")."""
    path = str(tmp_path / "r.h5")
    sim = sphcore.Simulation(dam(), threads=1)
    sim.run(t_end=0.01, output=path, every=0.002, checkpoint_every=5, max_steps=12)
    n = len(sphcore.load(path))
    again = sphcore.Simulation.resume(path)
    again.run()
    res = sphcore.load(path)
    assert res.status == "done" and len(res) > n and res.times[-1] >= 0.01 - 1e-12
    whole = sphcore.Simulation(dam(), threads=1)
    whole.run(t_end=0.01, output=str(tmp_path / "w.h5"), every=0.002)
    assert list(res.steps) == list(sphcore.load(tmp_path / "w.h5").steps)


def test_the_front_series_is_recorded_by_step_too():
    """'front' is recorded after each step (at t + dt of its row) by step() as well as run(): step() left it
    out, so after sim.step(5); sim.run(...) the series was 5 rows short and paired with the wrong times."""
    s = sphcore.scenes.dam_break(dim=2, dx=0.05).model_copy(update={"diagnostics": ["front"]})
    a = sphcore.Simulation(s, threads=1)
    a.step(5)
    a.run(t_end=0.01)
    b = sphcore.Simulation(s, threads=1)
    b.run(t_end=0.01)
    da, db = a.diagnostics.arrays(), b.diagnostics.arrays()
    assert len(da["front"]) == len(da["t"]) == len(db["t"]) == a.steps > 5
    assert np.array_equal(da["front"], db["front"])
    c = sphcore.Simulation(s, threads=1)
    for k in range(3):
        c.step(1)
        assert c.diagnostics.arrays()["front"][-1] == c.front()     # the state the step left, at t + dt


def test_one_checkpoint_seeds_several_simulations_and_stays_as_it_was():
    """restore_state copies: it kept the caller's arrays, so stepping one restored Simulation moved the
    checkpoint (2e-2 m here) and every other Simulation seeded from it; a read-only array failed later."""
    src = sphcore.Simulation(dam(), threads=1).step(5)
    arrays, attrs = src.checkpoint_state()
    frozen = {k: v.copy() for k, v in arrays.items()}
    for a in arrays.values():
        a.setflags(write=False)
    ref = copy.deepcopy(src).step(4)
    sims = [sphcore.Simulation(dam(), threads=1) for _ in range(3)]
    for s in sims:
        s.restore_state(arrays, attrs)
        s.step(4)
        assert same_state(s, ref)
    assert all(np.array_equal(arrays[k], frozen[k]) for k in arrays)


@pytest.mark.parametrize("before", ["evaluate", "restore"])
def test_pairs_between_pec_steps_leaves_the_run_as_it_was(before):
    """pec's predictor reads the last evaluation's rates; pairs() on a Simulation with no list (after
    evaluate() or restore_state()) sorted the particles and left those rates in the old order: the run
    went 4e-6 m another way."""
    sc = sphcore.scenes.periodic_box(dim=2, n_side=30, v_scale=1.0, integrator="pec")
    ref = sphcore.Simulation(sc, threads=1).step(17)
    sim = sphcore.Simulation(sc, threads=1).step(7)
    if before == "evaluate":
        sim.evaluate()
    else:
        saved = sim.checkpoint_state()
        sim = sphcore.Simulation(sc, threads=1)
        sim.restore_state(*saved)
    i, j = sim.pairs()
    assert len(i) == len(j) > 0
    sim.step(10)
    assert same_state(sim, ref)


def test_progress_is_called_once_per_frame():
    """The last frame's report was made twice (and a False from the second call was ignored)."""
    sim = sphcore.Simulation(dam(), threads=1)
    steps = []
    sim.run(t_end=0.01, every=0.002, progress=lambda info: steps.append(info["step"]))
    assert steps == sorted(set(steps)) and len(steps) == 5, steps
    assert steps[-1] == sim.steps


def test_run_refuses_a_step_from_its_own_callback_and_still_lets_it_look():
    """The lock lets run()'s own thread back in: a step() from the progress callback moved the state under
    the run (its file skipped grid frames and said "done").  Looking (state, evaluate, a copy) stays allowed."""
    for integrator in ("symplectic", "pec"):
        sim = sphcore.Simulation(dam(integrator=integrator), threads=1)
        looked = []

        def progress(info):
            looked.append((sim.state.x.shape, sim.evaluate()[0].shape, copy.deepcopy(sim).step(1).steps))
            for call in (lambda: sim.step(1), lambda: sim.run(t_end=1.0),
                         lambda: sim.restore_state(*sim.checkpoint_state())):
                with pytest.raises(RuntimeError, match=r"called from inside run\(\)"):
                    call()

        sim.run(t_end=0.004, every=0.001, progress=progress)
        assert len(looked) == 4
        ref = sphcore.Simulation(dam(integrator=integrator), threads=1).run(t_end=0.004, every=0.001)
        assert same_state(sim, ref)
        sim.step(1)                       # after the run, as before


def test_run_refuses_a_t_end_already_passed_and_a_string_t_end():
    """run(t_end=0.01) at t = 0.02 did nothing, silently (t_end is a time, not a duration); t_end='1' was
    taken as 1.0 while every other argument is checked strictly.  t_end equal to the time is a no-op."""
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.run(t_end=0.002)
    t, steps = sim.time, sim.steps
    assert t >= 0.002 and steps > 0
    with pytest.raises(ValueError, match=r"t_end = 0.001 s is before the simulation's time, t = .* not a duration"):
        sim.run(t_end=0.001)
    for bad in ("1", b"1"):
        with pytest.raises(ValueError, match=r"t_end must be a finite number > 0, got"):
            sim.run(t_end=bad)
    sim.run(t_end=t)
    assert (sim.time, sim.steps) == (t, steps)


def test_an_unbuilt_source_tree_says_why_it_cannot_be_imported(tmp_path):
    """After `pip install .`, `python -c "import sphcore"` in the checkout imports the unbuilt tree (the
    current directory comes first on sys.path): it said "No module named 'sphcore._openmp'"; it now says
    which tree it is and the two ways out."""
    import shutil

    src = os.path.dirname(sphcore.__file__)
    pkg = tmp_path / "sphcore"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("*.so", "*.c", "__pycache__", "_bench"))
    (tmp_path / "setup.py").write_text("# a checkout\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # (as after a non-editable install: an editable install's finder would map sphcore to this checkout)
    code = ("import sys; sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in repr(f).lower()]; "
            "sys.path.insert(0, '.'); import sphcore")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert r.returncode != 0
    assert "sphcore is imported from its source tree" in r.stderr and "pip install -e ." in r.stderr, r.stderr


@pytest.mark.parametrize("change,words", [
    ({"rho_band": 0.001}, r"run.rho_band = 0.001: the start's fluid densities span \[1000.*outside rho0"),
    ({"dt_floor": 1.0}, r"run.dt_floor = 1 s is above the first step's acoustic limit"),
])
def test_a_start_the_run_would_stop_at_is_refused_by_name(tmp_path, change, words):
    """A dam break's hydrostatic start lies outside rho_band = 0.001 (its bottom is 0.5 % dense), and no step
    reaches dt_floor = 1 s: both were "diverged at step 0" after the file was written.  Now a ValueError
    naming the setting, before any file."""
    scene = sphcore.scenes.dam_break(dim=2, dx=0.05).with_run(**change)
    with pytest.raises(ValueError, match=words):
        sphcore.Simulation(scene, threads=1)
    assert list(tmp_path.iterdir()) == []


def test_a_floor_above_the_viscous_step_is_refused_by_name():
    """dx = 1e-9 m with water's viscosity: the viscous limit 0.04 h^2 / nu = 6.8e-14 s is below the default
    floor 1e-12 s (the acoustic one is not), which was "time step collapsed" at step 0, exit 3, with the file
    written.  A floor below it runs."""
    scene = sphcore.scenes.periodic_box(dim=2, n_side=10, dx=1e-9, c0=10.0)
    assert scene.physics.viscosity == 1e-3
    with pytest.raises(ValueError, match=r"run.dt_floor = 1e-12 s is above the first step's viscous limit, "
                                         r"0.04 h\^2 / nu \(nu = 1e-06 m\^2/s\) = 6.76e-14 s"):
        sphcore.Simulation(scene, threads=1)
    sim = sphcore.Simulation(scene.with_run(dt_floor=1e-16), threads=1)
    sim.step(2)
    assert sim.dt == pytest.approx(6.76e-14, rel=1e-3)


def test_a_start_faster_than_sound_is_refused_by_name():
    x = (np.arange(5) + 0.5) * 0.02
    v = np.zeros((5, 2))
    v[2] = (12.0, 0.0)
    scene = sphcore.scenes.from_arrays(np.c_[x, np.full(5, 0.05)], v=v, h=0.026, dx=0.02,
                                       domain=([0, 0], [0.1, 0.1]), c0=10.0)
    with pytest.raises(ValueError, match=r"physics.c0 = 10 m/s: the start's largest fluid speed, 12 m/s, exceeds"):
        sphcore.Simulation(scene, threads=1)


def test_a_run_cut_short_by_max_steps_says_so_in_its_file(tmp_path):
    """Status stays "done" (the run did what it was asked), and the file's reason says it stopped at
    max_steps short of t_end (nothing said so: `sphcore info` showed a plain "done"); a resume to t_end
    clears it."""
    out = tmp_path / "ms.h5"
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.run(t_end=0.05, output=str(out), max_steps=5)
    res = sphcore.load(out)
    assert res.status == "done" and res.reason.startswith("stopped at max_steps = 5 at t = "), res.reason
    assert "short of t_end = 0.05 s" in res.reason
    sphcore.Simulation.resume(out, threads=1).run()
    res = sphcore.load(out)
    assert res.status == "done" and res.reason is None and res[-1].time >= 0.05


# ---- the Simulation's own record: its scene, its clock ------------------------------------------------
def test_a_simulations_scene_is_fixed_for_its_run(tmp_path):
    """sim.scene.physics.gravity = [0, 0] was accepted: gravity still acted (the kernels' constants were
    set) while the results file recorded none, and a resume of that file ran another flow (4e-3 m off).
    Every field of the Simulation's scene, nested ones too, now refuses a change; copies may be edited."""
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    for obj, name, value in ((sim.scene.physics, "gravity", [0.0, 0.0]), (sim.scene.physics, "c0", 5.0),
                             (sim.scene.run, "cfl", 0.1), (sim.scene, "h", 0.07), (sim.scene.builder, "params", {})):
        with pytest.raises(AttributeError, match=r"part of a Simulation's scene \(sim.scene\), fixed for its run"):
            setattr(obj, name, value)
    sim.run(t_end=0.01, output=str(tmp_path / "a.h5"))          # (run's own with_run copy is fixed too)
    with pytest.raises(AttributeError, match="fixed for its run"):
        sim.scene.physics.c0 = 5.0
    assert sphcore.load(tmp_path / "a.h5").scene.physics.gravity == [0.0, -9.81]
    deep = sim.scene.model_copy(deep=True)
    deep.physics.c0 = 5.0                                       # a deep copy is the user's own
    assert deep.physics.c0 == 5.0 and sim.scene.physics.c0 != 5.0
    shallow = sim.scene.model_copy()
    shallow.name = "other"                                      # its top is its own; what it shares is not
    with pytest.raises(AttributeError, match="fixed for its run"):
        shallow.physics.c0 = 5.0
    import copy
    import pickle

    for other in (copy.deepcopy(sim), pickle.loads(pickle.dumps(sim))):
        with pytest.raises(AttributeError, match="fixed for its run"):
            other.scene.physics.c0 = 5.0


def test_the_scene_records_the_strategy_and_precision_that_ran(tmp_path):
    """Simulation(strategy=, precision=) overrode the scene's, but sim.scene and the file's scene still said
    reftable / float64, so Simulation(load(f).scene) ran another strategy and precision."""
    scene = sphcore.scenes.dam_break(dim=2, dx=0.05)
    assert (scene.run.strategy, scene.run.precision) == ("reftable", "float64")
    sim = sphcore.Simulation(scene, strategy="stencil", precision="float32", threads=1)
    assert (sim.scene.run.strategy, sim.scene.run.precision) == ("stencil", "float32")
    assert (scene.run.strategy, scene.run.precision) == ("reftable", "float64")     # the caller's is not touched
    sim.run(t_end=0.005, output=str(tmp_path / "s.h5"))
    again = sphcore.Simulation(sphcore.load(tmp_path / "s.h5").scene, threads=1)
    assert (again.strategy, again.precision) == ("stencil", "float32")


@pytest.mark.parametrize("name, value", [("time", 0.0), ("steps", 0), ("dt", 1e-3), ("timings", {})])
def test_the_clock_is_read_only(name, value):
    """sim.time = 5 made the motion laws, frames and t_end read another clock; sim.timings = {} failed in
    the next step with KeyError: 'neighbour'."""
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.step(2)
    before = (sim.time, sim.steps, sim.dt, dict(sim.timings))
    with pytest.raises(AttributeError, match=rf"Simulation.{name} is read-only"):
        setattr(sim, name, value)
    assert (sim.time, sim.steps, sim.dt, dict(sim.timings)) == before
    sim.step(1)
    assert sim.steps == 3 and sim.time > before[0]


def test_a_checkpoint_of_another_scene_is_refused_by_name():
    """A dx = 0.025 dam break's checkpoint ran on in a dx = 0.02 Simulation, whose scene still said 0.02."""
    a = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    a.step(3)
    arrays, attrs = a.checkpoint_state()
    b = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.04), threads=1)
    with pytest.raises(ValueError, match=r"checkpoint: its scene differs from this Simulation's in \['builder', "
                                         r"'domain_hi', 'domain_lo', 'dx', 'h'\]"):
        b.restore_state(arrays, attrs)
    assert b.steps == 0
    c = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05, cfl=0.1), strategy="gather", threads=1)
    c.restore_state(arrays, attrs)          # run settings and the strategy may differ
    assert c.steps == 3


@pytest.mark.parametrize("spoil, words", [
    (lambda ar, at: ar.pop("x"), r"checkpoint: missing \['x'\]"),
    (lambda ar, at: at.pop("time"), r"checkpoint: missing \['time'\]"),
    (lambda ar, at: ar["x"].__setitem__((0, 0), np.nan), "checkpoint field x: holds NaN or Inf"),
    (lambda ar, at: ar["id"].__setitem__(1, ar["id"][0]), r"checkpoint field id: must be distinct particle ids"),
])
def test_a_damaged_checkpoint_is_refused_by_name(spoil, words):
    """restore_state({}, {}) was KeyError: 'x'; a NaN position ran to the next step's divergence check."""
    a = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    a.step(2)
    arrays, attrs = a.checkpoint_state()
    spoil(arrays, attrs)
    with pytest.raises(ValueError, match=words):
        sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1).restore_state(arrays, attrs)


def test_replace_changes_fields_by_path_and_validates():
    s = sphcore.scenes.dam_break(dim=2, dx=0.05)
    r = s.replace({"physics.c0": 50.0, "run.cfl": 0.1, "physics.gravity.1": -5.0}, diagnostics=["front"])
    assert (r.physics.c0, r.run.cfl, r.physics.gravity, r.diagnostics) == (50.0, 0.1, [0.0, -5.0], ["front"])
    assert s.physics.c0 != 50.0 and s.physics.gravity == [0.0, -9.81]       # the original as it was
    for changes, words in (({"Physics.c0": 1}, r"replace: 'Physics' is not a field; known there: \['builder'"),
                           ({"physics.c00": 1}, r"replace: 'physics.c00' is not a field; known there: \['c0'"),
                           ({"physics.c0": -1}, r"replace: physics.c0: Input should be greater than 0 \(got -1\)"),
                           ({"physics.gravity.5": 1}, r"'5' is not an index of its list \(0..1\)"),
                           ({"physics.c0.x": 1}, r"replace: physics.c0 is a value, not a section")):
        with pytest.raises(ValueError, match=words):
            s.replace(changes)


def test_model_copy_refuses_a_mistyped_name_and_a_dict_for_a_model():
    """model_copy(update={"Physics": ...}) was accepted and changed nothing; {"physics": {"c0": 50}} made a
    whole Physics of defaults (the dam break lost its gravity) with a pydantic serialisation warning."""
    s = sphcore.scenes.dam_break(dim=2, dx=0.05)
    with pytest.raises(ValueError, match=r"Scene.model_copy\(update=\): 'Physics' is not a field"):
        s.model_copy(update={"Physics": s.physics})
    with pytest.raises(ValueError, match=r"would replace the whole Physics with an unchecked dict"):
        s.model_copy(update={"physics": {"c0": 50}})
    with pytest.raises(ValueError, match=r"Motion.model_copy\(update=\): 'amplitud' is not a field"):
        sphcore.scenes.wave_tank(dim=2).motion[0].model_copy(update={"amplitud": 0.03})
    assert s.model_copy(update={"physics": s.physics.model_copy(update={"c0": 50.0})}).physics.gravity == [0.0, -9.81]


@pytest.mark.parametrize("make, words", [
    (lambda: sphcore.Physics(c0=-1), r"^Physics: c0: Input should be greater than 0 \(got -1\)$"),
    (lambda: sphcore.Run(cfl=0), r"^Run: cfl: Input should be greater than 0 \(got 0\)$"),
    (lambda: setattr(sphcore.Run(), "cfl", -1), r"^Run: cfl: Input should be greater than 0 \(got -1\)$"),
    (lambda: sphcore.scenes.dam_break(dim=2).with_run(cfl=-1), r"^with_run: cfl: Input should be greater than 0"),
    (lambda: sphcore.Motion(select_lo=[0, 0], select_hi=[1, 1], direction=[1, 0]),
     r"^Motion: law 'sine' needs amplitude and period$"),
])
def test_models_made_directly_say_what_is_wrong_in_one_line(make, words):
    """Physics(c0=-1) was pydantic's several lines with a web address (the builders' and from_arrays'
    errors were one line already); JSON validation keeps pydantic's located errors (the service's 422)."""
    import pydantic

    with pytest.raises(ValueError, match=words) as e:
        make()
    assert "\n" not in str(e.value) and "errors.pydantic.dev" not in str(e.value)
    with pytest.raises(pydantic.ValidationError):
        sphcore.Run.model_validate({"cfl": -1})


@pytest.mark.parametrize("make, words", [
    (lambda: sphcore.scenes.periodic_box(dim=2, n_side=3), r"n_side = 3: .* n_side >= 6"),     # was a length
    (lambda: sphcore.scenes.periodic_box(dim=2, n_side=6, skin=0.2), r"n_side >= 7"),
    (lambda: sphcore.scenes.dam_break(dim=2, dxx=0.1), r"unknown parameter\(s\) \['dxx'\]; known: \['a',"),
])
def test_builder_calls_name_the_parameter(make, words):
    with pytest.raises(ValueError, match=words):
        make()
    sphcore.scenes.periodic_box(dim=2, n_side=6)


@pytest.mark.parametrize("value", ["abc", -1, 2.5, True])
def test_a_bad_thread_rule_is_refused_by_name(value):
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1)
    sim.min_particles_per_thread = value
    with pytest.raises(ValueError, match=r"min_particles_per_thread must be a whole number >= 0"):
        sim.step(1)
    sim.min_particles_per_thread = 0
    sim.step(1)


def test_a_scene_saved_reads_back_equal_and_a_bad_file_is_named(tmp_path):
    s = sphcore.scenes.wave_tank(dim=2, n=8, absorber=0.5).replace({"physics.c0": 20.0})
    s.save(tmp_path / "s.json")
    assert sphcore.Scene.read(tmp_path / "s.json") == s
    assert not (tmp_path / "s.json.tmp").exists()
    (tmp_path / "bad.json").write_text((tmp_path / "s.json").read_text().replace('"c0": 20.0', '"c0": -1'))
    with pytest.raises(ValueError, match=r"bad.json: physics.c0: Input should be greater than 0 \(got -1"):
        sphcore.Scene.read(tmp_path / "bad.json")
    with pytest.raises(ValueError, match=r"none.json: cannot be read"):
        sphcore.Scene.read(tmp_path / "none.json")


def test_a_scene_of_walls_only_is_warned_of():
    x = np.array([[0.1, 0.1], [0.2, 0.1]])
    s = sphcore.scenes.from_arrays(x, kind=[1, 1], h=0.013, dx=0.01, domain=([0, 0], [1, 1]), c0=10.0)
    with pytest.warns(UserWarning, match="the scene has no fluid particles"):
        sphcore.Simulation(s, threads=1)


def test_walls_that_drive_out_of_the_domain_on_their_own_velocity_are_warned_of():
    """A wall row at 1 m/s in a unit box, from x = 0.45 .. 0.55: a run to t = 1 takes it out at t = 0.45 s
    (it went on outside the domain unchecked).  Warned of at run(), once; not at the start (a particle set
    made to evaluate() runs nothing), nor for a run that ends before, nor on a periodic axis."""
    import warnings as _w

    x = np.c_[np.linspace(0.45, 0.55, 6), np.full(6, 0.1)]
    v = np.tile([1.0, 0.0], (6, 1))
    s = sphcore.scenes.from_arrays(np.r_[x, [[0.5, 0.5]]], v=np.r_[v, [[0.0, 0.0]]], kind=[1] * 6 + [0], h=0.026,
                                   dx=0.02, domain=([0, 0], [1, 1]), c0=20.0, t_end=1.0)
    with _w.catch_warnings():
        _w.simplefilter("error")
        sim = sphcore.Simulation(s, threads=1)
        sim.evaluate()
        sim.run(t_end=0.01)                                         # gone only after this run's end
        sphcore.Simulation(s.replace(periodic=[0]), threads=1).run(t_end=0.5)     # periodic: it wraps
    with pytest.warns(UserWarning, match=r"leave the domain at t = 0.45 s, before this run's t_end = 0.5 s"):
        sim.run(t_end=0.5)
    with _w.catch_warnings():
        _w.simplefilter("error")
        sim.run(t_end=0.52)                                         # (once)


def test_from_arrays_takes_motion_and_damping_and_reference_comes_with_the_package():
    """from_arrays(motion=...) was "Extra inputs are not permitted"; sphcore.reference (which the README and
    wave_tank's docstring use) was an AttributeError after a plain `import sphcore`."""
    x = np.c_[np.linspace(0.45, 0.55, 6), np.full(6, 0.1)]
    m = sphcore.Motion(select_lo=[0.4, 0.0], select_hi=[0.6, 0.2], direction=[1, 0], amplitude=0.01, period=1.0)
    z = sphcore.Damping(start=[0.7, 0.0], end=[0.9, 0.0])
    s = sphcore.scenes.from_arrays(np.r_[x, [[0.5, 0.5]]], kind=[1] * 6 + [0], h=0.026, dx=0.02,
                                   domain=([0, 0], [1, 1]), c0=20.0, motion=[m], damping=[z])
    assert s.motion == [m] and s.damping == [z]
    assert sphcore.reference.wave_number(1.0, 0.2) > 0


def test_the_compressibility_scale_counts_the_whole_column():
    """A 1 m deep 3D tank at 6 rows: the column is 6 dx = 1 m high, sqrt(g H) = 3.13 m/s (was 5 dx, 2.86 m/s,
    so c0 = 30 m/s, below 10 sqrt(g H) = 31.3, was not warned of)."""
    sc = sphcore.scenes.hydrostatic_tank(dim=3, n=6, H=1.0)
    with pytest.warns(sphcore.CompressibilityWarning, match=r"sqrt\(g H\) = 3.13 m/s"):
        sphcore.Simulation(sc.replace({"physics.c0": 30.0}), threads=1)
