"""Job service without a server: the store and supervisor's restart and shutdown paths, simulated (a row
left 'running' as a dead server leaves it, a stand-in worker process that ignores SIGTERM); settings;
request validation."""
from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from service.settings import Settings
from service.store import JobStore
from service.supervisor import Supervisor, _Running


def _running_job(store: JobStore, step=7, time=0.01, options=None):
    store.submit(scene_name="dam_break", n_particles=1, scene_json="{}", options=options or {}, max_queued=10)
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


@pytest.mark.parametrize("var, bad, words, good", [
    # SPHCORE_SIMD=<unknown> reaches every worker, and each run would refuse it: the service says so at start,
    # in one line naming the variable, instead of failing every job
    ("SPHCORE_SIMD", "sse9", ["SPHCORE_SIMD must be one of", "'sse9'"], "generic"),
    # SPHCORE_MAX_QUEUED=0 passed the check and made every POST /jobs a 429
    ("SPHCORE_MAX_QUEUED", "0", ["SPHCORE_MAX_QUEUED: ", "greater than or equal to 1"], "1"),
    # SPHCORE_COMPRESSION=<unknown>: every POST was a 202 and every job failed at step 0 writing its file
    ("SPHCORE_COMPRESSION", "bogus", ["SPHCORE_COMPRESSION: compression: expected 'gzip'"], "lzf"),
])
def test_a_setting_no_job_could_use_stops_the_service_before_it_starts(tmp_path, monkeypatch, var, bad, words, good):
    from service.main import ServiceConfigError, check_settings

    monkeypatch.setenv(var, bad)
    with pytest.raises(ServiceConfigError) as exc:
        check_settings({"data_dir": tmp_path / "data"})
    msg = str(exc.value)
    assert msg.startswith(words[0]) and all(w in msg for w in words) and "\n" not in msg, msg
    monkeypatch.setenv(var, good)
    check_settings({"data_dir": tmp_path / "data"})


def test_a_misspelt_setting_stops_the_service_naming_it_and_the_setting_meant(tmp_path, monkeypatch):
    """pydantic-settings ignores unknown SPHCORE_* names: SPHCORE_MAX_PARTICLE=1000000 left the limit at
    200000 without a word."""
    from service.main import ServiceConfigError, check_settings

    monkeypatch.setenv("SPHCORE_MAX_PARTICLE", "1000000")
    with pytest.raises(ServiceConfigError) as exc:
        check_settings({"data_dir": tmp_path / "data"})
    msg = str(exc.value)
    assert "SPHCORE_MAX_PARTICLE (did you mean SPHCORE_MAX_PARTICLES?)" in msg and "\n" not in msg, msg
    monkeypatch.delenv("SPHCORE_MAX_PARTICLE")
    monkeypatch.setenv("SPHCORE_MAX_PARTICLES", "1000000")
    monkeypatch.setenv("SPHCORE_COMPRESSION", "lzf")          # the package's own variables are not settings
    assert check_settings({"data_dir": tmp_path / "data"}).max_particles == 1_000_000


def test_the_package_variables_the_service_accepts_are_read_somewhere():
    """service.settings.PACKAGE_ENV lists the SPHCORE_* names that are not settings: each must be read by the
    package, its build or its benchmark (else a stale name would pass the misspelling check)."""
    from service.settings import PACKAGE_ENV

    root = Path(__file__).resolve().parents[1]
    text = "".join(p.read_text() for d in ("sphcore", "bench") for p in (root / d).rglob("*.py"))
    text += (root / "setup.py").read_text()
    assert [name for name in sorted(PACKAGE_ENV) if name not in text] == []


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


# ---------------------------------------------------------------- results file unreadable after a worker's death
_KILLED_JUST_AFTER_CREATE = ("import h5py, os, signal, sys; f = h5py.File(sys.argv[1], 'w'); "
                             "os.kill(os.getpid(), signal.SIGKILL)")


#: a job row's options as the API shows them (service.models.JobOptions)
_OPTIONS = {"t_end": 0.01, "every": 0.005, "strategy": "reftable", "precision": "float64", "threads": 1,
            "max_steps": 100}


def _worker_killed_after_creating(out):
    """A stand-in worker SIGKILLed just after it created its out.h5: HDF5 leaves ~96 unreadable bytes."""
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_JUST_AFTER_CREATE, str(out)])
    assert proc.wait(timeout=60) == -signal.SIGKILL
    return proc


def _http_error(fn, *args):
    from fastapi import HTTPException

    with pytest.raises(HTTPException) as exc:
        fn(*args)
    return exc.value


def test_an_unreadable_results_file_is_set_aside_when_the_worker_is_killed(setup):
    """Worker SIGKILLed just after creating out.h5: the job failed with its result links set and /result
    serving the unreadable bytes, while /result.xmf and /gauges were 404 'no readable results'.  Now the file
    is moved aside (bytes kept, the note says so): links null, and every download a 404 naming why."""
    import h5py

    from service.routers import jobs

    s, store, sup = setup()
    job_id, attempt = _running_job(store, options=_OPTIONS)
    out = s.job_dir(job_id) / "out.h5"
    proc = _worker_killed_after_creating(out)
    data = out.read_bytes()
    assert 0 < len(data) < 1024 and h5py.is_hdf5(out)   # (HDF5's signature is there: is_hdf5 alone says yes)
    sup._running[job_id] = _Running(job_id, attempt, proc, s.job_dir(job_id) / "worker.log")
    sup._reap()
    row = store.get(job_id)
    assert row["status"] == "failed" and "SIGKILL" in row["error"]["reason"], row
    assert not out.exists() and (out.parent / "out.h5.unreadable").read_bytes() == data   # nothing lost
    assert "out.h5 unreadable" in row["note"] and "kept as out.h5.unreadable" in row["note"], row["note"]
    job = jobs.job_out(row, s)
    assert job.result.h5 is None and job.result.xmf is None
    for fn, args in ((jobs.get_result, (job_id, s, store)), (jobs.get_result_xmf, (job_id, s, store)),
                     (jobs._gauges, (job_id, ["0.1,0.1"], [], [], "fluid", None, s, store))):
        err = _http_error(fn, *args)
        assert err.status_code == 404 and "no readable results" in err.detail, (fn, err.detail)
        assert "out.h5.unreadable" in err.detail, err.detail
    # a settle retried (its first store write failed) does not move or note anything twice
    sup._check_results(job_id)
    assert store.get(job_id)["note"] == row["note"]


@pytest.mark.parametrize("requeue", [False, True], ids=["interrupt", "requeue"])
def test_recovery_sets_an_unreadable_file_aside_unless_the_job_is_queued_again(setup, requeue):
    """A server killed while its worker had only just created out.h5: on restart the interrupted job's file is
    set aside; a re-queued job's stays where it is (its worker starts again from t = 0 and replaces it)."""
    import sphcore
    from service_fixtures import dam

    s, store, sup = setup(requeue_interrupted=requeue)
    job_id, _ = _running_job(store, options=_OPTIONS)
    out = s.job_dir(job_id) / "out.h5"
    _worker_killed_after_creating(out)
    good, _ = _running_job(store)        # a readable file (a run's) is left alone
    good_out = s.job_dir(good) / "out.h5"
    good_out.parent.mkdir(parents=True)
    sim = sphcore.Simulation(sphcore.Scene.model_validate(dam(t_end=0.01)), threads=1)
    sim.run(t_end=0.01, every=0.005, output=str(good_out), checkpoint_every=0)
    sup.recover()
    row = store.get(job_id)
    assert row["status"] == ("queued" if requeue else "interrupted"), row
    assert out.is_file() is requeue and (out.parent / "out.h5.unreadable").is_file() is not requeue
    assert ("unreadable" in (row["note"] or "")) is not requeue, row["note"]
    assert good_out.is_file() and "unreadable" not in (store.get(good)["note"] or "")
    if requeue:    # a cancel while queued again stops it for good: checked then
        from service.routers import jobs

        class _Sup:
            def wake(self):
                pass

        job = jobs.cancel_job(job_id, s, store, _Sup())
        assert job.status == "cancelled" and job.result.h5 is None, job
        assert not out.exists() and (out.parent / "out.h5.unreadable").is_file()
        assert "kept as out.h5.unreadable" in job.note, job.note


def test_result_of_a_file_damaged_after_the_job_stopped_is_404(setup):
    """/result served bytes HDF5 cannot open (a file damaged on disk after the job stopped) with a 200,
    where /result.xmf answered 404 'no readable results'; now both are 404."""
    from service.routers import jobs

    s, store, sup = setup()
    job_id, attempt = _running_job(store)
    out = s.job_dir(job_id) / "out.h5"
    _worker_killed_after_creating(out)
    assert store.finish(job_id, attempt, "done")
    for fn in (jobs.get_result, jobs.get_result_xmf):
        err = _http_error(fn, job_id, s, store)
        assert err.status_code == 404 and "no readable results" in err.detail, err.detail
    assert out.is_file()          # (a request moves nothing)


# ---------------------------------------------------------------- no ETA once stopped
def test_a_stopped_job_has_no_eta(setup):
    """A failed job kept its last live ETA (e.g. fraction 0.02, eta 4.996 s); every stopped state (and a
    re-queued job) has eta null now, a done one 0."""
    s, store, sup = setup()
    live = {"step": 7, "time": 0.01, "fraction": 0.02, "eta": 4.996}

    def running():
        job_id, attempt = _running_job(store)
        store.progress(job_id, attempt, live, {})
        return job_id, attempt

    ends = {}
    j, a = running()
    store.finish(j, a, "failed", error={"reason": "worker process killed by signal SIGKILL"})   # (the supervisor's)
    ends["failed, no progress given"] = j
    j, a = running()
    store.finish(j, a, "failed", progress=live, error={"reason": "simulation diverged"})        # (the worker's)
    ends["failed"] = j
    j, a = running()
    store.finish(j, a, "cancelled", progress=live)
    ends["cancelled"] = j
    j, a = running()
    store.interrupt(j, a, "server shutdown while the job was running", False)
    ends["interrupted"] = j
    j, a = running()
    store.interrupt(j, a, "server shutdown while the job was running", True)
    assert store.get(j)["status"] == "queued"
    ends["re-queued"] = j
    j, a = running()
    store.cancel(j)
    store.interrupt(j, a, "server stopped while the job was running", False)
    ends["cancel pending at a server stop"] = j
    for what, j in ends.items():
        prog = store.get(j)["progress"]
        assert prog["eta"] is None and prog["step"] == 7 and prog["fraction"] == 0.02, (what, prog)
    store.cancel(ends["re-queued"])                 # cancelled while queued again
    assert store.get(ends["re-queued"])["progress"]["eta"] is None
    j, a = running()
    store.finish(j, a, "done", progress={**live, "fraction": 1.0, "eta": 1e-9})
    assert store.get(j)["progress"]["eta"] == 0.0


# ---------------------------------------------------------------- settings, queries
@pytest.mark.parametrize("text, words", [("1:2:3:4", "at most 3 parts"), ("::::", "at most 3 parts"),
                                         ("0:5:0", "non-zero step"), ("::0", "non-zero step")])
def test_a_bad_frames_query_says_what_is_wrong(text, words):
    """frames=1:2:3:4 was told 'expected start:stop:step with a non-zero step'."""
    from service.routers.jobs import Invalid, _frame_range

    with pytest.raises(Invalid) as exc:
        _frame_range(text, 10)
    (item,) = exc.value.items
    assert item["loc"] == ["query", "frames"] and words in item["msg"], item
    assert ("non-zero" in item["msg"]) is (words == "non-zero step"), item
    assert _frame_range("1:8:3", 10) == range(1, 8, 3) and _frame_range("-1", 10) == range(9, 10)


# ---------------------------------------------------------------- purge (service.purge)
def _job_files(s: Settings, job_id: str):
    d = s.job_dir(job_id)
    d.mkdir(parents=True)
    (d / "out.h5").write_bytes(b"results")
    (d / "worker.log").write_text("log")
    return d


def test_purge_deletes_a_stopped_job_and_refuses_a_running_one(setup):
    from service.purge import purge_job

    s, store, sup = setup()
    done, attempt = _running_job(store)
    store.finish(done, attempt, "done")
    d = _job_files(s, done)
    running, _ = _running_job(store)
    rd = _job_files(s, running)
    store.submit(scene_name="dam_break", n_particles=1, scene_json="{}", options={}, max_queued=10)
    queued = store.list(status="queued")[0][0]

    row, deleted = purge_job(s, store, done)
    assert deleted and row["status"] == "done" and row["id"] == done
    assert store.get(done) is None and not d.exists() and not d.with_name(d.name + ".purged").exists()
    assert purge_job(s, store, done) == (None, False)          # a second purge: unknown id
    row, deleted = purge_job(s, store, running)
    assert not deleted and row["status"] == "running"
    assert (rd / "out.h5").read_bytes() == b"results" and store.get(running)["status"] == "running"
    # a queued job (no files yet) is purged and never claimed
    row, deleted = purge_job(s, store, queued["id"])
    assert deleted and row["status"] == "queued" and store.claim_next() is None


def test_a_purge_whose_delete_fails_keeps_the_files(setup):
    """The delete fails inside the transaction (a trigger stands in for a full disk): the row stays and so do
    its files, under their own name: the failure the rename-inside-the-transaction order exists for."""
    import sqlite3

    from service.purge import purge_job

    s, store, sup = setup()
    job_id, attempt = _running_job(store)
    store.finish(job_id, attempt, "failed")
    d = _job_files(s, job_id)
    store.conn().execute("CREATE TRIGGER nodelete BEFORE DELETE ON jobs BEGIN SELECT RAISE(ABORT, 'disk'); END")
    with pytest.raises(sqlite3.IntegrityError):
        purge_job(s, store, job_id)
    assert store.get(job_id)["status"] == "failed"
    assert (d / "out.h5").read_bytes() == b"results" and not d.with_name(d.name + ".purged").exists()


def test_the_next_start_finishes_a_purge_a_crash_cut_short(setup):
    """A crash after the rename but before the commit: the row is there and the directory comes back.  After
    the commit but before the removal: no row, and the directory goes.  A results directory without a row
    that no purge renamed (a database replaced by hand) is left alone."""
    from service.purge import SUFFIX, sweep

    s, store, sup = setup()
    kept, attempt = _running_job(store)
    store.finish(kept, attempt, "done")
    d = _job_files(s, kept)
    d.rename(d.with_name(d.name + SUFFIX))                     # crash before the commit
    gone = "0" * 32
    g = _job_files(s, gone)
    g.rename(g.with_name(g.name + SUFFIX))                     # crash after the commit (no row)
    stray = _job_files(s, "1" * 32)                            # no row, never purged
    assert sweep(s, store) == (1, 1)
    assert (d / "out.h5").read_bytes() == b"results"
    assert not g.exists() and not g.with_name(g.name + SUFFIX).exists()
    assert (stray / "out.h5").is_file()
    assert sweep(s, store) == (0, 0)


def test_a_purge_whose_commit_fails_restores_the_files_and_a_retry_finishes(setup, monkeypatch):
    """A full disk at the commit (507): the job keeps its row and its files under their own name (they were
    left renamed: the job said done with no results until a restart, and a retry left the renamed
    directory behind).  A leftover <id>.purged of this job is removed by the next purge."""
    import sqlite3

    from service.purge import SUFFIX, purge_job

    s, store, sup = setup()
    job_id, attempt = _running_job(store)
    store.finish(job_id, attempt, "done")
    d = _job_files(s, job_id)
    real = store.purge

    def full_disk(job_id, move_files=None):
        move_files()
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(store, "purge", full_disk)
    with pytest.raises(sqlite3.OperationalError):
        purge_job(s, store, job_id)
    assert (d / "out.h5").read_bytes() == b"results" and not d.with_name(d.name + SUFFIX).exists()
    assert store.get(job_id)["status"] == "done"
    monkeypatch.setattr(store, "purge", real)
    d.rename(d.with_name(d.name + SUFFIX))       # (as an older failure left it)
    row, deleted = purge_job(s, store, job_id)
    assert deleted and not d.exists() and not d.with_name(d.name + SUFFIX).exists()


def test_a_purge_waits_for_a_reader_of_the_jobs_files(setup):
    """A download streaming (or a gauges read) counts as a reader: the purge is a 409 with Retry-After,
    and goes through once the reader has ended."""
    from fastapi import HTTPException

    from service.purge import Readers
    from service.routers import jobs

    s, store, sup = setup()
    job_id, attempt = _running_job(store, options=_OPTIONS)
    store.finish(job_id, attempt, "done")
    _job_files(s, job_id)
    readers = Readers()
    readers.enter(job_id, lambda: None)
    with pytest.raises(HTTPException) as ei:
        jobs.cancel_job(job_id, s, store, sup, readers, purge=True)
    assert ei.value.status_code == 409 and ei.value.headers == {"Retry-After": "1"}
    assert "in progress" in ei.value.detail and store.get(job_id) is not None
    readers.end(job_id)
    assert jobs.cancel_job(job_id, s, store, sup, readers, purge=True).id == job_id
    assert store.get(job_id) is None and not s.job_dir(job_id).exists()


def test_a_killed_workers_error_names_its_files_last_frame(setup):
    """error.step / time of a worker killed between progress reports: its results file's last frame (it was
    the last report's, earlier than frames the file holds)."""
    import sphcore
    from service_fixtures import dam

    s, store, sup = setup()
    job_id, attempt = _running_job(store, step=1, time=1e-4, options=_OPTIONS)
    out = s.job_dir(job_id) / "out.h5"
    out.parent.mkdir(parents=True)
    sphcore.Simulation(sphcore.Scene.model_validate(dam(t_end=0.01)), threads=1).run(
        t_end=0.01, every=0.005, output=str(out), checkpoint_every=0)
    last = sphcore.load(out).frame(-1)
    proc = subprocess.Popen([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"])
    proc.wait(timeout=30)
    sup._running[job_id] = _Running(job_id, attempt, proc, s.data_dir / "worker.log")
    sup._reap()
    err = store.get(job_id)["error"]
    assert "SIGKILL" in err["reason"] and (err["step"], err["time"]) == (last.step, last.time) != (1, 1e-4), err


def test_a_resume_queues_an_interrupted_or_cancelled_job_again(setup):
    """POST /jobs/{id}/resume (store.requeue): interrupted and cancelled jobs go back to queued, with a note,
    no error and no finish time, and the next claim is their next attempt; other states are refused; the
    queue limit holds."""
    from service.store import QueueFull

    s, store, sup = setup()
    job_id, attempt = _running_job(store, options=_OPTIONS)
    store.interrupt(job_id, attempt, "server stopped", requeue=False)
    assert store.get(job_id)["status"] == "interrupted"
    row, queued = store.requeue(job_id, max_queued=10)
    assert queued and row["status"] == "queued" and row["error"] is None and row["finished"] is None
    assert "queued again by a resume (interrupted after attempt 1)" in row["note"], row["note"]
    assert store.claim_next() == (job_id, 2)
    store.finish(job_id, 2, "done")
    row, queued = store.requeue(job_id, max_queued=10)
    assert not queued and row["status"] == "done"
    assert store.requeue("0" * 32, max_queued=10) == (None, False)
    other, a2 = _running_job(store, options=_OPTIONS)
    store.finish(other, a2, "cancelled")
    store.submit(scene_name="x", n_particles=1, scene_json="{}", options={}, max_queued=1)
    with pytest.raises(QueueFull):
        store.requeue(other, max_queued=1)
    assert store.get(other)["status"] == "cancelled"
