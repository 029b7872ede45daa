"""Job service, quick end-to-end: a real uvicorn server in a subprocess, talked to over HTTP."""
from __future__ import annotations

import json
import time

import h5py
import pytest

from service_fixtures import dam, make_server, server  # noqa: F401  (fixtures)

MODULES = {"neighbour", "interaction", "update", "output"}


def test_submit_run_download(server, tmp_path):
    job = server.submit(dam(t_end=0.05), every=0.01, threads=1)
    assert job["status"] in ("queued", "running")
    assert len(job["id"]) == 32 and job["n_particles"] > 100
    assert job["options"]["t_end"] == 0.05 and job["options"]["every"] == 0.01
    assert job["options"]["threads"] == 1 and job["options"]["strategy"] == "reftable"

    done = server.wait(job["id"], timeout=60)
    assert done["status"] == "done", done
    assert MODULES <= set(done["timings"]), done["timings"]
    assert done["timings"]["neighbour"] > 0
    assert done["progress"]["fraction"] == pytest.approx(1.0)
    assert done["progress"]["time"] >= 0.05 and done["progress"]["step"] > 0
    assert done["error"] is None and done["worker_pid"] is None
    assert done["result"]["h5"] == f"/jobs/{job['id']}/result"

    r = server.client.get(done["result"]["h5"])
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-hdf5"
    path = tmp_path / "dl.h5"
    path.write_bytes(r.content)
    with h5py.File(path, "r") as f:
        assert len(f["frames"]) >= 5
        last = f["frames"][sorted(f["frames"])[-1]]
        assert last["x"].shape == (job["n_particles"], 2)

    r = server.client.get(done["result"]["xmf"])
    assert r.status_code == 200 and "<Xdmf" in r.text and f"{job['id']}.h5:" in r.text
    # a sidecar the worker never wrote (it was SIGKILLed before closing its file) is written on demand
    xmf = server.data_dir / "jobs" / job["id"] / "out.xmf"
    xmf.unlink()
    assert server.job(job["id"])["result"]["xmf"] == f"/jobs/{job['id']}/result.xmf"
    again = server.client.get(f"/jobs/{job['id']}/result.xmf")
    assert again.status_code == 200 and again.text == r.text and xmf.is_file()
    assert sorted(p.name for p in xmf.parent.iterdir()) == ["out.h5", "out.xmf", "worker.log"]

    listed = server.client.get("/jobs", params={"status": "done"}).json()
    assert job["id"] in [j["id"] for j in listed["jobs"]] and listed["total"] >= 1


def test_get_routes_answer_head_and_the_result_answers_conditional_requests(server):
    """HEAD was a 405 on every route (curl -I, wget --spider, download managers ask for a result's size and
    date first), and a download with If-None-Match / If-Modified-Since was sent whole again: now HEAD gives
    GET's status and headers with no body, and a result that has not changed is a 304."""
    job = server.submit(dam(t_end=0.01), threads=1)
    assert server.wait(job["id"], timeout=60)["status"] == "done"
    c = server.client
    size = (server.data_dir / "jobs" / job["id"] / "out.h5").stat().st_size
    for path in ("/health", "/scenes", "/jobs", f"/jobs/{job['id']}", f"/jobs/{job['id']}/result",
                 f"/jobs/{job['id']}/result.xmf"):
        get, head = c.get(path), c.head(path)
        assert head.status_code == get.status_code == 200, (path, head.status_code)
        assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"], path
        assert int(head.headers["content-length"]) == len(get.content), path
    assert int(c.head(f"/jobs/{job['id']}/result").headers["content-length"]) == size
    assert c.head("/jobs/" + "0" * 32).status_code == 404 and c.head("/nosuch").status_code == 404
    assert c.request("PUT", f"/jobs/{job['id']}").status_code == 405
    assert not any("head" in ops for ops in c.get("/openapi.json").json()["paths"].values())   # one GET each

    url = f"/jobs/{job['id']}/result"
    first = c.get(url)
    etag, modified = first.headers["etag"], first.headers["last-modified"]
    for headers in ({"if-none-match": etag}, {"if-none-match": f'"other", W/{etag}'}, {"if-none-match": "*"},
                    {"if-modified-since": modified}):
        r = c.get(url, headers=headers)
        assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == etag, headers
    for headers in ({"if-none-match": '"other"'}, {"if-modified-since": "Mon, 01 Jan 2001 00:00:00 GMT"},
                    {"if-none-match": '"other"', "if-modified-since": modified},   # the tag decides
                    {"if-modified-since": "yesterday"}):
        r = c.get(url, headers=headers)
        assert r.status_code == 200 and r.content == first.content, headers
    part = c.get(url, headers={"range": "bytes=0-7"})
    assert part.status_code == 206 and part.content == first.content[:8] == b"\x89HDF\r\n\x1a\n"
    outside = c.get(url, headers={"range": f"bytes={size + 10}-{size + 20}"})
    assert outside.status_code == 416                                          # (documented: test_info_endpoints)


def test_info_endpoints(server):
    h = server.client.get("/health").json()
    assert h["ok"] is True and h["version"] and "openmp" in h["openmp"] and h["queue_length"] == 0
    scenes = server.client.get("/scenes").json()
    names = {s["name"]: s for s in scenes}
    assert "dam_break" in names and "dx" in names["dam_break"]["params"] and names["dam_break"]["doc"]
    for info in scenes:     # every parameter with its default, its limits in words and its schema
        assert set(info["limits"]) == set(info["params"]) == set(info["params_schema"]["properties"]), info["name"]
    assert names["periodic_box"]["limits"]["n_side"] == "int >= 1"
    assert names["periodic_box"]["params_schema"]["properties"]["jitter"]["exclusiveMaximum"] == 1
    assert server.client.get("/docs").status_code == 200
    paths = server.client.get("/openapi.json").json()["paths"]
    assert "/jobs" in paths
    # the documented response types are what is served (the XDMF was also documented as JSON)
    for path, media in (("/jobs/{job_id}/result", "application/x-hdf5"),
                        ("/jobs/{job_id}/result.xmf", "application/xml"),
                        ("/jobs/{job_id}", "application/json"), ("/jobs/{job_id}/gauges", "application/json")):
        assert list(paths[path]["get"]["responses"]["200"]["content"]) == [media], (path, paths[path]["get"])
    job = paths["/jobs/{job_id}"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert job == {"$ref": "#/components/schemas/Job"}
    for path, ops in paths.items():     # the store's errors (service/errors.py) on every job route
        if path.startswith("/jobs"):
            for op in ops.values():
                assert {"503", "507"} <= set(op["responses"]), (path, op["responses"].keys())
    # the statuses a client must handle are documented, and a retryable one with its Retry-After header
    assert {"200", "206", "304", "416"} <= set(paths["/jobs/{job_id}/result"]["get"]["responses"])
    for path, method, status in (("/jobs", "post", "429"), ("/jobs", "post", "503"),
                                 ("/jobs/{job_id}", "delete", "409"), ("/jobs/{job_id}", "get", "503")):
        assert "Retry-After" in paths[path][method]["responses"][status].get("headers", {}), (path, method, status)
    comps = server.client.get("/openapi.json").json()["components"]["schemas"]
    assert {"n_excluded", "n_particles"} <= set(comps["Job"]["properties"])
    assert "n_excluded" in comps["Progress"]["properties"]


def _detail(r):
    return json.dumps(r.json()["detail"])


def test_bad_input_is_4xx(make_server):
    s = make_server(max_particles=1000, max_steps=5000, max_body_bytes=64 * 1024)
    c = s.client
    # malformed JSON, unknown fields, out-of-range values -> 422 naming the field
    r = c.post("/jobs", content=b'{"scene": ', headers={"content-type": "application/json"})
    assert r.status_code == 422 and "json" in _detail(r).lower()
    r = c.post("/jobs", json={"scene": dam(), "colour": "red"})
    assert r.status_code == 422 and "colour" in _detail(r)
    bad = dam()
    bad["h"] = -1.0
    r = c.post("/jobs", json={"scene": bad})
    assert r.status_code == 422 and '"h"' in _detail(r)
    r = c.post("/jobs", json={"scene": dam(), "strategy": "magic"})
    assert r.status_code == 422 and "strategy" in _detail(r)
    r = c.post("/jobs", json={"scene": dam(), "t_end": -1})
    assert r.status_code == 422 and "t_end" in _detail(r)
    # a boolean or a string is not a number (was: true accepted as 1, "5" as 5)
    for key, value in (("max_steps", True), ("threads", True), ("max_steps", "5"), ("t_end", True), ("every", "0.01")):
        r = c.post("/jobs", json={"scene": dam(), key: value})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", key], (key, value, r.text)
    bad = dam()
    bad["builder"]["params"] = {}
    r = c.post("/jobs", json={"scene": bad})
    assert r.status_code == 422 and "params" in _detail(r)
    for key, value, words in (("dx", float("inf"), ["builder.params: dx", "finite"]),
                              ("a", 5.0, ["builder.params: a = 5 must be <= tank_length"])):
        bad = dam()
        bad["builder"]["params"][key] = value
        r = c.post("/jobs", content=json.dumps({"scene": bad}).replace("Infinity", "1e999"),
                   headers={"content-type": "application/json"})
        assert r.status_code == 422 and all(w in _detail(r) for w in words), _detail(r)
    # explicit particles: every value checked at submission (was: accepted, then the job failed)
    import numpy as np
    import sphcore

    x = np.array([[0.25, 0.25], [0.35, 0.25], [0.25, 0.35], [0.35, 0.35]])
    good = json.loads(sphcore.scenes.from_arrays(x, h=0.13, dx=0.1, domain=([0, 0], [1, 1])).model_dump_json())
    for key, value, words in (("mass", [-1.0] * 4, ["particles.mass must be > 0"]),
                              ("v", [[1e999, 0.0]] * 4, ["particles.v must be finite"]),
                              ("kind", [7] * 4, ["particles.kind must be 0 (fluid) or 1 (wall)"])):
        bad = json.loads(json.dumps(good))
        bad["particles"][key] = value
        r = c.post("/jobs", content=json.dumps({"scene": bad}).replace("Infinity", "1e999"),
                   headers={"content-type": "application/json"})
        assert r.status_code == 422 and all(w in _detail(r) for w in words), _detail(r)
    # limits -> 422 naming the limit
    r = c.post("/jobs", json={"scene": dam(dx=0.01)})
    assert r.status_code == 422 and "max_particles=1000" in _detail(r), _detail(r)
    assert r.json()["detail"][0]["loc"] == ["body", "scene", "particles"]
    r = c.post("/jobs", json={"scene": dam(t_end=100.0)})
    assert r.status_code == 422 and "max_steps=5000" in _detail(r)
    r = c.post("/jobs", json={"scene": dam(), "max_steps": 10**6})
    assert r.status_code == 422 and "max_steps=5000" in _detail(r)
    r = c.post("/jobs", json={"scene": dam(), "every": 1e-9})
    assert r.status_code == 422 and "max_frames" in _detail(r)
    # oversized body -> 413, with and without Content-Length
    r = c.post("/jobs", content=b" " * (65 * 1024), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "max_body_bytes" in r.text

    def chunks():
        for _ in range(70):
            yield b" " * 1024

    r = c.post("/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    # unknown ids and path tricks -> 404
    for jid in ("0" * 32, "nope", "..", "..%2F..%2Fjobs.sqlite", "%2e%2e", "0" * 31 + "G"):
        for suffix in ("", "/result", "/result.xmf"):
            r = c.get(f"/jobs/{jid}{suffix}")
            assert r.status_code == 404, (jid, suffix, r.status_code)
        assert c.delete(f"/jobs/{jid}").status_code == 404
    assert c.get("/jobs/../jobs.sqlite").status_code == 404
    assert c.get("/jobs", params={"status": "bogus"}).status_code == 422
    assert c.get("/jobs", params={"limit": 0}).status_code == 422
    # nothing was queued by any of this
    assert c.get("/jobs").json()["total"] == 0


def test_cancel_queued_and_running(server, tmp_path):
    """Timings are reported while running; a queued job cancelled never starts; a running one stops at the
    next step and keeps its frames."""
    a = server.submit(dam(t_end=20.0), every=0.05, threads=1)
    b = server.submit(dam(t_end=0.05))
    running = server.wait(a["id"], timeout=30,
                          check=lambda j: j["status"] == "running" and j["progress"] and j["progress"]["step"] > 0
                          and j["timings"].get("neighbour", 0) > 0 and j["worker_pid"])
    assert MODULES <= set(running["timings"])
    assert running["progress"]["fraction"] < 1 and running["progress"]["eta"] is not None
    assert server.client.get(f"/jobs/{a['id']}/result").status_code == 409
    assert running["result"] == {"h5": None, "xmf": None}      # no links to downloads that are 409
    assert (server.data_dir / "jobs" / a["id"] / "out.h5").is_file()

    cb = server.client.delete(f"/jobs/{b['id']}")
    assert cb.status_code == 200 and cb.json()["status"] == "cancelled"
    ca = server.client.delete(f"/jobs/{a['id']}")
    assert ca.status_code == 200 and ca.json()["cancel_requested"] is True
    a_end = server.wait(a["id"], timeout=30)
    assert a_end["status"] == "cancelled", a_end
    assert a_end["result"] == {"h5": f"/jobs/{a['id']}/result", "xmf": f"/jobs/{a['id']}/result.xmf"}
    assert 0 < a_end["progress"]["time"] < 20.0 and MODULES <= set(a_end["timings"])
    assert a_end["progress"]["eta"] is None     # stopped: no time left to estimate (was: the last live ETA)
    r = server.client.get(f"/jobs/{a['id']}/result")
    assert r.status_code == 200
    (tmp_path / "a.h5").write_bytes(r.content)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert len(f["frames"]) >= 1

    b_end = server.job(b["id"])
    assert b_end["status"] == "cancelled" and b_end["started"] is None and b_end["attempt"] == 0
    assert server.client.get(f"/jobs/{b['id']}/result").status_code == 404
    # idempotent on finished jobs
    assert server.client.delete(f"/jobs/{b['id']}").json()["status"] == "cancelled"


def test_purge_forgets_a_stopped_job_and_its_files(server):
    """DELETE ?purge=true: a queued job is forgotten and never starts; a running one is 409 (cancel first);
    once stopped, its row and its directory go and every route of its id is a 404."""
    c = server.client
    a = server.submit(dam(t_end=20.0), every=0.05, threads=1)
    server.wait(a["id"], timeout=30, check=lambda j: j["status"] == "running" and j["progress"])
    b = server.submit(dam(t_end=0.05))
    r = c.delete(f"/jobs/{b['id']}", params={"purge": "true"})
    assert r.status_code == 200 and r.json()["id"] == b["id"] and r.json()["status"] == "queued"
    assert c.get(f"/jobs/{b['id']}").status_code == 404
    r = c.delete(f"/jobs/{a['id']}", params={"purge": "true"})
    assert r.status_code == 409 and "cancel it first" in r.json()["detail"], r.text
    assert server.job(a["id"])["status"] == "running"          # the refused purge changed nothing
    c.delete(f"/jobs/{a['id']}")
    assert server.wait(a["id"], timeout=30)["status"] == "cancelled"
    d = server.data_dir / "jobs" / a["id"]
    assert (d / "out.h5").is_file()
    deadline = time.monotonic() + 30
    while (r := c.delete(f"/jobs/{a['id']}", params={"purge": "true"})).status_code == 409:
        assert "still ending" in r.json()["detail"] and r.headers["retry-after"] == "1", r.text
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled" and r.json()["result"] == {"h5": None, "xmf": None}
    assert not d.exists() and not d.with_name(d.name + ".purged").exists()
    for suffix in ("", "/result", "/result.xmf", "/gauges?at=0.1,0.1"):
        assert c.get(f"/jobs/{a['id']}{suffix}").status_code == 404, suffix
    assert c.delete(f"/jobs/{a['id']}", params={"purge": "true"}).status_code == 404
    assert c.get("/jobs").json()["total"] == 0
    # the server goes on: a new job runs after the purges
    n = server.submit(dam(t_end=0.02))
    assert server.wait(n["id"], timeout=60)["status"] == "done"


def test_one_server_per_data_dir(server):
    from service_fixtures import Server

    other = Server(server.data_dir)
    with pytest.raises(RuntimeError, match="in use by another"):
        other.start(timeout=30)
    log = other.log()
    assert other.stop() == 2 and "Traceback" not in log, log    # one line, before uvicorn starts
    assert server.client.get("/health").status_code == 200


@pytest.mark.parametrize("env, args, words", [
    ({"SPHCORE_MAX_PARTICLES": "abc"}, [], ["SPHCORE_MAX_PARTICLES", "valid integer", "'abc'"]),
    ({"SPHCORE_MAX_CONCURRENT": "0"}, [], ["SPHCORE_MAX_CONCURRENT", "greater than or equal to 1"]),
    # (was accepted, and every POST /jobs was a 429 "queue full")
    ({"SPHCORE_MAX_QUEUED": "0"}, [], ["SPHCORE_MAX_QUEUED", "greater than or equal to 1", "'0'"]),
    ({"SPHCORE_SHUTDOWN_GRACE": "inf"}, [], ["SPHCORE_SHUTDOWN_GRACE", "finite number", "'inf'"]),
    ({}, ["--data-dir", "{tmp}/a_file"], ["data directory", "a_file", "Not a directory"]),
    # a damaged job store (was: a traceback from uvicorn's startup, exit code 3)
    ({}, ["--data-dir", "{tmp}/bad_db"], ["job store", "bad_db/jobs.sqlite", "file is not a database"]),
])
def test_a_bad_setting_stops_the_server_in_one_line_naming_it(tmp_path, env, args, words):
    import os
    import subprocess
    import sys

    from service_fixtures import ROOT

    (tmp_path / "a_file").write_text("")
    (tmp_path / "bad_db").mkdir()
    (tmp_path / "bad_db" / "jobs.sqlite").write_bytes(b"not a database, " * 512)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args] or ["--data-dir", str(tmp_path / "data")]
    for cmd in ([sys.executable, "-m", "service"], [sys.executable, "-m", "sphcore", "serve"]):
        r = subprocess.run(cmd + ["--port", "1"] + args, cwd=str(ROOT), capture_output=True, text=True,
                           timeout=60, env={**os.environ, **env})
        assert r.returncode == 2, (r.returncode, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and all(w in lines[0] for w in words), r.stderr


def test_gauges_are_served_as_the_file_reads_them(server, tmp_path):
    """GET /jobs/{id}/gauges returns, frame by frame, what Result.probe gives on the downloaded file (JSON
    null where a gauge is dry); bad gauges are 422 naming the query parameter."""
    import numpy as np

    import sphcore

    job = server.submit(dam(t_end=0.03), every=0.01, threads=1)
    assert server.wait(job["id"], timeout=60)["status"] == "done"
    url = f"/jobs/{job['id']}/gauges"
    r = server.client.get(url, params=[("at", "0.05,0.05"), ("at", "0.9,0.6"), ("field", "p"), ("field", "v"),
                                       ("height", "0.1"), ("frames", "1:")])
    assert r.status_code == 200, r.text
    g = r.json()
    assert g["columns"][:3] == ["t", "p@(0.05,0.05)", "p@(0.9,0.6)"] and g["columns"][-1] == "height@(0.1)"
    path = tmp_path / "dl.h5"
    path.write_bytes(server.client.get(f"/jobs/{job['id']}/result").content)
    res = sphcore.load(path)
    s = res.probe([[0.05, 0.05], [0.9, 0.6]], ("p", "v"), heights=[0.1], frames=range(1, len(res)))
    want = np.column_stack([s["t"], s["p"], s["v"].reshape(len(s["t"]), -1), s["support"], s["height"]])
    got = np.array([[np.nan if v is None else v for v in row] for row in g["rows"]])
    assert got.shape == want.shape == (len(res) - 1, 10)
    assert np.allclose(got, want, rtol=1e-12, equal_nan=True)
    assert np.isnan(got[:, 2]).all()                    # (0.9, 0.6) is above the water: null
    bad = [([("at", "0.1")], "at"), ([("at", "x,1")], "at"), ([("at", "0.1,9")], "at"), ([("height", "9")], "height"),
           ([], "at"), ([("at", "0.1,0.1"), ("field", "T")], "field"), ([("at", "0.1,0.1"), ("frames", "99")], "frames"),
           ([("at", "0.1,0.1"), ("frames", "a:b")], "frames"), ([("at", "0.1,0.1"), ("kinds", "walls")], "kinds")]
    for params, name in bad:
        r = server.client.get(url, params=params)
        assert r.status_code == 422, (params, r.text)
        assert r.json()["detail"][0]["loc"] == ["query", name], (params, r.text)
        assert r.json()["detail"][0]["msg"].startswith(name) or name in ("at", "frames", "height"), r.text
    assert server.client.get("/jobs/nope/gauges", params={"at": "0.1,0.1"}).status_code == 404
    # a frame with non-finite positions (as a diverged run's last frame has): the gauges read its other
    # particles (sphcore.probe leaves those out), the other frames as before (was: 422 blaming the `at`
    # gauge with scipy's "data must be finite")
    params = [("at", "0.05,0.05"), ("height", "0.1")]
    before = server.client.get(url, params=params).json()["rows"]
    with h5py.File(server.data_dir / "jobs" / job["id"] / "out.h5", "a") as f:
        f["frames"][sorted(f["frames"])[-1]]["x"][0, 0] = np.nan
    r = server.client.get(url, params=params)
    assert r.status_code == 200, r.text
    after = r.json()["rows"]
    assert after[:-1] == before[:-1] and after[-1][0] == before[-1][0], (before, after)
    assert all(v is not None for v in after[-1]), after[-1]
    for params, name in (([("at", "0.1,9")], "at"), ([("height", "9")], "height")):   # still the gauges' 422
        r = server.client.get(url, params=params)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", name], r.text
    # a damaged file (a frame's dataset deleted) is a 404 like a truncated one (was: 500 KeyError)
    with h5py.File(server.data_dir / "jobs" / job["id"] / "out.h5", "a") as f:
        del f["frames/000001/p"]
    r = server.client.get(url, params={"at": "0.05,0.05"})
    assert r.status_code == 404 and "no readable results" in r.text, r.text


def test_gauge_requests_are_bounded_by_the_settings(make_server):
    s = make_server(max_gauges=2, max_gauge_work=500)
    job = s.submit(dam(t_end=0.02), every=0.01, threads=1)
    assert s.wait(job["id"], timeout=60)["status"] == "done"
    url = f"/jobs/{job['id']}/gauges"
    r = s.client.get(url, params=[("at", "0.1,0.1")] * 3)
    assert r.status_code == 422 and "max_gauges=2" in r.text
    r = s.client.get(url, params={"at": "0.1,0.1"})             # every frame: over max_gauge_work
    assert r.status_code == 422 and "max_gauge_work=500" in r.text and r.json()["detail"][0]["loc"] == ["query", "frames"]
    r = s.client.get(url, params={"at": "0.1,0.1", "frames": "-1"})   # one frame is within it
    assert r.status_code == 200 and len(r.json()["rows"]) == 1


def test_checkpoint_every_zero_writes_no_checkpoints(make_server, tmp_path):
    """SPHCORE_CHECKPOINT_EVERY=0: none, the final one of a finished run included (was: one at the end);
    the default writes them (periodic and final)."""
    import sphcore

    for every, n_checkpoints in ((0, 0), (200, 1)):   # (the run is ~75 steps: only the final one)
        s = make_server(name=f"ck{every}", checkpoint_every=every)
        job = s.submit(dam(t_end=0.03), every=0.01, threads=1)
        assert s.wait(job["id"], timeout=60)["status"] == "done"
        path = tmp_path / f"ck{every}.h5"
        path.write_bytes(s.client.get(f"/jobs/{job['id']}/result").content)
        res = sphcore.load(path)
        assert len(res.checkpoints) == n_checkpoints, res.checkpoints
        if n_checkpoints:
            assert res.checkpoints[-1][1] == res.steps[-1]
        s.stop()


def _flyers_scene(t_end):
    """A 2D fluid block (100 particles) in a box periodic along x, and two particles shooting up and out
    through the top face within a few dozen steps: removed from the run (excluded), the block runs on."""
    import numpy as np

    import sphcore

    dx = 0.01
    g = (np.arange(10) + 0.5) * dx
    X, Y = np.meshgrid(g, g, indexing="ij")
    x = np.r_[np.c_[X.ravel(), Y.ravel()], [[0.03, 0.285], [0.07, 0.29]]]
    v = np.r_[np.zeros((100, 2)), [[0.0, 4.0], [0.0, 3.0]]]
    scene = sphcore.scenes.from_arrays(x, v=v, h=1.3 * dx, dx=dx, domain=([0.0, 0.0], [0.1, 0.3]), periodic=(0,),
                                       c0=20.0, t_end=t_end)
    return json.loads(scene.model_dump_json())


def test_the_job_counts_the_particles_excluded_from_the_run(server, tmp_path):
    """n_excluded (job and progress): the fluid particles that left the domain and were removed, live while
    running and final when done, as the results file's /excluded records them (was: not reported at all)."""
    import sphcore

    job = server.submit(_flyers_scene(0.01), every=0.002, threads=1)
    assert job["n_excluded"] is None                    # queued: no progress report yet
    done = server.wait(job["id"], timeout=60)
    assert done["status"] == "done", done
    assert done["n_excluded"] == done["progress"]["n_excluded"] == 2, done
    path = tmp_path / "ex.h5"
    path.write_bytes(server.client.get(done["result"]["h5"]).content)
    assert sphcore.load(path).summary()["excluded"] == 2
    # while running: the live count, from the worker's progress reports
    job = server.submit(_flyers_scene(50.0), every=0.5, threads=1)
    running = server.wait(job["id"], timeout=60, check=lambda j: j["status"] == "running" and j["progress"]
                          and j["progress"]["time"] > 0.005)
    assert running["n_excluded"] == running["progress"]["n_excluded"] == 2, running
    server.client.delete(f"/jobs/{job['id']}")
    end = server.wait(job["id"], timeout=30)
    assert end["status"] == "cancelled" and end["n_excluded"] == 2, end


def test_a_low_sound_speed_warning_reaches_the_job(server):
    """sphcore's CompressibilityWarning at set-up (c0 below 10 x the flow's speed) is in the job's progress,
    where an HTTP client sees it (was: only in worker.log); a scene without one has none."""
    low = dam(t_end=0.01)
    low["physics"]["c0"] = 3.0
    job = server.submit(low, every=0.005, threads=1)
    done = server.wait(job["id"], timeout=60)
    assert done["status"] in ("done", "failed"), done
    w = done["progress"]["warnings"]
    assert len(w) == 1 and w[0].startswith("physics.c0 = 3 m/s is below 10 x the flow's velocity scale"), w
    ok = server.wait(server.submit(dam(t_end=0.01), every=0.005, threads=1)["id"], timeout=60)
    assert ok["status"] == "done" and ok["progress"]["warnings"] == [], ok
    # float32 in a 1 km domain: the PrecisionWarning reaches the job too
    import numpy as np

    import sphcore

    xs = np.arange(0.005, 0.1, 0.01) + 500.0
    x = np.stack(np.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2)
    far = sphcore.scenes.from_arrays(x, v=np.full(x.shape, 0.05), h=0.013, dx=0.01,
                                     domain=((0, 0), (1000, 1000)), c0=10.0)
    job = server.submit(json.loads(far.model_dump_json()), t_end=0.001, every=0.001, threads=1, precision="float32")
    w = server.wait(job["id"], timeout=60)["progress"]["warnings"]
    assert len(w) == 1 and w[0].startswith("precision float32: positions"), w
    # a fixed run.dt above the adaptive step's acoustic bound: the TimeStepWarning too
    coarse = dam(t_end=0.01)
    coarse["run"]["dt"] = 4.0 * coarse["run"]["cfl"] * coarse["h"] / coarse["physics"]["c0"]
    w = server.wait(server.submit(coarse, every=0.005, threads=1)["id"], timeout=60)["progress"]["warnings"]
    assert len(w) == 1 and w[0].startswith("run.dt = ") and "acoustic bound" in w[0], w


def test_the_particle_count_is_the_runs_once_it_started(server, tmp_path):
    """n_particles is estimated from the builder's parameters at submission (640 for this scene) and is the
    built scene's exact count (690) once the job has started (was: the estimate for good)."""
    import sphcore

    job = server.submit(dam(t_end=0.002, dx=0.02), every=0.001, threads=1)
    done = server.wait(job["id"], timeout=60)
    assert done["status"] == "done", done
    exact = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.02), threads=1).n_initial
    assert done["n_particles"] == exact
    path = tmp_path / "r.h5"
    path.write_bytes(server.client.get(done["result"]["h5"]).content)
    with h5py.File(path, "r") as f:
        assert f["frames"][sorted(f["frames"])[-1]]["x"].shape[0] == exact


def test_a_port_in_use_stops_the_server_before_any_job_starts(server, tmp_path):
    """A second server on the first one's port: one line and exit 2, and its own queued job is still queued
    with no attempt used (the supervisor started before uvicorn failed to bind: it launched the job, then
    killed it, one attempt used per failed start)."""
    import subprocess
    import sys

    from service.store import JobStore

    data = tmp_path / "other"
    store = JobStore(data / "jobs.sqlite")
    job = store.submit(scene_name="dam_break", n_particles=1, scene_json=json.dumps(dam()),
                       options={"t_end": 0.05, "every": 0.01, "threads": 1, "strategy": "reftable",
                                "precision": "float64"}, max_queued=10)
    r = subprocess.run([sys.executable, "-m", "service", "--port", str(server.port), "--data-dir", str(data)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot listen there" in r.stderr and str(server.port) in r.stderr, r.stderr
    row = store.get(job["id"])
    assert row["status"] == "queued" and row["attempt"] == 0 and row["started"] is None, row
    r = subprocess.run([sys.executable, "-m", "service", "--port", "99999", "--data-dir", str(data)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--port: must be a whole number in [0, 65535]" in r.stderr, r.stderr


def test_a_job_from_a_builders_name_and_parameters(server):
    """POST /jobs {"builder": {"name", "params"}}: the server makes the scene (a client without sphcore can
    run the builders GET /scenes lists; a {"scene": {"builder": ...}} was a 422 for the missing domain, h, dx
    and physics).  Bad names and parameters are 422s naming them; the particle limit holds."""
    import sphcore

    c = server.client
    r = c.post("/jobs", json={"builder": {"name": "dam_break", "params": {"dim": 2, "dx": 0.05}}, "t_end": 0.02,
                              "every": 0.01, "threads": 1})
    assert r.status_code == 202, r.text
    done = server.wait(r.json()["id"], timeout=60)
    assert done["status"] == "done" and done["scene_name"] == "dam_break", done
    got = sphcore.load(server.data_dir / "jobs" / done["id"] / "out.h5").scene.model_dump()
    want = sphcore.scenes.dam_break(dim=2, dx=0.05).model_dump()
    assert {k: v for k, v in got.items() if k != "run"} == {k: v for k, v in want.items() if k != "run"}
    # Scene fields that are not builder parameters, by dotted path (the CLI's --set physics.wall_model=adami)
    r = c.post("/jobs", json={"builder": {"name": "dam_break", "params": {"dim": 2, "dx": 0.05},
                                          "set": {"physics.wall_model": "adami", "physics.delta": 0.1}},
                              "t_end": 0.01, "every": 0.01, "threads": 1})
    assert r.status_code == 202, r.text
    done = server.wait(r.json()["id"], timeout=60)
    ph = sphcore.load(server.data_dir / "jobs" / done["id"] / "out.h5").scene.physics
    assert done["status"] == "done" and ph.wall_model == "adami" and ph.delta == 0.1, done
    # a run.<field> goes through the builder, as the CLI's --set: couette's fixed step is made for pec
    r = c.post("/jobs", json={"builder": {"name": "couette", "params": {"n": 8},
                                          "set": {"run.integrator": "pec", "physics.delta": 0.05}},
                              "t_end": 1e-3, "every": 1e-3, "threads": 1})
    assert r.status_code == 202, r.text
    done = server.wait(r.json()["id"], timeout=60)
    sc = sphcore.load(server.data_dir / "jobs" / done["id"] / "out.h5").scene
    want = sphcore.scenes.couette(n=8, integrator="pec")
    assert done["status"] == "done" and done["progress"]["warnings"] == [], done
    assert sc.run.integrator == "pec" and sc.run.dt == want.run.dt and sc.physics.delta == 0.05
    for body, loc, words in (
            ({"builder": {"name": "dam_brake"}}, ["body", "builder", "name"], "unknown scene 'dam_brake'"),
            ({"builder": {"name": "dam_break", "params": {"dx": -1}}}, ["body", "builder", "params"],
             "dx: Input should be greater than 0"),
            ({"builder": {"name": "dam_break", "params": {"dim": 3, "dx": 0.002}}}, ["body", "builder", "params"],
             "exceed the limit max_particles="),
            ({"builder": {"name": "dam_break"}, "scene": dam()}, ["body"], "exactly one of scene"),
            ({"builder": {"name": "dam_break", "params": {"physics.wall_model": "adami"}}},
             ["body", "builder", "params"], "unknown parameter"),
            ({"builder": {"name": "dam_break", "set": {"physics.wall_model": "adamy"}}}, ["body", "builder", "set"],
             "physics.wall_model: Input should be 'dynamic' or 'adami'"),
            ({"builder": {"name": "dam_break", "set": {"physics.wall_modle": "adami"}}}, ["body", "builder", "set"],
             "is not a field"),
            ({"t_end": 1.0}, ["body"], "exactly one of scene")):
        r = c.post("/jobs", json=body)
        assert r.status_code == 422, (body, r.text)
        items = r.json()["detail"]
        assert any(it["loc"][:len(loc)] == loc and words in it["msg"] for it in items), (body, items)
