"""A stopped job's results file: is it readable?  Checked once when a job stops after its worker ended
abnormally (killed, stopped by the server, a cancel escalated to SIGKILL), not on every request.

A worker killed just after it created ``out.h5`` leaves a file HDF5 cannot open (~96 bytes: the superblock
without the rest).  Such a file is moved aside -- kept, renamed to ``out.h5.unreadable`` -- and the job's
note says so: its result links are then null and its downloads a 404 naming why (the README's promise that
the links are set exactly when the downloads are served).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional

log = logging.getLogger("sphcore.service")

RESULT = "out.h5"
UNREADABLE = RESULT + ".unreadable"      # a results file set aside (bytes kept): see set_aside_unreadable
#: what reading a damaged or truncated results file raises (sphcore.ResultsFileError is a ValueError)
READ_ERRORS = (OSError, ValueError, KeyError, RuntimeError)


def _why(exc: Exception, path: Path) -> str:
    msg = str(exc).replace(f"{path}: ", "").replace(str(path), RESULT)
    return f"{type(exc).__name__}: {msg}"[:300]


def read_error(path: Path) -> Optional[str]:
    """None if ``path`` reads as a results file (sphcore.load: its metadata and frame list), else why not."""
    import sphcore

    try:
        sphcore.load(path)
    except FileNotFoundError:
        return None
    except READ_ERRORS as exc:
        return _why(exc, path)
    return None


def open_error(path: Path) -> Optional[Exception]:
    """The quick check a download makes: None if HDF5 opens ``path`` (superblock and root group), else the
    error.  A file whose worker has ended holds no write lock; a reader's shared lock is no obstacle."""
    import h5py

    try:
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            if "unable to lock file" not in str(exc).lower():
                raise
            f = h5py.File(path, "r", locking=False)
        f.close()
    except READ_ERRORS as exc:
        return exc
    return None


def set_aside(job_dir: Path) -> Optional[Path]:
    """The set-aside file of a job (``out.h5.unreadable``), if there is one."""
    p = Path(job_dir) / UNREADABLE
    return p if p.is_file() else None


def set_aside_unreadable(settings, store, job_id: str) -> Optional[str]:
    """For a job that has stopped for good (not queued again, not running): if its ``out.h5`` cannot be read,
    rename it to ``out.h5.unreadable`` (the bytes stay) and add a line to the job's note.  Returns the line,
    or None when there was nothing to do.  Idempotent: a retry after a failed note write adds the line."""
    row = store.get(job_id)
    if row is None or row["status"] in ("queued", "running"):
        return None      # a re-queued job's worker resumes from, or replaces, the file: left as it is
    d = settings.job_dir(job_id)
    path, dest = d / RESULT, d / UNREADABLE
    if path.is_file():
        why = read_error(path)
        if why is None:
            return None
        if dest.exists():     # (a terminal job never runs again: cannot happen, but never overwrite bytes)
            k = 1
            while d.joinpath(f"{UNREADABLE}.{k}").exists():
                k += 1
            dest = d / f"{UNREADABLE}.{k}"
        try:
            os.replace(path, dest)
        except OSError as exc:   # left in place: the download's own check still answers 404
            log.warning("job %s: unreadable %s could not be moved aside: %s", job_id, path, exc)
            return None
        log.warning("job %s: results file unreadable (%s): moved to %s", job_id, why, dest.name)
        line = (f"results file {RESULT} unreadable ({why}): kept as {dest.name}, no downloads")
    elif dest.is_file() and UNREADABLE not in (row.get("note") or ""):
        line = f"results file {RESULT} unreadable: kept as {dest.name}, no downloads"
    else:
        return None
    store.add_note(job_id, line)
    return line
