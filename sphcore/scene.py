"""Scene model: everything needed to reproduce a run, as one JSON document.

A Scene is either *built* (``builder`` names a function in :mod:`sphcore.scenes` plus its
parameters, so the JSON stays small and the particles are regenerated exactly) or *explicit*
(``particles`` carries the arrays, as made by :func:`sphcore.scenes.from_arrays`).  The JSON
(``model_dump_json`` / ``model_validate_json``) is what the job service accepts, what the HDF5
file stores, and what a resumed run checks its physics against.

Validation names the field and the bound.  Limits that depend on who is asking (the job
service allows fewer particles than a workstation) come through the validation context:
``Scene.model_validate_json(text, context={"max_particles": 100_000})``; with
``"max_particles_name": "max_particles"`` the message names the caller's setting
(``particles: 250000 particles exceed the limit max_particles=100000``).
"""
from __future__ import annotations

import json
import math
from typing import Any, Literal, Optional

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, ValidationInfo, field_validator,
                      model_validator)

import contextvars

#: the cell list's cells (its keys are int64): a domain reaching this many for its h is refused
MAX_TOTAL_CELLS = 2**62
#: the most points of a Motion table (law 'table')
MAX_TABLE = 1_000_000

from .state import validate_particles

#: set while a Scene's validator rebuilds its builder's scene (which validates a Scene of its own)
_REBUILDING = contextvars.ContextVar("sphcore_scene_rebuilding", default=False)

#: default ceiling on the particle count of one scene (a setting of the service lowers it)
DEFAULT_MAX_PARTICLES = 20_000_000
#: the paper's calibrated viscous constant in 3D (Cleary 1998).  2D has no value in the paper: its
#: default is calibrated the way the paper's was -- the xi that makes the viscous term exact for shear
#: (Couette) flow on the particle lattice at the scene's h/dx (4.947 at h/dx = 1.3, tending to the
#: continuum value d + 2 = 4 for large h/dx); the continuum value itself leaves the effective viscosity
#: 19 % low at h/dx = 1.3 (measured in Couette flow)
XI_3D = 4.96333
XI_2D_CONTINUUM = 4.0
STRATEGIES = ("reftable", "atomic", "private", "gather", "stencil")
PRECISIONS = ("float64", "float32")
INTEGRATORS = ("symplectic", "pec")
#: supported h/dx.  Below 1 the Wendland support (2h) holds only the 4 (6) axis and 4 (12) diagonal lattice
#: neighbours in 2D (3D) or fewer, and the 2D viscous term's lattice calibration (Physics.xi) runs away:
#: xi = 7.1 at 1.0, 47 at 0.8, 304 at 0.75, infinite below 1/sqrt(2), where the support misses the diagonals
H_OVER_DX_RANGE = (1.0, 4.0)


def validation_message(exc) -> str:
    """One line naming the field(s) of a pydantic ValidationError (``run.cfl: Input should be greater than 0
    (got -1)``): what the builders, from_arrays and the CLI report."""
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "__root__")
        msg = e.get("msg", "")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        inp = e.get("input")
        if e.get("type") != "extra_forbidden" and isinstance(inp, (int, float, str)) and len(repr(inp)) <= 40:
            msg += f" (got {inp!r})"  # the value given, as the builders' messages say it (not whole objects)
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


class FieldError(ValueError):
    """A model made or changed directly (``sphcore.Physics(c0=-1)``, ``run.cfl = 0``) with bad fields: one
    line naming each field and its limit, after the model's name (pydantic's own text ran to several lines
    with a web address).  ``detail`` is the line without the model's name."""

    def __init__(self, model: str, detail: str):
        super().__init__(f"{model}: {detail}")
        self.detail = detail


def field_message(exc: ValueError) -> str:
    """The one-line ``field: limit (got value)`` text of a pydantic ValidationError or a FieldError."""
    return exc.detail if isinstance(exc, FieldError) else validation_message(exc)


class _OneLineErrors(type(BaseModel)):    # (pydantic's model metaclass, not imported from its private module)
    """``Physics(c0=-1)`` called directly raises a FieldError; pydantic's own validation (model_validate,
    nested models, the service's JSON) does not call the class, so its located errors stay as they are (an
    overridden __init__ would be called there too, and its errors lose their locations)."""

    def __call__(cls, *args, **kwargs):
        try:
            return super().__call__(*args, **kwargs)
        except ValidationError as exc:
            raise FieldError(cls.__name__, validation_message(exc)) from None


class _Strict(BaseModel, metaclass=_OneLineErrors):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)
    #: why this object may not change (set by freeze() on a Simulation's own scene), or None
    _frozen_by: Optional[str] = PrivateAttr(None)

    def __setattr__(self, name, value):
        if not name.startswith("_"):
            why = (self.__pydantic_private__ or {}).get("_frozen_by")
            if why:
                raise AttributeError(f"{type(self).__name__}.{name}: {why}")
        try:
            super().__setattr__(name, value)
        except ValidationError as exc:
            raise FieldError(type(self).__name__, validation_message(exc)) from None

    def __eq__(self, other):
        """Equal fields (pydantic's own also compared the private freeze flag: a Simulation's scene differed
        from the one it was made of)."""
        if not isinstance(other, BaseModel):
            return NotImplemented
        return type(self) is type(other) and self.__dict__ == other.__dict__

    __hash__ = None

    def __delattr__(self, name):
        why = (self.__pydantic_private__ or {}).get("_frozen_by")
        if why and not name.startswith("_"):
            raise AttributeError(f"{type(self).__name__}.{name}: {why}")
        super().__delattr__(name)

    def model_copy(self, *, update=None, deep: bool = False):
        """pydantic's copy, which may be changed: a deep copy throughout, a shallow one at its top (the parts
        it shares with a frozen original stay frozen).  ``update``'s values are not validated (Scene.replace
        validates), but its names are, and a dict is refused where a model goes: pydantic took a mistyped
        name silently, and ``{"physics": {"c0": 50}}`` became a whole Physics of defaults (the dam break
        lost its gravity)."""
        fields = type(self).model_fields
        for key, value in (update or {}).items():
            if key not in fields:
                raise ValueError(f"{type(self).__name__}.model_copy(update=): {key!r} is not a field; known: "
                                 f"{sorted(fields)}")
            if isinstance(self.__dict__.get(key), BaseModel) and isinstance(value, dict):
                raise ValueError(f"{type(self).__name__}.model_copy(update={{{key!r}: dict}}) would replace the whole "
                                 f"{type(self.__dict__[key]).__name__} with an unchecked dict (fields left out lose "
                                 f"their values); change single fields with Scene.replace({{'{key}.<field>': value}})")
        out = super().model_copy(update=update, deep=deep)
        freeze(out, None, deep)
        return out

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_numbers(cls, value, info: ValidationInfo):
        # pydantic's lax mode reads true as 1 (physics.rho0: true -> 1.0 kg/m^3): a boolean is taken only
        # by a boolean field
        if isinstance(value, bool) and cls.model_fields[info.field_name].annotation is not bool:
            raise ValueError("expected a number, not a boolean")
        return value


def freeze(model: BaseModel, why: Optional[str], deep: bool = True) -> None:
    """Refuse (AttributeError, with ``why``) every later assignment to ``model``'s fields -- and, with
    ``deep``, its sub-models' (lists of them too); ``why = None`` allows them again."""
    if not isinstance(model, _Strict):
        return
    model.__pydantic_private__ = {**(model.__pydantic_private__ or {}), "_frozen_by": why}
    if not deep:
        return
    for name in type(model).model_fields:
        value = model.__dict__.get(name)
        if isinstance(value, list):     # (a list of models: motion, damping; not a particle array's rows, which
            if value and isinstance(value[0], _Strict):    # a per-item walk made O(N) at every copy)
                for item in value:
                    freeze(item, why, True)
        elif isinstance(value, _Strict):
            freeze(value, why, True)


#: a builder-made scene's fields that come from its params alone (the rest a file or a replace may have edited)
BUILDER_DERIVED = ("dim", "dx", "h", "domain_lo", "domain_hi", "periodic", "particles", "builder")


def remade_with_params(data: dict, new: dict) -> dict:
    """A builder-made scene's JSON data (a dict) made again by its builder with the params ``new`` changed:
    the scene the builder makes of them, with the data's own edits kept -- every physics, run or scene field
    whose value differs from what the builder makes of the data's params.  A param the builder resolved from
    its default (None: a width of n / 4 rows, a tank height of 1.5 depth) is resolved again from the new
    params, not kept at the old value (--set H=0.5 kept a 1 m tank's width 1.0 and its viscosity).  A
    ValueError when the data's motion is not the builder's (it was edited: new params would make it again)."""
    from . import scenes as _scenes

    b = data["builder"]
    name, old = b["name"], dict(b["params"])
    entry = _scenes.BUILDERS[name]
    defaults = entry.params
    passed = dict(old)
    for k, default in defaults.items():   # (params stored resolved from None: pass None again, unless set)
        if default is None and old.get(k) is not None and k not in new:
            try:
                again = _scenes.build(name, **{**old, k: None}).builder.params.get(k)
            except (TypeError, ValueError):
                continue
            if again == old[k]:
                passed[k] = None
    before = json.loads(_scenes.build(name, **old).model_dump_json())
    after = json.loads(_scenes.build(name, **{**passed, **new}).model_dump_json())
    if data.get("motion", []) != before.get("motion", []):
        # (kept, it ran the old params' motion: the new period, the new wall rows of a finer dx, not moved)
        raise ValueError(f"{', '.join(sorted(new))}: the scene's motion is not the one builder {name!r} makes of "
                         f"its params, and new params make the motion again; edit the motion (motion.K.<field>), "
                         f"or change the params where the scene was made")
    for key, mine in data.items():
        if key in BUILDER_DERIVED or key not in before:
            continue
        if isinstance(mine, dict) and isinstance(before[key], dict):
            for k, v in mine.items():
                if before[key].get(k) != v:
                    after[key][k] = v
        elif mine != before[key]:
            after[key] = mine
    return after


def _builder_entry(name: str):
    from . import scenes as _scenes

    return _scenes.BUILDERS[name]


def _path_step(node, key: str, where: str):
    """node[key] for a dotted path's step: a list takes an index, a dict a name it has."""
    if isinstance(node, list):
        if not (key.isdecimal() and int(key) < len(node)):
            raise ValueError(f"replace: {where}: {key!r} is not an index of its list (0..{len(node) - 1})")
        return node[int(key)]
    if not isinstance(node, dict) or key not in node:
        raise ValueError(f"replace: {where!r} is not a field" + (f"; known there: {sorted(node)}"
                                                                  if isinstance(node, dict) else ""))
    return node[key]


class Physics(_Strict):
    """Fluid model.  Work a term needs is done only when the term is on."""

    rho0: float = Field(1000.0, gt=0, description="reference density [kg/m^3]")
    c0: float = Field(..., gt=0, description="numerical sound speed [m/s] (Tait EOS, Eq. 5)")
    gamma: float = Field(7.0, ge=1.0, le=10.0, description="Tait exponent (paper: 7)")
    viscosity: float = Field(0.0, ge=0, description="dynamic viscosity mu [Pa s]; 0 skips the viscous term")
    gravity: Optional[list[float]] = Field(None, description="body force per unit mass [m/s^2], one per axis; None = off")
    xi: Optional[float] = Field(None, gt=0, description="viscous constant of Eq. 3; default 4.96333 (3D, the paper) / "
                                "the lattice-calibrated value for the scene's h/dx (2D, 4.947 at 1.3)")
    eta_over_h: float = Field(0.01, gt=0, le=1.0, description="eta / h, singularity smoothing of Eq. 3 (paper: 0.01)")
    delta: float = Field(0.0, ge=0.0, le=1.0, description="delta-SPH density diffusion coefficient (Molteni & "
                         "Colagrossi 2009; 0.1 is usual); 0 = off")
    wall_rho_floor: bool = Field(True, description="wall particles keep rho >= rho0, p >= 0 (DualSPHysics)")
    wall_model: Literal["dynamic", "adami"] = Field(
        "dynamic", description="wall particles' pressure: dynamic = their density by continuity (Crespo et al. "
        "2007, DualSPHysics' DBC: a dry wall the fluid rises along is compressed and pushes it back); adami = "
        "the fluid's pressure around them plus the hydrostatic head (Adami, Hu & Adams 2012, PySPH), set at "
        "every evaluation: for water that climbs dry walls (sloshing, run-up), 2.5-4x the dynamic boundary's "
        "pressure noise in an impact (README, Validation)")

    @field_validator("gravity")
    @classmethod
    def _finite_gravity(cls, g):
        if g is not None and not all(math.isfinite(x) for x in g):
            raise ValueError("gravity components must be finite")
        return g


class Run(_Strict):
    """How to integrate.  Every field may be overridden per run (CLI --set, service options)."""

    t_end: float = Field(1.0, gt=0, description="end time [s]")
    integrator: Literal["symplectic", "pec"] = Field(
        "symplectic",
        description="symplectic: DualSPHysics' symplectic predictor-corrector, 2 force evaluations per step; "
        "pec: the same scheme with the previous midpoint rates in the predictor, 1 evaluation per step",
    )
    cfl: float = Field(0.2, gt=0, le=2.0, description="Courant number of the adaptive time step")
    dt: Optional[float] = Field(None, gt=0, description="fixed time step [s]; None = adaptive (CFL, force, viscous)")
    every: Optional[float] = Field(None, gt=0, description="output interval in simulated time; None = t_end / 20")
    strategy: Literal["reftable", "atomic", "private", "gather", "stencil"] = Field(
        "reftable", description="interaction strategy: reftable (the paper's reference table), atomic, private, "
        "gather (no list, pairs twice), stencil (no list, half-stencil cell walk: the fastest)")
    precision: Literal["float64", "float32"] = "float64"
    skin: float = Field(0.0, ge=0, le=1.0, description="neighbour-list (stencil: cell-list) skin as a fraction of 2h; 0 = rebuild every evaluation")
    rho_band: float = Field(0.5, gt=0, lt=1.0, description="divergence if |rho/rho0 - 1| exceeds this")
    dt_floor: float = Field(1e-12, gt=0, description="divergence if the adaptive dt falls below this")
    max_out_fraction: float = Field(
        0.05, ge=0, le=1.0,
        description="fluid particles that leave the domain through a non-periodic face (a splash over an open "
        "tank's wall) are removed from the run, as DualSPHysics excludes them, up to this fraction of the "
        "initial fluid; one more stops the run as diverged (0 = stop at the first)")
    checkpoint_every: Optional[int] = Field(None, ge=1, description="write a restart checkpoint every this many steps")
    max_steps: Optional[int] = Field(None, ge=1, description="stop after this many steps of one run (a resumed "
                                                            "run counts its own steps afresh)")


class Particles(_Strict):
    """Explicit particle arrays (lists in JSON).  v, rho, mass, kind default sensibly."""

    # NaN/inf pass here so the Scene's particle check refuses them naming the array ("particles.mass ...
    # must be finite") instead of one pydantic error per element
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=True)

    x: list[list[float]]
    v: Optional[list[list[float]]] = None
    rho: Optional[list[float]] = None
    mass: Optional[list[float]] = None
    kind: Optional[list[int]] = None
    mu: Optional[list[float]] = Field(None, description="per-particle dynamic viscosity [Pa s]; None = physics.viscosity")


def rotate_about(p: np.ndarray, c: np.ndarray, k: np.ndarray, angle: float) -> np.ndarray:
    """Points p (N, 3) turned by ``angle`` [rad] about the unit axis k through c (Rodrigues' formula,
    right-handed)."""
    r = p - c
    cs, sn = math.cos(angle), math.sin(angle)
    return c + r * cs + np.cross(k, r) * sn + np.outer(r @ k, k) * (1.0 - cs)


def _no_boolean_items(cls, value):
    """A list field's validator: JSON true / false are not coordinates (lax mode read them as 1 and 0)."""
    if isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in value):
        raise ValueError("expected numbers, not booleans")
    return value


class Motion(_Strict):
    """Prescribed motion of a group of wall particles: a piston or flap wavemaker, a shaken or pitching tank
    (DualSPHysics' mvrectsinu / mvrotsinu, and mvpredef for a table).  The group is the wall particles whose
    *initial* positions lie in the box [select_lo, select_hi]; fluid in the box does not move with it.  With
    tau = max(t - start, 0) the motion's coordinate s(t) follows one of two laws:

    * ``law='sine'`` (the default): s(t) = amplitude * (sin(2 pi tau / period + phase) - sin(phase)), zero at
      the start: phase = -pi/2 starts at rest (s = amplitude (1 - cos): a stroke of 2 amplitude), phase = 0
      with the largest speed;
    * ``law='table'``: s is interpolated linearly in tau between the pairs (``times``, ``values``), held at its
      last value after the last time (the group stops) and at 0 before the first; ``values[0]`` must be 0 (the
      group starts where its particles are).  A ramp at constant speed U for D seconds is ``times=[0, D]``,
      ``values=[0, U D]``; a piston signal measured in a flume is its samples (``np.loadtxt`` them).

    'translate' moves the group by s(t) along ``direction`` (a unit vector is made of it) [m]; 'rotate' turns
    it by the angle s(t) [rad] about ``center`` (2D: about z; 3D: about ``axis``, right-handed).  Each step
    moves the group exactly to where the law puts it at the step's end, at the chord velocity, which the
    viscous term and the dynamic boundary see."""

    kind: Literal["translate", "rotate"] = "translate"
    select_lo: list[float] = Field(..., description="the moving group: wall particles starting inside this box [m]")
    select_hi: list[float]
    law: Literal["sine", "table"] = Field("sine", description="'sine': amplitude, period, phase; 'table': times, "
                                                                "values (linear between them)")
    amplitude: Optional[float] = Field(None, ge=-1e9, le=1e9, description="sine: m (translate) or rad (rotate); its "
                                                                          "sign sets the first way")
    period: Optional[float] = Field(None, ge=1e-12, le=1e12, description="sine: s")
    phase: float = Field(0.0, ge=-1e3, le=1e3, description="sine: rad: -pi/2 starts at rest, 0 at the largest "
                                                            "speed")
    times: Optional[list[float]] = Field(None, min_length=2, max_length=MAX_TABLE,
                                         description="table: the times after start [s], increasing, from >= 0")
    values: Optional[list[float]] = Field(None, min_length=2, max_length=MAX_TABLE,
                                          description="table: s at those times, m (translate) or rad (rotate); "
                                                      "values[0] = 0")
    start: float = Field(0.0, ge=0, le=1e12, description="s: the group is still before this time")
    direction: Optional[list[float]] = Field(None, description="translate: the axis of motion (normalised)")
    center: Optional[list[float]] = Field(None, description="rotate: the centre of rotation [m]")
    axis: Optional[list[float]] = Field(None, description="rotate in 3D: the rotation axis (normalised); 2D: "
                                                           "leave None (about z)")

    @model_validator(mode="after")
    def _check_law(self):
        if self.law == "sine":
            missing = [n for n in ("amplitude", "period") if getattr(self, n) is None]
            if missing:
                raise ValueError(f"law 'sine' needs {' and '.join(missing)}")
            if self.times is not None or self.values is not None:
                raise ValueError("times and values are for law 'table'")
            return self
        given = [n for n in ("amplitude", "period") if getattr(self, n) is not None]
        if given or self.phase != 0.0:
            raise ValueError(f"{', '.join(given) or 'phase'} is for law 'sine'; law 'table' takes times and values")
        if self.times is None or self.values is None:
            raise ValueError("law 'table' needs times and values (at least 2 of each)")
        t, v = self.times, self.values
        if len(t) != len(v):
            raise ValueError(f"times and values must have the same length, got {len(t)} and {len(v)}")
        if t[0] < 0:
            raise ValueError(f"times[0] must be >= 0 (times are counted from start), got {t[0]:g}")
        bad = next((k for k in range(1, len(t)) if not t[k] > t[k - 1]), None)
        if bad is not None:
            raise ValueError(f"times must increase: times[{bad}] = {t[bad]:g} after times[{bad - 1}] = {t[bad - 1]:g}")
        if t[-1] > 1e12:
            raise ValueError(f"times must be <= 1e12 s, got {t[-1]:g}")
        if v[0] != 0.0:
            raise ValueError(f"values[0] must be 0 (the group starts where its particles are), got {v[0]:g}")
        if max(abs(x) for x in v) > 1e9:
            raise ValueError("values must lie in [-1e9, 1e9]")
        return self

    _no_booleans = field_validator("select_lo", "select_hi", "direction", "center", "axis", "times", "values",
                                   mode="before")(_no_boolean_items)

    def check_dim(self, d: int, where: str):
        for name in ("select_lo", "select_hi"):
            if len(getattr(self, name)) != d:
                raise ValueError(f"{where}.{name} must have {d} entries (dim={d})")
        if not all(lo <= hi for lo, hi in zip(self.select_lo, self.select_hi)):
            raise ValueError(f"{where}: select_lo must be <= select_hi on every axis")
        if self.kind == "translate":
            if self.direction is None or len(self.direction) != d or not any(self.direction):
                raise ValueError(f"{where}.direction: a translation needs a non-zero direction of {d} entries")
            if self.center is not None or self.axis is not None:
                raise ValueError(f"{where}: center and axis are for kind 'rotate'")
        else:
            if self.center is None or len(self.center) != d:
                raise ValueError(f"{where}.center: a rotation needs its centre, {d} entries")
            if d == 3 and (self.axis is None or len(self.axis) != 3 or not any(self.axis)):
                raise ValueError(f"{where}.axis: a 3D rotation needs a non-zero axis of 3 entries")
            if d == 2 and self.axis is not None:
                raise ValueError(f"{where}.axis: a 2D rotation is about z; leave axis None")
            if self.direction is not None:
                raise ValueError(f"{where}.direction is for kind 'translate'")

    def extremes(self) -> tuple[float, float]:
        """The least and largest s(t) over all t, in order: sine, amplitude (+-1 - sin(phase)); table, the
        least and largest value (0 among them)."""
        if self.law == "table":
            return float(min(self.values)), float(max(self.values))
        a, b = self.amplitude * (-1.0 - math.sin(self.phase)), self.amplitude * (1.0 - math.sin(self.phase))
        return (a, b) if a <= b else (b, a)

    @staticmethod
    def unit(vector) -> np.ndarray:
        """``vector`` normalised, scaled first so that a norm of 1e200 or 1e-200 neither overflows nor vanishes."""
        v = np.asarray(vector, dtype=np.float64)
        v = v / np.abs(v).max()
        return v / np.linalg.norm(v)

    def coordinate(self, t: float) -> float:
        """s(t): the displacement [m] or angle [rad] at time t."""
        tau = max(float(t) - self.start, 0.0)
        if self.law == "table":
            return float(np.interp(tau, self.times, self.values, left=0.0))
        return self.amplitude * (math.sin(2.0 * math.pi * tau / self.period + self.phase) - math.sin(self.phase))

    def acceleration(self, t: float) -> float:
        """s''(t) [m/s^2 or rad/s^2]: a sine's -A w^2 sin(w (t - start) + phase) from its start (0 before); a
        table's 0 (piecewise linear: its kinks are impulses, which the walls' chord velocities carry)."""
        tau = float(t) - self.start
        if self.law == "table" or tau < 0.0:
            return 0.0
        w = 2.0 * math.pi / self.period
        return -self.amplitude * w * w * math.sin(w * tau + self.phase)

    def rate(self, t: float) -> float:
        """s'(t): a sine's A w cos(w (t - start) + phase) from its start (0 before); a table's slope there."""
        tau = float(t) - self.start
        if tau < 0.0:
            return 0.0
        if self.law == "table":
            k = int(np.clip(np.searchsorted(self.times, tau, side="right") - 1, 0, len(self.times) - 2))
            return 0.0 if tau >= self.times[-1] else float((self.values[k + 1] - self.values[k]) /
                                                           (self.times[k + 1] - self.times[k]))
        w = 2.0 * math.pi / self.period
        return self.amplitude * w * math.cos(w * tau + self.phase)

    def peak_rate(self) -> float:
        """The largest |ds/dt|: sine, amplitude 2 pi / period; table, its steepest segment."""
        if self.law == "table":
            return float(np.max(np.abs(np.diff(self.values) / np.diff(self.times))))
        return abs(self.amplitude) * 2.0 * math.pi / self.period

    def time_scale(self) -> float:
        """The law's shortest time [s]: the period, or the table's shortest interval."""
        return self.period if self.law == "sine" else float(np.min(np.diff(self.times)))

    def describe(self) -> str:
        """The law in words (``sphcore info``)."""
        unit = "m" if self.kind == "translate" else "rad"
        if self.law == "table":
            lo, hi = self.extremes()
            return (f"table of {len(self.times)} points over {self.times[-1]:g} s, s in [{lo:g}, {hi:g}] {unit}, "
                    f"peak rate {self.peak_rate():g} {unit}/s")
        return f"amplitude {self.amplitude:g} {unit}, period {self.period:g} s, phase {self.phase:g} rad"


class Damping(_Strict):
    """A damping zone (DualSPHysics' <damping> plane; a numerical beach that absorbs waves at a tank's end).
    The zone starts at the plane through ``start`` normal to ``end - start``; a fluid particle at a distance
    d beyond it has its velocity multiplied, after each step of length dt, by

        max(0, 1 - dt * redumax * f^2 * factor),    f = min(d / |end - start|, 1),

    componentwise (``factor`` per axis), up to ``overlimit`` beyond ``end`` (None: the whole half-space past
    ``end``).  The reduction grows smoothly from 0 at ``start`` to full at ``end``, so a wave entering it is
    damped over the zone's length with little reflection; a zone of one to two wavelengths is the usual
    choice (Altomare et al. 2017).  Wall particles are not touched; nor is anything when a scene has no zone."""

    start: list[float] = Field(..., description="a point on the plane where the damping starts [m]")
    end: list[float] = Field(..., description="where the damping reaches its full strength [m]; end - start is "
                                              "the zone's direction")
    overlimit: Optional[float] = Field(None, ge=0, le=1e12, description="m: how far beyond end the full damping "
                                                                        "goes on; None: everywhere beyond")
    redumax: float = Field(10.0, ge=0, le=1e9, description="1/s: the largest velocity reduction rate")
    factor: Optional[list[float]] = Field(None, description="per axis, in [0, 1], multiplying the reduction "
                                                            "(None: 1 on every axis)")

    _no_booleans = field_validator("start", "end", "factor", mode="before")(_no_boolean_items)

    def check_dim(self, d: int, where: str):
        for name in ("start", "end") + (("factor",) if self.factor is not None else ()):
            if len(getattr(self, name)) != d:
                raise ValueError(f"{where}.{name} must have {d} entries (dim={d})")
        if self.factor is not None and not all(0.0 <= f <= 1.0 for f in self.factor):
            raise ValueError(f"{where}.factor: each entry must lie in [0, 1], got {self.factor}")
        if not any(b != a for a, b in zip(self.start, self.end)):
            raise ValueError(f"{where}: end must differ from start (end - start is the zone's direction)")

    def length(self) -> float:
        """|end - start| [m]."""
        return float(np.linalg.norm(np.subtract(self.end, self.start, dtype=np.float64)))


class Builder(_Strict):
    name: str
    params: dict[str, Any] = Field(default_factory=dict)


class Scene(_Strict):
    """One SPH problem: geometry, particles (explicit or built), physics and run settings."""

    name: str = "custom"
    dim: Literal[2, 3] = 3
    domain_lo: list[float]
    domain_hi: list[float]
    periodic: list[int] = Field(default_factory=list, description="periodic axes (0 = x, 1 = y, 2 = z)")

    @field_validator("periodic", mode="before")
    @classmethod
    def _axes_not_booleans(cls, value):
        # JSON true / false are not axis numbers: a boolean mask must not pass for the axes 1, 0
        if isinstance(value, (list, tuple)):
            for a in value:
                if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)):
                    raise ValueError(f"axis indices (0 = x, 1 = y, 2 = z) expected, got {a!r}"
                                     + (" (a boolean)" if isinstance(a, (bool, np.bool_)) else ""))
        return value
    h: float = Field(..., gt=0, description="smoothing length [m] (kernel support 2h)")
    dx: float = Field(..., gt=0, description="initial particle spacing [m]")
    physics: Physics
    run: Run = Field(default_factory=Run)
    builder: Optional[Builder] = None
    particles: Optional[Particles] = None
    motion: list[Motion] = Field(default_factory=list, description="prescribed motion of wall particle groups "
                                 "(Motion: a wavemaker, a shaken or pitching tank); none: walls keep their velocity")
    damping: list[Damping] = Field(default_factory=list, description="damping zones (Damping: a numerical beach "
                                   "that absorbs waves); none: no damping work")
    diagnostics: list[Literal["front", "energy"]] = Field(
        default_factory=list, description="extra per-step diagnostics: 'front' (largest x of the fluid, the dam "
        "break's), 'energy' (the fluid's internal, potential and total energy beside the kinetic: "
        "Simulation.energy)")

    # ---- validation -------------------------------------------------------------------------
    @model_validator(mode="after")
    def _check(self, info: ValidationInfo):
        d = self.dim
        for field in ("domain_lo", "domain_hi"):
            vals = getattr(self, field)
            if len(vals) != d:
                raise ValueError(f"{field} must have {d} entries (dim={d}), got {len(vals)}")
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{field} must be finite")
        for a in range(d):
            if not self.domain_hi[a] > self.domain_lo[a]:
                raise ValueError(f"domain_hi[{a}] must be > domain_lo[{a}]")
        if any(a < 0 or a >= d for a in self.periodic) or len(set(self.periodic)) != len(self.periodic):
            raise ValueError(f"periodic axes must be distinct integers in [0, {d - 1}]")
        ratio = self.h / self.dx
        lo, hi = H_OVER_DX_RANGE
        if not lo <= ratio <= hi:
            raise ValueError(f"h/dx = {ratio:.4g} is outside the supported range [{lo}, {hi}]")
        self._check_periodic_lengths(self.run)
        if self.physics.gravity is not None and len(self.physics.gravity) != d:
            raise ValueError(f"physics.gravity must have {d} entries (dim={d})")
        for k, m in enumerate(self.motion):
            m.check_dim(d, f"motion[{k}]")
        for k, z in enumerate(self.damping):
            z.check_dim(d, f"damping[{k}]")
        self.cell_counts()      # (a domain too large for h: refused here, where a service job is submitted)
        if (self.builder is None) == (self.particles is None):
            raise ValueError("exactly one of 'builder' and 'particles' must be given")
        if self.builder is not None:
            from . import scenes as _scenes

            if self.builder.name not in _scenes.BUILDERS:
                raise ValueError(f"builder.name: unknown scene {self.builder.name!r}; known: {sorted(_scenes.BUILDERS)}")
            self.builder.__dict__["params"] = _scenes.BUILDERS[self.builder.name].check_params(self.builder.params)
        else:
            self._check_particles()
        limit, limit_name = DEFAULT_MAX_PARTICLES, None
        if info.context and info.context.get("max_particles") is not None:
            limit = int(info.context["max_particles"])
            limit_name = info.context.get("max_particles_name")   # the caller's setting, named in the message
        try:
            n = self.estimated_particles()
        except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError) as exc:
            raise ValueError(f"builder.params: invalid parameters for scene {self.builder.name!r}: "
                             f"{type(exc).__name__}: {exc}") from None
        if n > limit:
            raise ValueError(f"particles: {n} particles exceed the limit "
                             + (f"{limit_name}={limit}" if limit_name else f"of {limit}"))
        if self.builder is not None and not _REBUILDING.get():
            self._check_builder_geometry()       # after the limit: it may build the particles
        return self

    def check_motion(self, arrays: dict) -> list[np.ndarray]:
        """The particles of each motion group (indices into ``arrays``, the scene's particles): the wall
        particles starting in its box.  Refused by name: a box holding no wall particle, a particle in two
        groups, and a law that takes its group out of the domain on a non-periodic axis (DualSPHysics stops
        a run there; here the walls would go on outside it unchecked)."""
        x0 = np.asarray(arrays["x"], dtype=np.float64)
        wall = np.asarray(arrays["kind"]) != 0
        taken = np.zeros(len(x0), bool)
        groups = []
        lo_d, hi_d = np.asarray(self.domain_lo, float), np.asarray(self.domain_hi, float)
        for k, m in enumerate(self.motion):
            sel = wall & np.all((x0 >= np.asarray(m.select_lo, float)) & (x0 <= np.asarray(m.select_hi, float)), axis=1)
            if not sel.any():
                raise ValueError(f"motion[{k}]: no wall particle starts inside select_lo {m.select_lo} .. select_hi "
                                 f"{m.select_hi} (fluid in the box does not move with a group)")
            if (sel & taken).any():
                j = int(np.flatnonzero(sel & taken)[0])
                raise ValueError(f"motion[{k}]: wall particle {j} at {x0[j].tolist()} is in an earlier group too")
            taken |= sel
            ids = np.flatnonzero(sel)
            swept = self._swept(m, x0[ids])
            for a in range(self.dim):
                if a in self.periodic:
                    continue
                low, high = float(swept[:, a].min()), float(swept[:, a].max())
                if low < lo_d[a] or high > hi_d[a]:
                    raise ValueError(f"motion[{k}]: its walls reach {'xyz'[a]} = {low if low < lo_d[a] else high:.6g}, "
                                     f"beyond the domain [{lo_d[a]:g}, {hi_d[a]:g}] on axis {a}; widen the domain or "
                                     f"make the amplitude smaller")
            groups.append(ids)
        return groups

    def _swept(self, m: "Motion", p0: np.ndarray) -> np.ndarray:
        """The group's positions at the law's extremes (translate) or at 65 angles over its range (rotate)."""
        s_lo, s_hi = m.extremes()
        d = self.dim
        if m.kind == "translate":
            u = m.unit(m.direction)
            return np.concatenate([p0 + s_lo * u, p0 + s_hi * u])
        c = np.zeros(3)
        c[:d] = m.center
        k = np.array([0.0, 0.0, 1.0]) if d == 2 else m.unit(m.axis)
        p = np.zeros((len(p0), 3))
        p[:, :d] = p0
        return np.concatenate([rotate_about(p, c, k, th)[:, :d] for th in np.linspace(s_lo, s_hi, 65)])

    def cell_counts(self) -> list[int]:
        """Cells per axis of the cell list (side >= the cutoff 2h (1 + run.skin)), or a ValueError naming the
        domain when their product reaches 2^62 or an extent overflows (domain_hi = 1e308 was an OverflowError
        when the job started)."""
        cutoff = 2.0 * self.h * (1.0 + self.run.skin)
        counts, total = [], 1
        for a in range(self.dim):
            extent = self.domain_hi[a] - self.domain_lo[a]
            ratio = extent / cutoff
            if not math.isfinite(ratio) or ratio >= MAX_TOTAL_CELLS:
                raise ValueError(f"domain: its extent along axis {a}, {extent:g} m, is too large for h = {self.h:g} "
                                 f"({ratio:g} cells of the cutoff {cutoff:g} m)")
            counts.append(max(1, int(math.floor(ratio))))
            total *= counts[-1]
        if total >= MAX_TOTAL_CELLS:
            raise ValueError(f"domain: {total:,} potential cells reach the limit of 2^62 = {MAX_TOTAL_CELLS:,}; "
                             f"the domain is too large for h = {self.h}")
        return counts

    def _check_builder_geometry(self):
        """A built scene's geometry is what its builder makes of builder.params (the particles come from
        the params, the cell grid and the kernel from dim, dx, h, periodic and the domain): an edited
        Scene JSON whose fields and params disagree (dx changed, not the params, or the reverse) would run
        particles laid out for one spacing with the kernel of another.  The domain may differ (results
        files from an older builder) as long as the particles lie inside it."""
        from . import scenes as _scenes

        token = _REBUILDING.set(True)
        try:
            ref = _scenes.BUILDERS[self.builder.name].make(**self.builder.params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"builder.params: invalid parameters for scene {self.builder.name!r}: {exc}") from None
        finally:
            _REBUILDING.reset(token)
        how = (f"change builder.params instead (CLI: sphcore run {self.builder.name} --set <param>=...; "
               f"Python: sphcore.scenes.build({self.builder.name!r}, ...))")
        for field in ("dim", "dx", "h", "periodic"):
            mine, theirs = getattr(self, field), getattr(ref, field)
            same = (math.isclose(mine, theirs, rel_tol=1e-12, abs_tol=0.0) if isinstance(mine, float)
                    else mine == theirs)
            if not same:
                raise ValueError(f"{field} = {mine} differs from what builder {self.builder.name!r} makes of its "
                                 f"params ({theirs}); {how}")
        for a in self.periodic:      # a periodic length is the lattice's period: another one leaves a gap
            mine, theirs = self.domain_hi[a] - self.domain_lo[a], ref.domain_hi[a] - ref.domain_lo[a]
            if not math.isclose(mine, theirs, rel_tol=1e-12, abs_tol=0.0):
                raise ValueError(f"periodic axis {a}: length {mine:.6g} differs from the period {theirs:.6g} builder "
                                 f"{self.builder.name!r} lays its particles out with; {how}")
        if self.motion and self.motion != ref.motion:   # (the builder's own is right by construction)
            self.check_motion(self.make_particles())
        inside = all(lo <= rlo and hi >= rhi for lo, hi, rlo, rhi in
                     zip(self.domain_lo, self.domain_hi, ref.domain_lo, ref.domain_hi))
        if not inside:       # a smaller domain: the particles themselves must fit
            try:
                validate_particles(self.make_particles(), self.dim, self.domain_lo, self.domain_hi, self.periodic)
            except ValueError as exc:
                raise ValueError(f"{exc}: the domain [{self.domain_lo}, {self.domain_hi}] does not hold the "
                                 f"particles builder {self.builder.name!r} makes of its params") from None

    def _check_particles(self):
        """Explicit particles: the lists' shapes, then every value as the Simulation will check it (finite,
        rho and mass > 0, mu >= 0, kind 0/1, x inside the domain, no two at one position), so a bad Scene
        JSON is refused when it is submitted, not when its job starts."""
        p = self.particles
        n = len(p.x)
        d = self.dim
        if n == 0:   # (it ran: steps of nothing, frames without particles)
            raise ValueError("particles.x: at least one particle is needed, got none")
        if any(len(row) != d for row in p.x):
            raise ValueError(f"particles.x must be a list of {d}-vectors")
        if p.v is not None and (len(p.v) != n or any(len(row) != d for row in p.v)):
            raise ValueError(f"particles.v must be {n} x {d}")
        for field in ("rho", "mass", "kind", "mu"):
            arr = getattr(p, field)
            if arr is not None and len(arr) != n:
                raise ValueError(f"particles.{field} must have {n} entries")
        arrays = validate_particles(self.make_particles(), d, self.domain_lo, self.domain_hi, self.periodic)
        from .scenes import _check_distinct   # (as from_arrays checks it: a Scene JSON sent to the service or
        # to `sphcore run` took two particles at one place, and ran on their 0/0 pair)

        try:
            _check_distinct(arrays["x"], self.domain_lo, self.domain_hi, self.periodic, self.h)
        except ValueError as exc:
            raise ValueError(f"particles.{exc}") from None
        if self.motion:    # (so a job service refuses a bad motion at submission, not when its job starts)
            self.check_motion(arrays)

    def estimated_particles(self) -> int:
        if self.particles is not None:
            return len(self.particles.x)
        from . import scenes as _scenes

        return int(_scenes.BUILDERS[self.builder.name].estimate(self))

    # ---- derived ----------------------------------------------------------------------------
    @property
    def xi(self) -> float:
        if self.physics.xi is not None:
            return self.physics.xi
        if self.dim == 3:
            return XI_3D
        from .scenes._geometry import lattice_xi

        return float(lattice_xi(2, self.h / self.dx))

    def _check_periodic_lengths(self, run: "Run"):
        for a in self.periodic:
            length = self.domain_hi[a] - self.domain_lo[a]
            if length < 2.0 * 2.0 * self.h * (1.0 + run.skin):
                raise ValueError(
                    f"periodic axis {a}: domain length {length:.6g} must be >= 2 x kernel support "
                    f"(4h(1+skin) = {4 * self.h * (1 + run.skin):.6g})"
                )

    def replace(self, changes: Optional[dict] = None, /, **fields) -> "Scene":
        """A validated copy with fields changed, by name (``scene.replace(h=0.02, diagnostics=["front"])``)
        or by dotted path, as the CLI's --set (``scene.replace({"physics.c0": 30, "run.cfl": 0.2,
        "motion.0.amplitude": 0.03})``).  Unknown names and bad values are a ValueError naming them; the
        original is not changed.  A builder-made scene keeps its builder's rules (a changed dx is refused:
        ``sphcore.scenes.build(name, **params)`` makes it again)."""
        import pydantic

        data = self.model_dump(exclude={"particles"})
        changes = {**(changes or {}), **fields}
        prefix = "builder.params."
        params = {k[len(prefix):]: changes.pop(k) for k in list(changes) if str(k).startswith(prefix)}
        if params:     # (they were recorded, and the run used the old ones: the builder makes the scene again)
            if self.builder is None:
                raise ValueError(f"replace: {sorted(prefix + k for k in params)}: this scene has no builder")
            if "builder" in changes:
                raise ValueError("replace: give the builder whole or builder.params.<name>, not both")
            unknown = sorted(set(params) - set(_builder_entry(self.builder.name).params))
            if unknown:
                raise ValueError(f"replace: {[prefix + k for k in unknown]}: not parameters of builder "
                                 f"{self.builder.name!r}; known: {sorted(_builder_entry(self.builder.name).params)}")
            try:
                data = remade_with_params(json.loads(self.model_dump_json(exclude={"particles"})), params)
            except ValueError as exc:
                raise ValueError(f"replace: {exc}") from None
        for path, value in changes.items():
            parts = str(path).split(".")
            node, where = data, []
            for p in parts[:-1]:
                where.append(p)
                node = _path_step(node, p, ".".join(where))
                if not isinstance(node, (dict, list)):
                    raise ValueError(f"replace: {'.'.join(where)} is a value, not a section (in {path!r})")
            last = parts[-1]
            if isinstance(node, list):
                _path_step(node, last, path)
                node[int(last)] = value
            elif last not in node:
                raise ValueError(f"replace: {path!r} is not a field; known there: {sorted(node)}")
            else:
                node[last] = value
        if self.particles is not None and "particles" not in fields:
            data["particles"] = self.particles   # (an instance: validated, not copied; see Simulation)
        try:
            return Scene.model_validate(data)
        except pydantic.ValidationError as exc:
            raise ValueError(f"replace: {validation_message(exc)}") from None

    def save(self, path) -> None:
        """Write the scene as JSON (what ``sphcore run scene.json``, the job service and ``Scene.read``
        take).  The file is written whole or not at all."""
        import os
        from pathlib import Path

        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.model_dump_json(indent=1) + "\n")
        os.replace(tmp, path)

    @classmethod
    def read(cls, path) -> "Scene":
        """A Scene from a JSON file (``Scene.save``; a results file holds its own: ``sphcore.load(f).scene``),
        validated: a ValueError naming the file and the field."""
        import pydantic
        from pathlib import Path

        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
        try:
            return cls.model_validate_json(text)
        except pydantic.ValidationError as exc:
            raise ValueError(f"{path}: {validation_message(exc)}") from None

    def with_run(self, **changes) -> "Scene":
        """A copy with run settings changed, validated: the Run fields, and the one scene rule a run
        setting enters (a periodic length of at least 4h(1 + skin))."""
        try:
            run = Run.model_validate({**self.run.model_dump(), **changes})   # unknown names refused too
        except ValidationError as exc:
            raise FieldError("with_run", validation_message(exc)) from None
        self._check_periodic_lengths(run)
        return self.model_copy(update={"run": run}, deep=True)   # (shallow, it shared physics, builder and
        # particles with the original: an edit of the copy's physics changed both)

    def make_particles(self) -> dict[str, np.ndarray]:
        """Materialise the particle arrays: x (N, dim), v (N, dim), rho, mass, kind (int8)."""
        if self.builder is not None:
            from . import scenes as _scenes

            arrays = _scenes.BUILDERS[self.builder.name].particles(self)
        else:
            p = self.particles
            arrays = {"x": np.asarray(p.x, dtype=np.float64).reshape(-1, self.dim)}
            n = arrays["x"].shape[0]
            arrays["v"] = (
                np.zeros((n, self.dim)) if p.v is None else np.asarray(p.v, dtype=np.float64).reshape(n, self.dim)
            )
            arrays["rho"] = np.full(n, self.physics.rho0) if p.rho is None else np.asarray(p.rho, dtype=np.float64)
            vol = self.dx**self.dim
            arrays["mass"] = (
                np.full(n, self.physics.rho0 * vol) if p.mass is None else np.asarray(p.mass, dtype=np.float64)
            )
            # wide here: an out-of-range kind is refused by name in validate_particles, not by an int8 overflow
            arrays["kind"] = np.zeros(n, np.int8) if p.kind is None else np.asarray(p.kind, dtype=np.int64)
            if p.mu is not None:
                arrays["mu"] = np.asarray(p.mu, dtype=np.float64)
        if "mu" not in arrays:
            arrays["mu"] = np.full(arrays["x"].shape[0], self.physics.viscosity)
        return arrays
