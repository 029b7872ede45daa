"""The step loop: the paper's three modules per force evaluation, each timed on its own.

    neighbour    cell keys -> stable counting sort -> reorder every array -> neighbour cells ->
                 half pair list (+ reference table for `reftable`); skipped while a skin-extended
                 list is still valid (no particle moved more than half the skin since it was built)
    interaction  one of the four strategies (sphcore.interaction)
    update       EOS, integrator stages, periodic wrap, the per-step reductions for dt and health

Everything the kernels receive is validated and coerced here first (shape, dtype, finite values,
ranges, domain, periodic box), so the kernels themselves never raise.
"""
from __future__ import annotations

import array
import contextlib
import json
import math
import os
import signal
import threading
import time as _time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from . import cells as _cells
from . import interaction as _inter
from . import pairs as _pairs
from . import update as _update
from ._openmp import effective_threads
from .scene import INTEGRATORS, MAX_TOTAL_CELLS, PRECISIONS, STRATEGIES, XI_3D, Motion, Run, Scene, freeze, rotate_about  # noqa: F401
from .state import ParticleState, validate_particles

MODULES = ("neighbour", "interaction", "update", "output")
#: dense cell grids up to this many cells per particle (plus a constant); sparser boxes use the
#: compact occupied-cell list with binary search
DENSE_CELLS_PER_PARTICLE = 4
#: viscous time-step condition dt <= VISCOUS_DT_FACTOR h^2 / nu_max.  Morris et al. (1997) give 0.125 for
#: their form; with the paper's Cleary form (xi, harmonic mean) the creeping-flow dam break (Re ~ 0.08)
#: diverged at 0.125 and was stable at 0.08 (symplectic) / 0.05 (pec), so 0.04 keeps a margin.  That is at
#: the paper's xi = 4.96333; the viscous term grows in proportion to xi, and so does its stability limit
#: (couette.py: dt <= 0.115 (4 / xi) h^2 / nu, symplectic), so a larger xi scales the factor by XI_3D / xi.
#: The paper's 3D value and the 2D lattice value at h/dx >= 1.3 leave it as it is; the 2D lattice value at
#: h/dx 1.0-1.3 (7.14-4.95) and the 3D lattice value of the channel builders (5.76 at 1.3) shorten it to
#: 0.69-1 and 0.86 of what it was (those builders run on their own fixed step unless run.dt = None)
VISCOUS_DT_FACTOR = 0.04
#: the viscous term's stability limit for dv/dt = -lambda v, lambda_max h^2 / nu = 17.4 (2D, xi = 4) on the
#: lattice, in proportion to xi: dt <= 0.115 (4 / xi) h^2 / nu for the symplectic scheme, half of it for pec
#: (the analysis is in scenes/couette.py, whose VISCOUS_DT = 0.1 runs the channel builders' fixed step at 87 %
#: of it; measured: diverges at 0.125, stable at 0.107).
#: A fixed run.dt above it is warned of (TimeStepWarning); the adaptive step keeps VISCOUS_DT_FACTOR
VISCOUS_DT_STABLE = 0.115


def expected_neighbours(dim: int, h_over_dx: float) -> float:
    """Particles inside a kernel support (radius 2h) on a lattice of spacing dx, its own excluded: the
    continuum count, pi (2h/dx)^2 in 2D and 4/3 pi (2h/dx)^3 in 3D (21.2 and 73.6 at h = 1.3 dx)."""
    r = 2.0 * h_over_dx
    return math.pi * r * r if dim == 2 else 4.0 / 3.0 * math.pi * r ** 3


def simd_env(name: str):
    """The instruction set the environment variable `name` (SPHCORE_SIMD or SPHCORE_SIMD_ROWS) names, or
    None when it is unset or empty; ValueError naming the variable and its allowed values otherwise.
    Simulation refuses a bad value; build_info() reports it (its `simd_env_error`)."""
    value = os.environ.get(name) or None
    if value is not None and value not in _inter.STENCIL_ISAS:
        raise ValueError(f"{name} must be one of {_inter.STENCIL_ISAS}, got {value!r}")
    return value


def _whole(name: str, value, minimum: int) -> int:
    """An integer argument (an int, a numpy integer or an integral float), refused by name otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float, np.floating)):
        raise ValueError(f"{name} must be a whole number >= {minimum}, got {value!r}")
    if isinstance(value, (float, np.floating)) and not (math.isfinite(value) and float(value).is_integer()):
        raise ValueError(f"{name} must be a whole number >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be a whole number >= {minimum}, got {value!r}")
    return int(value)


def _positive(name: str, value) -> float:
    """A finite number > 0, refused by name otherwise (a string too: t_end='1' was taken as 1.0)."""
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if isinstance(value, bool) or not (x > 0 and math.isfinite(x)):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return x


def _callable_or_none(name: str, value):
    if value is not None and not callable(value):
        raise ValueError(f"{name} must be callable or None, got {type(value).__name__}")
    return value


class SimulationDiverged(RuntimeError):
    """The run became unphysical; carries where and why."""

    def __init__(self, step, time, reason, ids=None, values=None):
        self.step, self.time, self.reason = int(step), float(time), reason
        self.ids = [] if ids is None else [int(i) for i in ids]
        self.values = [] if values is None else [float(v) for v in values]
        extra = f"; particles {self.ids[:5]} values {self.values[:5]}" if self.ids else ""
        super().__init__(f"simulation diverged at step {self.step}, t = {self.time:.6g}: {reason}{extra}")


class _DeferredSignals:
    """Ctrl-C (and, with ``term``, SIGTERM) is noted -- ``interrupted`` gets the signal's name -- rather than
    raised, so the step under way completes; a second signal raises KeyboardInterrupt at once.  Only in the
    main thread and for signals that have Python's default handling: a caller's own handler (the CLI's and
    the job service's, which stop through `cancel`) is left in charge.  ``restore()`` puts the handlers back;
    ``redeliver()`` then raises a signal that was noted but never acted on (one that came after the caller's
    last look), so a request to stop is never lost.  As a context manager: restore on exit, and redeliver
    when the block ended normally."""

    def __init__(self, term: bool = False):
        self.interrupted = []
        self._old = {}
        if threading.current_thread() is not threading.main_thread():
            return
        default = {signal.SIGINT: signal.default_int_handler}
        if term and hasattr(signal, "SIGTERM"):
            default[signal.SIGTERM] = signal.SIG_DFL
        for sig, handler in default.items():
            if signal.getsignal(sig) is handler:
                try:
                    self._old[sig] = signal.signal(sig, self._on_signal)
                except ValueError:  # pragma: no cover - not the main interpreter
                    pass

    def _on_signal(self, signum, frame):
        if self.interrupted:
            raise KeyboardInterrupt
        self.interrupted.append(signal.Signals(signum).name)

    def restore(self):
        old, self._old = self._old, {}
        for sig, handler in old.items():
            signal.signal(sig, handler)

    def redeliver(self):
        if self.interrupted:
            signal.raise_signal(getattr(signal, self.interrupted[0]))

    def __enter__(self):
        return self.interrupted

    def __exit__(self, et, ev, tb):
        self.restore()
        if et is None:
            self.redeliver()


class CompressibilityWarning(UserWarning):
    """physics.c0 is low for the flow: density will vary by more than ~1 % (see Simulation)."""


class TimeStepWarning(UserWarning):
    """A fixed run.dt above what the start allows: the adaptive step's acoustic bound, the viscous stability
    limit or the motion bound (see Simulation._warn_fixed_dt)."""


class PrecisionWarning(UserWarning):
    """float32 positions too coarse for the domain: a step's move is rounded by more than 10 % of it (see
    Simulation._warn_precision)."""


class Cancelled(RuntimeError):
    """run() stopped on request: the progress callback returned False, cancel() returned True, or Ctrl-C
    (after the step under way; the results file is finalised with a checkpoint to resume from)."""


@dataclass
class _Lists:
    ukeys: np.ndarray
    ustart: np.ndarray
    nbr: np.ndarray
    nnb: np.ndarray
    nshift: Optional[np.ndarray] = None
    off: Optional[np.ndarray] = None
    pj: Optional[np.ndarray] = None
    roff: Optional[np.ndarray] = None
    own: Optional[np.ndarray] = None
    rev: Optional[np.ndarray] = None
    x_built: Optional[np.ndarray] = None
    n_pairs: int = 0
    builds: int = 0


def _column(name: str):
    """One series' storage: a typed array (8 bytes a value; a list of Python floats took 32)."""
    return array.array("q" if name in _INT_COLUMNS else "d")


_INT_COLUMNS = ("step", "frame_step", "wall_penetrations")


def _append(columns: dict, row: dict):
    for k, v in row.items():
        c = columns.get(k)
        if c is None:
            c = columns[k] = _column(k)
        c.append(v)


@dataclass
class Diagnostics:
    """Per-step time series (kept in memory, written with the results), as typed arrays: about 64 bytes a
    step for the default columns."""

    cols: dict = field(default_factory=lambda: {k: _column(k) for k in ("t", "dt", "step", "ke", "vmax", "rho_min",
                                                                       "rho_max")})

    frames: dict = field(default_factory=lambda: {k: _column(k) for k in ("frame_t", "frame_step",
                                                                         "wall_penetrations")})

    def add(self, **row):
        _append(self.cols, row)

    def add_frame(self, **row):
        _append(self.frames, row)

    def arrays(self):
        """Per-step series (t, dt, step, ke, vmax, rho_min, rho_max[, front]) and per-frame series
        (frame_t, frame_step, wall_penetrations), as 1-D arrays."""
        # copies: a view would pin the array (it cannot grow while exported), and the next step would fail
        out = {k: np.array(v) for k, v in self.cols.items()}
        out.update({k: np.array(v) for k, v in self.frames.items()})
        return out


#: why a Simulation's scene may not change (scene.freeze)
SCENE_FROZEN = ("this is part of a Simulation's scene (sim.scene), fixed for its run: an edit reached half of the "
                "run (c0 did, gravity and viscosity did not) and the results file recorded it as run.  Edit a copy "
                "(scene.replace({'physics.c0': 30}), or scene.model_copy(deep=True)) and make a new Simulation")


def _own_copy(scene: Scene) -> Scene:
    """The Simulation's own copy of its scene, validated anew.  A Scene made by ``model_copy(update=...)``
    skips every check (physics.eta_over_h = 0 ran and wrote a file no reader would open; h/dx = 0.5 was a
    ZeroDivisionError), and a scene edited after the Simulation was made (through a copy sharing its
    physics) changed half the run: the equation of state read it live, the kernel constants did not.
    Explicit particles are validated again but not copied (their Python lists cost ~390 B a particle; the
    Simulation holds them as arrays from here on, and reads the lists only to write the scene into a results
    file): replace ``scene.particles`` whole rather than editing its lists in place."""
    import pydantic

    from .scene import validation_message

    data = scene.model_dump(exclude={"particles"})
    if scene.particles is not None:
        data["particles"] = scene.particles     # (an instance: pydantic takes it as it is, the Scene checks it)
    try:
        return Scene.model_validate(data)
    except pydantic.ValidationError as exc:
        raise ValueError(f"scene: {validation_message(exc)}") from None


class Simulation:
    """A WCSPH run of one Scene (its own validated copy: ``sim.scene``; later edits of the one given do not
    reach it).

    strategy: reftable | atomic | private | gather | stencil (default: the scene's run.strategy).
    ``reftable`` and ``gather`` each sum in a fixed order, so each gives bitwise the same result for any
    thread count (the two differ from each other by rounding); ``stencil`` is reproducible at a given thread
    count; ``atomic`` and ``private`` only at 1 thread.  All agree to rounding (1e-12 in float64).
    precision: float64 | float32 (default: the scene's).
    threads: None = every thread OpenMP offers; a whole number is capped at that, and OMP_NUM_THREADS
    caps both (``sim.threads``; ``sim.threads_used`` is fewer still below ``sim.particles_per_thread``
    particles per thread: min_particles_per_thread, 3,000 in 2D at h = 1.3 dx, scaled by the work per particle).
    The cell walk (half-list build, stencil interaction) and the reftable row kernels pick the best
    instruction set at run time (the rows: AVX2 on AMD's AVX-512 cores, ``interaction.row_isa()``);
    SPHCORE_SIMD=generic|avx2|avx512 caps both, SPHCORE_SIMD_ROWS names the rows' own (capped at the
    CPU's; ``sim.info()["simd"]``, ``["simd_rows"]``).  Results are bitwise reproducible on one
    instruction set (a resume on another is warned of).
    One Simulation takes one thread at a time: a call from another thread waits ``lock_wait`` seconds for the
    running one to end, then is refused (a run holds it throughout; read it in the progress callback).
    Ctrl-C in step() or run(), and SIGTERM in run(), stop at the end of the step under way.

    Reading it: ``sim.time`` [s], ``sim.steps``, ``sim.dt`` (the last step's; also in ``info()``);
    ``sim.state``, a ParticleState copy of the particles in the scene's coordinates, in the current cell
    order with their ids (``state.id``: sort by it for the input order); ``frame_fields()``, what a frame
    writes, in id order; ``probe`` / ``surface_height`` / ``energy`` / ``front``.  The
    arrays ``sim.x``, ``sim.v``, ``sim.rho``, ``sim.p``, ... are the kernels' working set: sorted by cell,
    positions relative to the domain's lower corner and three columns wide in 2D.  Read ``state`` instead,
    and do not write them (``restore_state`` sets a state).
    """

    def __init__(self, scene: Scene, strategy: Optional[str] = None, precision: Optional[str] = None,
                 threads: Optional[int] = None):
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a sphcore.Scene, got {type(scene).__name__}")
        scene = _own_copy(scene)
        strategy = scene.run.strategy if strategy is None else strategy
        precision = scene.run.precision if precision is None else precision
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if scene.run.integrator not in INTEGRATORS:
            raise ValueError(f"run.integrator must be one of {INTEGRATORS}")
        if (strategy, precision) != (scene.run.strategy, scene.run.precision):
            # the scene records what runs (its file's scene said reftable / float64 of a stencil / float32 run,
            # so Simulation(load(f).scene) ran another one); (set on the own copy: its run is validated)
            scene.__dict__["run"] = Run.model_validate({**scene.run.model_dump(), "strategy": strategy,
                                                        "precision": precision})
        freeze(scene, SCENE_FROZEN)
        self.scene = scene
        self.strategy = strategy
        self.precision = precision
        self.dtype = np.dtype(precision)
        self.threads = effective_threads(None if threads is None else _whole("threads", threads, 1))
        simd, rows = simd_env("SPHCORE_SIMD"), simd_env("SPHCORE_SIMD_ROWS")
        #: cap on the instruction set of the cell walk and the reftable rows (None: the best the CPU has)
        self.stencil_isa = simd
        #: the reftable row kernels' own instruction set, capped at the CPU's (None: row_isa(), capped
        #: by stencil_isa)
        self.row_isa = rows
        self.dim = scene.dim
        self._setup_geometry()
        arrays = validate_particles(scene.make_particles(), scene.dim, scene.domain_lo, scene.domain_hi,
                                    scene.periodic)
        self._check_range(arrays)
        self._motion_ids = scene.check_motion(arrays) if scene.motion else []
        scale = self._velocity_scale(arrays)       # (the start's: both warnings read it)
        self._warn_compressibility(scale)
        self._warn_precision(arrays, scale)
        self._check_start(arrays)
        self._load_arrays(arrays)
        self._setup_motion(arrays)
        self._setup_damping()
        self._check_dt_floor()
        self._warn_fixed_dt()
        # walls that move at a velocity of their own, outside any motion group (constant for good: only the
        # groups' velocities change), which a run may take out of the domain (_warn_walls_leaving)
        free = np.asarray(arrays["kind"]) != 0
        for ids in self._motion_ids:
            free[ids] = False
        self._walls_move_freely = bool(np.asarray(arrays["v"])[free].any())
        self._warned_walls = False
        self._time = 0.0
        self._steps = 0
        self._dt = None
        self.evaluations = 0
        self._timings = {k: 0.0 for k in MODULES}
        self.last_timings = {k: 0.0 for k in MODULES}
        self.diagnostics = Diagnostics()
        #: particles at the start, and its fluid ones (the base of run.max_out_fraction)
        self.n_initial = self.n
        self.n_fluid_initial = int(np.count_nonzero(self.kind == 0))
        #: fluid particles removed after leaving the domain (DualSPHysics' excluded particles):
        #: column -> list, one entry per particle (id, step, t, x, v at removal)
        self.excluded = {"id": [], "step": [], "t": [], "x": [], "v": []}
        self.n_excluded = 0
        #: the results file this Simulation's last run() wrote (a new run() may not truncate it)
        self._wrote: Optional[str] = None
        self._lists: Optional[_Lists] = None
        self._rates_valid = False   # acc/drho belong to the current state (kdk reuses them)
        self._last_stats = None
        #: between a step's predictor and its end: a step cut off there (a second Ctrl-C, an error inside
        #: it) leaves no consistent state, and step/run/evaluate/check/checkpoint refuse to go on from it
        self._mid_step = False
        self._diverged_before_change = True
        #: one thread at a time in the methods and views (the kernels share this Simulation's buffers: two
        #: threads in them crashed the process); re-entrant, so a progress callback may use them
        self._lock = threading.RLock()
        if self._adami:
            if not scene.physics.wall_rho_floor:
                warnings.warn("physics.wall_model = 'adami' with wall_rho_floor = False: the walls take the fluid's "
                              "tension, which pulls it in; a 2D dam break at dx = 0.01 reached 2.4x the speed and "
                              "put fluid inside the wall (keep the floor for free-surface flows)", stacklevel=2)
            # the start's walls are Adami's (frame 0 showed the scene's own wall densities, the builders'
            # hydrostatic ones, which the first evaluation replaces)
            self._neighbour()
            self._eos()
            self._wall_pressure()

    # ------------------------------------------------------------------ set-up
    def _setup_geometry(self):
        sc = self.scene
        d = self.dim
        self.origin = np.zeros(3)
        self.origin[:d] = sc.domain_lo
        box = np.ones(3)
        box[:d] = np.asarray(sc.domain_hi) - np.asarray(sc.domain_lo)
        self.box = box
        self._no_periodic = np.zeros(3, dtype=np.int32)
        self.periodic = np.zeros(3, dtype=np.int32)
        for a in sc.periodic:
            self.periodic[a] = 1
        self._any_periodic = bool(self.periodic.any())   # (fixed for the run: read every step)
        self.support = 2.0 * sc.h
        # neighbours a particle has on the scene's lattice, against a 2D run's at h = 1.3 dx: the work per
        # particle that min_particles_per_thread is counted in
        self._work_scale = expected_neighbours(d, sc.h / sc.dx) / expected_neighbours(2, 1.3)
        self._per_thread = (None, 0)     # (min_particles_per_thread, the count it gives here)
        self.skin = sc.run.skin * self.support
        self.cutoff = self.support + self.skin
        counts = sc.cell_counts() + [1] * (3 - d)       # (the scene refused a domain too large for h)
        total = counts[0] * counts[1] * counts[2]
        ncell = np.asarray(counts, dtype=np.int64)
        self.ncell = ncell
        self.total_cells = total
        self.inv_cs = ncell / box
        self.inv_cs[d:] = 0.0
        # local-origin domain bounds for the outside-the-domain check
        # (widened by a few units in the last place of the run precision: a particle the scene check accepts
        # on a face, x = domain_hi, must not read as outside once shifted and rounded to float32)
        tol = 4.0 * float(np.finfo(self.dtype).eps) * box
        self._lo_bound = -tol
        self._hi_bound = box + tol
        if d == 2:
            self._lo_bound[2], self._hi_bound[2] = -1.0, 1.0
        ph = sc.physics
        h = sc.h
        with np.errstate(all="ignore"):   # (inf in extreme units: _check_range then names it)
            hh = np.float64(h)
            norm = float(21.0 / (16.0 * math.pi * hh**3) if d == 3 else 7.0 / (4.0 * math.pi * hh**2))
            gradc = float(5.0 * norm / hh**2)
        self.kernel_norm = norm
        mu_on = False  # decided from the particle arrays in _load_arrays
        g = [0.0, 0.0, 0.0]
        if ph.gravity is not None:
            g[:d] = ph.gravity
        self.consts = {
            "inv2h": 1.0 / (2.0 * h),
            "gradc": gradc,
            "eta2": (ph.eta_over_h * h) ** 2,
            "xi4": 4.0 * sc.xi,
            "viscous": mu_on,
            "gravity": any(x != 0.0 for x in g),
            "g": g,
            "delta": float(ph.delta), "h": float(h), "c0": float(ph.c0),
            "dim": int(d),
        }

    # ------------------------------------------------------------------ prescribed wall motion
    #: the adaptive step resolves a sinusoidal wall motion with at least this many steps a period (at a
    #: period of 1e-4 s the acoustic step, 4e-4 s, sampled the piston 0.24 times a period: aliased); a
    #: table's kinks need no resolving, the chord velocity lands on them
    STEPS_PER_MOTION_PERIOD = 20

    def _setup_motion(self, a: dict):
        """The groups of scene.motion (Scene.check_motion: the wall particles that start in each box; a box
        without one, a particle in two groups, a law leaving the domain refused by name): their ids, start
        positions in the kernels' frame (relative to the domain's corner) and the law's unit vectors."""
        self._motion = []
        periods = [m.period for m in self.scene.motion if m.law == "sine"]
        self._motion_dt = min(periods) / self.STEPS_PER_MOTION_PERIOD if periods else math.inf
        d = self.dim
        x0 = np.asarray(a["x"], dtype=np.float64)
        for m, ids in zip(self.scene.motion, self._motion_ids):
            p0 = np.zeros((len(ids), 3))
            p0[:, :d] = x0[ids] - self.origin[:d]
            g = {"law": m, "ids": ids, "p0": p0}
            if m.kind == "translate":
                u = np.zeros(3)
                u[:d] = m.unit(m.direction)
                g["u"] = u
            else:
                c = np.zeros(3)
                c[:d] = np.asarray(m.center, float) - self.origin[:d]
                g["c"], g["axis"] = c, (np.array([0.0, 0.0, 1.0]) if d == 2 else m.unit(m.axis))
            self._motion.append(g)
        if self._motion:   # the start's velocities: the law's at t = 0 (one-sided: the group is still before)
            for g in self._motion:
                self.v[g["ids"]] = self._motion_velocity(g, 0.0, 1e-9 * g["law"].time_scale()).astype(self.dtype)

    def _rows_of(self, ids) -> np.ndarray:
        """id -> row of an order given by its ids (the arrays are in cell order; a rebuild re-sorts them)."""
        where = np.empty(self.n_initial, dtype=np.int64)
        where[ids] = np.arange(len(ids))
        return where

    def _motion_acceleration(self, g, rows) -> np.ndarray:
        """A moving group's acceleration at the evaluation's time (Adami's (g - a_w) term), from its law: a
        translation's s'' u; a rotation's s'' k x r - s'^2 r_perp about its axis k (r from the centre, at the
        particles' positions now).  Exact and stateless: a resumed run sees what the uninterrupted one did."""
        law = g["law"]
        t = self.time if self._t_eval is None else self._t_eval
        if law.kind == "translate":
            return law.acceleration(t) * g["u"]
        k = g["axis"]
        r = self.x[rows].astype(np.float64) - g["c"]
        r_perp = r - np.outer(r @ k, k)
        return law.acceleration(t) * np.cross(k, r) - law.rate(t) ** 2 * r_perp

    @staticmethod
    def _motion_positions(g, t: float) -> np.ndarray:
        s = g["law"].coordinate(t)
        if g["law"].kind == "translate":
            return g["p0"] + s * g["u"]
        return rotate_about(g["p0"], g["c"], g["axis"], s)

    def _motion_velocity(self, g, t: float, dt: float) -> np.ndarray:
        """The chord velocity over [t, t + dt]: the kernels move walls by v dt in a step, so they land exactly
        where the law puts them at its end."""
        if g["law"].kind == "translate":
            return np.broadcast_to((g["law"].coordinate(t + dt) - g["law"].coordinate(t)) / dt * g["u"],
                                   g["p0"].shape)
        return (self._motion_positions(g, t + dt) - self._motion_positions(g, t)) / dt

    def _move_walls(self, dt: float):
        """Before a step: each moving group's velocity, the chord over [t, t + dt] (positions follow it in the
        update kernels).  The particles are found by id (the arrays are in cell order)."""
        where = self._rows_of(self.id)
        for g in self._motion:
            self.v[where[g["ids"]]] = self._motion_velocity(g, self.time, dt)

    # ------------------------------------------------------------------ damping zones
    def _setup_damping(self):
        """scene.damping in the kernels' frame: each zone's start point, unit normal, length, reach beyond
        its start and per-axis factor."""
        d = self.dim
        self._damping = []
        for z in self.scene.damping:
            p0, n, f = np.zeros(3), np.zeros(3), np.zeros(3)
            p0[:d] = np.asarray(z.start, float) - self.origin[:d]
            n[:d] = Motion.unit(np.subtract(z.end, z.start, dtype=np.float64))
            f[:d] = 1.0 if z.factor is None else z.factor
            L = z.length()
            self._damping.append({"p0": p0, "n": n, "L": L, "reach": math.inf if z.overlimit is None
                                  else L + z.overlimit, "redumax": z.redumax, "factor": f})

    def _damp(self, dt: float):
        """After a step: the fluid in each damping zone has its velocity multiplied by
        max(0, 1 - dt redumax f^2 factor), f the depth into the zone over its length, capped at 1
        (DualSPHysics' damping plane).  Positions are the step's own; the next step starts from these
        velocities."""
        fluid = self.kind == 0
        for z in self._damping:
            depth = (self.x - z["p0"]) @ z["n"]            # (float64: the zone's offset is)
            sel = np.flatnonzero(fluid & (depth > 0.0) & (depth <= z["reach"]))
            if not len(sel):
                continue
            f = np.minimum(depth[sel] / z["L"], 1.0)
            keep = np.maximum(1.0 - (dt * z["redumax"] * f * f)[:, None] * z["factor"], 0.0)
            self.v[sel] *= keep.astype(self.dtype)

    def _motion_speed(self, a: dict) -> float:
        """The largest wall speed the motions reach (for the compressibility check): a translation's peak
        rate; a rotation's times its farthest particle's distance from the axis."""
        top = 0.0
        x0 = np.asarray(a["x"], dtype=np.float64)
        for m, ids in zip(self.scene.motion, self._motion_ids):
            r = 1.0
            if m.kind == "rotate":
                rr = np.zeros((len(ids), 3))
                rr[:, :self.dim] = x0[ids] - np.asarray(m.center, float)
                k = np.array([0.0, 0.0, 1.0]) if self.dim == 2 else m.unit(m.axis)
                r = float(np.linalg.norm(rr - np.outer(rr @ k, k), axis=1).max())
            top = max(top, m.peak_rate() * r)
        return top

    def _check_start(self, a: dict):
        """A start the run's own divergence checks would stop at step 0 is refused before anything is written,
        by the setting's name (it was "diverged at step 0", exit 3, after the file was made): fluid densities
        outside run.rho_band and a fluid speed above c0 (and, once the arrays are loaded, a run.dt_floor above
        the first step's limits: _check_dt_floor)."""
        sc = self.scene
        run, ph = sc.run, sc.physics
        fl = a["kind"] == 0
        self._start_vmax = None
        if not fl.any():
            if len(fl):   # (an all-wall particle set ran its steps and wrote its frames without a word)
                warnings.warn("the scene has no fluid particles (every particle is a wall): the run only moves "
                              "walls by their prescribed velocities", UserWarning, stacklevel=4)
            return
        rho = np.asarray(a["rho"], dtype=np.float64)[fl]
        band = run.rho_band
        lo, hi = ph.rho0 * (1 - band), ph.rho0 * (1 + band)
        if rho.min() < lo or rho.max() > hi:
            raise ValueError(f"run.rho_band = {band:g}: the start's fluid densities span [{rho.min():.6g}, "
                             f"{rho.max():.6g}], outside rho0 (1 +- {band:g}) = [{lo:.6g}, {hi:.6g}] that the run "
                             f"stops at; widen run.rho_band (below 1) or give densities within it")
        v = np.asarray(a["v"], dtype=np.float64)[fl]
        vmax = float(np.sqrt((v * v).sum(axis=1)).max())
        if vmax > ph.c0:
            raise ValueError(f"physics.c0 = {ph.c0:.6g} m/s: the start's largest fluid speed, {vmax:.6g} m/s, "
                             f"exceeds it, where the run stops (WCSPH wants c0 >= 10 x the flow's speed)")
        self._start_vmax = vmax   # (the step-floor check, once the viscosity is loaded: _check_dt_floor)

    def _check_dt_floor(self):
        """A run.dt_floor above the first step's limit from the start's speeds or its viscosity is refused
        by the setting's name: the acoustic cfl h / (c0 + max |v|) and the viscous 0.04 h^2 / nu_max bound
        the adaptive step from above, so the run would stop at once ("time step collapsed" at step 0, exit
        3, after the file was made: the viscous case at dx = 1e-9 m with water's viscosity).  The force limit
        needs the first evaluation's accelerations; its run stops by the divergence check."""
        run = self.scene.run
        limits = [] if run.dt is not None else self._start_dt_limits(fixed=False)
        if not limits:
            return
        limit, what = min(limits)
        if run.dt_floor > limit:
            raise ValueError(f"run.dt_floor = {run.dt_floor:.3g} s is above the first step's {what} = {limit:.3g} "
                             f"s, so the run would stop at once; the floor is a divergence guard (default 1e-12 "
                             f"s): give one below the step")

    def _start_dt_limits(self, fixed: bool) -> list:
        """The start's bounds on a step, (seconds, name): the adaptive step's acoustic bound; its viscous bound
        VISCOUS_DT_FACTOR h^2 / nu (fixed=False: what the adaptive step takes) or the viscous stability limit
        VISCOUS_DT_STABLE (4 / xi) h^2 / nu, half for pec (fixed=True: what a fixed step is held to); the
        motion bound.  [] until the start's speeds are known."""
        sc = self.scene
        run, ph = sc.run, sc.physics
        vmax = self._start_vmax
        if vmax is None:
            return []
        limits = [(run.cfl * sc.h / (ph.c0 + vmax),
                   f"the adaptive step's acoustic bound run.cfl h / (c0 + max |v|) = {run.cfl:g} x {sc.h:.4g} / "
                   f"({ph.c0:.4g} + {vmax:.3g})" if fixed else "acoustic limit, cfl h / (c0 + max |v|)")]
        if self.consts["viscous"] and self._mu_max > 0:
            nu = self._mu_max / ph.rho0
            if fixed:
                f = VISCOUS_DT_STABLE * (0.5 if run.integrator == "pec" else 1.0)
                limits.append((f * min(1.0, 16.0 / self.consts["xi4"]) * sc.h ** 2 / nu,
                               f"the viscous stability limit {f:g} (4 / xi) h^2 / nu ({run.integrator}, nu = "
                               f"{nu:.3g} m^2/s)"))
            else:
                limits.append((VISCOUS_DT_FACTOR * min(1.0, 4.0 * XI_3D / self.consts["xi4"]) * sc.h ** 2 / nu,
                               f"viscous limit, {VISCOUS_DT_FACTOR:g} h^2 / nu (nu = {nu:.3g} m^2/s)"))
        if math.isfinite(self._motion_dt):
            limits.append((self._motion_dt, f"{'the motion bound' if fixed else 'motion limit'}, the shortest "
                                            f"motion period / {self.STEPS_PER_MOTION_PERIOD}"))
        return limits

    def _warn_fixed_dt(self):
        """A fixed run.dt runs as given (a time-step study means it), but one above what the start allows is
        warned of (TimeStepWarning), each bound by name: the adaptive step's acoustic bound run.cfl h / (c0 +
        max |v|), the viscous stability limit VISCOUS_DT_STABLE (4 / xi) h^2 / nu (half for pec) and the
        motion bound.  Measured with fixed steps in 2D: the dam break at dt = 0.3 h / c0 diverged after 4,177
        symplectic steps and at 0.2 after 5,916 pec steps, the inviscid periodic box at 0.3 after 3,377
        symplectic steps, so the acoustic bound is the adaptive step's own, not a stability limit with a margin.
        Only the start is known here: a flow that speeds up (a dam break) needs a smaller step later, which
        the adaptive step takes and a fixed one does not (the run then stops with the fixed run.dt named)."""
        sc = self.scene
        run = sc.run
        if run.dt is None:
            return
        over = [(lim, what) for lim, what in self._start_dt_limits(fixed=True) if run.dt > lim * (1 + 1e-9)]
        if over:
            hint = ""
            if sc.builder is not None and self._builders_own_dt():
                # (couette / poiseuille derive their fixed step from the integrator given to them)
                hint = (f"; a builder's fixed step is made for the run settings passed to it: pass them there "
                        f"(scenes.{sc.builder.name}(integrator={run.integrator!r}), sphcore run {sc.builder.name} "
                        f"--set integrator={run.integrator}), not to with_run or replace afterwards")
            warnings.warn(f"run.dt = {run.dt:.4g} s is above " + "; and above ".join(
                f"{what} = {lim:.4g} s ({run.dt / lim:.3g}x)" for lim, what in over)
                + f": the run may diverge (run.dt = None steps adaptively){hint}", TimeStepWarning, stacklevel=3)

    def _builders_own_dt(self) -> bool:
        """Whether run.dt is the one the scene's builder made of its params (not one set afterwards)."""
        from . import scenes as _scenes

        sc = self.scene
        try:
            return _scenes.build(sc.builder.name, **sc.builder.params).run.dt == sc.run.dt
        except Exception:   # (a hand-edited builder block: no hint, the warning stands)
            return False

    def _warn_walls_leaving(self, t_end: float):
        """Wall particles given a velocity of their own (in no motion group) move at it for good: warned of,
        once, when a run would take one out of the domain (a non-periodic axis) before its t_end, where it
        went on outside unchecked (a motion law's excursion is checked by Scene.check_motion).  At run()
        and not at the start: a particle set made only to evaluate() is not warned of a run it never does."""
        if self._warned_walls or not self._walls_move_freely:
            return
        wall = self.kind != 0
        if self._motion:
            moved = np.zeros(self.n_initial, bool)
            for g in self._motion:
                moved[g["ids"]] = True
            wall &= ~moved[self.id]
        v = np.asarray(self.v[wall], dtype=np.float64)
        if not v.any():
            return
        x = np.asarray(self.x[wall], dtype=np.float64)       # (relative to domain_lo)
        first = math.inf
        with np.errstate(divide="ignore", invalid="ignore"):
            for ax in range(self.dim):
                if self.periodic[ax]:
                    continue
                t_hi = np.where(v[:, ax] > 0, (self.box[ax] - x[:, ax]) / v[:, ax], np.inf)
                t_lo = np.where(v[:, ax] < 0, -x[:, ax] / v[:, ax], np.inf)
                first = min(first, float(np.min(t_hi)), float(np.min(t_lo)))
        if self.time + first < t_end:
            self._warned_walls = True
            warnings.warn(f"wall particles with a velocity of their own (in no scene.motion group) leave the domain "
                          f"at t = {self.time + first:.4g} s, before this run's t_end = {t_end:g} s, and go on "
                          f"outside it unchecked: widen the domain, or give them a motion (a Motion law 'table' "
                          f"for a ramp)", UserWarning, stacklevel=4)

    def _velocity_scale(self, a: dict) -> tuple[float, float]:
        """(the fluid's largest speed, sqrt(g H) for its column under gravity) at the start; (0, 0) with no
        fluid."""
        fl = a["kind"] == 0
        if not fl.any():
            return 0.0, 0.0
        v = a["v"][fl]
        vmax = float(np.sqrt((v * v).sum(axis=1)).max())
        from .scenes._geometry import gravity_column

        gn, H = gravity_column(a["x"], fl, self.scene.physics.gravity, self.scene.periodic, self.scene.dx)
        # a wall driven by scene.motion drives the fluid at its speed
        return max(vmax, self._motion_speed(a)), math.sqrt(gn * H)

    def _warn_compressibility(self, scale: tuple[float, float]):
        """WCSPH keeps density within ~1 % when c0 >= 10 x the flow's velocity scale: the fluid's largest speed,
        or sqrt(g H) for a column H high under gravity (its hydrostatic compression is g H / c0^2).  Below that
        the run goes on (it may be meant: a c0 sweep) with a CompressibilityWarning saying so."""
        ph = self.scene.physics
        vmax, sgh = scale
        scale = max(vmax, sgh)
        if scale > 0 and ph.c0 < 10.0 * scale * (1 - 1e-9):
            what = (f"max |v| = {vmax:.3g} m/s, the moving walls' included" if vmax >= sgh and self.scene.motion
                    else f"max |v| = {vmax:.3g} m/s" if vmax >= sgh else f"sqrt(g H) = {sgh:.3g} m/s")
            pct = 100 * (scale / ph.c0) ** 2
            pct = f"{pct:.2g}" if pct < 100 else f"{pct:.0f}"     # (was "1e+02 %")
            warnings.warn(f"physics.c0 = {ph.c0:.4g} m/s is below 10 x the flow's velocity scale ({what}): density "
                          f"will vary by about {pct} % or more (WCSPH keeps it near "
                          f"1 % with c0 >= {10 * scale:.3g} m/s)", CompressibilityWarning, stacklevel=3)

    #: PrecisionWarning above this rounding of a typical step's move (a fraction of it)
    PRECISION_ROUNDING = 0.1

    def _warn_precision(self, a: dict, scale: tuple[float, float]):
        """float32 holds positions relative to the domain's lower corner, to a spacing of about 6e-8 of the
        distance from it.  A step moves a particle by about v dt; where that spacing is more than 10 % of the
        move, the moves are rounded and the flow drifts (measured: a block at the centre of a 1 km domain at
        dx = 1 cm went 0.19 dx and half its speed astray in 0.02 s; 0.012 dx in a 100 m one; 7e-5 dx in 1 m).
        The move is estimated at the start: the velocity scale (as CompressibilityWarning's, or c0 / 10 when
        the start is at rest without gravity) times the first step (run.dt, or the acoustic CFL limit).  The
        run goes on, with a PrecisionWarning naming the figures and float64."""
        if self.dtype != np.float32 or not len(a["x"]):
            return
        sc = self.scene
        ph = sc.physics
        lo = np.asarray(sc.domain_lo, dtype=np.float64)
        hi = np.asarray(sc.domain_hi, dtype=np.float64)
        far = float(max(np.abs(np.asarray(a["x"], dtype=np.float64) - lo).max(), (hi - lo).max()))
        spacing = float(np.spacing(np.float32(far)))
        scale = max(*scale)
        if scale <= 0:
            scale = ph.c0 / 10.0
        dt = sc.run.dt if sc.run.dt is not None else sc.run.cfl * sc.h / ph.c0
        move = scale * dt
        if move > 0 and spacing > self.PRECISION_ROUNDING * move:
            warnings.warn(f"precision float32: positions {far:.3g} m from the domain's lower corner are held to "
                          f"{spacing:.2g} m ({spacing / sc.dx:.2g} dx), {100 * spacing / move:.2g} % of a step's move "
                          f"(about {move:.2g} m: {scale:.3g} m/s x dt {dt:.2g} s), so the flow drifts as the moves "
                          f"are rounded; use precision='float64' (or a smaller domain, or a larger dx)",
                          PrecisionWarning, stacklevel=3)

    def _check_range(self, a: dict):
        """Every particle value and kernel constant must be representable in the run precision: float32
        holds magnitudes up to 3.4e38 and down to 1.2e-38, so a scene in extreme units (dx = 1e20 m gives a
        mass of 1e43 kg; h = 1e-9 m a kernel gradient constant of 1e46) would otherwise run on inf and
        zeros and finish "done".  A float64 scene can overflow its constants too (h ~ 1e-70)."""
        fi = np.finfo(self.dtype)
        big, tiny = float(fi.max), float(fi.tiny)
        name = self.precision
        fix = "use float64 or units that bring it in range" if name == "float32" else "use units that bring it in range"

        def check(what, vals, underflow=True):
            vals = np.abs(np.asarray(vals, dtype=np.float64)).ravel()
            if not len(vals):
                return
            bad = ~np.isfinite(vals) | (vals > big)
            if bad.any():
                k = int(np.argmax(bad))
                raise ValueError(f"{what} = {vals[k]:.4g} exceeds {name}'s range (magnitudes up to {big:.3g}): {fix}")
            under = (vals > 0) & (vals < tiny) if underflow else np.zeros(0, bool)
            if under.any():
                k = int(np.argmax(under))
                raise ValueError(f"{what} = {vals[k]:.4g} is below {name}'s smallest normal number ({tiny:.3g}): {fix}")

        # (a position or a velocity that rounds to 0 is harmless; a mass or a density that does is not)
        check("particles.x - domain_lo", a["x"] - np.asarray(self.scene.domain_lo), underflow=False)
        check("particles.v", a["v"], underflow=False)
        check("particles.mu", a["mu"], underflow=False)
        for key in ("rho", "mass"):
            check(f"particles.{key}", a[key])
        c = self.consts
        check("kernel constant 1 / 2h", c["inv2h"])
        check("kernel gradient constant 5 norm / h^2", c["gradc"])
        check("viscous eta^2 = (physics.eta_over_h h)^2", c["eta2"])
        ph = self.scene.physics
        with np.errstate(all="ignore"):
            check("Tait stiffness B = rho0 c0^2 / gamma", np.float64(ph.rho0) * ph.c0 * ph.c0 / ph.gamma)
            rho = np.asarray(a["rho"], dtype=np.float64)
            mu = np.asarray(a["mu"], dtype=np.float64)
            if len(mu) and mu.max() > 0:   # the viscous pair product, before its division (the run stops at
                qm = float((mu / rho).max())   # a speed above c0, so |v_ij| <= 2 c0, and |r_ij| <= 2h)
                check("the viscous pair product xi4 (mu / rho)^2 |v_ij| |r_ij| at |v_ij| = 2 c0, |r_ij| = 2h",
                      c["xi4"] * qm * qm * 2.0 * ph.c0 * 2.0 * self.scene.h, underflow=False)

    def _load_arrays(self, a: dict):
        n = a["x"].shape[0]
        d = self.dim
        dt = self.dtype
        self.n = n
        x = np.zeros((n, 3), dtype=np.float64)
        x[:, :d] = a["x"]
        x -= self.origin
        self.x = np.ascontiguousarray(x, dtype=dt)
        if self._any_periodic:
            _update.wrap(self.x, self.box, self.periodic, self.threads_used)
        self.v = np.zeros((n, 3), dtype=dt)
        self.v[:, :d] = a["v"]
        self.rho = np.ascontiguousarray(a["rho"], dtype=dt)
        self.mass = np.ascontiguousarray(a["mass"], dtype=dt)
        self.mu = np.ascontiguousarray(a["mu"], dtype=dt)
        self.kind = np.ascontiguousarray(a["kind"], dtype=np.int8)
        self.id = np.arange(n, dtype=np.int64)
        self.p = np.zeros(n, dtype=dt)
        self.pr = np.zeros(n, dtype=dt)
        self.qm = np.zeros(n, dtype=dt)
        self.acc = np.zeros((n, 3), dtype=dt)
        self.drho = np.zeros(n, dtype=dt)
        self.v_n = np.zeros((n, 3), dtype=dt)
        self.rho_n = np.zeros(n, dtype=dt)
        self._reset_buffers()                          # (and _note_uniform: the largest mu)
        self.consts["viscous"] = self._mu_max > 0.0
        self.has_walls = bool(n and (self.kind != 0).any())
        self._adami = self.has_walls and self.scene.physics.wall_model == "adami"
        self._t_eval = None
        self.consts["walls"] = self.has_walls

    def _reset_buffers(self):
        """Drop every work array sized by the particle count (after loading or removing particles)."""
        self._work = None
        self._cell_cache = None
        self._scratch = None
        self._fbuf = None
        self._list_pool = {}      # grow-only pair list (pj, rev) and pair buffers, reused per build (pairs.pool_buffer)
        self._hbuf = None
        self._lists = None
        self._rates_valid = False
        self._pending_stats = None   # (steps, evaluations) -> stats of that state, from the pec corrector
        self._pending_keys = None    # the predicted positions' cell keys, for the next rebuild
        self._note_uniform()

    def _note_uniform(self):
        """The per-particle constants (mass, mu, kind) that hold one value for every particle: a
        permutation leaves such an array unchanged, so the reorder skips it (the periodic box and
        most tanks: all three).  Also the largest mu, which the viscous time-step limit reads every
        step (a reorder keeps it; loading, removing or restoring particles comes back here)."""
        self._uniform = {name for name in ("mass", "mu", "kind")
                         if self.n == 0 or bool((getattr(self, name) == getattr(self, name)[0]).all())}
        self._mu_max = float(self.mu.max()) if self.n else 0.0

    def _reordered(self):
        """The names of the arrays a rebuild must permute."""
        return [name for name in self._SORTED if name not in self._uniform]

    # ------------------------------------------------------------------ public views
    @property
    def state(self) -> ParticleState:
        """A copy of the particles (x, v, rho, p, mass, mu, kind, id) in the current (cell-sorted) order."""
        with self._exclusive("state", whole=False):
            d = self.dim
            self._eos()   # p follows rho (no stale pressure before the first evaluation)
            return ParticleState(
                x=self.x[:, :d].astype(np.float64) + self.origin[:d],
                v=self.v[:, :d].copy(), rho=self.rho.copy(), p=self.p.copy(), mass=self.mass.copy(),
                mu=self.mu.copy(), kind=self.kind.copy(), id=self.id.copy(),
            )

    @property
    def n_pairs(self) -> int:
        return 0 if self._lists is None else self._lists.n_pairs

    def pairs(self):
        """The half pair list as input indices (i_id, j_id): the last neighbour search's, made at the
        positions of the last force evaluation (with the symplectic scheme that is the step's midpoint, and
        with a skin the list covers cutoff + skin), or one built now at the current positions when there is
        none (a new or restored Simulation).  Not for gather or stencil, which keep no list."""
        if self.strategy in ("gather", "stencil"):
            raise ValueError(f"the {self.strategy} strategy keeps no pair list")
        with self._exclusive("pairs"):
            if self._lists is None:
                ids = self.id.copy() if self._rates_valid else None
                self._neighbour()
                if ids is not None and not np.array_equal(ids, self.id):
                    # the build sorted the particles: the rates pec's next predictor reads (the last
                    # evaluation's) follow them (were left in the old order, and the run went another way)
                    at = self._rows_of(ids)[self.id]
                    self.acc[:] = self.acc[at]
                    self.drho[:] = self.drho[at]
            L = self._lists
            i_sorted = np.repeat(np.arange(self.n), np.diff(L.off))
            return self.id[i_sorted], self.id[L.pj]

    #: below this many particles per thread a parallel region costs more than it saves, counted for a 2D
    #: run at h = 1.3 dx (21.2 neighbours); a run whose particles have more neighbours (3D, a larger h/dx)
    #: does more work per particle, and the count scales down with it: 865 per thread in 3D at 1.3 dx.
    #: Measured: on the first (Sapphire Rapids) host the 2D dam break's list build at 2,018 particles took
    #: 134 us per rebuild on 1 thread and 212 us on 2, at 6,518 particles 498 vs 426 us; on the Zen 3 host
    #: (BENCHMARKS 0.10) 2 threads won from a few hundred particles in the 3D box and from about 1,700 in
    #: the 3D dam break (two thirds of it walls).  0 disables the rule.
    min_particles_per_thread = 3000

    @property
    def threads_used(self) -> int:
        """The threads the kernels run with: `threads`, fewer when the run is too small to share."""
        per = self.particles_per_thread
        return self.threads if per <= 0 else max(1, min(self.threads, self.n // per))

    @property
    def particles_per_thread(self) -> int:
        """The particles each thread needs in this run: min_particles_per_thread scaled by the neighbours a
        particle has at the scene's dim and h/dx (rounded: h/dx = 1.3 in 2D gives 3,000 exactly), 0 when
        the rule is off."""
        m = self.min_particles_per_thread
        if m != self._per_thread[0]:      # (kept: the kernels ask for threads_used several times a step)
            if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 0:
                raise ValueError(f"min_particles_per_thread must be a whole number >= 0 (0: the rule off), got "
                                 f"{m!r}")       # (was "TypeError: '>' not supported" in the next step)
            self._per_thread = (m, max(1, round(m / self._work_scale)) if m > 0 else 0)
        return self._per_thread[1]

    def info(self) -> dict:
        return {"n_particles": self.n, "dim": self.dim, "strategy": self.strategy, "precision": self.precision,
                "threads": self.threads, "threads_used": self.threads_used, "n_pairs": self.n_pairs, "cells": int(self.total_cells),
                "viscous": self.consts["viscous"], "gravity": self.consts["gravity"], "walls": self.has_walls,
                "delta_sph": self.consts["delta"] > 0,
                "simd": self._simd_used(), "simd_rows": self._row_simd_used(),
                "integrator": self.scene.run.integrator,
                "time": float(self.time), "steps": int(self.steps),
                "dt": None if self.dt is None else float(self.dt)}

    def _isa_setting(name):
        """stencil_isa / row_isa: None or one of the instruction sets, refused by name when set (a bad name
        was taken, and failed at the next step or info())."""
        def get(self):
            return self.__dict__.get("_" + name)

        def set_(self, value):
            if value is not None and value not in _inter.STENCIL_ISAS:
                raise ValueError(f"{name} must be None or one of {tuple(_inter.STENCIL_ISAS)}, got {value!r}")
            self.__dict__["_" + name] = value

        return property(get, set_)

    stencil_isa = _isa_setting("stencil_isa")
    row_isa = _isa_setting("row_isa")
    del _isa_setting

    def _simd_used(self):
        """Instruction set of the cell walk (list build and stencil interaction); None for gather."""
        if self.strategy == "gather":
            return None
        return _inter.STENCIL_ISAS[_pairs.isa_index(self.stencil_isa)]

    def _row_simd_used(self):
        """Instruction set of reftable's row kernels (both phases); None for the other strategies."""
        if self.strategy != "reftable":
            return None
        return _inter.row_isa(self.stencil_isa, self.row_isa)

    # ------------------------------------------------------------------ module 1
    #: arrays reordered with the particles (acc/drho are always recomputed after a reorder)
    _SORTED = ("x", "v", "rho", "mass", "mu", "kind", "id", "v_n", "rho_n")
    #: above this fraction of moved particles a rebuild reorders into new arrays, below it in place
    _partial_reorder_max = 0.5
    #: pec: the corrector's pass also reduces the next step's stats (dt, health checks) of the state it
    #: leaves -- the next step starts from the same rates -- instead of a pass of their own
    fuse_stats = True
    #: with no skin (a rebuild every evaluation) the predictor writes the cell keys of the positions it
    #: predicts, for the rebuild that follows
    fuse_keys = True
    #: arrays a checkpoint holds (pec feeds the last rates into the next predictor)
    _STATE = _SORTED + ("acc", "drho")

    def _lists_valid(self) -> bool:
        L = self._lists
        if L is None or self.skin <= 0.0 or L.x_built is None:
            return False
        # the cell walks (stencil, gather) apply each neighbour cell's periodic image shift to the
        # particles listed in it, so a particle wrapped across a periodic face (x jumped by L: listed in
        # its old cell, it would get the wrong image) forces a rebuild; the pair lists use the minimum image
        per = self._no_periodic if self.strategy in ("stencil", "gather") else self.periodic
        d2 = _update.max_displacement2(self.x, L.x_built, self.box, per, self.threads_used)
        return d2 < (0.5 * self.skin) ** 2

    def _neighbour(self):
        if self._lists_valid():
            return
        T = self.threads_used
        n = self.n
        builds = (self._lists.builds if self._lists else 0) + 1
        self._lists = None            # free the old list before the new one is built (peak memory)
        keys, self._pending_keys = self._pending_keys, None     # from the predictor, when it wrote them
        if keys is None or len(keys) != n:
            keys = _cells.cell_keys(self.x, self.inv_cs, self.ncell, T)
        dense = self.total_cells <= DENSE_CELLS_PER_PARTICLE * n + 4096
        if dense:
            order, ukeys, ustart = _cells.counting_sort(keys, self.total_cells, T)
        else:
            order = np.argsort(keys, kind="stable")
            sk = keys[order]
            ukeys, first = np.unique(sk, return_index=True)
            ustart = np.append(first, n).astype(np.int64)
            ukeys = ukeys.astype(np.int64)
        order = np.ascontiguousarray(order, dtype=np.int64)
        _cells.sort_cells_by_x(self.x, ustart, order, T)   # the cell walk's x-windows need x order inside cells
        moved = _cells.moved_rows(order, T)
        names = self._reordered()
        if len(moved) > self._partial_reorder_max * n:
            # most particles moved (the first build, a scene given in another order): one full pass
            new = _cells.reorder_rows([getattr(self, name) for name in names], order, T)
            for name, arr in zip(names, new):
                setattr(self, name, arr)
        elif len(moved):
            # the usual rebuild: only the particles that changed cell or x rank move, in place, their
            # rows gathered through a kept scratch block (grow-only, like the pair list)
            arrays = [getattr(self, name) for name in names]
            row = sum(a.nbytes // max(n, 1) for a in arrays)
            scratch = _pairs.pool_buffer(self._list_pool, "reorder", len(moved) * row, np.uint8)
            _cells.reorder_rows_inplace(arrays, order, moved, T, scratch)
        cached = self._cell_cache
        if cached is not None and _cells.same_keys(cached[0], ukeys):
            nbr, nnb, nshift = cached[1:]   # same occupied cells as last time: same neighbour table
        else:
            nbr, nnb, nshift = _cells.cell_neighbours(ukeys, self.ncell, self.periodic, dense, T)
            self._cell_cache = (ukeys, nbr, nnb, nshift)
        del keys, order
        L = _Lists(ukeys=ukeys, ustart=ustart, nbr=nbr, nnb=nnb, nshift=nshift, builds=builds)
        if self.strategy not in ("gather", "stencil"):
            # the chunks write their rows first into memory that is dead during the build: reftable's
            # pair buffer, else a kept staging block (fresh chunk buffers fault in every page every build)
            pool = self._list_pool
            stage = self._fbuf if self.strategy == "reftable" else pool.get("stage")
            try:
                L.off, L.pj = _pairs.build_half_list(self.x, self.kind, ukeys, int(self.ncell[0]), ustart, nbr,
                                                     nnb, nshift, self.box, self.periodic, self.cutoff, T,
                                                     self.stencil_isa, self._soa_scratch(), pool, stage)
            except MemoryError as exc:    # (name the strategies that need no list: stencil ran such a scene)
                if str(exc).startswith("pair list:"):
                    raise MemoryError(f"{exc}, or strategy 'stencil' (or 'gather'), which keeps no pair "
                                      f"list") from None
                raise
            del stage
            L.n_pairs = npairs = len(L.pj)
            if self.strategy != "reftable":
                _pairs.pool_buffer(pool, "stage", npairs + npairs // 2 + 65536)   # for the next build
            else:
                L.roff, L.rev, L.own = _pairs.build_reftable(L.off, L.pj, T, pool)
                # the pair buffers, like the list, grow-only in the pool (16 rows of slack: a few more
                # pairs at the next build need no new buffer); the diffusion buffer exists only when the
                # scene asks for delta-SPH
                self._fbuf = self._hbuf = None   # a growing buffer frees the old one first
                self._fbuf = _pairs.pool_buffer(pool, "fbuf", npairs, self.dtype, 2, slack=16)
                self._hbuf = (_pairs.pool_buffer(pool, "hbuf", npairs, self.dtype, slack=16)
                              if self.consts["delta"] > 0 else np.empty(0, dtype=self.dtype))
        else:
            L.n_pairs = 0
        if self.skin > 0.0:
            L.x_built = self.x.copy()
        self._lists = L

    # ------------------------------------------------------------------ module 2
    def _interaction(self):
        T = self.threads_used
        L = self._lists
        args = (self.x, self.v, self.rho, self.mass, self.pr, self.qm, self.mu, self.kind)
        if self.strategy == "reftable":
            _inter.reftable(*args, L.off, L.pj, L.roff, L.rev, L.own, self._fbuf, self._hbuf, self.box,
                            self.periodic, self.consts, self.acc, self.drho, T, self._row_simd_used(),
                            same_mass="mass" in self._uniform, same_mu="mu" in self._uniform,
                            reach=self.cutoff + self.skin)   # (a rebuild once any particle moved skin / 2)
        elif self.strategy == "atomic":
            _inter.atomic(*args, L.off, L.pj, self.box, self.periodic, self.consts, self.acc, self.drho, T)
        elif self.strategy == "private":
            _inter.private(*args, L.off, L.pj, self.box, self.periodic, self.consts, self._private_work(), self.acc,
                           self.drho, T)
        elif self.strategy == "stencil":
            _inter.stencil(*args, L.ukeys, int(self.ncell[0]), L.ustart, L.nbr, L.nnb, L.nshift, self.box,
                           self.periodic, self.support, self.cutoff, self.consts, self._private_work(), self.acc, self.drho, T, self.stencil_isa,
                           self._soa_scratch())
        else:
            _inter.gather(*args, L.ustart, L.nbr, L.nnb, L.nshift, self.box, self.periodic, self.support, self.consts,
                          self.acc, self.drho, T)

    def _adami_walls(self):
        """Before an evaluation outside a step (check(), evaluate()): the walls' density, which Adami's
        pressure overwrites (the state is the steps' alone: a resume, a frame after it, a hash, see the
        same walls whether or not the state was looked at)."""
        return (self.id.copy(), self.rho.copy(), self.rho_n.copy()) if self._adami else None

    def _adami_restore(self, kept):
        if kept is None:
            return
        ids, rho, rho_n = kept
        at = slice(None)
        if not np.array_equal(ids, self.id):     # (the evaluation's neighbour search re-sorted the particles)
            at = self._rows_of(ids)[self.id]
        self.rho[:] = rho[at]
        self.rho_n[:] = rho_n[at]
        self._eos()

    def _wall_pressure(self):
        """physics.wall_model = "adami": the wall particles' pressure from the fluid around them (Adami, Hu &
        Adams 2012), with the body force and each moving group's acceleration; their density from the EOS."""
        L = self._lists
        ph = self.scene.physics
        gw = None
        if self._motion:
            gw = np.empty((self.n, 3))
            gw[:] = self.consts["g"]
            where = self._rows_of(self.id)
            for g in self._motion:
                rows = where[g["ids"]]
                gw[rows] -= self._motion_acceleration(g, rows)
        model = (float(self.scene.h), ph.rho0, ph.c0, ph.gamma, bool(ph.wall_rho_floor), self.consts["viscous"],
                 np.asarray(self.consts["g"], dtype=np.float64), gw, self.threads_used)
        state = (self.x, self.rho, self.p, self.pr, self.qm, self.mu, self.kind)
        if self.strategy == "reftable":     # a wall's pairs in the reference table: ~10x fewer candidates
            _update.wall_pressure_table(*state, L.off, L.pj, L.roff, L.rev, L.own, self.box, self.periodic, *model)
        else:
            _update.wall_pressure(*state, L.ustart, L.nbr, L.nnb, self.box, self.periodic, *model)

    def _private_work(self):
        """Thread-private accumulators (threads, N, 4) of the private and stencil strategies."""
        T = self.threads_used
        if self._work is None or self._work.shape[:2] != (T, self.n):
            self._work = np.empty((T, self.n, 4), dtype=self.dtype)
        return self._work

    def _soa_scratch(self):
        """Kept scratch (6 N) for the cell walk's structure-of-arrays copies of x and v."""
        if self._scratch is None or self._scratch.shape[0] != 6 * self.n or self._scratch.dtype != self.dtype:
            self._scratch = np.empty(6 * self.n, dtype=self.dtype)
        return self._scratch

    def _eos(self):
        ph = self.scene.physics
        _update.eos(self.rho, self.mu, self.p, self.pr, self.qm, ph.rho0, ph.c0, ph.gamma,
                    self.consts["viscous"], self.threads_used)

    def _evaluate_rates(self, tm):
        """Neighbour + EOS + interaction at the current state; tm accumulates module times."""
        t0 = _time.perf_counter()
        self._neighbour()
        t1 = _time.perf_counter()
        self._eos()
        t2 = _time.perf_counter()
        if self.n:
            if self._adami:
                self._wall_pressure()
            self._interaction()
            if self._adami:
                # the walls' density is set from the fluid at each evaluation, not integrated: with a zero
                # rate and this as the corrector's start value the step ends with the last evaluation's
                # (frames show Adami's pressure at the step's midpoint; pec kept the start's for ever)
                walls = self.kind != 0
                self.drho[walls] = 0
                self.rho_n[walls] = self.rho[walls]
        t3 = _time.perf_counter()
        tm["neighbour"] += t1 - t0
        tm["update"] += t2 - t1
        tm["interaction"] += t3 - t2
        self.evaluations += 1
        self._rates_valid = True

    def evaluate(self):
        """(dv/dt (N, dim), drho/dt (N,)) for the current state, in the order of ``sim.state`` read after
        the call: the evaluation's neighbour search may re-sort the particles, so a state read before it
        can list them in another order (``state.id`` maps either to input order).  No time advance, and the
        run goes on as if it had not been called (with ``pec``, whose predictor reuses the last midpoint's
        rates, those are kept).  Wall rows hold the fluid's force on the wall per unit mass (no body
        force)."""
        with self._exclusive("evaluate"):
            keep = self.checkpoint_state() if self.scene.run.integrator == "pec" and self._rates_valid else None
            tm = {k: 0.0 for k in MODULES}
            walls = self._adami_walls() if keep is None else None
            self._evaluate_rates(tm)
            self._adami_restore(walls)
            self._add_timings(tm)
            a, d = self.acc[:, : self.dim].astype(np.float64), self.drho.astype(np.float64)
            if keep is None:
                return a, d
            # (was: the current state's rates replaced the midpoint's, and the run went another way)
            evaluations, ids = self.evaluations, self.id.copy()
            self._restore_state(*keep)            # the arrays' order too: the evaluation may have sorted them
            self.evaluations = evaluations
            at = self._rows_of(ids)[self.id]
            return a[at], d[at]

    # ------------------------------------------------------------------ module 3
    def _stats(self):
        return _update.stats(self.v, self.acc, self.rho, self.mass, self.x, self.kind, self._lo_bound,
                             self._hi_bound, self.periodic, self.threads_used)

    def _time_step(self, st) -> float:
        run = self.scene.run
        if run.dt is not None:
            return float(run.dt)
        ph = self.scene.physics
        h = self.scene.h
        rho_max = st["rho_max"] if st["n_fluid"] else ph.rho0
        try:     # (Python floats: numpy scalars and errstate cost a few us a step)
            c_max = ph.c0 * (max(rho_max, 1e-30) / ph.rho0) ** (0.5 * (ph.gamma - 1.0))
        except OverflowError:   # (inf for a density far off rho0: the health check names it)
            c_max = math.inf
        dt = run.cfl * h / (c_max + math.sqrt(st["vmax2"]))
        amax = math.sqrt(st["amax2"])
        if amax > 0:
            dt = min(dt, run.cfl * math.sqrt(h / amax))
        if self.consts["viscous"] and self._mu_max > 0:   # (0 once every particle has left: no limit)
            nu_max = self._mu_max / ph.rho0
            dt = min(dt, VISCOUS_DT_FACTOR * min(1.0, 4.0 * XI_3D / self.consts["xi4"]) * h * h / nu_max)
        return min(dt, self._motion_dt)

    def _check_health(self, st, dt):
        run = self.scene.run
        ph = self.scene.physics
        if st["nonfinite"]:
            bad = ~(np.isfinite(self.rho) & np.isfinite(self.x).all(1) & np.isfinite(self.v).all(1)
                    & np.isfinite(self.acc).all(1))
            ids = self.id[bad][:10]
            raise SimulationDiverged(self.steps, self.time, f"{st['nonfinite']} particles have NaN/Inf fields",
                                     ids, self.rho[bad][:10])
        if st["n_fluid"]:
            band = run.rho_band
            lo, hi = ph.rho0 * (1 - band), ph.rho0 * (1 + band)
            if st["rho_min"] < lo or st["rho_max"] > hi:
                fl = self.kind == 0
                badm = fl & ((self.rho < lo) | (self.rho > hi))
                raise SimulationDiverged(
                    self.steps, self.time,
                    f"density left the band rho0 (1 +- {band}) = [{lo:.6g}, {hi:.6g}]: "
                    f"min {st['rho_min']:.6g}, max {st['rho_max']:.6g} (the usual causes: c0 too low for the "
                    f"flow -- WCSPH wants c0 >= 10 x its largest speed -- or too large a time step: "
                    f"{'the fixed run.dt' if run.dt is not None else 'run.cfl'})",
                    self.id[badm][:10], self.rho[badm][:10])
            if st["vmax2"] > ph.c0 * ph.c0:     # (a velocity blow-up the density band need not see)
                fast = (self.kind == 0) & ((self.v.astype(np.float64) ** 2).sum(axis=1) > ph.c0 * ph.c0)
                raise SimulationDiverged(
                    self.steps, self.time,
                    f"fluid speed {math.sqrt(st['vmax2']):.6g} m/s exceeds the sound speed c0 = {ph.c0:.6g} m/s: "
                    f"the weakly-compressible model no longer holds (the usual causes: too large a time step -- "
                    f"{'the fixed run.dt' if run.dt is not None else 'run.cfl'} -- or c0 too low for the flow)",
                    self.id[fast][:10], np.sqrt((self.v[fast][:10].astype(np.float64) ** 2).sum(axis=1)))
        if st["outside"]:
            self._out_limit(self._outside())
        if dt is not None and run.dt is None and dt < run.dt_floor:
            raise SimulationDiverged(self.steps, self.time,
                                     f"time step collapsed: dt = {dt:.3e} < dt_floor = {run.dt_floor:.3e}")

    # ------------------------------------------------------------------ particles that leave the domain
    def _outside(self) -> np.ndarray:
        """Mask of the fluid particles beyond a non-periodic face of the domain (the stats' 'outside')."""
        out = np.zeros(self.n, bool)
        for a in range(self.dim):
            if not self.periodic[a]:
                out |= (self.x[:, a] < self._lo_bound[a]) | (self.x[:, a] > self._hi_bound[a])
        return out & (self.kind == 0)

    def _out_limit(self, out: np.ndarray):
        """Raise SimulationDiverged when removing the particles of `out` would exceed run.max_out_fraction."""
        k = int(np.count_nonzero(out))
        frac = self.scene.run.max_out_fraction
        if self.n_excluded + k <= frac * self.n_fluid_initial:
            return
        idx = np.flatnonzero(out)[:10]
        faces, values = [], []
        for i in idx:       # the first face each particle crossed, and its coordinate there
            for a in range(self.dim):
                if not self.periodic[a] and not self._lo_bound[a] <= self.x[i, a] <= self._hi_bound[a]:
                    side = "min" if self.x[i, a] < self._lo_bound[a] else "max"
                    faces.append(f"{'xyz'[a]} {side}")
                    values.append(float(self.x[i, a]) + self.origin[a])
                    break
        raise SimulationDiverged(
            self.steps, self.time,
            f"{k} fluid particle{'s' if k != 1 else ''} left the domain (through {', '.join(sorted(set(faces)))}); with the "
            f"{self.n_excluded} removed before, more than run.max_out_fraction = {frac:g} of the "
            f"{self.n_fluid_initial} fluid particles", self.id[idx], values)

    def _exclude(self, out: np.ndarray):
        """Remove the fluid particles of `out` (they left the domain): DualSPHysics' excluded particles.
        Their id, step, time, position and velocity go to `excluded` (and the results file)."""
        self._out_limit(out)
        d = self.dim
        ex = self.excluded
        ex["id"].extend(self.id[out].tolist())
        k = int(np.count_nonzero(out))
        ex["step"].extend([self.steps] * k)
        ex["t"].extend([self.time] * k)
        ex["x"].extend((self.x[out, :d].astype(np.float64) + self.origin[:d]).tolist())
        ex["v"].extend(self.v[out, :d].astype(np.float64).tolist())
        self.n_excluded += k
        keep = ~out
        for name in self._STATE + ("p", "pr", "qm"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name)[keep]))
        self.n = int(self.x.shape[0])
        self._reset_buffers()

    # ------------------------------------------------------------------ stepping
    def _add_timings(self, tm):
        for k in MODULES:
            self.timings[k] += tm[k]
        self.last_timings = dict(tm)

    def _one_step(self):
        # a step cut off anywhere (an interrupt in a reorder, an exclusion, the predictor...) leaves no state to
        # go on from; only the health checks' SimulationDiverged, raised before anything changed, clears it
        self._mid_step = True
        try:
            self._step_body()
        except SimulationDiverged:
            if self._diverged_before_change:
                self._mid_step = False
            raise
        self._mid_step = False

    def _step_body(self):
        self._diverged_before_change = True
        tm = {k: 0.0 for k in MODULES}
        ph = self.scene.physics
        floor = bool(ph.wall_rho_floor)
        T = self.threads_used
        integ = self.scene.run.integrator
        if integ == "symplectic" or not self._rates_valid:
            self._evaluate_rates(tm)
        t0 = _time.perf_counter()
        # pec: the last step's corrector pass also reduced the stats of the state it left (same rates)
        pending, self._pending_stats = self._pending_stats, None
        st = pending[1] if pending is not None and pending[0] == (self.steps, self.evaluations) else self._stats()
        if st["outside"]:
            # fluid that left the domain is removed (up to run.max_out_fraction), and the rates of the
            # particles that remain are evaluated again without it
            tm["update"] += _time.perf_counter() - t0
            self._exclude(self._outside())
            self._evaluate_rates(tm)
            t0 = _time.perf_counter()
            st = self._stats()
        dt = self._time_step(st)
        self._last_stats = st
        self._check_health(st, dt)
        nan = float("nan")   # no fluid left (run.max_out_fraction = 1): no density range
        self.diagnostics.add(t=self.time, dt=dt, step=self.steps, ke=st["ke"], vmax=math.sqrt(st["vmax2"]),
                             rho_min=st["rho_min"] if st["n_fluid"] else nan,
                             rho_max=st["rho_max"] if st["n_fluid"] else nan)
        if "energy" in self.scene.diagnostics:   # opt-in: O(N) numpy per step
            e = self.energy()
            self.diagnostics.add(e_internal=e["internal"], e_potential=e["potential"], e_total=e["total"])
        # predict, evaluate at the midpoint, correct (DualSPHysics' symplectic scheme).  `pec` skips the
        # start-of-step evaluation above: the previous midpoint rates feed the predictor (one evaluation/step)
        # (the periodic wrap in the same passes: one sweep over the arrays per stage)
        per = self.periodic if self._any_periodic else None
        # with no skin the evaluation rebuilds the cell list: the predictor also writes every particle's
        # cell key, as DualSPHysics' position update does, so the rebuild need not read x again
        keys = (_pairs.pool_buffer(self._list_pool, "keys", self.n, np.int64)[: self.n]
                if self.skin <= 0.0 and self.fuse_keys else None)
        self._diverged_before_change = False
        if self._motion:     # prescribed wall motion (scene.motion): off the path of a scene without any
            self._move_walls(dt)
        _update.symplectic_predict(self.x, self.v, self.rho, self.acc, self.drho, self.v_n, self.rho_n,
                                   self.kind, dt, ph.rho0, floor, T, self.box, per, keys, self.inv_cs, self.ncell)
        self._pending_keys = keys
        tm["update"] += _time.perf_counter() - t0
        self._t_eval = self.time + 0.5 * dt      # (the midpoint: Adami's moving walls read their law there)
        try:
            self._evaluate_rates(tm)
        finally:
            self._t_eval = None
        t0 = _time.perf_counter()
        fused = None
        if integ == "pec" and self.fuse_stats:
            fused = _update.correct_stats(self.x, self.v, self.rho, self.acc, self.drho, self.v_n, self.rho_n,
                                          self.kind, self.mass, self._lo_bound, self._hi_bound, self.box,
                                          self.periodic, dt, ph.rho0, floor, T)
        else:
            _update.symplectic_correct(self.x, self.v, self.rho, self.acc, self.drho, self.v_n, self.rho_n,
                                       self.kind, dt, ph.rho0, floor, T, self.box, per)
        self._rates_valid = integ == "pec"
        if self._damping:    # damping zones (scene.damping): off the path of a scene without any
            self._damp(dt)
            fused = None     # (the corrector's speeds are the undamped ones: the next step reduces its own)
        tm["update"] += _time.perf_counter() - t0
        self._dt = dt
        self._time += dt
        self._steps += 1
        if fused is not None:
            self._pending_stats = ((self.steps, self.evaluations), fused)
        self._add_timings(tm)
        if "front" in self.scene.diagnostics:
            # after the step: at t + dt of the step's row (was added by run() only, so step() left the series
            # short of the others, and its rows paired with the wrong times)
            self.diagnostics.add(front=self.front())

    def step(self, n: int = 1):
        """Advance n time steps.  Ctrl-C stops at the end of the step under way and raises KeyboardInterrupt,
        so the state is always a whole number of steps on (the usual interrupt, look, continue); a second
        Ctrl-C interrupts at once, and the Simulation then refuses to go on (continue from a checkpoint)."""
        n = _whole("n", n, 0)
        with self._exclusive("step"), _DeferredSignals() as interrupted:
            self._not_inside_run("step")
            for _ in range(n):
                self._one_step()
                if interrupted:
                    raise KeyboardInterrupt(f"interrupted (SIGINT) after step {self.steps}, t = {self.time:.6g}")
        return self

    #: how long a call waits for another thread's call on this Simulation to end before it is refused: two
    #: threads reading an idle Simulation take turns; one that steps or runs it holds it for its whole call
    lock_wait = 2.0

    @contextlib.contextmanager
    def _exclusive(self, what: str, whole: bool = True):
        """One thread at a time in a Simulation's methods and views (the kernels share its buffers: two threads
        in them crashed the process; a view taken while another thread reorders could read arrays of two
        lengths); with ``whole``, never from a state a step was cut off in (the views may look at it)."""
        if not self._lock.acquire(timeout=self.lock_wait):
            raise RuntimeError(f"Simulation.{what}: another thread is stepping or evaluating this Simulation "
                               f"(waited {self.lock_wait:g} s); one Simulation takes one thread at a time (give "
                               f"each thread its own, or read it in run()'s progress callback)")
        try:
            if whole and self._mid_step:
                raise RuntimeError(f"Simulation.{what}: step {self.steps + 1} was cut off half-way (a second "
                                   f"Ctrl-C, or an error inside the step), so the state is not a consistent one; "
                                   f"continue from a checkpoint (Simulation.resume)")
            yield
        finally:
            self._lock.release()

    def check(self):
        """Health check of the current state (raises SimulationDiverged)."""
        with self._exclusive("check"):
            if not self._rates_valid:
                tm = {k: 0.0 for k in MODULES}
                walls = self._adami_walls()
                self._evaluate_rates(tm)
                self._adami_restore(walls)
                for k in MODULES:        # (counted in sim.evaluations, so its time is in sim.timings)
                    self.timings[k] += tm[k]
            st = self._stats()
            self._check_health(st, self._time_step(st))
            return st

    def __copy__(self):
        raise TypeError("copy.copy(Simulation) would share its particle arrays, so stepping one would corrupt "
                        "the other: use copy.deepcopy(sim)")

    def __getstate__(self):      # (pickle, deepcopy: a lock is not copied, each copy gets its own)
        import copy

        with self._exclusive("copy", whole=False):
            # copied whole while no other thread's call changes it (pickle and deepcopy read the arrays after
            # this returns; the list buffers change in place)
            return copy.deepcopy({k: v for k, v in self.__dict__.items() if k not in ("_lock", "_in_run")})

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.RLock()

    def __repr__(self):
        return (f"<sphcore.Simulation {self.scene.name!r} {self.dim}D, {self.n} particles, "
                f"{self.strategy}/{self.precision}, {self.threads_used} thread{'s' if self.threads_used != 1 else ''}, "
                f"{self.scene.run.integrator}, step {self.steps}, t = {self.time:.6g} s>")

    # ------------------------------------------------------------------ the run's clock (read-only)
    def _read_only(self, name: str):
        raise AttributeError(f"Simulation.{name} is read-only: the run's own record, which the motion laws, the "
                             f"frames and t_end read; start again with a new Simulation, or set a state with "
                             f"restore_state")

    def _clock(name, doc):
        """A read-only view of the run's own ``_<name>`` (assigning it is refused by name)."""
        def get(self):
            return self.__dict__["_" + name]

        def set_(self, value):
            self._read_only(name)

        return property(get, set_, doc=doc)

    time = _clock("time", "The simulation time [s].")
    steps = _clock("steps", "Time steps taken.")
    dt = _clock("dt", "The last step's time step [s] (None before the first).")
    timings = _clock("timings", 'Cumulative seconds per module: {"neighbour", "interaction", "update", "output"}.')
    del _clock

    # ------------------------------------------------------------------ checkpoint / restart
    def checkpoint_state(self):
        """(arrays, attrs): everything needed to continue bit for bit -- all particle arrays in their
        current order, integrator stage data, time, step, dt and the list-reuse state."""
        with self._exclusive("checkpoint_state"):
            return self._checkpoint_state()

    def _checkpoint_state(self):
        arrays = {name: getattr(self, name).copy() for name in self._STATE}
        L = self._lists
        if self.skin > 0.0 and L is not None and L.x_built is not None:
            arrays["x_built"] = L.x_built.copy()
        attrs = {"time": self.time, "steps": self.steps, "dt": -1.0 if self.dt is None else self.dt,
                 "evaluations": self.evaluations, "rates_valid": bool(self._rates_valid),
                 "n_excluded": int(self.n_excluded),
                 "strategy": self.strategy, "precision": self.precision,
                 "scene_json": self.scene.model_dump_json()}
        return arrays, attrs

    def restore_state(self, arrays: dict, attrs: dict):
        """Inverse of checkpoint_state: the arrays are copied (the same checkpoint may seed several
        Simulations).  The scene and precision must match; the strategy may differ (the state is the same
        arrays, so two strategies can be compared on one state)."""
        with self._exclusive("restore_state", whole=False):
            self._not_inside_run("restore_state")
            self._restore_state(arrays, attrs)

    #: the checkpoint attributes restore_state reads
    _STATE_ATTRS = ("time", "steps", "dt", "evaluations", "rates_valid")

    def _check_checkpoint(self, arrays: dict, attrs: dict) -> int:
        """A checkpoint this Simulation can continue, or a ValueError naming what is wrong with it: its
        arrays and attributes all there (a KeyError was all one got), its scene this one (but for run
        settings: a checkpoint of a dx = 0.025 dam break ran on in a dx = 0.02 one, its scene saying 0.02),
        its precision, finite values, and ids of this scene's particles.  Returns the particle count."""
        if not isinstance(arrays, dict) or not isinstance(attrs, dict):
            raise TypeError("restore_state(arrays, attrs): two dicts, as checkpoint_state() returns")
        missing = [k for k in self._STATE if k not in arrays] + [k for k in self._STATE_ATTRS if k not in attrs]
        if missing:
            raise ValueError(f"checkpoint: missing {missing} (restore_state takes checkpoint_state()'s two dicts)")
        if attrs.get("precision", self.precision) != self.precision:
            raise ValueError(f"checkpoint precision {attrs['precision']} != {self.precision}")
        if "scene_json" in attrs:
            theirs = json.loads(attrs["scene_json"])
            mine = json.loads(self.scene.model_dump_json())
            for d in (theirs, mine):
                d.pop("run", None)      # (run settings may differ, as for a resume)
            if theirs != mine:
                diff = sorted(k for k in set(theirs) | set(mine) if theirs.get(k) != mine.get(k))
                raise ValueError(f"checkpoint: its scene differs from this Simulation's in {diff}; a checkpoint "
                                 f"continues the scene it was taken of (Simulation(Scene.model_validate_json("
                                 f"attrs['scene_json'])) makes that one)")
        n = np.asarray(arrays["x"]).shape[0]     # fewer than at the start when particles were excluded
        if n > self.n_initial:
            raise ValueError(f"checkpoint holds {n} particles, more than the scene's {self.n_initial}")
        for name in self._STATE:
            a = np.asarray(arrays[name])
            cur = getattr(self, name)
            if a.shape != (n,) + cur.shape[1:]:
                raise ValueError(f"checkpoint field {name}: shape {a.shape} != {(n,) + cur.shape[1:]}")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise ValueError(f"checkpoint field {name}: holds NaN or Inf")
        ids = np.asarray(arrays["id"])
        if n and (ids.min() < 0 or ids.max() >= self.n_initial or len(np.unique(ids)) != n):
            raise ValueError(f"checkpoint field id: must be distinct particle ids in [0, {self.n_initial})")
        return n

    def _restore_state(self, arrays: dict, attrs: dict):
        n = self._check_checkpoint(arrays, attrs)
        for name in self._STATE:
            a = np.asarray(arrays[name])
            cur = getattr(self, name)
            # a copy, always (was ascontiguousarray: the caller's arrays became the run's, so stepping one
            # restored Simulation moved every other one seeded from the same checkpoint, and a read-only
            # array failed in the next step's reorder)
            setattr(self, name, np.array(a, dtype=cur.dtype, order="C", copy=True))
        if n != self.n:
            for name in ("p", "pr", "qm"):
                setattr(self, name, np.zeros(n, dtype=self.dtype))
            self.n = n
            self._reset_buffers()
        self.n_excluded = int(attrs.get("n_excluded", 0))
        self._time = float(attrs["time"])
        self._steps = int(attrs["steps"])
        self._dt = None if float(attrs["dt"]) < 0 else float(attrs["dt"])
        self.evaluations = int(attrs["evaluations"])
        self._rates_valid = bool(attrs["rates_valid"])
        self._pending_stats = None
        self._pending_keys = None
        self._mid_step = False
        self._note_uniform()
        self._lists = None
        if "x_built" in arrays and self.skin > 0.0:
            # rebuild the reused list exactly as it was built: at x_built, in the current order
            x_now = self.x
            self.x = np.ascontiguousarray(arrays["x_built"], dtype=self.dtype)
            self._neighbour()
            self.x = x_now

    @classmethod
    def resume(cls, path, threads=None, *, t_end=None, every=None, strategy=None, **run_overrides):
        """Continue a run from the last complete checkpoint in its HDF5 file.  Run settings (t_end,
        every, max_steps, checkpoint_every) may change; physics may not (the scene comes from the file).
        The run goes on with the checkpoint's strategy and precision, as its file records them: ``strategy``
        is a check (a different one is refused, not silently ignored).  To run another strategy from the
        same state, seed a new Simulation with ``restore_state(*checkpoint_state())`` and its own output."""
        from . import io as _io

        scene_json, arrays, attrs = _io.read_checkpoint(path)
        scene = Scene.model_validate_json(scene_json)
        allowed = {"max_steps", "checkpoint_every", "every", "t_end"}
        bad = sorted(set(run_overrides) - allowed)
        if bad:
            raise ValueError(f"resume: only run settings {sorted(allowed)} may change, not {bad}")
        changes = dict(run_overrides)
        if t_end is not None:
            changes["t_end"] = t_end
        if every is not None:
            changes["every"] = every
        if changes:
            from .scene import FieldError

            try:
                scene = scene.with_run(**changes)
            except FieldError as exc:   # (was pydantic's multi-line text with its URL)
                raise ValueError(f"resume: {exc.detail}") from None
        if strategy is not None and strategy not in STRATEGIES:
            raise ValueError(f"resume: strategy must be one of {STRATEGIES}, got {strategy!r}")
        if strategy is not None and strategy != attrs["strategy"]:
            raise ValueError(f"resume: strategy {strategy!r} differs from the checkpoint's {attrs['strategy']!r}")
        sim = cls(scene, strategy=attrs["strategy"], precision=attrs["precision"], threads=threads)
        sim.restore_state(arrays, attrs)
        # one warning for whatever differs: the vector kernels' sums round differently per instruction set,
        # and stencil's sums follow its thread count (README: reproducible at one thread count)
        differ, fix, why = [], [], []
        was, now = attrs.get("simd"), sim._simd_used()
        if was is not None and was != now and sim.strategy != "gather":
            differ.append(f"the checkpoint was written with the {was} kernels and this run uses {now}")
            fix.append(f"SPHCORE_SIMD={was}")
        # (a checkpoint from before the rows had their own choice ran them on its "simd")
        was, now = attrs.get("simd_rows", was), sim._row_simd_used()
        if was is not None and now is not None and was != now:
            differ.append(f"the checkpoint's reftable rows ran the {was} kernels and this run's rows run {now}")
            fix.append(f"SPHCORE_SIMD_ROWS={was}")
        if fix:
            differ[-1] += " (this CPU, SPHCORE_SIMD or SPHCORE_SIMD_ROWS)"
            why.append("the vector kernels' sums round differently per instruction set")
            fix = [" ".join(fix) + " on a CPU that has the kernels"]
        was, now = attrs.get("threads_used"), sim.threads_used    # (not in checkpoints before the 34th session)
        if sim.strategy == "stencil" and was is not None and int(was) != now:
            differ.append(f"the checkpoint's stencil sums ran on {int(was)} thread(s) and this run's on {now}")
            why.append("stencil adds up per-thread partner sums, so its rounding follows the thread count")
            fix.append(f"threads={int(attrs.get('threads', was))}")
        if differ:
            warnings.warn(f"resume: {', and '.join(differ)}: it continues, but not bit for bit -- "
                          f"{' and '.join(why)} ({', and '.join(fix)} restore{'s' if len(fix) == 1 else ''} the match)",
                          RuntimeWarning, stacklevel=2)
        sim.resumed_from = str(path)
        # the particles excluded before the checkpoint (the file's /excluded rows of earlier steps)
        ex = _io.Result(path).excluded
        keep = ex["step"] < sim.steps
        sim.excluded = {k: ex[k][keep].tolist() for k in ("id", "step", "t", "x", "v")}
        if len(sim.excluded["id"]) != sim.n_excluded:
            raise _io.CheckpointError(f"{path}: the checkpoint counts {sim.n_excluded} excluded particles, the "
                                      f"file's /excluded holds {len(sim.excluded['id'])} before step {sim.steps}")
        return sim

    def checkpoint(self, path):
        """Write the full state into the run's HDF5 file (created if missing)."""
        from . import io as _io

        with self._exclusive("checkpoint"):
            _io.write_checkpoint_file(self, path)

    # ------------------------------------------------------------------ output helpers
    def frame_fields(self) -> dict:
        """Current fields in input (id) order, as written to the results file."""
        with self._exclusive("frame_fields", whole=False):
            return self._frame_fields()

    def _frame_fields(self) -> dict:
        d = self.dim
        if self.n == self.n_initial:
            inv = np.empty(self.n, dtype=np.int64)
            inv[self.id] = np.arange(self.n)
        else:                                      # some particles were removed (excluded): ids have gaps
            inv = np.argsort(self.id, kind="stable")
        self._eos()
        return {
            "x": (self.x[inv, :d].astype(np.float64) + self.origin[:d]),
            "v": self.v[inv, :d].copy(), "rho": self.rho[inv].copy(), "p": self.p[inv].copy(),
            "kind": self.kind[inv].copy(), "id": self.id[inv].copy(),
        }

    def wall_penetrations(self) -> np.ndarray:
        """Ids of fluid particles closer than dx/2 to a wall particle (they went through the wall layer)."""
        if not self.has_walls or self.n == 0:
            return np.zeros(0, dtype=np.int64)
        with self._exclusive("wall_penetrations"):
            if self._lists is None:
                self._neighbour()
            L = self._lists
            flags = _update.wall_contacts(self.x, self.kind, L.ustart, L.nbr, L.nnb, self.box, self.periodic,
                                          0.5 * self.scene.dx, self.threads_used)
            return self.id[flags.astype(bool)]

    def energy(self) -> dict:
        """The fluid's energy budget [J]: kinetic sum m v^2 / 2; internal sum m e(rho), the Tait equation's
        elastic energy e(rho) = integral of p / rho^2 d rho from rho0 (>= 0); potential -sum m g . (x - domain_lo)
        (0 without gravity); and their total.  Without viscosity, walls or delta-SPH the paper's equations
        (Eq. 3-5) conserve the total exactly in time-continuous form, so its drift measures the time
        integration (tests/test_stability.py); viscosity can only lower it.  Wall particles are left out
        (they do not move; the dynamic boundary exchanges energy with the fluid).  A body force along a
        periodic axis (a force-driven channel) has no potential there -- a particle that wraps would change
        it by m g L -- so its components on periodic axes are left out of ``potential``, and the total then
        grows by the work that force does on the flow.  gamma = 1 takes e's limit B/rho0 (ln s + 1/s - 1)."""
        with self._exclusive("energy", whole=False):
            return self._energy()

    def _energy(self) -> dict:
        ph = self.scene.physics
        fl = self.kind == 0
        m = self.mass[fl].astype(np.float64)
        v = self.v[fl, :self.dim].astype(np.float64)
        rho = self.rho[fl].astype(np.float64)
        B, g, r0 = ph.c0 ** 2 * ph.rho0 / ph.gamma, ph.gamma, ph.rho0
        # e(rho) = B [ (rho/rho0)^(g-1) / ((g-1) rho0) + 1/rho ] - B g / ((g-1) rho0), written so that it
        # does not cancel near rho0: B/rho0 [ (s^(g-1) - 1)/(g-1) + (1/s - 1) ], s = rho/rho0
        sr = rho / r0
        # (gamma = 1, allowed: (s^0 - 1)/0 was NaN; the limit is ln s)
        grow = np.log(sr) if g == 1 else np.expm1((g - 1) * np.log(sr)) / (g - 1)
        e = B / r0 * (grow - (sr - 1) / sr)
        kinetic = 0.5 * float(np.sum(m[:, None] * v * v))
        internal = float(np.sum(m * e))
        potential = 0.0
        if ph.gravity is not None:
            x = self.x[fl, :self.dim].astype(np.float64)      # (stored relative to domain_lo)
            gv = np.asarray(ph.gravity, dtype=np.float64).copy()
            gv[list(self.scene.periodic)] = 0.0     # (a wrap made the total jump by m g L: see the docstring)
            potential = -float(np.sum(m * (x @ gv)))
        return {"kinetic": kinetic, "internal": internal, "potential": potential,
                "total": kinetic + internal + potential}

    def probe(self, points, fields=("p",), *, kinds: str = "fluid") -> dict:
        """Gauge readings now (see sphcore.probe): ``fields`` (p, rho, v) at ``points`` (P, dim) by the
        Shepard-normalised SPH interpolant of the fluid particles (``kinds="all"``: walls too); with
        ``support``, the kernel sum (~1 in the fluid, ~1/2 on a free surface, 0 in air: values NaN)."""
        from .probe import Gauges

        with self._exclusive("probe", whole=False):    # (a refusal named Simulation.state)
            st = self.state
        return Gauges(self.scene).read(st.x, st.rho, st.p, st.v, st.mass, st.kind, points, fields, kinds)

    def surface_height(self, at, *, axis: Optional[int] = None) -> np.ndarray:
        """Free-surface height above each location ``at`` ((G, dim - 1): x in 2D, (x, y) in 3D): the highest
        point of the vertical line (against gravity; ``axis`` to choose) where the fluid's kernel sum is
        >= 1/2: with gravity along +axis, "highest" is the smallest coordinate.  NaN where the line meets no
        fluid."""
        from .probe import Gauges

        with self._exclusive("surface_height", whole=False):
            st = self.state
        return Gauges(self.scene).heights(st.x, st.rho, st.mass, st.kind, at, axis)

    def front(self) -> float:
        """Largest x of the fluid inside the domain (the dam-break surge front); fluid beyond a
        non-periodic face is left out, as the next step excludes it.  NaN with no fluid."""
        with self._exclusive("front", whole=False):
            fl = (self.kind == 0) & ~self._outside()
            if not fl.any():
                return float("nan")
            return float(self.x[fl, 0].max()) + self.origin[0]

    def run(self, t_end: Optional[float] = None, output: Optional[str] = None, every: Optional[float] = None,
            progress: Optional[Callable[[dict], Optional[bool]]] = None, max_steps: Optional[int] = None,
            cancel: Optional[Callable[[], bool]] = None, checkpoint_every: Optional[int] = None,
            compression: Optional[str] = None):
        """Integrate until ``time >= t_end`` (no step is shortened, so runs split anywhere match bitwise)
        or ``max_steps`` more steps.  With ``output`` frames go to an HDF5 file every ``every`` seconds of
        simulated time; a Simulation made by ``resume`` writes into the file it was resumed from unless given
        another ``output``.  ``progress(info)`` is called after each frame; returning False, or ``cancel()``
        returning True, stops the run cleanly (Cancelled is raised after the file is finalised).
        ``compression`` of the file's datasets: "gzip", "gzip:N" (0..9), "lzf" or "none" (default: the
        SPHCORE_COMPRESSION variable, else none; a resume keeps its file's unless given another).
        A diverging run raises SimulationDiverged after the frames so far and a last diagnostic frame
        are written.  Returns self."""
        with self._exclusive("run"):
            self._not_inside_run("run")
            self._in_run = True
            try:
                return self._run(t_end, output, every, progress, max_steps, cancel, checkpoint_every, compression)
            finally:
                self._in_run = False

    def _not_inside_run(self, what: str):
        """step / run / restore_state from run()'s own progress or cancel callback (the same thread, so the
        lock lets it in) moved the state under the run: its file then skipped grid frames and said "done"."""
        if getattr(self, "_in_run", False):
            raise RuntimeError(f"Simulation.{what}: called from inside run() (its progress or cancel callback); "
                               f"return False from progress to stop the run, then call {what}")
        self.particles_per_thread     # (a bad min_particles_per_thread refused here, before a step begins)

    def _run(self, t_end, output, every, progress, max_steps, cancel, checkpoint_every, compression=None):
        # every argument is checked before anything runs or any file is touched
        run = self.scene.run
        t_end = _positive("t_end", run.t_end if t_end is None else t_end)
        # (did nothing: t_end is a time, not a duration).  A run ends up to one step past its t_end (the last
        # step is not shortened), so a t_end within the last step is reached already: nothing to do
        if t_end < self.time - (self.dt or 0.0) * (1 + 1e-9) - 1e-12 * self.time:
            raise ValueError(f"t_end = {t_end:g} s is before the simulation's time, t = {self.time:.6g} s (step "
                             f"{self.steps}): t_end is the time to run to, not a duration; to go on for T more "
                             f"seconds give t_end = sim.time + T")
        every = (run.every if run.every is not None else t_end / 20.0) if every is None else every
        every = _positive("every", every)
        self._warn_walls_leaving(t_end)
        # 0 = no step (max_steps: what a resumed service job has left) / no checkpoints
        max_steps = run.max_steps if max_steps is None else _whole("max_steps", max_steps, 0)
        if checkpoint_every is not None:
            checkpoint_every = _whole("checkpoint_every", checkpoint_every, 0)
            if checkpoint_every and output is None:
                raise ValueError("checkpoint_every: the checkpoints go into the results file; give output too")
        else:
            checkpoint_every = run.checkpoint_every
        _callable_or_none("progress", progress)
        _callable_or_none("cancel", cancel)
        if compression is not None:
            from .io import _compression_opts

            _compression_opts(compression)      # (a ValueError naming compression and its forms)
            if output is None and getattr(self, "resumed_from", None) is None:
                raise ValueError("compression: compresses the results file; give output too")
        if output is None and getattr(self, "resumed_from", None) is not None:
            output = self.resumed_from     # a resumed run goes on in its file (was: in memory only, nothing kept)
        if output is not None and self._wrote and os.path.exists(str(output)):
            from .io import _same_path

            src = getattr(self, "resumed_from", None)
            appends = src is not None and _same_path(src, output)     # (a resumed run appends to its file)
            if _same_path(self._wrote, output) and not appends:   # the writer would start the file anew
                raise ValueError(f"output {output}: holds this simulation's earlier frames, which a new run() "
                                 f"would overwrite; write to another file (or run once to the final t_end, with "
                                 f"checkpoint_every to continue later by Simulation.resume)")
        # the run's settings go into the scene that the results file and its checkpoints store, so that
        # Simulation.resume continues to the same t_end, on the same frame grid, with the same checkpoints
        ck_store = checkpoint_every if checkpoint_every else None
        if (t_end, every, ck_store) != (run.t_end, run.every, run.checkpoint_every):
            self.scene = self.scene.with_run(t_end=t_end, every=every, checkpoint_every=ck_store)
            freeze(self.scene, SCENE_FROZEN)
        writer = None
        if output is not None:
            from . import io as _io

            writer = _io.ResultWriter.for_simulation(self, output, compression=compression)   # (refuses an
            # uncreatable path by name)
            self._wrote = str(output)
        wall0 = _time.perf_counter()
        step0 = self.steps
        status, reason = "done", None
        # checkpoints at the multiples of checkpoint_every (a resumed run keeps the continuous run's)
        ck_next = None if not checkpoint_every else (self.steps // checkpoint_every + 1) * checkpoint_every

        def emit(stop=False):
            if writer is not None:
                t0 = _time.perf_counter()
                self.diagnostics.add_frame(frame_t=self.time, frame_step=self.steps,
                                           wall_penetrations=len(self.wall_penetrations()))
                writer.write_frame(self, stop=stop)
                dt_out = _time.perf_counter() - t0
                self.timings["output"] += dt_out
                self.last_timings["output"] = dt_out

        def report():
            if progress is None:
                return True
            el = _time.perf_counter() - wall0
            frac = min(1.0, self.time / t_end) if t_end else 0.0
            if max_steps:
                frac = max(frac, (self.steps - step0) / max_steps)
            info = {"step": self.steps, "time": self.time, "t_end": t_end, "fraction": frac, "dt": self.dt,
                    "elapsed": el, "eta": (el / frac - el) if frac > 0 else None,
                    "timings": dict(self.timings), "steps_per_s": (self.steps - step0) / el if el > 0 else 0.0}
            return progress(info) is not False

        def next_output_time(t):
            # a fixed grid k * every: a resumed run writes its frames at the same steps as the continuous run
            q = t / every * (1 + 1e-12)
            if not math.isfinite(q):   # (a fixed dt of 1e308, or a subnormal every: past any grid point)
                return math.inf
            return (math.floor(q) + 1) * every

        # Ctrl-C stops at the next step boundary (a second Ctrl-C interrupts at once): a state caught
        # half-way through a step is never written as a frame or a checkpoint
        signals = _DeferredSignals(term=True)
        interrupted = signals.interrupted
        honoured = False
        reported = None      # the step of the last progress report
        try:
            if writer is not None and writer.frames_written == 0:
                emit()
            next_out = next_output_time(self.time)
            while self.time < t_end and (max_steps is None or self.steps - step0 < max_steps):
                if interrupted:
                    raise Cancelled(f"interrupted ({interrupted[0]})")
                if cancel is not None and cancel():
                    raise Cancelled("cancelled")
                self._one_step()
                on_grid = self.time >= next_out - 1e-12 * every
                ck_due = ck_next is not None and self.steps >= ck_next and writer is not None
                if on_grid or ck_due:
                    # the health check is at the start of a step: a state the last step left broken must not
                    # go out as a regular frame or a checkpoint first (it did: a resume then loaded it)
                    self._check_health(self._stats(), None)
                if on_grid:
                    emit()
                    next_out = next_output_time(self.time)
                    reported = self.steps
                    if not report():
                        raise Cancelled("stopped by the progress callback")
                if ck_due:
                    writer.write_checkpoint(self)
                    ck_next = (self.steps // checkpoint_every + 1) * checkpoint_every
            self.check()
            if writer is not None and writer.last_frame_step != self.steps:
                # a run cut short by max_steps ends off the frame grid, like a cancel: a resume drops that
                # frame, so the resumed file holds the frames of the continuous run
                emit(stop=self.time < t_end)
            if self.time < t_end:   # (status "done", and nothing said it stopped short: the reason says so)
                reason = (f"stopped at max_steps = {max_steps} at t = {self.time:.6g} s, short of t_end = "
                          f"{t_end:.6g} s (resume to go on)")
            if reported != self.steps:   # (the last frame's report was made twice, the second one's False ignored)
                report()
        except SimulationDiverged as exc:
            status, reason = "diverged", str(exc)
            if writer is not None:
                writer.write_frame(self, diagnostic=True)
            raise
        except (Cancelled, KeyboardInterrupt) as exc:
            honoured = True          # (the stop was acted on: nothing to redeliver)
            status, reason = "cancelled", str(exc) or "interrupted"
            if not self._mid_step and writer is not None:   # (a step cut off half-way: no checkpoint of it)
                if writer.last_frame_step != self.steps:
                    emit(stop=True)      # off the output grid: dropped again by a resume from here
                writer.write_checkpoint(self)
            raise
        except BaseException as exc:
            status, reason = "failed", f"{type(exc).__name__}: {exc}"
            if not self._mid_step and writer is not None:
                # an error between steps (the progress callback's, say) leaves a whole state: a checkpoint
                # of it makes the run resumable (was: "failed" and nothing to resume from)
                try:
                    writer.write_checkpoint(self)
                except Exception:   # (the file itself may be what failed)
                    pass
            raise
        finally:
            signals.restore()
            if writer is not None:
                writer.close(self, status=status, reason=reason)
            if not honoured:     # a signal after the loop's last look, or before a divergence or an error: the
                signals.redeliver()      # file is final now, and a request to stop is never lost
        return self
