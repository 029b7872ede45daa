"""Service settings (pydantic-settings; environment variables prefixed ``SPHCORE_``, e.g.
``SPHCORE_MAX_PARTICLES=50000``).  Every limit has a safe default."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

MAX_GRACE = 86_400.0   # s: the longest cancel_grace / shutdown_grace (a day)

# SPHCORE_* variables that are not service settings: read by the package, its build and its benchmark
# (the server passes them on to its workers).  Any other SPHCORE_* name is a misspelt setting.
PACKAGE_ENV = frozenset({
    "SPHCORE_COMPRESSION", "SPHCORE_SIMD", "SPHCORE_SIMD_ROWS", "SPHCORE_FINAL_CHECKPOINT",   # the package
    "SPHCORE_DEBUG", "SPHCORE_NATIVE", "SPHCORE_NO_OPENMP", "SPHCORE_BUILD_JOBS",             # setup.py
    "SPHCORE_BENCH_PROG", "SPHCORE_BENCH_SCRIPT",                                             # sphcore bench
})


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SPHCORE_", extra="ignore")

    data_dir: Path = Field(Path("sphcore-data"), description="job database (jobs.sqlite) and result files (jobs/<id>/)")
    max_particles: int = Field(200_000, ge=1, description="largest scene accepted (estimated particle count)")
    max_steps: int = Field(1_000_000, ge=1, description="longest run accepted (estimated or requested steps); "
                                                        "also a hard stop in the worker")
    max_frames: int = Field(10_000, ge=1, description="most output frames per run (t_end / every)")
    # (0 passed and made every POST /jobs a 429: at least one job must be able to queue)
    max_queued: int = Field(100, ge=1, description="queued jobs beyond this are refused with 429 (at least 1)")
    max_body_bytes: int = Field(1 << 20, ge=1024, description="request bodies over this get 413")
    max_concurrent: int = Field(1, ge=1, description="jobs running at the same time (one worker process each)")
    threads_per_job: Optional[int] = Field(None, ge=1, description="thread cap per job; None = all cores")
    requeue_interrupted: bool = Field(False, description="jobs interrupted by a server stop are queued again on the "
                                                         "next start (else they stay 'interrupted'); they resume "
                                                         "from their last checkpoint (see checkpoint_every)")
    checkpoint_every: Optional[int] = Field(200, ge=0, description="a running job writes a checkpoint into its "
                                                                   "out.h5 every this many steps (and at the end, "
                                                                   "and at a clean stop); a re-queued job resumes "
                                                                   "from it.  0 / None: no checkpoints (not even "
                                                                   "the final one; a clean stop still writes its "
                                                                   "own), re-queued jobs start again from t = 0")
    max_gauges: int = Field(100, ge=1, description="most gauges (points plus heights) per /jobs/{id}/gauges request")
    max_gauge_work: int = Field(20_000_000, ge=1, description="largest particles x frames a /jobs/{id}/gauges "
                                                              "request reads (beyond: 422, pick frames or download "
                                                              "the file)")
    # every float setting is finite and bounded: inf / nan / 1e300 would be accepted here and then break the
    # server later (thread.join(timeout=inf) raises OverflowError at shutdown)
    poll_interval: float = Field(0.2, gt=0, le=10, allow_inf_nan=False, description="supervisor poll period [s]")
    progress_interval: float = Field(0.25, gt=0, le=60, allow_inf_nan=False,
                                     description="worker progress / cancel-flag poll period [s]")
    cancel_grace: float = Field(30.0, gt=0, le=MAX_GRACE, allow_inf_nan=False,
                                description="seconds a running job gets to stop after a cancel before its worker "
                                            "is killed (at most a day)")
    shutdown_grace: float = Field(10.0, ge=0, le=MAX_GRACE, allow_inf_nan=False,
                                  description="seconds a worker gets to finalise its file on shutdown (at most a day)")

    @property
    def db_path(self) -> Path:
        return Path(self.data_dir) / "jobs.sqlite"

    def job_dir(self, job_id: str) -> Path:
        return Path(self.data_dir) / "jobs" / job_id

    def effective_threads(self, requested: Optional[int]) -> int:
        """A job's thread count: its request, capped by threads_per_job and the machine's cores."""
        import os

        cores = os.cpu_count() or 1
        cap = min(self.threads_per_job or cores, cores)
        return max(1, min(requested or cap, cap))


def unknown_env(environ) -> list[str]:
    """'SPHCORE_X (did you mean SPHCORE_Y?)' for each SPHCORE_* variable that is neither a setting nor one of
    the package's own: pydantic-settings ignores such names, so a misspelt limit would silently keep its
    default (SPHCORE_MAX_PARTICLE=1000000 left the limit at 200000)."""
    import difflib

    known = {f"SPHCORE_{name.upper()}" for name in Settings.model_fields} | PACKAGE_ENV
    out = []
    for key in sorted(environ):
        if key.upper().startswith("SPHCORE_") and key.upper() not in known:
            near = difflib.get_close_matches(key.upper(), sorted(known), n=1, cutoff=0.7)
            out.append(f"{key} (did you mean {near[0]}?)" if near else key)
    return out

