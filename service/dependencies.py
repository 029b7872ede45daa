"""FastAPI dependencies: the app's settings, job store and supervisor (created in the lifespan)."""
from __future__ import annotations

from fastapi import HTTPException, Request

from .settings import Settings
from .store import JobStore, valid_id
from .supervisor import Supervisor


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> JobStore:
    return request.app.state.store


def get_supervisor(request: Request) -> Supervisor:
    return request.app.state.supervisor


def get_readers(request: Request):
    """The requests reading job files now (service.purge.Readers): a purge waits for them."""
    return request.app.state.readers


def job_row(job_id: str, store: JobStore) -> dict:
    """The job's row, or 404.  Ids are server-made uuid4 hex: anything else (path tricks included) is 404
    before it gets near the database or the file system."""
    row = store.get(job_id) if valid_id(job_id) else None
    if row is None:
        raise HTTPException(status_code=404, detail=f"no job with id {job_id[:80]!r}")
    return row
