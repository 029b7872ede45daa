"""Job service, issue 8 acceptance 3: a server restart with a running job and ``requeue_interrupted`` on
resumes the job from its checkpoint, and the final frames equal an uninterrupted run's (frame state
hashes and steps).  Real uvicorn server in a subprocess; every wait is bounded."""
from __future__ import annotations

import os
import signal
import sqlite3

import pytest

import sphcore
from service.store import JobStore
from service.worker import resume_or_start
from service_fixtures import dam, make_server  # noqa: F401  (fixtures)

T_END = 1.0      # s of simulated time: ~2500 steps of the tiny dam break, a few seconds of wall time
EVERY = 0.01     # a frame every ~25 steps, so stops fall between frames
CK = 50          # checkpoint cadence [steps]


def _scene(t_end=T_END, every=EVERY):
    return sphcore.Scene.model_validate(dam(t_end=t_end)).with_run(t_end=t_end, every=every)


def _uninterrupted(path, opts: dict, checkpoint_every=CK):
    """The same job run in this process without a stop: scene, strategy, precision, threads, every, t_end,
    max_steps and checkpoint cadence as the worker uses them."""
    sim = sphcore.Simulation(_scene(opts["t_end"], opts["every"]), strategy=opts["strategy"],
                             precision=opts["precision"], threads=opts["threads"])
    sim.run(t_end=opts["t_end"], output=str(path), every=opts["every"], max_steps=opts["max_steps"],
            checkpoint_every=checkpoint_every)
    return sphcore.load(path)


@pytest.mark.slow
@pytest.mark.parametrize("how", ["server-sigkill", "server-sigterm", "server-and-worker-sigkill"])
def test_requeued_job_resumes_from_its_checkpoint(make_server, tmp_path, how):
    s = make_server(requeue_interrupted=True, checkpoint_every=CK)
    job = s.submit(dam(t_end=T_END), every=EVERY, threads=1)
    opts = job["options"]
    assert opts["threads"] == 1
    # running and past at least one checkpoint (written at step CK)
    run = s.wait(job["id"], timeout=60, check=lambda j: j["status"] == "running" and j["worker_pid"]
                 and j["progress"] and j["progress"]["step"] >= CK + 5)
    assert run["attempt"] == 1 and run["resumed_from_step"] is None
    pid = run["worker_pid"]
    if how == "server-sigterm":
        s.stop(signal.SIGTERM)      # the worker is asked to stop, finalises its file (clean stop)
    elif how == "server-sigkill":
        s.stop(signal.SIGKILL)      # the worker gets SIGTERM from the kernel (PR_SET_PDEATHSIG): clean stop
    else:
        # no clean stop at all: the file is left as a crash leaves it (newest checkpoint = a periodic one)
        os.kill(pid, signal.SIGSTOP)   # so the death-signal SIGTERM cannot start a clean stop first
        s.stop(signal.SIGKILL)
        os.kill(pid, signal.SIGKILL)
    s.start()
    end = s.wait(job["id"], timeout=120)
    assert end["status"] == "done" and end["attempt"] == 2, end
    step_at_stop = run["progress"]["step"]
    assert end["resumed_from_step"] is not None and end["resumed_from_step"] >= CK, end
    if how == "server-and-worker-sigkill":
        assert end["resumed_from_step"] % CK == 0, end   # a crash leaves only the periodic checkpoints
    assert "re-queued" in end["note"] and f"resumed from the checkpoint at step {end['resumed_from_step']}" \
        in end["note"], end["note"]
    assert end["progress"]["fraction"] == pytest.approx(1.0)
    assert end["progress"]["step"] > step_at_stop

    r = s.client.get(f"/jobs/{job['id']}/result")
    assert r.status_code == 200, r.text
    got_path = tmp_path / "resumed.h5"
    got_path.write_bytes(r.content)
    got = sphcore.load(got_path)
    ref = _uninterrupted(tmp_path / "uninterrupted.h5", opts)
    assert got.status == "done" and ref.status == "done"
    assert len(got.resumes) == 1 and got.resumes[0]["step"] == end["resumed_from_step"]
    assert list(got.steps) == list(ref.steps)
    assert got.hashes == ref.hashes
    assert got.verify() == []
    # the job's timings are cumulative over both attempts, as the file's are; so is elapsed
    assert set(end["timings"]) == set(got.timings)
    for k, v in got.timings.items():
        assert end["timings"][k] == pytest.approx(v, rel=1e-12, abs=1e-12), (k, end["timings"], got.timings)
    assert end["progress"]["elapsed"] > run["progress"]["elapsed"]


def _stopped_at(path, stop_step, opts, checkpoint_every=20):
    """A clean stop (what the worker does on a server stop) at ``stop_step``."""
    sim = sphcore.Simulation(_scene(opts["t_end"], opts["every"]), threads=1)
    with pytest.raises(sphcore.Cancelled):
        sim.run(t_end=opts["t_end"], output=str(path), every=opts["every"], checkpoint_every=checkpoint_every,
                max_steps=opts["max_steps"], cancel=lambda: sim.steps >= stop_step)
    res = sphcore.load(path)
    assert res.status == "cancelled" and res.steps[-1] == stop_step and res.checkpoints[-1][1] == stop_step
    return res


# stop steps: before the first checkpoint, on a frame, between frames, on a periodic checkpoint, just after one
@pytest.mark.parametrize("stop_step", [10, 25, 37, 40, 41])
def test_resume_after_a_clean_stop_drops_its_off_grid_frame(tmp_path, stop_step):
    """Resuming from the clean-stop checkpoint drops the stop frame: the result equals the uninterrupted run."""
    resumed = stop_step
    opts = {"t_end": 0.05, "every": EVERY, "threads": 1, "strategy": "reftable", "precision": "float64",
            "max_steps": 10**6}
    ref = _uninterrupted(tmp_path / "ref.h5", opts, checkpoint_every=20)
    out = tmp_path / "out.h5"
    _stopped_at(out, stop_step, opts)
    sim, step, how = resume_or_start(sphcore, str(out), _scene(opts["t_end"], opts["every"]), opts)
    assert step == resumed, how
    assert ("resumed from" in how) == (resumed is not None), how
    sim.run(t_end=opts["t_end"], output=str(out), every=opts["every"], checkpoint_every=20,
            max_steps=opts["max_steps"])
    got = sphcore.load(out)
    assert list(got.steps) == list(ref.steps)
    assert got.hashes == ref.hashes


def test_resume_without_a_usable_file_starts_from_zero(tmp_path):
    opts = {"t_end": 0.05, "every": EVERY, "threads": 1, "strategy": "reftable", "precision": "float64",
            "max_steps": 10**6}
    scene = _scene(opts["t_end"], opts["every"])
    out = tmp_path / "out.h5"
    sim, step, how = resume_or_start(sphcore, str(out), scene, opts)           # no file
    assert step is None and sim.steps == 0 and "no results file" in how
    out.write_bytes(b"not hdf5")
    sim, step, how = resume_or_start(sphcore, str(out), scene, opts)           # garbage: replaced
    assert step is None and sim.steps == 0 and not out.exists()
    sphcore.Simulation(scene, threads=1).run(t_end=0.01, output=str(out), every=EVERY,
                                             checkpoint_every=0)
    import h5py

    with h5py.File(out, "a") as f:   # a finished run without checkpoints (final checkpoint removed)
        if "checkpoints" in f:
            del f["checkpoints"]
    sim, step, how = resume_or_start(sphcore, str(out), scene, opts)
    assert step is None and sim.steps == 0 and "no checkpoint" in how
    other = {**opts, "precision": "float32"}
    sphcore.Simulation(scene, threads=1).run(t_end=0.01, output=str(out), every=EVERY, checkpoint_every=5)
    sim, step, how = resume_or_start(sphcore, str(out), scene, other)          # another run's file
    assert step is None and "different run" in how


def test_store_adds_resumed_from_step_to_an_old_database(tmp_path):
    db = tmp_path / "jobs.sqlite"
    with sqlite3.connect(db) as c:   # the schema before the column existed
        c.executescript("""CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE,
            status TEXT NOT NULL, created TEXT NOT NULL, started TEXT, finished TEXT, updated TEXT,
            scene_name TEXT NOT NULL, n_particles INTEGER NOT NULL, scene_json TEXT NOT NULL,
            options_json TEXT NOT NULL, progress_json TEXT, timings_json TEXT, error_json TEXT, note TEXT,
            cancel TEXT, attempt INTEGER NOT NULL DEFAULT 0, worker_pid INTEGER);""")
    store = JobStore(db)
    row = store.submit(scene_name="dam_break", n_particles=1, scene_json="{}", options={}, max_queued=10)
    assert row["resumed_from_step"] is None
    job_id, attempt = store.claim_next()
    store.set_start(job_id, attempt, 40, "attempt 1 resumed from the checkpoint at step 40")
    assert store.get(job_id)["resumed_from_step"] == 40
    JobStore(db)   # opening it again is a no-op
    store.close()


def test_a_resumed_attempt_reports_cumulative_timings_and_elapsed(tmp_path):
    """Attempt 2 of a re-queued job continues attempt 1's file: the job's timings are the file's cumulative
    /timings (was: attempt 2's alone), and progress.elapsed adds attempt 1's wall time."""
    import subprocess
    import sys

    from service_fixtures import ROOT

    opts = {"t_end": 0.05, "every": EVERY, "threads": 1, "strategy": "reftable", "precision": "float64",
            "max_steps": 10**6}
    out = tmp_path / "out.h5"
    first = _stopped_at(out, 40, opts).timings       # attempt 1: a clean stop at step 40
    assert first["neighbour"] > 0
    store = JobStore(tmp_path / "jobs.sqlite")
    scene = _scene(opts["t_end"], opts["every"])
    store.submit(scene_name=scene.name, n_particles=1, scene_json=scene.model_dump_json(), options=opts,
                 max_queued=10)
    job_id, attempt = store.claim_next()
    store.progress(job_id, attempt, {"step": 40, "time": 0.01, "elapsed": 1000.0}, first)
    assert store.interrupt(job_id, attempt, "server stopped while the job was running", requeue=True)
    job_id, attempt = store.claim_next()
    assert attempt == 2
    r = subprocess.run([sys.executable, "-m", "service.worker", "--db", str(tmp_path / "jobs.sqlite"), "--job",
                        job_id, "--attempt", "2", "--out", str(out), "--checkpoint-every", "20"],
                       cwd=str(ROOT), capture_output=True, text=True, timeout=120,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stdout + r.stderr
    job = store.get(job_id)
    assert job["status"] == "done" and job["resumed_from_step"] == 40, job["note"]
    res = sphcore.load(out)
    assert set(job["timings"]) == set(res.timings)
    for k, v in res.timings.items():
        assert job["timings"][k] == pytest.approx(v, rel=1e-12, abs=1e-12), (k, job["timings"], res.timings)
        assert v >= first[k]
    assert job["timings"]["neighbour"] > first["neighbour"]
    assert 1000.0 < job["progress"]["elapsed"] < 1000.0 + 120
    assert job["progress"]["steps_per_s"] > 1e-3 * (job["progress"]["step"] - 40)  # this attempt's rate
    store.close()


@pytest.mark.slow
def test_a_cancelled_job_resumed_by_the_user_is_the_uninterrupted_run(make_server, tmp_path):
    """DELETE a running job, then POST /jobs/{id}/resume: it continues from the checkpoint its stop wrote
    and its file ends with the uninterrupted run's frames (hashes, steps)."""
    s = make_server(checkpoint_every=CK)
    job = s.submit(dam(t_end=2.0), every=EVERY, threads=1)
    s.wait(job["id"], timeout=60, check=lambda j: j["status"] == "running" and j["progress"]
           and j["progress"]["step"] >= CK + 5)
    s.client.delete(f"/jobs/{job['id']}")
    stopped = s.wait(job["id"], timeout=60)
    assert stopped["status"] == "cancelled", stopped
    assert s.client.post(f"/jobs/{job['id']}/resume").json()["status"] == "queued"
    end = s.wait(job["id"], timeout=120)
    assert end["status"] == "done" and end["attempt"] == 2 and end["resumed_from_step"] >= CK, end
    assert "queued again by a resume (cancelled after attempt 1)" in end["note"], end["note"]
    r = s.client.post(f"/jobs/{job['id']}/resume")
    assert r.status_code == 409 and "only an interrupted or cancelled job" in r.json()["detail"]
    got_path = tmp_path / "resumed.h5"
    got_path.write_bytes(s.client.get(f"/jobs/{job['id']}/result").content)
    got, ref = sphcore.load(got_path), _uninterrupted(tmp_path / "ref.h5", end["options"])
    assert list(got.steps) == list(ref.steps) and got.hashes == ref.hashes
