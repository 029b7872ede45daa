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
from pathlib import Path
from typing import Optional

from .store import JobStore, valid_id

log = logging.getLogger("sphcore.service")

SUFFIX = ".purged"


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

    def restore_files():
        if moved:
            os.replace(trash, d)

    row, deleted = store.purge(job_id, move_files, restore_files)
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
