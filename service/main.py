"""The FastAPI app (``create_app``) and its launcher (``serve``, what ``sphcore serve`` calls).

    python -m service --host 127.0.0.1 --port 8000 --data-dir DIR
"""
from __future__ import annotations

import logging
import os
import sqlite3
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Optional

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.openapi.utils import get_openapi

from . import errors, purge
from .middleware import BodyLimitMiddleware, HeadMiddleware
from .models import JobRequest
from .routers import health, jobs, scenes
from .settings import Settings
from .store import JobStore
from .supervisor import Supervisor

log = logging.getLogger("sphcore.service")


def _lock_data_dir(data_dir: Path):
    """One server per data directory: a second one would mark the first one's running jobs interrupted.
    The lock (flock) dies with the process, SIGKILL included; workers do not inherit it."""
    import fcntl

    f = open(data_dir / "server.lock", "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise RuntimeError(f"data directory {data_dir} is in use by another sphcore server") from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def create_app(settings: Optional[Settings] = None) -> FastAPI:
    settings = settings if settings is not None else Settings()
    settings = settings.model_copy(update={"data_dir": Path(settings.data_dir).expanduser().resolve()})

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        Path(settings.data_dir, "jobs").mkdir(parents=True, exist_ok=True)
        lock = _lock_data_dir(Path(settings.data_dir))
        store = JobStore(settings.db_path)
        supervisor = Supervisor(settings, store)
        await run_in_threadpool(supervisor.recover)
        await run_in_threadpool(purge.sweep, settings, store)    # purges a crash cut short (service.purge)
        app.state.store = store
        app.state.supervisor = supervisor
        supervisor.start()
        log.info("sphcore service: data in %s", Path(settings.data_dir).resolve())
        try:
            yield
        finally:
            await run_in_threadpool(supervisor.stop)
            lock.close()

    import sphcore

    app = FastAPI(
        title="sphcore job service",
        version=sphcore.__version__,
        description="Queue SPH runs, watch their progress and per-module timings, download the HDF5 results.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.readers = purge.Readers()
    app.include_router(jobs.router)
    app.include_router(scenes.router)
    app.include_router(health.router)
    errors.install(app)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(HeadMiddleware)

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        req = JobRequest.model_json_schema(ref_template="#/components/schemas/{model}")
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        comps.update(req.pop("$defs", {}))
        comps["JobRequest"] = req
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
    return app


class ServiceConfigError(ValueError):
    """A setting the service cannot start with (named, with its limit): reported in one line, before uvicorn."""


def check_settings(settings: dict) -> Settings:
    """Settings from keyword values and SPHCORE_* variables, and a data directory the server can create and
    lock -- or a ServiceConfigError naming the variable (not a traceback from uvicorn's startup)."""
    from pydantic import ValidationError

    from .settings import unknown_env

    unknown = unknown_env(os.environ)
    if unknown:
        raise ServiceConfigError(f"unknown variable{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}: not a "
                                 f"setting (service/README.md lists them); unset or correct it")
    try:
        s = Settings(**settings)
    except ValidationError as exc:
        parts = []
        for e in exc.errors():
            name = ".".join(str(p) for p in e.get("loc", ()))
            parts.append(f"SPHCORE_{name.upper()}: {e.get('msg', '')} (got {e.get('input')!r})")
        raise ServiceConfigError("; ".join(parts)) from None
    d = Path(s.data_dir).expanduser().resolve()
    try:
        Path(d, "jobs").mkdir(parents=True, exist_ok=True)
        if not os.access(d, os.W_OK):
            raise PermissionError(f"{d} is not writeable")
        _lock_data_dir(d).close()         # in use by another server? (the lifespan takes the lock for good)
    except RuntimeError as exc:
        raise ServiceConfigError(str(exc)) from None
    except OSError as exc:
        raise ServiceConfigError(f"data directory (--data-dir / SPHCORE_DATA_DIR) {d}: cannot be used "
                                 f"({exc.strerror or exc})") from None
    db = s.model_copy(update={"data_dir": d}).db_path
    try:   # the job store opens (not a damaged or read-only file, nor a full disk): else one line, not a traceback
        JobStore(db).close()
    except sqlite3.Error as exc:
        damaged = isinstance(exc, sqlite3.DatabaseError) and any(
            w in str(exc).lower() for w in ("not a database", "malformed"))
        # (only a damaged store is worth moving away: a full disk, a permission or a lock is not the store's fault)
        advice = "; move it away to start with an empty store" if damaged else ""
        raise ServiceConfigError(f"job store {db} (in --data-dir / SPHCORE_DATA_DIR) cannot be opened: "
                                 f"{exc}{advice}") from None
    import sphcore

    bad_simd = sphcore.build_info()["simd_env_error"]   # the workers inherit it: every run would refuse it
    if bad_simd:
        raise ServiceConfigError(f"{bad_simd} (every job's run would refuse to start)")
    from sphcore.io import compression_env_error

    if compression_env_error():   # (every job failed at step 0 writing its file)
        raise ServiceConfigError(f"{compression_env_error()} (every job's results file would refuse it)")
    return s


def serve(host: str = "127.0.0.1", port: int = 8000, data_dir=None, **settings) -> None:
    """Run the service with uvicorn until SIGINT / SIGTERM (other settings from SPHCORE_* variables).
    A bad setting raises ServiceConfigError before the server starts."""
    import uvicorn

    if data_dir is not None:
        settings["data_dir"] = Path(data_dir)
    checked = check_settings(settings)
    # the socket is bound before the app starts: a port in use stopped uvicorn after the lifespan had started
    # the supervisor, which launched queued jobs and then killed them, each failed start using up an attempt
    sock = _listen(host, port)
    app = create_app(checked)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=int(port), log_level="info"))
    log.info("sphcore service: listening on http://%s:%s", host, sock.getsockname()[1])
    server.run(sockets=[sock])


def _listen(host: str, port) -> "socket.socket":
    """A listening TCP socket on host:port, or a ServiceConfigError naming them (a port out of range, in
    use, an address this machine does not have)."""
    import socket

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ServiceConfigError(f"--port: must be a whole number in [0, 65535], got {port!r}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        family, kind, proto, _, addr = infos[0]
        sock = socket.socket(family, kind, proto)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(addr)
            sock.listen(2048)
        except OSError:
            sock.close()
            raise
    except OSError as exc:
        raise ServiceConfigError(f"--host {host} --port {port}: cannot listen there "
                                 f"({exc.strerror or exc})") from None
    sock.set_inheritable(False)
    return sock


def main(argv=None) -> None:
    import argparse

    p = argparse.ArgumentParser(prog="python -m service", description="sphcore job service")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data-dir", default=None,
                   help="job database and results (default: $SPHCORE_DATA_DIR or ./sphcore-data)")
    a = p.parse_args(argv)
    try:
        serve(host=a.host, port=a.port, data_dir=a.data_dir)
    except ServiceConfigError as exc:
        p.exit(2, f"{p.prog}: error: {exc}\n")
