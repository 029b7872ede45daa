"""SQLite (WAL) job store shared by the API process, its supervisor thread and the worker processes.

One connection per thread (``threading.local``); every multi-statement change runs in a
``BEGIN IMMEDIATE`` transaction, so the queue limit and the claim of the next job are atomic across
threads and processes.  Worker writes are guarded by ``attempt`` and ``status = 'running'``: a stale
worker (from before a restart) can never overwrite a newer state.
"""
from __future__ import annotations

import json
import math
import re
import sqlite3
import threading
import uuid
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Optional

STATUSES = ("queued", "running", "done", "failed", "cancelled", "interrupted")
TERMINAL = ("done", "failed", "cancelled", "interrupted")
ID_RE = re.compile(r"[0-9a-f]{32}")

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    status       TEXT NOT NULL,
    created      TEXT NOT NULL,
    started      TEXT,
    finished     TEXT,
    updated      TEXT,
    scene_name   TEXT NOT NULL,
    n_particles  INTEGER NOT NULL,
    scene_json   TEXT NOT NULL,
    options_json TEXT NOT NULL,
    progress_json TEXT,
    timings_json TEXT,
    error_json   TEXT,
    note         TEXT,
    cancel       TEXT,          -- NULL | 'user' | 'shutdown'
    attempt      INTEGER NOT NULL DEFAULT 0,
    worker_pid   INTEGER,
    resumed_from_step INTEGER,  -- this attempt continued from the checkpoint at this step (NULL: from t = 0)
    elapsed_before REAL         -- wall seconds of the earlier attempts, recorded when the job is re-queued
);
CREATE INDEX IF NOT EXISTS jobs_status_seq ON jobs (status, seq);
"""
#: columns added after the first release: (name, declaration), added to an older database on open
MIGRATIONS = (("resumed_from_step", "INTEGER"), ("elapsed_before", "REAL"))


class QueueFull(Exception):
    def __init__(self, limit: int):
        super().__init__(f"queue full: {limit} jobs already queued (max_queued={limit}); retry later")
        self.limit = limit


def now() -> str:
    return datetime.now(timezone.utc).isoformat()


def new_id() -> str:
    return uuid.uuid4().hex


def valid_id(job_id: str) -> bool:
    return isinstance(job_id, str) and ID_RE.fullmatch(job_id) is not None


def finite(x):
    """JSON-safe number: NaN / inf -> None (the API never emits NaN)."""
    if x is None:
        return None
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def clean(obj):
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj
    return finite(obj)


def _dumps(obj) -> Optional[str]:
    return None if obj is None else json.dumps(clean(obj), allow_nan=False)


#: attempts a job stopped before its first step is queued again for, with requeue_interrupted off
MAX_UNSTARTED_ATTEMPTS = 3

#: a stopped (or re-queued) job's progress keeps no ETA: "seconds of wall time left" is meaningless once the
#: worker is gone (was: the last live report's, e.g. 4.996 s on a failed job).  Applied to the row's stored
#: progress where a final state is written without a new one (SQLite's JSON1 json_set)
NO_ETA = ("progress_json = CASE WHEN progress_json IS NULL THEN NULL"
          " ELSE json_set(progress_json, '$.eta', json('null')) END")


def final_progress(progress: Optional[dict], status: str) -> Optional[dict]:
    """A stopped job's progress: ETA 0 when done, null otherwise."""
    if progress is None:
        return None
    return {**progress, "eta": 0.0 if status == "done" else None}


class JobStore:
    def __init__(self, path: Path | str):
        self.path = str(path)
        self._local = threading.local()
        self._write_lock = threading.Lock()
        Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        c = self.conn()
        c.execute("PRAGMA journal_mode=WAL")
        c.executescript(SCHEMA)
        self._migrate(c)

    @staticmethod
    def _migrate(c: sqlite3.Connection):
        have = {r[1] for r in c.execute("PRAGMA table_info(jobs)").fetchall()}
        for name, decl in MIGRATIONS:
            if name not in have:
                try:
                    c.execute(f"ALTER TABLE jobs ADD COLUMN {name} {decl}")
                except sqlite3.OperationalError as exc:  # another process added it first
                    if "duplicate column" not in str(exc).lower():
                        raise

    # ---------------------------------------------------------------- connections
    def conn(self) -> sqlite3.Connection:
        c = getattr(self._local, "conn", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=60.0, isolation_level=None, check_same_thread=False)
            c.row_factory = sqlite3.Row
            c.execute("PRAGMA busy_timeout=60000")
            c.execute("PRAGMA synchronous=FULL")
            self._local.conn = c
        return c

    def close(self):
        c = getattr(self._local, "conn", None)
        if c is not None:
            c.close()
            self._local.conn = None

    @contextmanager
    def tx(self) -> Iterator[sqlite3.Connection]:
        """A write transaction.  Threads of this process queue on a lock (cheaper and fairer than
        SQLite's busy back-off); other processes are serialised by BEGIN IMMEDIATE."""
        c = self.conn()
        with self._write_lock:
            c.execute("BEGIN IMMEDIATE")
            try:
                yield c
            except BaseException:
                c.execute("ROLLBACK")
                raise
            else:
                try:
                    c.execute("COMMIT")
                except BaseException:   # (a full disk at the commit: the transaction is undone, not left open)
                    if c.in_transaction:
                        c.execute("ROLLBACK")
                    raise

    # ---------------------------------------------------------------- API side
    def submit(self, *, scene_name: str, n_particles: int, scene_json: str, options: dict, max_queued: int) -> dict:
        job_id = new_id()
        with self.tx() as c:
            (n,) = c.execute("SELECT COUNT(*) FROM jobs WHERE status = 'queued'").fetchone()
            if n >= max_queued:
                raise QueueFull(max_queued)
            c.execute(
                "INSERT INTO jobs (id, status, created, updated, scene_name, n_particles, scene_json, options_json)"
                " VALUES (?, 'queued', ?, ?, ?, ?, ?, ?)",
                (job_id, now(), now(), scene_name, int(n_particles), scene_json, _dumps(options)),
            )
        return self.get(job_id)

    def get(self, job_id: str) -> Optional[dict]:
        row = self.conn().execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else self._row(row)

    def get_raw(self, job_id: str) -> Optional[sqlite3.Row]:
        return self.conn().execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()

    def list(self, status: Optional[str] = None, limit: int = 100, offset: int = 0) -> tuple[list[dict], int]:
        c = self.conn()
        if status:
            total = c.execute("SELECT COUNT(*) FROM jobs WHERE status = ?", (status,)).fetchone()[0]
            rows = c.execute("SELECT * FROM jobs WHERE status = ? ORDER BY seq LIMIT ? OFFSET ?",
                             (status, limit, offset)).fetchall()
        else:
            total = c.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]
            rows = c.execute("SELECT * FROM jobs ORDER BY seq LIMIT ? OFFSET ?", (limit, offset)).fetchall()
        return [self._row(r) for r in rows], total

    def counts(self) -> dict:
        rows = self.conn().execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall()
        out = {s: 0 for s in STATUSES}
        out.update({r[0]: r[1] for r in rows})
        return out

    def cancel(self, job_id: str) -> Optional[dict]:
        """Queued -> cancelled (never starts); running -> cancel flag for the worker; else unchanged."""
        with self.tx() as c:
            row = c.execute("SELECT status, attempt, note FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None
            if row["status"] == "queued" and not row["attempt"]:
                c.execute("UPDATE jobs SET status = 'cancelled', finished = ?, updated = ?, note = ?"
                          f", {NO_ETA} WHERE id = ?", (now(), now(), "cancelled before it started", job_id))
            elif row["status"] == "queued":   # re-queued after a server stop: it ran before (was: "before it started")
                said = f"cancelled while queued again after attempt {row['attempt']}; frames so far kept"
                c.execute(f"UPDATE jobs SET status = 'cancelled', finished = ?, updated = ?, note = ?, {NO_ETA}"
                          " WHERE id = ?", (now(), now(), f"{row['note']}; {said}" if row["note"] else said, job_id))
            elif row["status"] == "running":
                c.execute("UPDATE jobs SET cancel = 'user', updated = ? WHERE id = ? AND cancel IS NULL",
                          (now(), job_id))
        return self.get(job_id)

    def purge(self, job_id: str, move_files=None) -> tuple[Optional[dict], bool]:
        """Forget a job that is not running: its row goes, in one transaction (a supervisor's claim of a queued
        job comes either before it, and the purge is refused, or never).  ``move_files()`` runs inside the
        transaction, before the delete (the job's directory is renamed aside there: a crash before the commit
        leaves the row, and the renamed directory is put back at the next start; a delete or commit that
        fails is undone, and the caller puts the directory back).  Returns (the row as it was, deleted):
        (None, False) for an unknown id, (row, False) while it runs."""
        with self.tx() as c:
            row = c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None, False
            if row["status"] == "running":
                return self._row(row), False
            if move_files is not None:
                move_files()
            c.execute("DELETE FROM jobs WHERE id = ?", (job_id,))
        return self._row(row), True

    def ids(self) -> set[str]:
        return {r[0] for r in self.conn().execute("SELECT id FROM jobs").fetchall()}

    RESUMABLE = ("interrupted", "cancelled")

    def requeue(self, job_id: str, max_queued: int) -> tuple[Optional[dict], bool]:
        """A user's resume of an interrupted or cancelled job: queued again, its next attempt continuing from
        the last checkpoint in its results file (or from t = 0 when there is none).  Returns (row, queued):
        (None, False) for an unknown id, (row, False) for a job in another state."""
        with self.tx() as c:
            row = c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None, False
            if row["status"] not in self.RESUMABLE:
                return self._row(row), False
            (n,) = c.execute("SELECT COUNT(*) FROM jobs WHERE status = 'queued'").fetchone()
            if n >= max_queued:
                raise QueueFull(max_queued)
            prog = json.loads(row["progress_json"]) if row["progress_json"] else {}
            said = f"queued again by a resume ({row['status']} after attempt {row['attempt']})"
            c.execute("UPDATE jobs SET status = 'queued', updated = ?, finished = NULL, worker_pid = NULL,"
                      " cancel = NULL, error_json = NULL, elapsed_before = COALESCE(?, elapsed_before),"
                      f" note = ?, {NO_ETA} WHERE id = ?",
                      (now(), finite(prog.get("elapsed")), f"{row['note']}; {said}" if row["note"] else said,
                       job_id))
        return self.get(job_id), True

    # ---------------------------------------------------------------- supervisor side
    def claim_next(self) -> Optional[tuple[str, int]]:
        with self.tx() as c:
            row = c.execute("SELECT id, attempt FROM jobs WHERE status = 'queued' ORDER BY seq LIMIT 1").fetchone()
            if row is None:
                return None
            attempt = row["attempt"] + 1
            c.execute("UPDATE jobs SET status = 'running', started = ?, updated = ?, finished = NULL,"
                      " attempt = ?, cancel = NULL, progress_json = NULL, timings_json = NULL, error_json = NULL,"
                      " worker_pid = NULL, resumed_from_step = NULL WHERE id = ?", (now(), now(), attempt, row["id"]))
        return row["id"], attempt

    def set_worker_pid(self, job_id: str, attempt: int, pid: int):
        self.conn().execute("UPDATE jobs SET worker_pid = ?, updated = ? WHERE id = ? AND attempt = ?",
                            (pid, now(), job_id, attempt))

    def request_stop(self, job_id: str, attempt: int):
        """Shutdown: ask the worker to stop (it keeps its frames); the supervisor then marks the job."""
        self.conn().execute("UPDATE jobs SET cancel = 'shutdown' WHERE id = ? AND attempt = ? AND status = 'running'"
                            " AND cancel IS NULL", (job_id, attempt))

    def running(self) -> list[sqlite3.Row]:
        return self.conn().execute("SELECT * FROM jobs WHERE status = 'running' ORDER BY seq").fetchall()

    def interrupt(self, job_id: str, attempt: Optional[int], reason: str, requeue: bool) -> bool:
        """A running job whose worker is gone because the server stopped: interrupted, or queued again.
        A job whose user's cancel was still pending (the server stopped, or killed the worker, before the
        worker acted on the flag) becomes cancelled instead, its frames kept: never re-queued."""
        with self.tx() as c:
            row = c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None or row["status"] != "running" or (attempt is not None and row["attempt"] != attempt):
                return False
            prog = json.loads(row["progress_json"]) if row["progress_json"] else {}
            err = {"reason": reason, "step": prog.get("step"), "time": prog.get("time")}
            # did this attempt compute anything?  (no progress report yet, or still at its start: step 0, or the
            # checkpoint's step a resumed attempt started from)
            stepped = prog.get("step") not in (None, 0, row["resumed_from_step"])
            if row["cancel"] == "user":
                t = finite(prog.get("time"))
                where = (f"at step {prog.get('step')}, t = {t:.6g}" if t is not None and prog.get("step") is not None
                         else "before its first progress report")
                c.execute("UPDATE jobs SET status = 'cancelled', finished = ?, updated = ?, worker_pid = NULL,"
                          f" note = ?, {NO_ETA} WHERE id = ?",
                          (now(), now(), f"cancelled {where}: {reason}, before the worker acted on the cancel; "
                                         f"frames so far kept", job_id))
            elif requeue or (not stepped and row["attempt"] < MAX_UNSTARTED_ATTEMPTS):
                # (the attempts' elapsed wall time so far: a resumed attempt reports the sum).  A job stopped
                # before this attempt's first step lost nothing: it is queued again whatever requeue says (was:
                # interrupted -- a job submitted just before a server stop never ran), up to a few attempts (a
                # worker that always stops at start-up must not respawn for ever)
                why = "" if stepped else ", before its first step"
                c.execute("UPDATE jobs SET status = 'queued', updated = ?, worker_pid = NULL, cancel = NULL,"
                          f" note = ?, elapsed_before = COALESCE(?, elapsed_before), {NO_ETA} WHERE id = ?",
                          (now(), f"re-queued after: {reason} (attempt {row['attempt']}{why})",
                           finite(prog.get("elapsed")), job_id))
            else:
                c.execute("UPDATE jobs SET status = 'interrupted', finished = ?, updated = ?, worker_pid = NULL,"
                          f" error_json = ?, {NO_ETA} WHERE id = ?", (now(), now(), _dumps(err), job_id))
        return True

    # ---------------------------------------------------------------- worker side
    def poll(self, job_id: str, attempt: int) -> tuple[Optional[str], bool]:
        """(cancel flag, still mine): the worker stops if the flag is set or the row moved on."""
        row = self.conn().execute("SELECT status, attempt, cancel FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            return "gone", False
        mine = row["status"] == "running" and row["attempt"] == attempt
        return row["cancel"], mine

    def set_start(self, job_id: str, attempt: int, resumed_from_step: Optional[int], note: str):
        """How this attempt started: from the checkpoint at ``resumed_from_step``, or (None) from t = 0.
        ``note`` is appended to the row's note (which names the re-queue)."""
        self.conn().execute(
            "UPDATE jobs SET resumed_from_step = ?, updated = ?,"
            " note = CASE WHEN note IS NULL OR note = '' THEN ? ELSE note || '; ' || ? END"
            " WHERE id = ? AND attempt = ? AND status = 'running'",
            (resumed_from_step, now(), note, note, job_id, attempt))

    def progress(self, job_id: str, attempt: int, progress: dict, timings: dict, n_particles: Optional[int] = None):
        """The running attempt's live progress; with n_particles, the built scene's exact particle count in
        place of the estimate made at submission."""
        self.conn().execute(
            "UPDATE jobs SET progress_json = ?, timings_json = ?, updated = ?,"
            " n_particles = COALESCE(?, n_particles) WHERE id = ? AND attempt = ? AND status = 'running'",
            (_dumps(progress), _dumps(timings), now(), None if n_particles is None else int(n_particles),
             job_id, attempt))

    def finish(self, job_id: str, attempt: int, status: str, *, progress=None, timings=None, error=None,
               note=None) -> bool:
        assert status in TERMINAL
        sets = ["status = ?", "finished = ?", "updated = ?", "worker_pid = NULL"]
        args: list[Any] = [status, now(), now()]
        progress = final_progress(progress, status)      # (no ETA once stopped: 0 when done)
        if progress is None:
            sets.append(NO_ETA if status != "done" else
                        "progress_json = CASE WHEN progress_json IS NULL THEN NULL"
                        " ELSE json_set(progress_json, '$.eta', 0.0) END")
        for col, val in (("progress_json", progress), ("timings_json", timings), ("error_json", error)):
            if val is not None:
                sets.append(f"{col} = ?")
                args.append(_dumps(val))
        if note is not None:
            sets.append("note = ?")
            args.append(note)
        cur = self.conn().execute(
            f"UPDATE jobs SET {', '.join(sets)} WHERE id = ? AND attempt = ? AND status = 'running'",
            (*args, job_id, attempt))
        return cur.rowcount == 1

    def add_note(self, job_id: str, line: str):
        """Append a line to a stopped job's note (the supervisor's check of its results file)."""
        self.conn().execute(
            "UPDATE jobs SET updated = ?,"
            " note = CASE WHEN note IS NULL OR note = '' THEN ? ELSE note || '; ' || ? END"
            " WHERE id = ? AND status NOT IN ('queued', 'running')", (now(), line, line, job_id))

    # ---------------------------------------------------------------- rows
    @staticmethod
    def _row(r: sqlite3.Row) -> dict:
        def j(col):
            return json.loads(r[col]) if r[col] else None

        return {
            "id": r["id"], "status": r["status"], "created": r["created"], "started": r["started"],
            "finished": r["finished"], "updated": r["updated"], "scene_name": r["scene_name"],
            "n_particles": r["n_particles"], "options": j("options_json"), "progress": j("progress_json"),
            "timings": {k: v for k, v in (j("timings_json") or {}).items()
                        if isinstance(v, (int, float)) and not isinstance(v, bool)}, "error": j("error_json"), "note": r["note"],
            "cancel_requested": r["cancel"] == "user",   # a user's cancel, not a server stop's 'shutdown'
            "attempt": r["attempt"], "worker_pid": r["worker_pid"],
            "resumed_from_step": r["resumed_from_step"] if "resumed_from_step" in r.keys() else None,
        }
