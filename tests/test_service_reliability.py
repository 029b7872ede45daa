"""Job service reliability: restarts (SIGTERM / SIGKILL of the server), worker crashes, divergence,
concurrent submissions.  Real uvicorn server in a subprocess; every wait is bounded."""
from __future__ import annotations

import json
import os
import signal
import threading

import h5py
import httpx
import pytest

from service_fixtures import dam, make_server  # noqa: F401  (fixtures)

pytestmark = pytest.mark.slow
LONG = 20.0  # s of simulated time: ~50k steps, far longer than any test waits


def _running(server, job_id, timeout=30):
    return server.wait(job_id, timeout=timeout,
                       check=lambda j: j["status"] == "running" and j["worker_pid"] and j["progress"]
                       and j["progress"]["step"] > 0 and j["progress"]["time"] > 0.02)


def _frames(server, job_id, tmp_path) -> int:
    r = server.client.get(f"/jobs/{job_id}/result")
    assert r.status_code == 200, r.text
    p = tmp_path / f"{job_id}.h5"
    p.write_bytes(r.content)
    with h5py.File(p, "r") as f:
        return len(f["frames"])


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_restart_keeps_jobs(make_server, tmp_path, sig):
    s = make_server()
    a = s.submit(dam(t_end=LONG), every=0.01)
    b = s.submit(dam(t_end=0.05))
    c = s.submit(dam(t_end=0.05))
    a_run = _running(s, a["id"])
    assert s.job(b["id"])["status"] == "queued"
    s.stop(sig)
    s.start()
    a_after = s.job(a["id"])
    assert a_after["status"] == "interrupted", a_after
    assert "server" in a_after["error"]["reason"]
    assert a_after["error"]["step"] >= a_run["progress"]["step"]
    for j in (b, c):
        assert s.wait(j["id"], timeout=60)["status"] == "done"
    assert _frames(s, a["id"], tmp_path) >= 1  # the partial file of the interrupted run is readable
    assert s.client.get("/jobs").json()["total"] == 3


def test_requeue_interrupted(make_server):
    s = make_server(requeue_interrupted=True)
    a = s.submit(dam(t_end=1.0), every=0.1)
    _running(s, a["id"], timeout=30)
    s.stop(signal.SIGKILL)
    s.start()
    end = s.wait(a["id"], timeout=90)
    assert end["status"] == "done" and end["attempt"] == 2, end
    assert "re-queued" in end["note"]
    assert end["progress"]["fraction"] == pytest.approx(1.0)


def test_worker_sigkill_fails_job_and_next_runs(make_server, tmp_path):
    s = make_server()
    a = s.submit(dam(t_end=LONG), every=0.01)
    b = s.submit(dam(t_end=0.05))
    pid = _running(s, a["id"])["worker_pid"]
    os.kill(pid, signal.SIGKILL)
    a_end = s.wait(a["id"], timeout=30)
    assert a_end["status"] == "failed" and "SIGKILL" in a_end["error"]["reason"], a_end
    assert a_end["error"]["step"] > 0
    assert s.wait(b["id"], timeout=60)["status"] == "done"
    assert s.client.get("/health").json()["ok"] is True
    assert _frames(s, a["id"], tmp_path) >= 1  # frames up to the crash stay downloadable
    # the worker died before writing the XDMF sidecar: served all the same (written on demand)
    assert a_end["result"]["xmf"] == f"/jobs/{a['id']}/result.xmf"
    r = s.client.get(a_end["result"]["xmf"])
    assert r.status_code == 200 and f"{a['id']}.h5:/frames/000000/x" in r.text, r.text


def test_divergence_fails_with_step_time_reason(make_server, tmp_path):
    s = make_server()
    j = s.submit(dam(t_end=50.0, dt=1.0), every=1.0)
    end = s.wait(j["id"], timeout=60)
    assert end["status"] == "failed", end
    err = end["error"]
    assert "diverged" in err["reason"] and err["step"] >= 1 and err["time"] > 0
    assert _frames(s, j["id"], tmp_path) >= 1


def test_200_concurrent_submissions(make_server):
    s = make_server(max_queued=40)
    body = json.dumps({"scene": dam(t_end=LONG)}).encode()
    results = [None] * 200
    barrier = threading.Barrier(50)
    # one client shared by all threads (httpx.Client is thread-safe), one connection per thread
    client = httpx.Client(base_url=s.url, timeout=60,
                          limits=httpx.Limits(max_connections=200, max_keepalive_connections=200))

    def submit(k):
        if k < 50:
            barrier.wait(timeout=30)
        try:
            r = client.post("/jobs", content=body, headers={"content-type": "application/json"})
            results[k] = (r.status_code, r.json())
        except httpx.HTTPError as exc:  # a transport error would be a lost request: fail below
            results[k] = (None, repr(exc))

    threads = [threading.Thread(target=submit, args=(k,)) for k in range(200)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    client.close()
    assert all(r is not None for r in results)
    codes = [r[0] for r in results]
    assert set(codes) <= {202, 429, 503}, sorted(set(map(str, codes)))
    accepted = [r[1]["id"] for r in results if r[0] == 202]
    assert len(accepted) == len(set(accepted))
    assert 40 <= len(accepted) <= 40 + 4, len(accepted)  # max_queued plus the few the supervisor started
    assert codes.count(429) + codes.count(503) == 200 - len(accepted)
    listed = s.client.get("/jobs", params={"limit": 1000}).json()
    assert listed["total"] == len(accepted)
    assert {j["id"] for j in listed["jobs"]} == set(accepted)
    for jid in accepted:
        assert s.client.delete(f"/jobs/{jid}").status_code == 200
    for jid in accepted:
        assert s.wait(jid, timeout=30)["status"] == "cancelled"


def test_max_concurrent_two(make_server):
    s = make_server(max_concurrent=2)
    a = s.submit(dam(t_end=LONG))
    b = s.submit(dam(t_end=LONG))
    c = s.submit(dam(t_end=0.05))
    pa, pb = _running(s, a["id"])["worker_pid"], _running(s, b["id"])["worker_pid"]
    assert pa != pb and s.job(c["id"])["status"] == "queued"
    assert s.client.get("/health").json()["running"] == 2
    s.client.delete(f"/jobs/{a['id']}")
    assert s.wait(a["id"], timeout=30)["status"] == "cancelled"
    assert s.wait(c["id"], timeout=60)["status"] == "done"
    s.client.delete(f"/jobs/{b['id']}")
    assert s.wait(b["id"], timeout=30)["status"] == "cancelled"


def test_restart_stops_orphaned_worker(make_server):
    """A worker that outlived its server (here a stand-in process whose command line names the job) is
    stopped before the restarted server settles the job, so two workers never write one file."""
    import sqlite3
    import subprocess
    import sys

    s = make_server()
    a = s.submit(dam(t_end=LONG))
    _running(s, a["id"])
    s.stop(signal.SIGKILL)
    orphan = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", "service.worker", a["id"]])
    try:
        with sqlite3.connect(s.data_dir / "jobs.sqlite", timeout=30) as c:
            c.execute("UPDATE jobs SET worker_pid = ? WHERE id = ?", (orphan.pid, a["id"]))
        s.start()
        assert orphan.wait(timeout=30) == -signal.SIGTERM
        assert s.job(a["id"])["status"] == "interrupted"
    finally:
        if orphan.poll() is None:
            orphan.kill()
            orphan.wait()
