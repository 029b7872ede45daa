"""Exception handlers: known failures become 4xx (503 for a busy database, 507 for a full disk), never a bare 500."""
from __future__ import annotations

import logging
import sqlite3

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from .store import QueueFull

log = logging.getLogger("sphcore.service")


def install(app: FastAPI):
    @app.exception_handler(QueueFull)
    async def queue_full(request: Request, exc: QueueFull):
        return JSONResponse(status_code=429, content={"detail": str(exc)}, headers={"Retry-After": "5"})

    @app.exception_handler(sqlite3.OperationalError)
    async def db_busy(request: Request, exc: sqlite3.OperationalError):
        log.warning("database error on %s %s: %s", request.method, request.url.path, exc)
        if "full" in str(exc).lower():   # "database or disk is full": a retry in a second will not help
            return JSONResponse(status_code=507, content={"detail": f"job store cannot write, the data directory's "
                                                                    f"disk is full: {exc}"})
        return JSONResponse(status_code=503, content={"detail": f"job store busy, retry: {exc}"},
                            headers={"Retry-After": "1"})

    @app.exception_handler(UnicodeDecodeError)
    async def bad_text(request: Request, exc: UnicodeDecodeError):
        return JSONResponse(status_code=400, content={"detail": f"request is not valid UTF-8: {exc}"})

    @app.exception_handler(Exception)
    async def internal(request: Request, exc: Exception):  # a bug: log it, answer without a traceback
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(status_code=500, content={"detail": f"internal error: {type(exc).__name__}"})
