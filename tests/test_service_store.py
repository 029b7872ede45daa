"""Job service without a server: the store and supervisor's restart and shutdown paths, simulated (a row
left 'running' as a dead server leaves it, a stand-in worker process that ignores SIGTERM); settings;
request validation."""
from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from service.settings import Settings
from service.store import JobStore
from service.supervisor import Supervisor, _Running


def _running_job(store: JobStore, step=7, time=0.01):
    store.submit(scene_name="dam_break", n_particles=1, scene_json="{}", options={}, max_queued=10)
    job_id, attempt = store.claim_next()
    store.progress(job_id, attempt, {"step": step, "time": time}, {"neighbour": 1.0})
    return job_id, attempt


@pytest.fixture
def setup(tmp_path):
    def make(**settings):
        s = Settings(data_dir=tmp_path / "data", **settings)
        store = JobStore(s.db_path)
        return s, store, Supervisor(s, store)
    return make


@pytest.mark.parametrize("requeue", [False, True], ids=["interrupt", "requeue"])
def test_a_pending_user_cancel_survives_a_server_restart(setup, requeue):
    """DELETE on a running job, then the server dies before the worker polls the flag: on restart the job is
    cancelled (was: interrupted, or re-queued and run to the end)."""
    s, store, sup = setup(requeue_interrupted=requeue)
    job_id, _ = _running_job(store)
    other, _ = _running_job(store)
    assert store.cancel(job_id)["cancel_requested"] is True
    sup.recover()
    job = store.get(job_id)
    assert job["status"] == "cancelled" and job["finished"] and job["error"] is None, job
    assert "cancelled at step 7" in job["note"] and "frames so far kept" in job["note"], job["note"]
    assert job["progress"]["step"] == 7 and job["timings"] == {"neighbour": 1.0}
    # a job nobody cancelled is still interrupted / re-queued; the cancelled one never runs again
    assert store.get(other)["status"] == ("queued" if requeue else "interrupted")
    assert store.claim_next() == ((other, 2) if requeue else None)
    assert store.claim_next() is None


def test_a_pending_user_cancel_wins_when_shutdown_kills_the_worker(setup):
    """Server SIGTERM with a worker that does not stop within shutdown_grace: killed, and the job whose
    user's cancel was pending is cancelled, not interrupted / re-queued."""
    s, store, sup = setup(requeue_interrupted=True, shutdown_grace=0.2)
    job_id, attempt = _running_job(store)
    store.cancel(job_id)
    proc = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, "
                             "signal.SIG_IGN); print('ready', flush=True); time.sleep(60)"],
                            stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"ready"
        sup._running[job_id] = _Running(job_id, attempt, proc, s.data_dir / "worker.log")
        sup._shutdown_workers()
        assert proc.poll() == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    job = store.get(job_id)
    assert job["status"] == "cancelled" and job["attempt"] == 1, job


def test_cancel_requested_means_a_users_cancel(setup):
    """A server stop's 'shutdown' flag is not a cancel request (was: interrupted jobs read cancel_requested)."""
    s, store, sup = setup()
    job_id, attempt = _running_job(store)
    store.request_stop(job_id, attempt)
    assert store.get(job_id)["cancel_requested"] is False
    assert store.interrupt(job_id, attempt, "server shutdown while the job was running", False)
    job = store.get(job_id)
    assert job["status"] == "interrupted" and job["cancel_requested"] is False, job
    user, _ = _running_job(store)
    assert store.cancel(user)["cancel_requested"] is True


FLOATS = [name for name, f in Settings.model_fields.items() if f.annotation is float]


@pytest.mark.parametrize("value, words", [("inf", "finite number"), ("-inf", "finite number"),
                                          ("nan", "finite number"), ("1e300", "less than or equal to")])
@pytest.mark.parametrize("name", FLOATS)
def test_float_settings_are_finite_and_bounded(tmp_path, monkeypatch, name, value, words):
    """SPHCORE_SHUTDOWN_GRACE=inf was accepted and crashed the shutdown (OverflowError in thread.join)."""
    from service.main import ServiceConfigError, check_settings

    assert {"poll_interval", "progress_interval", "cancel_grace", "shutdown_grace"} <= set(FLOATS)
    monkeypatch.setenv(f"SPHCORE_{name.upper()}", value)
    with pytest.raises(ServiceConfigError) as exc:
        check_settings({"data_dir": tmp_path / "data"})
    msg = str(exc.value)
    assert msg.startswith(f"SPHCORE_{name.upper()}: ") and words in msg and "\n" not in msg, msg
    monkeypatch.setenv(f"SPHCORE_{name.upper()}", "0.5")
    assert getattr(check_settings({"data_dir": tmp_path / "data"}), name) == 0.5


def test_a_bad_simd_variable_stops_the_service_before_it_starts(tmp_path, monkeypatch):
    """SPHCORE_SIMD=<unknown> reaches every worker, and each run would refuse it: the service says so at
    start, in one line naming the variable, instead of failing every job."""
    from service.main import ServiceConfigError, check_settings

    monkeypatch.setenv("SPHCORE_SIMD", "sse9")
    with pytest.raises(ServiceConfigError) as exc:
        check_settings({"data_dir": tmp_path / "data"})
    msg = str(exc.value)
    assert msg.startswith("SPHCORE_SIMD must be one of") and "'sse9'" in msg and "\n" not in msg, msg
    monkeypatch.setenv("SPHCORE_SIMD", "generic")
    check_settings({"data_dir": tmp_path / "data"})


@pytest.mark.parametrize("t_end, every, frames", [(0.05, 0.01, 6), (0.04, 0.01, 5), (0.05, 0.0125, 5),
                                                   (0.05, 0.03, 3), (0.05, 0.1, 2)])
def test_max_frames_counts_the_frames_a_run_writes(t_end, every, frames):
    """t = 0 is a frame too: SPHCORE_MAX_FRAMES=5 let t_end / every = 5 through, and the run wrote 6."""
    import json

    from service.routers.jobs import Invalid, validate_request
    from service_fixtures import dam

    body = json.dumps({"scene": dam(t_end=t_end), "every": every}).encode()
    assert validate_request(body, Settings(max_frames=frames))[1]["options"]["every"] == every
    with pytest.raises(Invalid) as exc:
        validate_request(body, Settings(max_frames=frames - 1))
    (item,) = exc.value.items
    assert item["loc"] == ["body", "every"] and f"makes {frames} output frames" in item["msg"], item
    assert f"max_frames={frames - 1}" in item["msg"], item


def test_frame_count_matches_a_run(tmp_path):
    import sphcore
    from service.routers.jobs import _frames_written
    from service_fixtures import dam

    for t_end, every in ((0.05, 0.01), (0.05, 0.0125), (0.03, 0.02)):
        sim = sphcore.Simulation(sphcore.Scene.model_validate(dam(t_end=t_end)), threads=1)
        sim.run(t_end=t_end, every=every, output=str(tmp_path / "out.h5"), checkpoint_every=0)
        assert len(sphcore.load(tmp_path / "out.h5")) == _frames_written(t_end, every), (t_end, every)


@pytest.mark.parametrize("progress", [None, {"step": 0, "time": 0.0}], ids=["no-report", "step-0"])
def test_a_job_stopped_before_its_first_step_is_queued_again(setup, progress):
    """A server stop between the claim of a job and its first step (a job submitted just before the stop):
    queued again and run, not interrupted (was: 'interrupted', never run, with requeue_interrupted off)."""
    s, store, sup = setup(requeue_interrupted=False)
    store.submit(scene_name="dam_break", n_particles=1, scene_json="{}", options={}, max_queued=10)
    job_id, attempt = store.claim_next()
    if progress is not None:
        store.progress(job_id, attempt, progress, {})
    ran, _ = _running_job(store)          # this one made progress: interrupted, as before
    sup.recover()
    job = store.get(job_id)
    assert job["status"] == "queued" and job["error"] is None, job
    assert "before its first step" in job["note"], job["note"]
    assert store.get(ran)["status"] == "interrupted"
    assert store.claim_next() == (job_id, 2)       # (a new attempt number: a stale worker cannot write into it)
    # a worker that always stops before its first step is not queued again for ever
    from service.store import MAX_UNSTARTED_ATTEMPTS

    for attempt in range(2, MAX_UNSTARTED_ATTEMPTS + 1):
        assert store.interrupt(job_id, attempt, "worker stopped before the end (SIGTERM)", False)
        if attempt < MAX_UNSTARTED_ATTEMPTS:
            assert store.get(job_id)["status"] == "queued" and store.claim_next() == (job_id, attempt + 1)
    assert store.get(job_id)["status"] == "interrupted"


def test_cancel_of_a_requeued_job_says_it_ran(setup):
    """DELETE of a job queued again after a server stop: cancelled, its note naming the earlier attempt
    (was: 'cancelled before it started', though its first attempt's frames are served)."""
    s, store, sup = setup(requeue_interrupted=True)
    job_id, attempt = _running_job(store)
    sup.recover()
    assert store.get(job_id)["status"] == "queued"
    job = store.cancel(job_id)
    assert job["status"] == "cancelled" and job["attempt"] == 1, job
    assert "before it started" not in job["note"] and "after attempt 1" in job["note"], job["note"]
    assert job["note"].startswith("re-queued after: server stopped"), job["note"]
    fresh = store.submit(scene_name="dam_break", n_particles=1, scene_json="{}", options={}, max_queued=10)
    assert store.cancel(fresh["id"])["note"] == "cancelled before it started"


def test_a_failed_store_write_on_worker_death_is_retried(setup, monkeypatch):
    """The supervisor forgets a dead worker only once its job's state is recorded: a store write failing
    (disk full, database locked) is retried on the next tick (was: the job stayed 'running' for good)."""
    import sqlite3

    s, store, sup = setup()
    job_id, attempt = _running_job(store)
    proc = subprocess.Popen([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"])
    proc.wait(timeout=30)
    sup._running[job_id] = _Running(job_id, attempt, proc, s.data_dir / "worker.log")
    real, calls = store.finish, []

    def finish(*args, **kw):
        calls.append(args)
        if len(calls) == 1:
            raise sqlite3.OperationalError("database or disk is full")
        return real(*args, **kw)

    monkeypatch.setattr(store, "finish", finish)
    # a second dead worker: reaped although the first one's write fails (was: the tick stopped at the first)
    other, attempt2 = _running_job(store)
    proc2 = subprocess.Popen([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"])
    proc2.wait(timeout=30)
    sup._running = {job_id: sup._running[job_id], other: _Running(other, attempt2, proc2, s.data_dir / "w2.log")}
    sup._reap()                                        # the failure is logged, the other worker reaped
    assert store.get(job_id)["status"] == "running" and job_id in sup._running and sup._running[job_id].settle_failed
    assert store.get(other)["status"] == "failed" and other not in sup._running
    sup._reap()
    job = store.get(job_id)
    assert job["status"] == "failed" and "SIGKILL" in job["error"]["reason"], job
    assert job_id not in sup._running and len(calls) == 3


def test_a_failed_progress_write_does_not_fail_the_run(tmp_path):
    """The worker's periodic progress report or cancel-flag poll hitting a busy or full database skips that
    report; the run goes on (was: the job failed with 'OperationalError: database is locked')."""
    import json

    from service.routers.jobs import validate_request
    from service_fixtures import ROOT, dam

    s = Settings(data_dir=tmp_path / "data", threads_per_job=1)
    store = JobStore(s.db_path)
    _, fields = validate_request(json.dumps({"scene": dam(t_end=0.02), "every": 0.01}).encode(), s)
    job_id = store.submit(**fields, max_queued=10)["id"]
    _, attempt = store.claim_next()
    out = tmp_path / "out.h5"
    code = f"""
import sqlite3, sys
from service.store import JobStore
n = {{"progress": 0, "poll": 0}}
def flaky(name):
    real = getattr(JobStore, name)
    def f(self, *a, **kw):
        n[name] += 1
        if n[name] in (2, 3):     # (the first report is the one before the run starts)
            raise sqlite3.OperationalError("database is locked")
        return real(self, *a, **kw)
    return f
JobStore.progress, JobStore.poll = flaky("progress"), flaky("poll")
from service.worker import main
sys.exit(main({["--db", str(s.db_path), "--job", job_id, "--attempt", str(attempt), "--out", str(out),
                 "--progress-interval", "0.0001"]!r}))
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=str(ROOT), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    job = store.get(job_id)
    assert job["status"] == "done", (job, r.stderr)
    assert "progress not recorded: database is locked" in r.stderr
    assert "cancel flag not read: database is locked" in r.stderr


def test_a_full_disk_is_507_and_a_locked_store_503():
    import asyncio
    import sqlite3

    from fastapi import FastAPI
    from starlette.requests import Request

    from service import errors

    app = FastAPI()
    errors.install(app)
    handler = app.exception_handlers[sqlite3.OperationalError]
    req = Request({"type": "http", "method": "GET", "path": "/jobs", "query_string": b"", "headers": [],
                   "scheme": "http", "server": ("test", 80)})
    r = asyncio.run(handler(req, sqlite3.OperationalError("database or disk is full")))
    assert r.status_code == 507 and b"disk is full" in r.body and "retry-after" not in r.headers
    r = asyncio.run(handler(req, sqlite3.OperationalError("database is locked")))
    assert r.status_code == 503 and b"busy, retry" in r.body and r.headers["retry-after"] == "1"


def test_a_resumed_attempt_passes_the_set_up_warnings_on(tmp_path):
    # resume_or_start caught every warning of Simulation.resume to print it (a skipped corrupt checkpoint):
    # the CompressibilityWarning never reached the job's progress on a re-queued attempt
    import warnings

    import sphcore
    from service import worker

    scene = sphcore.scenes.dam_break(dim=2, dx=0.05, t_end=0.01)
    scene = scene.model_copy(update={"physics": scene.physics.model_copy(update={"c0": 3.0})})
    out = tmp_path / "out.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sphcore.Simulation(scene, threads=1).run(t_end=0.01, output=str(out), every=0.005, checkpoint_every=5)
    opts = {"t_end": 0.01, "every": 0.005, "threads": 1, "strategy": "reftable", "precision": "float64"}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", sphcore.CompressibilityWarning)
        sim, resumed, how = worker.resume_or_start(sphcore, str(out), scene.with_run(t_end=0.01, every=0.005), opts)
    assert resumed is not None, how
    assert [w.category for w in caught] == [sphcore.CompressibilityWarning], [str(w.message) for w in caught]
