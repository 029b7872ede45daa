"""/jobs: submit, list, inspect, cancel, download results."""
from __future__ import annotations

import math
import os
import re
import uuid
from pathlib import Path
from typing import Annotated, Optional

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import ValidationError

from ..dependencies import get_readers, get_settings, get_store, get_supervisor, job_row
from ..middleware import HEAD
from ..models import Gauges, Job, JobList, JobRequest, Message, Status, ValidationMessage
from ..purge import Readers, purge_job
from ..results import open_error, set_aside, set_aside_unreadable
from ..settings import Settings
from ..store import JobStore

#: the header a 429, a 503 and a retryable 409 carry (whole seconds to wait)
RETRY_AFTER = {"Retry-After": {"description": "seconds to wait before trying again", "schema": {"type": "integer"}}}
#: every job route reads or writes the job store (service/errors.py)
STORE_ERRORS = {503: {"model": Message, "description": "job store busy (locked): retry after Retry-After s",
                      "headers": RETRY_AFTER},
                507: {"model": Message, "description": "job store cannot write: the data directory's disk is full"}}
router = APIRouter(prefix="/jobs", tags=["jobs"], responses=STORE_ERRORS)

NOT_FOUND = {404: {"model": Message, "description": "unknown job id"}}
REQUEST_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/JobRequest"}}},
    }
}


ACTIVE = ("queued", "running")   # the worker may be writing the results: downloads are 409

LINKS = {
    name: {"operationId": op, "parameters": {"job_id": "$response.body#/id"}}
    for name, op in (("GetJob", "get_job"), ("CancelJob", "cancel_job"), ("GetResult", "get_result"),
                     ("GetResultXmf", "get_result_xmf"), ("GetGauges", "get_gauges"))
}


class Invalid(Exception):
    """422 in FastAPI's validation-error shape: [{loc, msg, type}]."""

    def __init__(self, items: list[dict]):
        super().__init__(items)
        self.items = items


def _invalid(loc, msg, type_="value_error") -> Invalid:
    return Invalid([{"loc": ["body", *loc], "msg": msg, "type": type_}])


def job_out(row: dict, settings: Settings) -> Job:
    """The job as the API shows it; result links only where the download is served (a stopped job whose
    out.h5 exists: the XDMF sidecar is written on demand when the worker never wrote it).  No HDF5 file is
    opened here: an unreadable out.h5 was moved aside when the job stopped (service.results)."""
    links = {}
    if row["status"] not in ACTIVE and (settings.job_dir(row["id"]) / "out.h5").is_file():
        links = {"h5": f"/jobs/{row['id']}/result", "xmf": f"/jobs/{row['id']}/result.xmf"}
    n_excluded = (row.get("progress") or {}).get("n_excluded")
    return Job.model_validate({**row, "n_excluded": n_excluded, "result": links})


def _estimated_steps(scene, t_end: float) -> Optional[float]:
    """Steps to t_end at the initial time step (fixed dt, or the acoustic CFL limit; the real adaptive
    step is never larger, so this is a lower bound of the run's length)."""
    run = scene.run
    dt = run.dt if run.dt is not None else run.cfl * scene.h / scene.physics.c0
    n = t_end / dt if dt > 0 else math.inf
    return n if math.isfinite(n) else math.inf


def _frames_written(t_end: float, every: float) -> float:
    """Frames a run writes (Simulation.run): t = 0, one at each k * every up to t_end, and one at t_end when
    it is off that grid -- 1 + ceil(t_end / every), up to rounding of the ratio (0.05 / 0.01 is 5.000000000000001)."""
    ratio = t_end / every
    return 1 + math.ceil(ratio * (1 - 1e-9)) if math.isfinite(ratio) else math.inf


_SCENE_LIMIT = "particles exceed the limit max_particles="


def _named_limit(e: dict, settings: Settings) -> dict:
    """A validation error as the API reports it; the Scene's particle-limit message (it names the setting:
    the validation context gives max_particles_name) is placed at scene.particles."""
    item = {"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]}
    msg = e["msg"].removeprefix("Value error, ")
    if msg.startswith("particles: ") and _SCENE_LIMIT in msg:
        item.update(loc=["body", "scene", "particles"], msg=msg.removeprefix("particles: "))
    return item


def _built_scene(b, settings: Settings):
    """The Scene a request's builder makes: the builder's own checks by name (422 at builder.params), then
    the Scene's, with the server's particle limit, as for a posted Scene (the particles are made only within
    it)."""
    import sphcore
    from sphcore.scene import _REBUILDING

    if b.name not in sphcore.scenes.BUILDERS:
        raise _invalid(["builder", "name"], f"unknown scene {b.name!r}; known: {sorted(sphcore.scenes.BUILDERS)}")
    token = _REBUILDING.set(True)     # (the geometry check, which makes the particles, comes below)
    try:
        made = sphcore.scenes.build(b.name, **b.params)
    except (TypeError, ValueError) as exc:
        raise _invalid(["builder", "params"], str(exc)[:500]) from None
    finally:
        _REBUILDING.reset(token)
    if b.set:
        try:
            made = made.replace(b.set)      # (checked by the paths as given: a 422 names them)
            run = sphcore.scenes.run_fields_of(b.set, b.params)
            if run:                          # through the builder, as the CLI's --set run.<field>
                token = _REBUILDING.set(True)
                try:
                    made = sphcore.scenes.build(b.name, **b.params, **run)
                finally:
                    _REBUILDING.reset(token)
                rest = {k: v for k, v in b.set.items() if not (k.startswith("run.") and k[4:] in run)}
                made = made.replace(rest) if rest else made
        except (TypeError, ValueError) as exc:
            raise _invalid(["builder", "set"], str(exc)[:500]) from None
    try:
        return sphcore.Scene.model_validate_json(made.model_dump_json(), context={
            "max_particles": settings.max_particles, "max_particles_name": "max_particles"})
    except ValidationError as exc:
        raise Invalid([{**_named_limit(e, settings), "loc": ["body", "builder", "params"]}
                       for e in exc.errors(include_url=False, include_context=False, include_input=False)])


def validate_request(body: bytes, settings: Settings) -> tuple[JobRequest, dict]:
    try:
        req = JobRequest.model_validate_json(body, context={"max_particles": settings.max_particles,
                                                            "max_particles_name": "max_particles"})
    except ValidationError as exc:
        raise Invalid([_named_limit(e, settings)
                       for e in exc.errors(include_url=False, include_context=False, include_input=False)])
    except Exception as exc:  # e.g. a builder's estimate choking on parameters it does not know
        raise _invalid(["scene", "builder", "params"], f"invalid scene: {type(exc).__name__}: {exc}"[:500])
    if req.builder is not None:
        req = req.model_copy(update={"scene": _built_scene(req.builder, settings)})
    scene = req.scene
    run = scene.run
    t_end = req.t_end if req.t_end is not None else run.t_end
    every = req.every if req.every is not None else (run.every if run.every is not None else t_end / 20.0)
    if not (every > 0 and math.isfinite(every)):
        raise _invalid(["every"], f"output interval every = {every!r} must be a positive number "
                                  f"(t_end = {t_end!r} is too small for the default t_end / 20)")
    frames = _frames_written(t_end, every)
    if not frames <= settings.max_frames:
        raise _invalid(["every"], f"t_end / every = {t_end / every:.4g} makes {frames:.4g} output frames (t = 0 "
                                  f"and one every `every` up to t_end), over the limit max_frames={settings.max_frames}")
    try:
        scene.with_run(t_end=t_end, every=every)
    except (ValidationError, ValueError) as exc:
        raise _invalid(["t_end"], f"invalid run settings: {exc}"[:500])
    n = scene.estimated_particles()
    if n > settings.max_particles:  # (the Scene validator already checks this through the context)
        raise _invalid(["scene", "particles"], f"{n} particles exceed the limit max_particles={settings.max_particles}")
    est = _estimated_steps(scene, t_end)
    if req.max_steps is not None:
        max_steps, where = req.max_steps, ["max_steps"]
    elif run.max_steps is not None:
        max_steps, where = run.max_steps, ["scene", "run", "max_steps"]
    else:
        max_steps, where = None, None
    if max_steps is not None and max_steps > settings.max_steps:
        raise _invalid(where, f"max_steps = {max_steps} exceeds the limit max_steps={settings.max_steps}")
    if max_steps is None:
        if est > settings.max_steps:
            raise _invalid(["t_end"], f"the run needs at least ~{est:.4g} steps (t_end / dt), over the limit "
                                      f"max_steps={settings.max_steps}; shorten t_end or set max_steps")
        max_steps = settings.max_steps
    options = {
        "t_end": t_end, "every": every,
        "strategy": req.strategy or run.strategy, "precision": req.precision or run.precision,
        "threads": settings.effective_threads(req.threads), "max_steps": int(max_steps),
        "estimated_steps": int(min(est, 2**62)),
    }
    return req, {"scene_name": scene.name, "n_particles": int(n), "scene_json": scene.model_dump_json(),
                 "options": options}


def _submit(body: bytes, settings: Settings, store: JobStore) -> Job:
    _, fields = validate_request(body, settings)
    row = store.submit(**fields, max_queued=settings.max_queued)
    return job_out(row, settings)


@router.post(
    "", status_code=202, response_model=Job, summary="Submit a run", operation_id="submit_job",
    openapi_extra=REQUEST_BODY,
    responses={
        202: {"description": "the job, queued", "links": LINKS},
        413: {"model": Message, "description": "body over max_body_bytes"},
        422: {"model": ValidationMessage, "description": "invalid scene or options, or over a limit (named)"},
        429: {"model": Message, "description": "queue full (max_queued); retry after Retry-After s",
              "headers": RETRY_AFTER},
    },
)
async def submit_job(request: Request, settings: Settings = Depends(get_settings),
                     store: JobStore = Depends(get_store), supervisor=Depends(get_supervisor)):
    """Queue a Scene for a run.  Returns 202 with the job; poll `GET /jobs/{id}`."""
    body = await request.body()
    try:
        job = await run_in_threadpool(_submit, body, settings, store)
    except Invalid as exc:
        return JSONResponse(status_code=422, content={"detail": exc.items})
    supervisor.wake()
    return job


@router.get("", response_model=JobList, operation_id="list_jobs", summary="List jobs (oldest first)")
def list_jobs(status: Optional[Status] = Query(None, description="only jobs in this state"),
              limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=2**31),
              settings: Settings = Depends(get_settings), store: JobStore = Depends(get_store)):
    rows, total = store.list(status, limit, offset)
    return JobList(jobs=[job_out(r, settings) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{job_id}", response_model=Job, operation_id="get_job", responses=NOT_FOUND,
            summary="A job's state, progress and timings")
def get_job(job_id: str, settings: Settings = Depends(get_settings), store: JobStore = Depends(get_store)):
    return job_out(job_row(job_id, store), settings)


@router.delete("/{job_id}", response_model=Job, operation_id="cancel_job",
               responses={**NOT_FOUND, 409: {"model": Message, "description": "purge=true on a job that is running "
                                             "(cancel it first), or, with a Retry-After header, one whose cancel "
                                             "is pending, whose worker is still ending, or whose results are "
                                             "being read (a download, gauges)", "headers": RETRY_AFTER}},
               summary="Cancel a job, or forget a stopped one (purge=true)")
def cancel_job(job_id: str, settings: Settings = Depends(get_settings), store: JobStore = Depends(get_store),
               supervisor=Depends(get_supervisor),
               readers=Depends(get_readers),
               purge: Annotated[bool, Query(description="forget the job: its row and its files (results, log) "
                                                        "are deleted and its id becomes a 404.  Refused (409) "
                                                        "while it runs: cancel it first; a queued job is purged "
                                                        "without ever starting")] = False):
    """A queued job becomes `cancelled` and never starts.  A running job gets `cancel_requested`; its worker
    stops at the next step, keeps the frames written so far and the job becomes `cancelled`.  Finished
    jobs are left as they are (the call is idempotent).

    With `purge=true` a job that is not running is deleted with its files, and the answer is the job as it
    was (its result links null); a running one is a 409."""
    before = job_row(job_id, store)
    if purge:
        return _purge(job_id, before, settings, store, supervisor, _readers(readers))
    row = store.cancel(job_id)
    if row is None:
        raise HTTPException(status_code=404, detail=f"no job with id {job_id!r}")
    if before["status"] == "queued" and before["attempt"] and row["status"] == "cancelled":
        # a job queued again after a server stop and now cancelled stops for good with its earlier attempts'
        # file: checked once, as the supervisor checks one whose worker ended abnormally
        set_aside_unreadable(settings, store, job_id)
        row = store.get(job_id) or row
    supervisor.wake()
    return job_out(row, settings)


@router.post("/{job_id}/resume", response_model=Job, operation_id="resume_job",
             responses={**NOT_FOUND, 409: {"model": Message, "description": "the job is not interrupted or cancelled"},
                        429: {"model": Message, "description": "queue full (max_queued)"}},
             summary="Queue an interrupted or cancelled job again, to continue from its checkpoint")
def resume_job(job_id: str, settings: Settings = Depends(get_settings), store: JobStore = Depends(get_store),
               supervisor=Depends(get_supervisor)):
    """An `interrupted` job (a server stop without `requeue_interrupted`) or a `cancelled` one goes back to
    `queued`; its next attempt continues from the last checkpoint in its `out.h5` (`resumed_from_step`), so
    its frames are those of an uninterrupted run, or starts again from t = 0 when the file has none.  Its
    t_end, output interval and step limit are the job's."""
    job_row(job_id, store)
    row, queued = store.requeue(job_id, settings.max_queued)
    if row is None:
        raise HTTPException(status_code=404, detail=f"no job with id {job_id!r}")
    if not queued:
        raise HTTPException(status_code=409, detail=f"job {job_id} is {row['status']}: only an interrupted or "
                                                    "cancelled job can be resumed")
    supervisor.wake()
    return job_out(row, settings)


def _readers(readers) -> Readers:
    """The app's readers; a private one when a route is called as a function (the store tests)."""
    return readers if isinstance(readers, Readers) else Readers()


def _purge(job_id: str, before: dict, settings: Settings, store: JobStore, supervisor, readers: Readers) -> Job:
    if before["status"] == "running" and before.get("cancel_requested"):
        raise HTTPException(status_code=409, headers={"Retry-After": "1"},
                            detail=f"job {job_id} is stopping (its cancel is pending): retry the purge once it "
                                   "has stopped")
    running = HTTPException(status_code=409, detail=f"job {job_id} is running: cancel it first (DELETE without "
                                                    "purge), then purge it once it has stopped")
    if supervisor.has_worker(job_id) and before["status"] != "running":
        # its row says it stopped, and its worker process is still ending (a moment): retry
        raise HTTPException(status_code=409, headers={"Retry-After": "1"},
                            detail=f"job {job_id} ({before['status']}): its worker process is still ending; "
                                   "retry the purge in a moment")
    with readers.lock:     # (no download can find the file between this check and the rename)
        if readers.count(job_id):
            raise HTTPException(status_code=409, headers={"Retry-After": "1"},
                                detail=f"job {job_id}: a download or gauges read of its results is in progress; "
                                       "retry the purge when it has ended")
        row, deleted = purge_job(settings, store, job_id)
    if row is None:
        raise HTTPException(status_code=404, detail=f"no job with id {job_id!r}")
    if not deleted:
        raise running
    return job_out(row, settings)     # (its directory is gone: no result links)


def _result_path(job_id: str, name: str, settings: Settings, store: JobStore):
    row = job_row(job_id, store)
    if row["status"] in ACTIVE:
        raise HTTPException(status_code=409, detail=f"job {job_id} is {row['status']}: its results are served "
                                                    "once it has stopped (done, failed, cancelled or interrupted)")
    path = settings.job_dir(job_id) / name
    if not path.is_file():
        aside = set_aside(settings.job_dir(job_id)) if name == "out.h5" else None
        if aside is not None:   # moved aside when the job stopped (service.results): the note says why
            raise HTTPException(status_code=404, detail=f"job {job_id} ({row['status']}) has no readable results: "
                                                        f"its out.h5 could not be read when the job stopped (kept "
                                                        f"on the server as {aside.name}; see the job's note)")
        raise HTTPException(status_code=404, detail=f"job {job_id} ({row['status']}) has no {name}")
    return path


RESULT_RESPONSES = {
    **NOT_FOUND,
    409: {"model": Message, "description": "the job is queued or running"},
}


@router.get("/{job_id}/result", response_class=FileResponse, operation_id="get_result",
            summary="The HDF5 results file",
            responses={200: {"content": {"application/x-hdf5": {}}, "description": "HDF5 file",
                             "headers": {"ETag": {"schema": {"type": "string"}},
                                         "Last-Modified": {"schema": {"type": "string"}},
                                         "Accept-Ranges": {"schema": {"type": "string"}}}},
                       206: {"content": {"application/x-hdf5": {}}, "description": "the byte range asked for "
                                                                                   "(Range: bytes=a-b)"},
                       304: {"description": "not modified: the If-None-Match / If-Modified-Since still holds"},
                       416: {"description": "the Range asked for lies outside the file"},
                       **RESULT_RESPONSES})
def get_result(job_id: str, settings: Settings = Depends(get_settings), store: JobStore = Depends(get_store),
               request: Request = None, readers=Depends(get_readers)):
    """Streams `out.h5` once the job has stopped.  Failed, cancelled and interrupted jobs serve the frames
    written so far (the writer flushes after each frame and finalises on stop).  A file HDF5 cannot open
    (damaged on disk after the job stopped) is a 404, as for `/result.xmf` and `/gauges`.  The response
    carries ETag and Last-Modified; a request whose If-None-Match (or, without it, If-Modified-Since) still
    holds is a 304 with no body (`curl -z`, `wget -N`, a client's cache); byte ranges are served."""
    readers = _readers(readers)   # the file found and the download counted, with no purge in between
    path = readers.enter(job_id, lambda: _result_path(job_id, "out.h5", settings, store))
    done = False
    try:
        exc = open_error(path)    # (a quick open: superblock and root group)
        if exc is not None:
            raise _unreadable(job_id, exc)
        response = _ReaderFileResponse(path, on_done=lambda: readers.end(job_id), media_type="application/x-hdf5",
                                       filename=f"{job_id}.h5",
                                       stat_result=path.stat())   # (the stat now: ETag and date compared below)
        if request is None:       # (called as a function)
            return response
        if _not_modified(request.headers, response.headers):
            return Response(status_code=304, headers={k: v for k, v in response.headers.items()
                                                      if k in ("etag", "last-modified", "cache-control")})
        if request.scope.get(HEAD):   # (HeadMiddleware drops the body; the file need not be read for it)
            return Response(status_code=200, headers=dict(response.headers))
        done = True               # (the response ends the count once its last byte is sent)
        return response
    finally:
        if not done:
            readers.end(job_id)


class _ReaderFileResponse(FileResponse):
    """A FileResponse that ends its reader's count when it has been sent, or its client went away."""

    def __init__(self, *args, on_done, **kwargs):
        super().__init__(*args, **kwargs)
        self._on_done = on_done

    async def __call__(self, scope, receive, send):
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._on_done()


def _not_modified(request_headers, response_headers) -> bool:
    """RFC 9110 13.1: If-None-Match (any listed tag, weak compare) decides when sent; otherwise
    If-Modified-Since, to the second of Last-Modified."""
    from email.utils import parsedate_to_datetime

    etag = response_headers.get("etag", "").removeprefix("W/")
    if (inm := request_headers.get("if-none-match")) is not None:
        return inm.strip() == "*" or etag in [t.strip().removeprefix("W/") for t in inm.split(",")]
    if (ims := request_headers.get("if-modified-since")) is not None:
        try:
            return parsedate_to_datetime(response_headers["last-modified"]) <= parsedate_to_datetime(ims)
        except (KeyError, TypeError, ValueError):
            return False      # (an unparsable date is ignored, as the RFC says)
    return False


def _query_invalid(name: str, msg: str) -> Invalid:
    return Invalid([{"loc": ["query", name], "msg": msg, "type": "value_error"}])


def _frame_range(text: Optional[str], n: int, name: str = "frames") -> range:
    """'a:b:c' (Python slice syntax, any part optional) or a single index, over n frames."""
    if text is None or text.strip() in ("", ":"):
        return range(n)
    try:
        parts = [int(p) if p.strip() else None for p in text.split(":")]
    except ValueError:
        raise _query_invalid(name, f"{name}={text[:60]!r}: expected an index or start:stop:step of integers") from None
    if len(parts) == 1:
        k = parts[0]
        if not -n <= k < n:
            raise _query_invalid(name, f"frame {k} out of range: the job has {n} frames")
        return range(k % n, k % n + 1)
    if len(parts) > 3:
        raise _query_invalid(name, f"{name}={text[:60]!r}: expected an index or start:stop:step (at most 3 parts, "
                                   f"got {len(parts)})")
    if len(parts) == 3 and parts[2] == 0:
        raise _query_invalid(name, f"{name}={text[:60]!r}: expected start:stop:step with a non-zero step")
    return range(*slice(*parts).indices(n))


def _coords(name: str, texts: list[str]) -> list[list[float]]:
    out = []
    for k, text in enumerate(texts):
        try:
            q = [float(c) for c in text.split(",")]
        except ValueError:
            raise _query_invalid(name, f"{name}[{k}] = {text[:60]!r}: expected comma-separated numbers") from None
        if not all(math.isfinite(c) for c in q):
            raise _query_invalid(name, f"{name}[{k}] = {text[:60]!r}: coordinates must be finite")
        out.append(q)
    return out


@router.get("/{job_id}/gauges", response_model=Gauges, operation_id="get_gauges",
            summary="Gauge time series read from the results (point fields, free-surface heights)",
            responses={**RESULT_RESPONSES, 422: {"model": ValidationMessage, "description": "bad gauges"}})
def get_gauges(job_id: str,
               at: list[str] = Query([], description="point gauge 'x,y[,z]' (repeat for more)"),
               field: list[str] = Query([], description="field read at the points: p, rho or v (repeat; "
                                                        "default p)"),
               height: list[str] = Query([], description="free-surface height gauge at 'x' (2D) or 'x,y' (3D)"),
               kinds: str = Query("fluid", description="particles the point gauges read: fluid or all"),
               frames: Optional[str] = Query(None, description="frames to read: an index or start:stop:step "
                                                               "(default all)"),
               settings: Settings = Depends(get_settings), store: JobStore = Depends(get_store),
               readers=Depends(get_readers)):
    """What `sphcore probe` writes, as JSON: each frame's gauge readings (see sphcore.probe: the Shepard-
    normalised SPH interpolant of the fluid, and the height where the fluid's kernel sum falls below 1/2).
    Served once the job has stopped, as its result is; the work is bounded by `max_gauges` and
    `max_gauge_work` (particles x frames)."""
    try:
        return _gauges(job_id, at, field, height, kinds, frames, settings, store, _readers(readers))
    except Invalid as exc:
        return JSONResponse(status_code=422, content={"detail": exc.items})


def _unreadable(job_id: str, exc: Exception) -> HTTPException:
    """404 for a results file that exists but cannot be read (truncated, garbage, a dataset missing)."""
    why = f"{type(exc).__name__}: {exc}" if isinstance(exc, KeyError) else str(exc)
    why = re.sub(r"[^\s'\"]*/jobs/" + re.escape(job_id) + r"(\.purged)?/", "", why)   # (no server paths)
    return HTTPException(status_code=404, detail=f"job {job_id} has no readable results ({why[:300]})")


def _gauges(job_id, at, field, height, kinds, frames, settings: Settings, store: JobStore,
            readers: Optional[Readers] = None) -> Gauges:
    readers = _readers(readers)
    with readers.reading(job_id, lambda: _result_path(job_id, "out.h5", settings, store)) as path:
        return _read_gauges(job_id, path, at, field, height, kinds, frames, settings)


def _read_gauges(job_id, path, at, field, height, kinds, frames, settings: Settings) -> Gauges:
    import numpy as np

    import sphcore
    from sphcore.probe import check_fields, check_kinds, column_names, table

    if not at and not height:
        raise _query_invalid("at", "give at least one gauge: at=x,y[,z] (a point) or height=x[,y]")
    if len(at) + len(height) > settings.max_gauges:
        raise _query_invalid("at", f"{len(at) + len(height)} gauges exceed the limit max_gauges={settings.max_gauges}")
    fields = tuple(dict.fromkeys(field)) or ("p",)
    for name, check, value in (("field", check_fields, fields), ("kinds", check_kinds, kinds)):
        try:    # sphcore.probe's own checks, reported under the query parameter's name
            check(value)
        except ValueError as exc:
            msg = str(exc)   # (sphcore names its argument `fields`; the query parameter is `field`)
            raise _query_invalid(name, "field" + msg[len("fields"):] if msg.startswith("fields") else msg) from None
    points, heights = _coords("at", at) or None, _coords("height", height) or None
    try:
        res = sphcore.load(path)
    except (OSError, ValueError, KeyError) as exc:   # a file cut short before its first flush, or damaged
        raise _unreadable(job_id, exc) from None
    for name, given, need in (("at", points, res.dim), ("height", heights, res.dim - 1)):
        for k, q in enumerate(given or []):
            if len(q) != need:
                raise _query_invalid(name, f"{name}[{k}]: a {res.dim}D scene needs {need} coordinate"
                                           f"{'s' if need > 1 else ''} per gauge, got {len(q)}")
    idx = _frame_range(frames, len(res))
    if len(idx) * (res.n_particles or 0) > settings.max_gauge_work:
        raise _query_invalid("frames", f"{len(idx)} frames x {res.n_particles} particles exceed the limit "
                                       f"max_gauge_work={settings.max_gauge_work}: read fewer frames "
                                       f"(frames=start:stop:step) or download the result")
    columns = ["t"] + column_names(res.dim, points, fields, heights)
    if len(idx) == 0:
        return Gauges(columns=columns, rows=[])
    try:
        s = res.probe(points, fields, kinds=kinds, heights=heights, frames=idx)
    except (KeyError, OSError, ValidationError) as exc:  # a frame's dataset (or the stored scene) damaged
        raise _unreadable(job_id, exc) from None
    except ValueError as exc:
        # sphcore.probe's complaint about a gauge names it points[k] / heights[k]: a 422 on the query parameter;
        # any other is the file's (was: every ValueError a 422 blaming the `at` gauges)
        gauge = _gauge_invalid(exc)
        raise (gauge if gauge is not None else _unreadable(job_id, exc)) from None
    data = table(s, res.dim, fields, has_points=points is not None, has_heights=heights is not None)
    rows = [[float(v) if np.isfinite(v) else None for v in row] for row in data]
    return Gauges(columns=columns, rows=rows)


def _gauge_invalid(exc: ValueError) -> Optional[Invalid]:
    """sphcore.probe's complaint about a gauge (it names it points[k] / heights[k]) as a 422 naming the query
    parameter (at / height), or None for another error (the frame's data)."""
    msg = str(exc)
    if re.match(r"heights\b", msg):     # (Result.probe names its heights= argument)
        return _query_invalid("height", "height" + msg[len("heights"):])
    if re.match(r"at\b", msg):
        return _query_invalid("height", "height" + msg[2:])
    if re.match(r"points\b", msg):
        return _query_invalid("at", "at" + msg[6:])
    return None


def _xmf(job_id: str, h5: Path) -> Path:
    """The stopped job's XDMF sidecar, written now (sphcore.io.write_xdmf) when the worker left none -- it
    was killed before closing its file -- or an older one than the .h5 (a resumed attempt killed later)."""
    xmf = h5.with_suffix(".xmf")
    try:
        if xmf.stat().st_mtime_ns >= h5.stat().st_mtime_ns:
            return xmf
    except FileNotFoundError:
        pass
    from sphcore.io import write_xdmf

    part = xmf.with_name(f"{xmf.name}.{uuid.uuid4().hex}.part")   # concurrent requests: one file each
    try:
        write_xdmf(h5, part)
        os.replace(part, xmf)
    except (OSError, ValueError, KeyError) as exc:
        raise _unreadable(job_id, exc) from None
    finally:
        for leftover in (part, part.with_name(part.name + ".tmp")):
            leftover.unlink(missing_ok=True)
    return xmf


@router.get("/{job_id}/result.xmf", operation_id="get_result_xmf", summary="The XDMF sidecar (ParaView)",
            response_class=Response,   # XML only (was also documented as application/json)
            responses={200: {"content": {"application/xml": {}}, "description": "XDMF file"}, **RESULT_RESPONSES})
def get_result_xmf(job_id: str, settings: Settings = Depends(get_settings), store: JobStore = Depends(get_store),
                   readers=Depends(get_readers)):
    """The XDMF sidecar, with its references to `out.h5` renamed to `<id>.h5` (the download name of
    `/jobs/{id}/result`), so both files saved side by side open in ParaView."""
    with _readers(readers).reading(job_id, lambda: _result_path(job_id, "out.h5", settings, store)) as h5:
        path = _xmf(job_id, h5)
        text = path.read_text(encoding="utf-8", errors="replace").replace("out.h5:", f"{job_id}.h5:")
    return Response(text, media_type="application/xml",
                    headers={"content-disposition": f'attachment; filename="{job_id}.xmf"'})
