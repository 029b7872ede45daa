"""Forgetting a stopped job: ``DELETE /jobs/{id}?purge=true`` removes its row and its files (``jobs/<id>/``:
``out.h5``, the XDMF sidecar, ``worker.log``, a set-aside ``out.h5.unreadable``).

Without it a long-lived server's data directory only grows.  The order makes a crash lose nothing that was
not asked for, and leave nothing behind that was:

1. inside the store's write transaction (which a supervisor's claim of a queued job also takes), the job's
   directory is renamed to ``jobs/<id>.purged`` -- one ``rename``, atomic;
2. the row is deleted and the transaction commits;
3. the renamed directory is removed.

A crash between 1 and 2 leaves the row (the transaction never committed) and a ``.purged`` directory: the
next start renames it back.  A crash between 2 and 3 leaves a ``.purged`` directory without a row: the next
start removes it.  Only directories this module renamed are ever removed: a directory of results without a
row (a database replaced by hand, say) is left alone.
"""
from __future__ import annotations

import logging
import os
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

from .store import JobStore, valid_id

log = logging.getLogger("sphcore.service")

SUFFIX = ".purged"


class Readers:
    """The requests reading a job's files now: a download streaming (until its last byte is sent), a gauges
    or XDMF request (while it reads).  A purge is refused (409, Retry-After) while a job has one; the lock
    makes "find the file and count the reader" and "see no reader and rename the directory" exclusive (a
    download whose file vanished between the two was a 500 from FileResponse, and one that found the
    directory renamed a 404 naming the server's path).  One server per data directory: one process."""

    def __init__(self):
        self.lock = threading.Lock()
        self._n: dict[str, int] = {}

    def count(self, job_id: str) -> int:
        return self._n.get(job_id, 0)

    def enter(self, job_id: str, find):
        """``find()`` (the file's checks) and the reader counted, under the lock; returns what find gave.
        The caller calls ``end`` when it has done reading."""
        with self.lock:
            found = find()
            self._n[job_id] = self._n.get(job_id, 0) + 1
        return found

    def end(self, job_id: str):
        with self.lock:
            n = self._n.get(job_id, 0) - 1
            if n > 0:
                self._n[job_id] = n
            else:
                self._n.pop(job_id, None)

    @contextmanager
    def reading(self, job_id: str, find):
        """``enter``, then the block counted as a reader until it ends."""
        found = self.enter(job_id, find)
        try:
            yield found
        finally:
            self.end(job_id)


def purge_job(settings, store: JobStore, job_id: str) -> tuple[Optional[dict], bool]:
    """Delete a job that is not running (its row, then its files).  Returns (its row as it was, deleted):
    (None, False) for an unknown id, (row, False) while it runs.  A directory that cannot be removed is logged
    and removed at the next start; the job is gone from the API either way."""
    d = settings.job_dir(job_id)
    trash = d.with_name(d.name + SUFFIX)
    moved = []

    def move_files():
        if d.exists():
            if trash.exists():      # a leftover of an earlier purge whose removal failed
                shutil.rmtree(trash)
            os.replace(d, trash)
            moved.append(True)
        elif trash.exists():        # this job's files, set aside by an earlier purge that failed: removed too
            moved.append(False)

    def restore_files():
        if moved and moved[0] and trash.exists() and not d.exists():
            os.replace(trash, d)

    try:
        row, deleted = store.purge(job_id, move_files)
    except BaseException:
        # the delete or its commit failed (a full disk: 507): the row stays, and so do its files, under
        # their own name (was: left renamed, so the job said done with no results until a restart)
        restore_files()
        raise
    if deleted and moved:
        _remove(trash, job_id)
    return row, deleted


def _remove(path: Path, job_id: str) -> bool:
    try:
        shutil.rmtree(path)
    except OSError as exc:
        log.warning("job %s: purged, but its files %s could not be removed yet (%s): retried at the next start",
                    job_id, path, exc)
        return False
    return True


def sweep(settings, store: JobStore) -> tuple[int, int]:
    """At start: finish the purges a crash interrupted.  A ``<id>.purged`` directory whose row is gone is
    removed; one whose row is still there (the crash came before the delete committed) is renamed back.
    Returns (removed, restored)."""
    jobs = Path(settings.data_dir) / "jobs"
    try:
        entries = [p for p in jobs.iterdir() if p.name.endswith(SUFFIX) and p.is_dir()]
    except OSError:
        return 0, 0
    if not entries:
        return 0, 0
    ids = store.ids()
    removed = restored = 0
    for p in entries:
        job_id = p.name[: -len(SUFFIX)]
        if not valid_id(job_id):
            continue
        if job_id in ids:
            dest = settings.job_dir(job_id)
            if dest.exists():       # (cannot happen: the rename is the only way the directory left)
                log.warning("job %s: both %s and %s exist; left as they are", job_id, dest.name, p.name)
                continue
            os.replace(p, dest)
            log.warning("job %s: a purge interrupted before it was recorded: its files are back", job_id)
            restored += 1
        elif _remove(p, job_id):
            removed += 1
    return removed, restored
