"""Scene builders.  Every builder returns a :class:`sphcore.Scene`; ``BUILDERS`` maps a name to
the builder's entry (``make``, ``particles``, ``estimate``, ``params`` with defaults, ``doc``).

A built scene stores only the builder name and its parameters; :meth:`Scene.make_particles`
calls the builder's ``particles`` to regenerate the arrays deterministically.
"""
from __future__ import annotations

import functools
import inspect
import typing
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np
import pydantic

BUILDERS: dict[str, "Entry"] = {}


@dataclass(frozen=True)
class Entry:
    name: str
    make: Callable
    particles: Callable
    estimate: Callable
    doc: str
    #: the builder's parameters (names, types, limits and defaults from its signature) as a pydantic model
    params_model: Any = None
    #: check(params) -> None: the limits between parameters (a column that must fit in its tank), on the
    #: stored params, raising ValueError
    check: Optional[Callable] = None

    @property
    def params(self) -> dict:
        """Builder parameters and their defaults."""
        sig = inspect.signature(self.make)
        return {k: p.default for k, p in sig.parameters.items() if p.default is not inspect.Parameter.empty}

    @property
    def params_schema(self) -> dict:
        """JSON schema of the parameters (types, limits, defaults): what ``GET /scenes`` serves."""
        return self.params_model.model_json_schema()

    @property
    def limits(self) -> dict:
        """Each parameter's type and limits in words (``int >= 1``, ``number in [0, 1)``, ``2 | 3``)."""
        return {k: _describe(v) for k, v in self.params_schema["properties"].items()}

    def check_params(self, params: dict) -> dict:
        """The stored ``builder.params`` of a Scene checked against the builder's signature: a ValueError
        naming the parameter and its limit (a Scene JSON sent to the service is checked as a build is).
        Returns them as the signature's types read them."""
        try:
            model = self.params_model.model_validate(params)
        except pydantic.ValidationError as exc:
            raise ValueError(f"builder.params: {params_message(exc, sorted(self.params_model.model_fields))}") from None
        # the values as the model reads them ("0.02" -> 0.02, as a Scene's own fields are read): the checks,
        # the particle estimate and the build compared a string with a float (a TypeError naming no field)
        params = {k: getattr(model, k) for k in params}
        if self.check is not None:
            try:
                self.check(params)
            except KeyError as exc:
                raise ValueError(f"builder.params: scene {self.name!r} needs the parameter {exc}") from None
        return params


def params_message(exc: pydantic.ValidationError, known=None) -> str:
    """``name: limit (got value)`` for each failing parameter (a union's alternatives joined by 'or'); an
    unknown name with the ``known`` ones."""
    by_param: dict[str, list] = {}
    for e in exc.errors():
        by_param.setdefault(str(e["loc"][0]) if e.get("loc") else "", []).append(e)
    parts = []
    for name, errs in by_param.items():
        msgs = list(dict.fromkeys(e.get("msg", "").removeprefix("Value error, ") for e in errs))
        if errs[0].get("type") == "extra_forbidden":     # (was pydantic's "Extra inputs are not permitted")
            parts.append(f"{name}: not a parameter of this scene" + (f"; known: {known}" if known else ""))
            continue
        got = f" (got {errs[0].get('input')!r})"
        parts.append(f"{name}: {' or '.join(msgs)}{got}")
    return "; ".join(parts)


def _describe(prop: dict) -> str:
    """A JSON-schema property in words."""
    if "anyOf" in prop:
        return " | ".join(_describe(p) for p in prop["anyOf"])
    if "enum" in prop:
        return " | ".join(repr(v) for v in prop["enum"])
    if "const" in prop:
        return repr(prop["const"])
    kind = {"integer": "int", "number": "number", "string": "str", "null": "None", "boolean": "bool"}.get(
        prop.get("type"), "any")
    lo = next(((b, prop[k]) for k, b in (("minimum", "["), ("exclusiveMinimum", "(")) if k in prop), None)
    hi = next(((b, prop[k]) for k, b in (("maximum", "]"), ("exclusiveMaximum", ")")) if k in prop), None)
    if lo and hi:
        return f"{kind} in {lo[0]}{lo[1]}, {hi[1]}{hi[0]}"
    if lo:
        return f"{kind} {'>=' if lo[0] == '[' else '>'} {lo[1]}"
    if hi:
        return f"{kind} {'<=' if hi[0] == ']' else '<'} {hi[1]}"
    return kind


def _params_model(make):
    """A pydantic model of the builder's keyword parameters: the annotations (Annotated limits included)
    and the defaults of its signature, finite numbers only (not booleans: ``jitter=True`` read 1.0),
    unknown names refused."""
    from ..scene import _Strict   # extra="forbid", allow_inf_nan=False, and no boolean read as a number

    hints = typing.get_type_hints(make, include_extras=True)
    fields = {k: (hints.get(k, Any), p.default) for k, p in inspect.signature(make).parameters.items()
              if p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD}
    return pydantic.create_model(f"{make.__name__}_params", __base__=_Strict, **fields)


def register(make, particles, estimate, check=None):
    """Register a builder; returns it wrapped so that every call (``build``, the module attribute, the
    CLI's --set, the trade sweep) checks its parameters first: a one-line ValueError naming the
    parameter and its limit instead of a geometry error further on.  ``check`` (see Entry) runs on the
    params the builder stores, when its Scene is validated."""
    model = _params_model(make)
    sig = inspect.signature(make)
    var_kw = next((k for k, p in sig.parameters.items() if p.kind is inspect.Parameter.VAR_KEYWORD), None)

    @functools.wraps(make)
    def checked(*args, **kwargs):
        named = sig.bind(*args, **kwargs).arguments
        run = named.pop(var_kw, {}) if var_kw else {}    # the Run fields: checked by Run itself
        from ..scene import Run

        unknown = sorted(set(run) - set(Run.model_fields))
        if unknown:     # (a typo was "dxx: Extra inputs are not permitted", where build() lists the names)
            known = sorted(set(model.model_fields) | set(Run.model_fields))
            raise ValueError(f"scene {make.__name__!r}: unknown parameter(s) {unknown}; known: {known}")
        try:
            values = model.model_validate(named)
        except pydantic.ValidationError as exc:
            known = sorted(set(model.model_fields) | (set(Run.model_fields) if var_kw else set()))
            raise ValueError(f"scene {make.__name__!r}: {params_message(exc, known)}") from None
        from ..scene import FieldError, field_message

        try:
            return make(**{k: getattr(values, k) for k in named}, **run)
        except (pydantic.ValidationError, FieldError) as exc:   # a Run field, or the Scene's own checks: one
            raise ValueError(f"scene {make.__name__!r}: {field_message(exc)}") from None   # line, by name

    entry = Entry(make.__name__, checked, particles, estimate, inspect.getdoc(make) or "", model, check)
    BUILDERS[entry.name] = entry
    return checked


def get(name: str) -> Entry:
    try:
        return BUILDERS[name]
    except KeyError:
        raise KeyError(f"unknown scene {name!r}; known: {sorted(BUILDERS)}") from None


def build(name: str, **params):
    """Scene from a builder name and parameters (what the CLI and the service call)."""
    from ..scene import Run

    entry = get(name)
    allowed = set(entry.params) | set(Run.model_fields)
    unknown = sorted(set(params) - allowed)
    if unknown:
        raise ValueError(f"scene {name!r}: unknown parameter(s) {unknown}; known: {sorted(allowed)}")
    return entry.make(**params)


def run_fields_of(dotted: dict, params: dict) -> dict:
    """The ``run.<field>`` entries of a dotted-path edit that a builder takes as its plain Run field (every
    builder does, build() above), less those ``params`` give already: {field: value}.  The CLI's --set and
    the service's builder.set pass them to the builder, which may derive from them (couette and poiseuille
    make their fixed step for the integrator given: a run.integrator edit after the builder kept the
    symplectic step, 1.74x pec's viscous limit)."""
    from ..scene import Run

    return {k[4:]: v for k, v in dotted.items()
            if k.count(".") == 1 and k.startswith("run.") and k[4:] in Run.model_fields and k[4:] not in params}


def from_arrays(x, v=None, rho=None, mass=None, kind=None, *, h, domain, periodic=(), rho0=1000.0, c0=None,
                gamma=7.0, viscosity=0.0, gravity=None, delta=0.0, dx=None, name="custom", motion=(), damping=(),
                **run):
    """A Scene for any particle set.

    x: (N, dim) positions; v: (N, dim); rho, mass: (N,) (defaults rho0 and rho0 dx^dim);
    kind: (N,) 0 = fluid, 1 = wall (walls keep their velocity); delta: delta-SPH coefficient; viscosity: dynamic mu [Pa s],
    scalar or (N,); domain: (lo, hi) sequences of dim floats; periodic: axes; dx: the spacing the particles
    were laid out at -- needed unless mass is given (the default mass is rho0 dx^dim; with mass given, dx
    defaults to the spacing the masses imply, dx^dim = m / rho, the median over the fluid: it sets the
    2D viscous constant xi and the h/dx range check, so give dx when the masses are not rho dx^dim); c0 default 10 x the flow's velocity scale: the largest of max |v|, sqrt(2 |g| H)
    (H the fluid's height along gravity) and 1 m/s, so that density varies by ~1 %; motion: sphcore.Motion
    groups of the walls, damping: sphcore.Damping zones (both also by ``Scene.replace``); run: Run fields.

    Walls are dynamic boundary particles (DualSPHysics' DBC): give them kind 1 and lay out
    ceil(2h / dx) rows (``sphcore.scenes.wall_layers(h, dx)``) on the fluid's lattice continued past the
    wall, with mass rho0 dx^dim, so that a fluid particle at the wall sees a full kernel support.  For
    still water under gravity start from the hydrostatic density, fluid and walls alike,
    ``rho = sphcore.scenes.hydrostatic_density(depth, rho0, c0, gamma, g)``, with mass = rho dx^dim,
    and some viscosity (the hydrostatic_tank builder uses nu = 0.05 h c0, i.e. mu = rho0 nu): with
    rho = rho0 and no viscosity the column rings for seconds.  Particles may not coincide.
    The Scene stores the particles as Python lists (its JSON form: what a results file and the service
    keep), about 390 B a particle on top of the run's arrays, for as long as the Scene or a Simulation of it
    lives; a builder scene stores only its parameters (the memory figures of docs/BENCHMARKS.md are theirs).
    """
    from ..scene import FieldError, Particles, Physics, Run, Scene, field_message

    x = _numbers(x, "x")
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"x must have shape (N, 2) or (N, 3), got {x.shape}")
    n, dim = x.shape
    lo, hi = _domain(domain, dim)
    h = _scalar(h, "h")
    if dx is None and mass is None and n:
        # (was: dx = h / 1.3 silently, so a lattice laid out at h = 1.5 dx got masses 33 % too large)
        raise ValueError("dx or mass: the default mass rho0 dx^dim needs the spacing the particles were laid "
                         "out at; give dx= (or mass=)")
    kinds = _kinds(kind, n)
    if dx is None:
        from ..scene import H_OVER_DX_RANGE

        dx = _implied_dx(mass, rho, rho0, kinds, n, dim, h)
        if h > 0 and not H_OVER_DX_RANGE[0] <= h / dx <= H_OVER_DX_RANGE[1]:
            raise ValueError(f"mass: the masses imply a spacing dx = (m / rho)^(1/{dim}) = {dx:.4g} (the fluid's "
                             f"median), so h/dx = {h / dx:.4g}, outside the supported range {list(H_OVER_DX_RANGE)}: "
                             f"give dx= (the spacing the particles were laid out at)")
    else:
        dx = _scalar(dx, "dx")
    periodic = _axes(periodic, dim)
    # (only on a valid h and domain: h = 0 made every particle "coincide", and a periodic axis of length <= 0
    # a numpy warning, before the Scene's own checks name the field)
    if (n >= 2 and np.isfinite(x).all() and np.isfinite(h) and h > 0
            and all(np.isfinite(l) and np.isfinite(u) and u > l for l, u in zip(lo, hi))):
        _check_distinct(x, lo, hi, periodic, h)

    def _opt(a, shape, field):
        if a is None:
            return None
        a = _numbers(a, field)
        if a.shape != shape:
            raise ValueError(f"{field} must have shape {shape}, got {a.shape}")
        return a.tolist()

    mu = _numbers(viscosity, "viscosity")
    if mu.ndim == 0:
        mu_list, mu_scalar = None, float(mu)
    else:
        mu_list = _opt(mu, (n,), "viscosity")
        bad = np.flatnonzero(~np.isfinite(mu))
        if len(bad):
            raise ValueError(f"viscosity must be finite (particle {bad[0]} has {mu[bad[0]]})")
        mu_scalar = float(mu.max(initial=0.0))
    if gravity is not None:
        g = _numbers(gravity, "gravity")
        if g.shape != (dim,):
            raise ValueError(f"gravity must be a sequence of {dim} numbers (dim = {dim}), got shape {g.shape}")
        gravity = g.tolist()
    if c0 is None:
        va = _numbers(v, "v") if v is not None else np.zeros((0, dim))
        if not np.isfinite(va).all():   # (the default c0 is taken from |v|)
            i = int(np.argmax(~np.isfinite(va).all(axis=-1)))
            raise ValueError(f"particles.v must be finite (particle {i} is {va[i]})")
        vmax = float(np.sqrt((va * va).sum(axis=-1)).max(initial=0.0)) if va.size else 0.0
        c0 = 10.0 * max(vmax, _gravity_speed(x, kinds, gravity, periodic, dx), 1.0)
    try:
        particles = Particles(x=x.tolist(), v=_opt(v, (n, dim), "v"), rho=_opt(rho, (n,), "rho"),
                              mass=_opt(mass, (n,), "mass"), kind=kinds, mu=mu_list)
        physics = Physics(rho0=rho0, c0=c0, gamma=gamma, viscosity=mu_scalar, delta=delta, gravity=gravity)
        return Scene(name=name, dim=dim, domain_lo=lo, domain_hi=hi, periodic=periodic, h=h, dx=dx,
                     physics=physics, run=Run(**run), particles=particles, motion=list(motion),
                     damping=list(damping))
    except (pydantic.ValidationError, FieldError) as exc:   # one line naming the field, as the builders'
        raise ValueError(f"from_arrays: {field_message(exc)}") from None


def _implied_dx(mass, rho, rho0, kinds, n, dim, h) -> float:
    """The spacing the masses imply, dx^dim = m / rho (rho0 dx^dim, PySPH's and DualSPHysics' convention, or
    the hydrostatic start's rho dx^dim), the median over the fluid particles (all of them without fluid).
    (Was h / 1.3, whatever the masses: a 2D lattice at h = 2 dx ran with the viscous constant of h = 1.3 dx,
    19 % too much viscosity.)  Masses or densities that are not valid give h / 1.3 here: the particles'
    own checks then refuse them by name."""
    try:
        m = np.asarray(mass, dtype=np.float64).reshape(n)
        r = np.full(n, float(rho0)) if rho is None else np.asarray(rho, dtype=np.float64).reshape(n)
    except (TypeError, ValueError):
        return h / 1.3
    fluid = np.asarray(kinds) == 0 if kinds is not None else np.ones(n, bool)
    sel = fluid if fluid.any() else np.ones(n, bool)
    with np.errstate(all="ignore"):
        vol = m[sel] / r[sel]
    if not (len(vol) and np.isfinite(vol).all() and (vol > 0).all()):
        return h / 1.3
    return float(np.median(vol) ** (1.0 / dim))


def _check_distinct(x, lo, hi, periodic, h):
    """No two particles at one position (to 1e-9 h: a periodic image's wrap rounds), periodic images
    included: positions quantised, rows sorted, neighbours compared (O(N log N), bounded memory however
    many coincide)."""
    y = x - np.asarray(lo, dtype=np.float64)
    for a in periodic:
        y[:, a] = np.mod(y[:, a], hi[a] - lo[a])
    q = 1e-9 * h
    y = np.round(y / q)
    for a in periodic:     # (a point at or just below the length -- mod can round up to it -- is in the bin of 0)
        top = np.round((hi[a] - lo[a]) / q)
        y[:, a] = np.where(y[:, a] >= top, 0.0, y[:, a])
    order = np.lexsort(y.T[::-1])
    same = (y[order[1:]] == y[order[:-1]]).all(axis=1)
    k = int(np.count_nonzero(same))
    if k:
        first = int(np.argmax(same))
        i, j = sorted((int(order[first]), int(order[first + 1])))
        raise ValueError(f"x: particles {i} and {j} lie at the same position {x[i].tolist()}"
                         f"{' (as periodic images)' if not np.allclose(x[i], x[j], rtol=0, atol=1e-9 * h) else ''} "
                         f"({k} coincident pair{'s' if k > 1 else ''} of neighbours in sorted order)")


def _gravity_speed(x, kind, gravity, periodic=(), dx=0.0) -> float:
    """sqrt(2 |g| H): the speed of fluid falling its own height H along gravity (the dam break's front),
    the velocity scale a still or sloshing fluid column sets for c0."""
    from ._geometry import gravity_column

    fluid = np.ones(len(x), bool) if kind is None else (np.asarray(kind) == 0)
    gn, H = gravity_column(x, fluid, gravity, periodic, dx)
    return float(np.sqrt(2.0 * gn * H))


def _numbers(value, name: str) -> np.ndarray:
    """A real-valued float64 array, or a ValueError naming the argument (ragged, complex, text, None)."""
    try:
        a = np.asarray(value)
    except ValueError:      # ragged nesting
        raise ValueError(f"{name}: expected a regular array of numbers (rows of equal length)") from None
    if a.dtype.kind == "c":
        raise ValueError(f"{name}: complex values are not accepted")
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{name}: expected numbers, got {a.dtype.name} values ({np.ravel(a)[:3].tolist()!r}...)"
                         if a.size else f"{name}: expected numbers")
    return a.astype(np.float64)


def _scalar(value, name: str) -> float:
    a = _numbers(value, name)
    if a.ndim != 0:
        raise ValueError(f"{name} must be one number, got shape {a.shape}")
    return float(a)


def _domain(domain, dim: int):
    """(lo, hi), each a sequence of dim numbers."""
    try:
        lo, hi = domain
    except (TypeError, ValueError):
        raise ValueError(f"domain must be (lo, hi), two sequences of {dim} numbers, got {domain!r}") from None
    out = []
    for side, vals in (("lo", lo), ("hi", hi)):
        a = _numbers(vals, f"domain {side}")
        if a.shape != (dim,):
            raise ValueError(f"domain {side} must have {dim} numbers (dim = {dim}), got shape {a.shape}")
        out.append(a.tolist())
    return out


def _axes(periodic, dim: int) -> list:
    """Periodic axis indices (0 = x, 1 = y, 2 = z); a boolean mask is not taken for indices."""
    try:
        axes = list(periodic)
    except TypeError:
        raise ValueError(f"periodic must be a sequence of axis indices, e.g. (0,) or (0, 1), got {periodic!r}") from None
    for a in axes:
        if (isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)) or not 0 <= a < dim
                or axes.count(a) > 1):
            raise ValueError(f"periodic must list distinct axis indices in [0, {dim - 1}] (0 = x, 1 = y, 2 = z), "
                             f"got {periodic!r}")
    return [int(a) for a in axes]


def _kinds(kind, n: int):
    """Particle kinds as whole numbers (0 fluid, 1 wall): 0.9 is refused, not truncated."""
    if kind is None:
        return None
    k = np.asarray(kind)
    k = k.astype(np.int64) if k.dtype.kind == "b" else _numbers(kind, "kind")    # (a wall mask: True = wall)
    if k.shape != (n,):
        raise ValueError(f"kind must have shape ({n},), got {k.shape}")
    bad = np.flatnonzero(~np.isin(k, (0.0, 1.0)))
    if len(bad):
        raise ValueError(f"particles.kind must be 0 (fluid) or 1 (wall) (particle {bad[0]} has {k[bad[0]]:g})")
    return k.astype(int).tolist()


from . import dam_break as _dam_break  # noqa: E402,F401  (registers)
from . import periodic_box as _periodic_box  # noqa: E402,F401
from . import couette as _couette  # noqa: E402,F401
from . import poiseuille as _poiseuille  # noqa: E402,F401
from . import hydrostatic_tank as _hydrostatic_tank  # noqa: E402,F401
from . import taylor_green as _taylor_green  # noqa: E402,F401
from . import wave_tank as _wave_tank  # noqa: E402,F401

# the registered (parameter-checking) builders
dam_break = BUILDERS["dam_break"].make
periodic_box = BUILDERS["periodic_box"].make
couette = BUILDERS["couette"].make
poiseuille = BUILDERS["poiseuille"].make
hydrostatic_tank = BUILDERS["hydrostatic_tank"].make
taylor_green = BUILDERS["taylor_green"].make
wave_tank = BUILDERS["wave_tank"].make

from ._geometry import hydrostatic_density, wall_layers  # noqa: E402  (public: for scenes made by from_arrays)

__all__ = ["BUILDERS", "build", "from_arrays", "get", "hydrostatic_density", "register", "wall_layers"] + sorted(BUILDERS)
