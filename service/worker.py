"""Worker process: runs one job and records its progress in the job store.

    python -m service.worker --db DATA/jobs.sqlite --job ID --attempt N --parent PID --out DATA/jobs/ID/out.h5 \
        [--checkpoint-every K]

The supervisor starts one per job.  The worker writes progress (step, time, fraction, ETA, per-module
timings) into the job row, polls the row's cancel flag through ``Simulation.run(cancel=...)`` and records
the final state: done, failed (divergence or error, with step, time and reason) or cancelled.  When the
server stops (cancel flag 'shutdown', SIGTERM, or the parent process dying -- PR_SET_PDEATHSIG) it
finalises the HDF5 file and exits with EXIT_INTERRUPTED, leaving the job to the supervisor (or the next
server start), which marks it interrupted or re-queues it.  With ``--checkpoint-every K`` the run writes a
checkpoint every K steps, and a re-queued job (attempt > 1) resumes from its old file (resume_or_start).
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import signal
import sqlite3
import sys
import time
import traceback
import warnings

from .store import JobStore, clean

EXIT_INTERRUPTED = 75  # EX_TEMPFAIL
PR_SET_PDEATHSIG = 1


def _die_with_parent():
    """Linux: SIGTERM this process when the thread that started it (the supervisor) goes away."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass


def _remove_results(out: str):
    for f in (out, os.path.splitext(out)[0] + ".xmf"):
        try:
            os.unlink(f)
        except FileNotFoundError:
            pass


@contextlib.contextmanager
def _final_checkpoint(on: bool):
    """checkpoint_every = 0 means no checkpoints: not even the one a finished run's ResultWriter adds at the
    end (it reads SPHCORE_FINAL_CHECKPOINT).  A clean stop's checkpoint is Simulation.run's own."""
    from sphcore.io import FINAL_CHECKPOINT_ENV as name

    old = os.environ.get(name)
    if not on:
        os.environ[name] = "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def file_timings(out: str) -> dict:
    """The per-module timings a results file holds (its /timings attrs: the earlier attempts' sum), which
    the ResultWriter of a resumed run adds to the new attempt's."""
    import h5py

    with h5py.File(out, "r") as f:
        tg = f.get("timings")
        return {} if tg is None else {str(k): float(v) for k, v in tg.attrs.items()}


def _setup_warnings(sphcore) -> tuple:
    """What sphcore warns of about a run as it sets it up, passed on in the job's progress.warnings: a c0 low
    for the flow, float32 positions too coarse for the domain, a fixed run.dt above the start's bounds."""
    return (sphcore.CompressibilityWarning, sphcore.PrecisionWarning, sphcore.TimeStepWarning)


def resume_or_start(sphcore, out: str, scene, opts: dict):
    """(sim, resumed_from_step, how) for a re-queued job: the run continued from the last usable checkpoint
    in its old ``out``, or (resumed_from_step None) a fresh Simulation when there is none.  A clean stop's
    frame sits off the output grid; resuming from the checkpoint at that step drops it (sphcore.io), so
    the file ends with exactly the frames of the uninterrupted run."""
    t_end, every, threads = float(opts["t_end"]), float(opts["every"]), int(opts["threads"])

    def fresh(why):
        _remove_results(out)
        sim = sphcore.Simulation(scene, strategy=opts["strategy"], precision=opts["precision"], threads=threads)
        return sim, None, f"started again from t = 0 ({why})"

    if not os.path.exists(out):
        return fresh("no results file")
    try:
        with warnings.catch_warnings(record=True) as caught:  # a corrupt newest checkpoint is skipped
            warnings.simplefilter("always")
            sim = sphcore.Simulation.resume(out, threads=threads, t_end=t_end, every=every)
        for w in caught:
            if issubclass(w.category, _setup_warnings(sphcore)):   # (the caller records these)
                warnings.warn(w.message)
            else:
                print(f"resume: {w.message}", file=sys.stderr, flush=True)
    except Exception as exc:
        return fresh(f"no usable checkpoint: {type(exc).__name__}: {exc}"[:500])
    from sphcore.io import same_run_key   # (what a checkpoint's scene must share with the job's)

    if (same_run_key(sim.scene) != same_run_key(scene) or sim.strategy != opts["strategy"]
            or sim.precision != opts["precision"]):
        return fresh("the checkpoint belongs to a different run")
    how = f"resumed from the checkpoint at step {sim.steps} (t = {sim.time:.6g})"
    return sim, int(sim.steps), how


def run_job(db: str, job_id: str, attempt: int, parent: int, out: str, progress_interval: float = 0.25,
            checkpoint_every: int = 0) -> int:
    stop = {"why": None}

    def on_term(signum, frame):
        stop["why"] = f"signal {signal.Signals(signum).name}"

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C in the server's terminal is the server's business
    _die_with_parent()
    if parent and os.getppid() != parent:
        return EXIT_INTERRUPTED

    store = JobStore(db)
    row = store.get_raw(job_id)
    if row is None or row["status"] != "running" or row["attempt"] != attempt:
        return 0
    import sphcore

    opts = json.loads(row["options_json"])
    t_end, every, max_steps = float(opts["t_end"]), float(opts["every"]), int(opts["max_steps"])
    # el0, timings0: wall time and per-module timings of the earlier attempts a resumed attempt continues, so
    # that the job reports cumulative values (as the results file's /timings do: ResultWriter adds them)
    state = {"sim": None, "last": 0.0, "wall0": time.perf_counter(), "cancel": None, "step0": 0, "f0": 0.0,
             "el0": 0.0, "timings0": {}, "warnings": []}

    def fraction(steps, t):
        frac = min(1.0, t / t_end) if t_end > 0 else 0.0
        return max(frac, min(1.0, steps / max_steps))

    def live_progress(sim):
        """The progress report (a stopped job's ETA is cleared by the store: store.finish / interrupt)."""
        el = time.perf_counter() - state["wall0"]
        frac = fraction(sim.steps, sim.time)
        f0 = state["f0"]  # a resumed attempt starts part-way: rates and ETA count this attempt's work
        eta = (el * (1.0 - frac) / (frac - f0)) if frac > f0 else None
        return {"step": sim.steps, "time": sim.time, "t_end": t_end, "fraction": frac, "dt": sim.dt,
                "elapsed": state["el0"] + el, "eta": eta,
                "steps_per_s": (sim.steps - state["step0"]) / el if el > 0 else None,
                "n_excluded": int(getattr(sim, "n_excluded", 0)),   # fluid that left the domain, removed
                "warnings": list(state["warnings"])}

    def timings(sim):
        base = state["timings0"]
        return {k: base.get(k, 0.0) + float(v) for k, v in sim.timings.items()}

    def write_progress(force=False):
        """True when a report was due (written or not: a failed write must not skip the cancel poll)."""
        sim = state["sim"]
        t = time.monotonic()
        if sim is None or (not force and t - state["last"] < progress_interval):
            return False
        state["last"] = t
        try:
            store.progress(job_id, attempt, live_progress(sim), timings(sim))
        except sqlite3.OperationalError as exc:  # busy or full: the run goes on, the next report retries (was:
            print(f"progress not recorded: {exc}", file=sys.stderr, flush=True)  # the job failed on it)
        return True

    def progress(info):
        write_progress()
        return None

    def user_cancel():
        """Poll the row (every progress_interval): True for a user's cancel; a server stop sets stop['why']."""
        if not write_progress():
            return False
        if parent and os.getppid() != parent:
            stop["why"] = "server process gone"
            return False
        try:
            flag, mine = store.poll(job_id, attempt)
        except sqlite3.OperationalError as exc:   # as for the progress report: polled again next interval
            print(f"cancel flag not read: {exc}", file=sys.stderr, flush=True)
            return False
        if not mine:
            stop["why"] = "job no longer assigned to this worker"
        elif flag == "shutdown":
            stop["why"] = "server shutdown"
        elif flag is not None:
            state["cancel"] = flag
            return True
        return False

    def cancel():
        if stop["why"] is None and user_cancel():
            return True
        return stop["why"] is not None   # a server stop: the run stops cleanly (stop frame + checkpoint)

    try:
        scene = sphcore.Scene.model_validate_json(row["scene_json"])
        scene = scene.with_run(t_end=t_end, every=every)
        # what the library warns of as it sets the run up (_setup_warnings: a c0 low for the flow) goes
        # into the job's progress, where a client sees it, as well as into worker.log
        with warnings.catch_warnings(record=True) as caught:
            for cat in _setup_warnings(sphcore):
                warnings.simplefilter("always", cat)
            if attempt > 1 and checkpoint_every:  # re-queued: continue from the checkpoint in the old file
                sim, resumed, how = resume_or_start(sphcore, out, scene, opts)
                print(f"job {job_id} attempt {attempt}: {how}", flush=True)
                if resumed is not None:
                    state["timings0"] = file_timings(out)
                    state["el0"] = float(row["elapsed_before"] or 0.0)
                store.set_start(job_id, attempt, resumed, f"attempt {attempt} {how}")
            else:
                if attempt > 1:
                    _remove_results(out)
                    store.set_start(job_id, attempt, None, f"attempt {attempt} started again from t = 0 "
                                                            f"(checkpoints disabled)")
                sim = sphcore.Simulation(scene, strategy=opts["strategy"], precision=opts["precision"],
                                         threads=int(opts["threads"]))
        for w in caught:
            print(f"warning: {w.message}", file=sys.stderr, flush=True)
            if issubclass(w.category, _setup_warnings(sphcore)):
                state["warnings"].append(str(w.message))
        state["sim"], state["step0"], state["f0"] = sim, sim.steps, fraction(sim.steps, sim.time)
        store.progress(job_id, attempt, live_progress(sim), timings(sim), n_particles=sim.n_initial)
        # max_steps bounds the whole job: a resumed attempt gets what the earlier ones left
        with _final_checkpoint(bool(checkpoint_every)):
            sim.run(t_end=t_end, output=out, every=every, progress=progress, cancel=cancel,
                    max_steps=max(0, max_steps - sim.steps), checkpoint_every=int(checkpoint_every or 0))
    except sphcore.Cancelled:
        sim = state["sim"]
        if stop["why"] is not None:  # the server is stopping: it (or the next start) marks the job
            store.progress(job_id, attempt, live_progress(sim), timings(sim))
            return EXIT_INTERRUPTED
        store.finish(job_id, attempt, "cancelled", progress=live_progress(sim),
                     timings=timings(sim),
                     note=f"cancelled at step {sim.steps}, t = {sim.time:.6g}; frames so far kept")
        return 0
    except sphcore.SimulationDiverged as exc:
        sim = state["sim"]
        err = {"reason": f"simulation diverged: {exc.reason}", "step": int(exc.step), "time": float(exc.time)}
        store.finish(job_id, attempt, "failed", progress=live_progress(sim), timings=timings(sim),
                     error=err)
        return 0
    except Exception as exc:  # any other failure is the job's, reported with its reason
        traceback.print_exc()
        sim = state["sim"]
        err = {"reason": f"{type(exc).__name__}: {exc}"[:2000],
               "step": None if sim is None else sim.steps, "time": None if sim is None else sim.time}
        store.finish(job_id, attempt, "failed", error=clean(err),
                     progress=None if sim is None else live_progress(sim),
                     timings=None if sim is None else timings(sim))
        return 0
    note = None
    if sim.time < t_end:
        note = f"stopped at max_steps = {max_steps} before t_end (t = {sim.time:.6g} of {t_end:.6g})"
    # (done: ETA 0 -- store.finish sets it for every final state: 0 when done, else null)
    store.finish(job_id, attempt, "done", progress=live_progress(sim), timings=timings(sim),
                 note=note)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.worker")
    p.add_argument("--db", required=True)
    p.add_argument("--job", required=True)
    p.add_argument("--attempt", type=int, required=True)
    p.add_argument("--parent", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--progress-interval", type=float, default=0.25)
    p.add_argument("--checkpoint-every", type=int, default=0)
    a = p.parse_args(argv)
    return run_job(a.db, a.job, a.attempt, a.parent, a.out, a.progress_interval, a.checkpoint_every)


if __name__ == "__main__":
    sys.exit(main())
