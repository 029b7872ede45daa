"""Request and response models of the job service."""
from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, model_validator

from sphcore import Scene

Status = Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]
Strategy = Literal["reftable", "atomic", "private", "gather", "stencil"]
Precision = Literal["float64", "float32"]


def _example() -> dict:
    import json

    from sphcore import scenes

    return {"scene": json.loads(scenes.dam_break(dim=2, dx=0.05, t_end=0.02).model_dump_json()),
            "every": 0.01, "threads": 1}


class BuilderRequest(BaseModel):
    """A scene made on the server by one of `GET /scenes`' builders (as `sphcore run NAME --set ...`)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="a builder of GET /scenes, e.g. dam_break")
    params: dict[str, Any] = Field(default_factory=dict, description="its parameters (GET /scenes: names, limits, "
                                                                     "defaults) and any Run field")
    set: dict[str, Any] = Field(default_factory=dict, description="Scene fields by dotted path, set on the built "
                                "scene as `sphcore run NAME --set` does for what is not a builder parameter, e.g. "
                                "{\"physics.wall_model\": \"adami\", \"physics.delta\": 0.1}")


class JobRequest(BaseModel):
    """A run: a Scene (the same JSON `sphcore run scene.json` takes), or a builder's name and parameters (the
    server makes the scene: no sphcore needed on the client), and optional run overrides."""

    # (the run overrides are strict: `true` or "5" for a number is a 422, not 1 / 5)
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        _example(), {"builder": {"name": "dam_break", "params": {"dim": 2, "dx": 0.05}}, "t_end": 0.02}]})

    scene: Optional[Scene] = Field(None, description="the scene; or give builder")
    builder: Optional[BuilderRequest] = Field(None, description="a builder and its parameters, instead of scene")
    t_end: Optional[float] = Field(None, gt=0, allow_inf_nan=False, strict=True,
                                   description="end time [s]; default scene.run.t_end")
    strategy: Optional[Strategy] = Field(None, description="interaction strategy; default scene.run.strategy")
    precision: Optional[Precision] = Field(None, description="default scene.run.precision")
    threads: Optional[int] = Field(None, ge=1, le=4096, strict=True,
                                   description="OpenMP threads; capped by the server's threads_per_job and the cores")
    every: Optional[float] = Field(None, gt=0, allow_inf_nan=False, strict=True,
                                   description="output interval [s]; default scene.run.every or t_end / 20")
    max_steps: Optional[int] = Field(None, ge=1, le=2**62, strict=True, description="stop after this many steps")

    @model_validator(mode="after")
    def _one_scene(self):
        if (self.scene is None) == (self.builder is None):
            raise ValueError("give exactly one of scene (a Scene JSON) and builder ({name, params})")
        return self


class JobOptions(BaseModel):
    t_end: float
    every: float
    strategy: Strategy
    precision: Precision
    threads: int
    max_steps: int = Field(description="hard step limit of the run (requested, or the server's max_steps)")
    estimated_steps: Optional[int] = None


class Progress(BaseModel):
    step: int
    time: Optional[float] = None
    t_end: Optional[float] = None
    fraction: Optional[float] = None
    eta: Optional[float] = Field(None, description="estimated seconds of wall time left, while running; 0 once "
                                                   "done, null once stopped otherwise (and while queued again)")
    elapsed: Optional[float] = Field(None, description="wall seconds the run has taken (a resumed job: its earlier "
                                                       "attempts included, as in timings)")
    steps_per_s: Optional[float] = None
    dt: Optional[float] = None
    n_excluded: Optional[int] = Field(None, description="fluid particles removed from the run so far because they "
                                                        "left the domain (the results file's /excluded group)")
    warnings: list[str] = Field(default_factory=list, description="what sphcore warned of as it set the run up, "
                                                                  "e.g. a c0 low for the flow (CompressibilityWarning), "
                                                                  "float32 positions too coarse for the domain "
                                                                  "(PrecisionWarning), a fixed run.dt above the "
                                                                  "start's bounds (TimeStepWarning)")


class JobError(BaseModel):
    reason: str
    step: Optional[int] = None
    time: Optional[float] = None


class ResultLinks(BaseModel):
    h5: Optional[str] = Field(None, description="URL of the HDF5 results: set once the job has stopped (done, "
                                                "failed, cancelled, interrupted) and wrote a file; null while "
                                                "queued or running (the download is 409 then), and when the "
                                                "file could not be read as the job stopped (set aside as "
                                                "out.h5.unreadable, the note says so)")
    xmf: Optional[str] = Field(None, description="URL of the XDMF sidecar: set with h5 (written on demand when "
                                                 "the worker was killed before writing it)")


class Job(BaseModel):
    id: str
    status: Status
    created: datetime
    started: Optional[datetime] = None
    finished: Optional[datetime] = None
    updated: Optional[datetime] = None
    scene_name: str
    n_particles: int = Field(..., description="the scene's particles: estimated from the builder's parameters at "
                                              "submission, the exact count once the job has started (a builder's "
                                              "walls and rounding make them differ by a few per cent)")
    n_excluded: Optional[int] = Field(
        None, description="fluid particles removed from the run because they left the domain (recorded in the "
                          "results file's /excluded group; bounded by the scene's run.max_out_fraction): live while "
                          "running, final once stopped; null before the job's first progress report")
    options: JobOptions
    progress: Optional[Progress] = None
    timings: dict[str, float] = Field(
        default_factory=dict, description="cumulative seconds per module: neighbour, interaction, update, output "
                                          "(a resumed job: over all attempts its results file continues)")
    error: Optional[JobError] = None
    note: Optional[str] = None
    cancel_requested: bool = Field(False, description="a user's DELETE asked this job to stop (a server stop does "
                                                      "not count)")
    attempt: int = 0
    worker_pid: Optional[int] = Field(None, description="pid of the worker process while running")
    resumed_from_step: Optional[int] = Field(
        None, description="this attempt (a re-queued job) continued from the checkpoint at this step of its "
                          "results file; None: it ran from t = 0")
    result: ResultLinks = Field(default_factory=ResultLinks)


class Gauges(BaseModel):
    """Gauge readings over a job's frames (sphcore.probe), as a table: one row per frame, ``t`` first; a value
    is null where the gauge is dry (no fluid within 2h, or no free surface above a height gauge); particles
    without a finite position (a diverged run's last frame) are left out."""
    columns: list[str] = Field(description="'t', then e.g. 'p@(0.1,0.05)', 'v_x@(...)', 'support@(...)', "
                                           "'height@(0.1)'")
    rows: list[list[Optional[float]]]


class JobList(BaseModel):
    jobs: list[Job]
    total: int
    limit: int
    offset: int


class SceneInfo(BaseModel):
    name: str
    params: dict[str, Any] = Field(description="the builder's parameters and their defaults")
    limits: dict[str, str] = Field(description="each parameter's type and limits in words, e.g. 'int >= 1'")
    params_schema: dict[str, Any] = Field(description="JSON schema of the parameters (types, limits, defaults)")
    doc: str


class Health(BaseModel):
    ok: bool
    version: str
    openmp: dict[str, Any]
    cpu_count: int
    queue_length: int
    running: int
    max_concurrent: int
    counts: dict[str, int]


class Message(BaseModel):
    detail: str


class ValidationItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationMessage(BaseModel):
    detail: list[ValidationItem]
