"""Helpers and fixtures for the job-service tests: a real uvicorn server in a subprocess on a free
127.0.0.1 port with a temporary data directory, always terminated (and its workers reaped) at teardown.

Import the fixtures into a test module with ``from service_fixtures import *  # noqa``.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parent.parent
TERMINAL = ("done", "failed", "cancelled", "interrupted")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dam(t_end=0.05, dx=0.05, **run) -> dict:
    """A tiny 2D dam break (~220 particles) as a Scene JSON object."""
    import sphcore

    scene = sphcore.scenes.dam_break(dim=2, dx=dx, t_end=t_end)
    if run:
        scene = scene.with_run(**run)
    return json.loads(scene.model_dump_json())


class Server:
    """``python -m service`` on 127.0.0.1:<free port>; settings through SPHCORE_* variables."""

    def __init__(self, data_dir: Path, **settings):
        self.data_dir = Path(data_dir)
        self.settings = {"threads_per_job": 1, "poll_interval": 0.05, "progress_interval": 0.1,
                         "shutdown_grace": 10, **settings}
        self.proc: subprocess.Popen | None = None
        self.port = None
        self.client: httpx.Client | None = None
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30.0) -> "Server":
        assert self.proc is None
        self.port = free_port()
        env = dict(os.environ)
        for k, v in self.settings.items():
            env[f"SPHCORE_{k.upper()}"] = str(v)
        env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["OMP_NUM_THREADS"] = "1"
        self.starts += 1
        self.log_path = self.data_dir.parent / f"{self.data_dir.name}-server-{self.starts}-{self.port}.log"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port),
                 "--data-dir", str(self.data_dir)], cwd=str(ROOT), env=env, stdout=log, stderr=subprocess.STDOUT)
        self.client = httpx.Client(base_url=self.url, timeout=30.0)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if self.client.get("/health").status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop(signal.SIGKILL)
        raise RuntimeError(f"server did not come up in {timeout} s:\n{self.log()}")

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-4000:]
        except OSError:
            return ""

    def stop(self, sig=signal.SIGTERM, timeout: float = 30.0) -> int | None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.proc is None:
            return None
        proc, self.proc = self.proc, None
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        return proc.returncode

    def restart(self, sig=signal.SIGTERM) -> "Server":
        self.stop(sig)
        return self.start()

    # ------------------------------------------------------------------ helpers
    def submit(self, scene=None, expect=202, **options) -> dict:
        r = self.client.post("/jobs", json={"scene": scene if scene is not None else dam(), **options})
        assert r.status_code == expect, (r.status_code, r.text)
        return r.json()

    def job(self, job_id) -> dict:
        r = self.client.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        return r.json()

    def wait(self, job_id, until=TERMINAL, timeout: float = 60.0, check=None) -> dict:
        """Poll a job until its status is in ``until`` (or ``check(job)`` is true)."""
        deadline = time.monotonic() + timeout
        job = None
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if check(job) if check is not None else job["status"] in until:
                return job
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} did not reach {until} in {timeout} s: {job}\n{self.log()}")

    def kill_workers(self):
        """Teardown hygiene: SIGKILL any worker process still recorded as running in the store."""
        db = self.data_dir / "jobs.sqlite"
        if not db.exists():
            return
        try:
            import psutil

            with sqlite3.connect(db, timeout=10) as c:
                rows = c.execute("SELECT id, worker_pid FROM jobs WHERE worker_pid IS NOT NULL").fetchall()
            for job_id, pid in rows:
                try:
                    p = psutil.Process(pid)
                    if job_id in p.cmdline():
                        p.kill()
                except (psutil.Error, OSError):
                    pass
        except Exception:
            pass


@pytest.fixture
def make_server(tmp_path):
    """Factory: ``make_server(**settings)`` -> started Server; all are stopped at teardown."""
    servers = []

    def make(name="data", **settings):
        s = Server(tmp_path / name, **settings)
        servers.append(s)
        return s.start()

    yield make
    for s in servers:
        s.stop(signal.SIGTERM, timeout=20)
        s.kill_workers()


@pytest.fixture
def server(make_server):
    return make_server()
