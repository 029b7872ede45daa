"""Supervisor: a thread in the API process that takes queued jobs (FIFO, ``max_concurrent`` at a time),
starts one worker process per job and watches it.

* A worker that exits without recording a final state crashed: the job is failed with a reason naming
  the signal (``worker process killed by signal SIGKILL``) or the exit code and the log tail.
* Shutdown: running workers are asked to stop (cancel flag 'shutdown', then SIGTERM, then SIGKILL after
  ``shutdown_grace``); they finalise their HDF5 file and the job becomes ``interrupted`` (or ``queued``
  again with ``requeue_interrupted``).
* Startup recovery: rows left ``running`` by a server that died are handled the same way, after making
  sure no orphaned worker of that job is still writing.
* A job that stops for good after such an abnormal end has its ``out.h5`` checked once (service.results):
  a file that cannot be read (a worker killed just after creating it) is moved aside, bytes kept, and the
  job's note says so, so that its result links are null and its downloads 404.
"""
from __future__ import annotations

import logging
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from .results import set_aside_unreadable
from .settings import Settings
from .store import JobStore
from .worker import EXIT_INTERRUPTED

log = logging.getLogger("sphcore.service")
_ROOT = str(Path(__file__).resolve().parent.parent)  # so `python -m service.worker` imports this package


@dataclass
class _Running:
    job_id: str
    attempt: int
    proc: subprocess.Popen
    log_path: Path
    cancel_seen: Optional[float] = None
    settle_failed: bool = False     # its end could not be recorded yet (logged once; retried every tick)


def _signal_name(rc: int) -> str:
    try:
        return signal.Signals(-rc).name
    except ValueError:
        return f"signal {-rc}"


def _tail(path: Path, n: int = 800) -> str:
    try:
        data = path.read_bytes()[-n:]
    except OSError:
        return ""
    return data.decode("utf-8", "replace").strip()


def _is_worker_of(pid: int, job_id: str) -> bool:
    try:
        import psutil

        cmd = psutil.Process(pid).cmdline()
    except Exception:
        return False
    return "service.worker" in cmd and job_id in cmd


def _alive(pid: int) -> bool:
    """True while the process exists and is not a zombie (an orphan's zombie may linger unreaped)."""
    try:
        import psutil

        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except ImportError:  # pragma: no cover - psutil is a dependency
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    except Exception:  # NoSuchProcess -> gone; AccessDenied -> not ours to wait for
        return False


def _wait_gone(pid: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return False


def _last_frame(path: Path) -> Optional[tuple[int, float]]:
    """(step, time) of the last frame of a dead worker's results file, or None (no file, none readable)."""
    if not path.is_file():
        return None
    try:
        import sphcore

        res = sphcore.load(path)
        if len(res) == 0:
            return None
        fr = res.frame(-1)
        return int(fr.step), float(fr.time)
    except Exception:   # (a file the kill left unreadable: the results check sets it aside)
        return None


class Supervisor:
    def __init__(self, settings: Settings, store: JobStore):
        self.settings = settings
        self.store = store
        self._running: dict[str, _Running] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    # ---------------------------------------------------------------- lifecycle
    def recover(self):
        """Called once at startup, before serving: settle jobs left 'running' by a previous server."""
        for row in self.store.running():
            pid = row["worker_pid"]
            if pid and _is_worker_of(pid, row["id"]):
                log.warning("job %s: stopping orphaned worker %s", row["id"], pid)
                try:
                    os.kill(pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
                if not _wait_gone(pid, self.settings.shutdown_grace) and _is_worker_of(pid, row["id"]):
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    _wait_gone(pid, 5.0)
            if self.store.interrupt(row["id"], None, "server stopped while the job was running",
                                    self.settings.requeue_interrupted):
                self._check_results(row["id"])

    def start(self):
        self._thread = threading.Thread(target=self._loop, name="sphcore-supervisor", daemon=True)
        self._thread.start()

    def wake(self):
        self._wake.set()

    def stop(self):
        """Stop taking jobs; ask running workers to finish their files; mark their jobs interrupted."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self.settings.shutdown_grace + 30)

    @property
    def n_running(self) -> int:
        return len(self._running)

    def has_worker(self, job_id: str) -> bool:
        """True while this job's worker process has not been reaped (its row may say done already)."""
        return job_id in self._running

    # ---------------------------------------------------------------- loop (one thread owns the workers)
    def _loop(self):
        while not self._stop.is_set():
            try:
                self._reap()
                while len(self._running) < self.settings.max_concurrent and not self._stop.is_set():
                    claim = self.store.claim_next()
                    if claim is None:
                        break
                    self._launch(*claim)
            except Exception:  # never let the supervisor die; retry on the next tick
                log.exception("supervisor tick failed")
            self._wake.wait(self.settings.poll_interval)
            self._wake.clear()
        try:
            self._shutdown_workers()
        except Exception:
            log.exception("supervisor shutdown failed")
        self.store.close()

    def _launch(self, job_id: str, attempt: int):
        try:
            self._spawn(job_id, attempt)
        except Exception as exc:  # e.g. the data directory is not writable: the job fails, the loop goes on
            log.exception("job %s: could not start its worker", job_id)
            self.store.finish(job_id, attempt, "failed",
                              error={"reason": f"could not start the worker: {type(exc).__name__}: {exc}"})

    def _spawn(self, job_id: str, attempt: int):
        d = self.settings.job_dir(job_id)
        d.mkdir(parents=True, exist_ok=True)
        out = d / "out.h5"  # a re-queued job's old file stays: the worker resumes from it or replaces it
        row = self.store.get(job_id)
        threads = int(row["options"]["threads"]) if row else 1
        log_path = d / "worker.log"
        env = dict(os.environ)
        env["OMP_NUM_THREADS"] = str(threads)
        env["PYTHONPATH"] = _ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        cmd = [sys.executable, "-m", "service.worker", "--db", str(self.store.path), "--job", job_id,
               "--attempt", str(attempt), "--parent", str(os.getpid()), "--out", str(out),
               "--progress-interval", str(self.settings.progress_interval),
               "--checkpoint-every", str(self.settings.checkpoint_every or 0)]
        with open(log_path, "ab") as logf:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True, close_fds=True)
        self.store.set_worker_pid(job_id, attempt, proc.pid)
        self._running[job_id] = _Running(job_id, attempt, proc, log_path)
        log.info("job %s: started worker %s (attempt %s)", job_id, proc.pid, attempt)

    def _reap(self):
        for job_id, r in list(self._running.items()):
            rc = r.proc.poll()
            if rc is None:
                self._escalate_cancel(r)
                continue
            # the worker is forgotten only once its job's final state is recorded: a store write that fails
            # (disk full, database locked) is retried on the next tick (was: the job stayed 'running' for good);
            # the other workers are reaped meanwhile, and the failure is logged once per job
            try:
                self._settle(job_id, r, rc)
            except (sqlite3.Error, OSError) as exc:   # the store's: kept for the next tick (a bug propagates)
                if not r.settle_failed:
                    log.warning("job %s: its end (worker exit %s) could not be recorded yet: %s; retrying",
                                job_id, rc, exc)
                    r.settle_failed = True
                continue
            del self._running[job_id]

    def _settle(self, job_id: str, r: _Running, rc: int):
        """Record the end of a worker that exited without recording a final state (a no-op when it did)."""
        if rc == EXIT_INTERRUPTED:  # SIGTERM from outside, or the row was taken away from it
            self.store.interrupt(job_id, r.attempt, "worker stopped before the end (SIGTERM)",
                                 self.settings.requeue_interrupted)
            self._check_results(job_id, retry=True)
            return
        if rc < 0:
            reason = f"worker process killed by signal {_signal_name(rc)}"
        else:
            reason = f"worker process exited with code {rc} without reporting a result"
            tail = _tail(r.log_path)
            if tail:
                reason += f"; log tail: {tail}"
        row = self.store.get(job_id)
        prog = (row or {}).get("progress") or {}
        step, time_ = prog.get("step"), prog.get("time")
        last = _last_frame(self.settings.job_dir(job_id) / "out.h5")
        if last is not None and (step is None or last[0] > step):
            # the file's last frame is later than the last progress report (made every progress_interval)
            step, time_ = last
        wrote = self.store.finish(job_id, r.attempt, "failed",
                                  error={"reason": reason, "step": step, "time": time_})
        if wrote or rc != 0:    # (an exit 0 whose worker recorded its own final state is a normal end)
            self._check_results(job_id, retry=True)

    def _check_results(self, job_id: str, retry: bool = False):
        """After an abnormal worker end: a job now stopped for good (not re-queued) whose out.h5 cannot be
        read has the file moved aside and a line in its note (service.results).  Idempotent: with ``retry``
        a store error propagates, and the settle that failed is repeated on the next tick; otherwise any
        failure is logged (the job's state is recorded already)."""
        try:
            set_aside_unreadable(self.settings, self.store, job_id)
        except (sqlite3.Error, OSError):
            if retry:
                raise
            log.exception("job %s: results check failed", job_id)
        except Exception:
            log.exception("job %s: results check failed", job_id)

    def _escalate_cancel(self, r: _Running):
        """A worker that ignores a user's cancel for cancel_grace seconds (hung in a kernel) is killed."""
        flag, mine = self.store.poll(r.job_id, r.attempt)
        if flag != "user" or not mine:
            return
        t = time.monotonic()
        if r.cancel_seen is None:
            r.cancel_seen = t
        elif t - r.cancel_seen > self.settings.cancel_grace:
            log.warning("job %s: worker %s ignored the cancel for %.0f s, killing it", r.job_id, r.proc.pid,
                        t - r.cancel_seen)
            r.proc.kill()
            r.proc.wait(timeout=10)
            del self._running[r.job_id]
            self.store.finish(r.job_id, r.attempt, "cancelled",
                              note=f"worker killed: it did not stop within cancel_grace={self.settings.cancel_grace} s")
            self._check_results(r.job_id)

    def _shutdown_workers(self):
        if not self._running:
            return
        for r in self._running.values():
            self.store.request_stop(r.job_id, r.attempt)
            try:
                r.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + self.settings.shutdown_grace
        while self._running and time.monotonic() < deadline:
            if all(r.proc.poll() is not None for r in self._running.values()):
                break
            time.sleep(0.05)
        for r in self._running.values():
            if r.proc.poll() is None:
                log.warning("job %s: worker %s did not stop in time, killing it", r.job_id, r.proc.pid)
                r.proc.kill()
                r.proc.wait(timeout=10)
        # jobs whose worker recorded a final state are left alone; the others become interrupted / queued
        for r in list(self._running.values()):
            rc = r.proc.poll()
            del self._running[r.job_id]
            if self.store.interrupt(r.job_id, r.attempt, "server shutdown while the job was running",
                                    self.settings.requeue_interrupted) or rc != 0:
                self._check_results(r.job_id)
