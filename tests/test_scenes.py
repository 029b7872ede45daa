"""Scene builders: JSON round trip, documented parameters, geometry, and validation errors that name the
field and the bound."""
import json
import math

import numpy as np
import pydantic
import pytest

import sphcore
from sphcore import Scene
from sphcore import reference as ref
from sphcore.scenes._geometry import lattice_shear_factor, lattice_wall_offset, lattice_xi

BUILT = {
    "couette2": lambda: sphcore.scenes.couette(dim=2),
    "couette3": lambda: sphcore.scenes.couette(dim=3, n=8, xi="lattice"),
    "poiseuille2": lambda: sphcore.scenes.poiseuille(dim=2, wall_gap=0.5),
    "poiseuille3": lambda: sphcore.scenes.poiseuille(dim=3, n=8),
    "tank2": lambda: sphcore.scenes.hydrostatic_tank(dim=2),
    "tank3": lambda: sphcore.scenes.hydrostatic_tank(dim=3, n=6),
    "taylor_green": lambda: sphcore.scenes.taylor_green(n=16),
    "dam_break2": lambda: sphcore.scenes.dam_break(dim=2, dx=0.05),
}
NEW = ("couette", "poiseuille", "hydrostatic_tank", "taylor_green")


@pytest.mark.parametrize("key", sorted(BUILT))
def test_json_round_trip_is_exact(key):
    s = BUILT[key]()
    text = s.model_dump_json()
    back = Scene.model_validate_json(text)
    assert back == s
    assert back.model_dump_json() == text
    a, b = s.make_particles(), back.make_particles()
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert s.estimated_particles() == len(a["x"])


@pytest.mark.parametrize("name", NEW)
def test_registered_and_documented(name):
    entry = sphcore.scenes.get(name)
    assert name in sphcore.scenes.BUILDERS and getattr(sphcore.scenes, name) is entry.make
    for param in entry.params:
        if param in ("dim",):
            continue
        assert param in entry.doc, f"{name}: parameter {param!r} not documented"
    # the service / CLI path
    s = sphcore.scenes.build(name, t_end=0.1)
    assert s.run.t_end == 0.1 and s.builder.name == name


def test_couette_geometry_walls_where_the_exact_solution_puts_them():
    s = sphcore.scenes.couette(dim=2, n=20)
    p = s.builder.params
    a = s.make_particles()
    x, kind, v = a["x"], a["kind"], a["v"]
    gap = -lattice_wall_offset(2, 1.3, p["layers"])
    assert p["wall_gap"] == pytest.approx(gap)
    ys = np.unique(np.round(x[:, 1] / s.dx, 9))
    assert np.allclose(np.diff(ys), 1.0)  # one lattice across fluid and walls
    fl, lo, up = kind == 0, (kind == 1) & (x[:, 1] < 0.5 * p["L"]), (kind == 1) & (x[:, 1] > 0.5 * p["L"])
    # effective no-slip planes (first wall row + offset) are the plates y = 0, y = L
    off = lattice_wall_offset(2, 1.3, p["layers"]) * s.dx
    assert x[lo, 1].max() - off == pytest.approx(0.0, abs=1e-12)
    assert x[up, 1].min() + off == pytest.approx(p["L"], rel=1e-12)
    assert np.all(v[up, 0] == p["V0"]) and np.all(v[lo] == 0) and np.all(v[fl] == 0)
    assert len(np.unique(np.round(x[lo, 1], 12))) == p["layers"] == math.ceil(2 * 1.3)
    assert s.periodic == [0] and s.domain_hi[0] - s.domain_lo[0] >= 4 * s.h
    assert s.physics.viscosity == pytest.approx(1000.0 * 1e-6)
    # midway placement
    m = sphcore.scenes.couette(dim=2, n=20, wall_gap=0.5)
    xm, km = m.make_particles()["x"], m.make_particles()["kind"]
    assert xm[(km == 1) & (xm[:, 1] < 0), 1].max() == pytest.approx(-0.5 * m.dx)
    assert xm[km == 0, 1].min() == pytest.approx(0.5 * m.dx)


def test_couette_3d_periodic_across_and_xi_choices():
    s = sphcore.scenes.couette(dim=3, n=8)
    assert s.periodic == [0, 2]
    assert s.xi == pytest.approx(lattice_xi(3, 1.3)) and s.builder.params["xi"] == "lattice"
    assert sphcore.scenes.couette(dim=3, n=8, xi=None).xi == pytest.approx(4.96333)
    assert sphcore.scenes.couette(dim=2, n=8, xi=None).xi == pytest.approx(lattice_xi(2, 1.3))  # the 2D default
    assert sphcore.scenes.couette(dim=3, n=8, xi=4.96333).physics.xi == 4.96333


def _viscous_rate_max(dim, h_over_dx, xi, nk=9):
    """lambda_max h^2 / nu of the SPH viscous term (Eq. 3, Wendland, support 2h, harmonic-mean mu) on the
    square / cubic lattice, by Fourier analysis independent of the builders' constants: a velocity mode
    e exp(i k.r) decays at the rates of the matrix 2 xi sum_j V_j |F(r_j)| (1 - cos k.r_j) r_j r_j^T / r_j^2
    (units dx = 1), maximised over k on an nk^dim grid of [0, pi]^dim (at h/dx = 1.3 the maximum is the
    zone's corner, on the grid)."""
    import itertools

    h = float(h_over_dx)
    norm = 21.0 / (16.0 * math.pi * h**3) if dim == 3 else 7.0 / (4.0 * math.pi * h**2)
    R = int(math.ceil(2 * h))
    o = np.array(list(itertools.product(range(-R, R + 1), repeat=dim)), dtype=float)
    r = np.sqrt((o**2).sum(1))
    o, r = o[(r > 0) & (r < 2 * h)], r[(r > 0) & (r < 2 * h)]
    absF = -5.0 * norm / h**2 * (r / (2 * h) - 1) ** 3
    best = 0.0
    for k in itertools.product(np.linspace(0.0, math.pi, nk), repeat=dim):
        w = absF * (1.0 - np.cos(o @ np.array(k))) / r**2
        best = max(best, float(np.linalg.eigvalsh(2.0 * xi * np.einsum("n,ni,nj->ij", w, o, o)).max()))
    return best * h * h


@pytest.mark.parametrize("name", ["couette", "poiseuille"])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_channel_fixed_step_is_stable_for_the_xi_the_run_uses(name, dim, integrator):
    """The builders' fixed step is taken with the xi the run uses (Scene.xi): xi=None keeps the Scene
    default -- in 2D the lattice value, so exactly the 'lattice' scene, time step included; in 3D the
    paper's 4.96333 -- and every choice is inside the viscous term's stability limit, lambda_max dt <= 2
    for the symplectic scheme, <= 1 for pec (its predictor reuses the previous midpoint rates).  (xi=None
    in 2D took dt from xi = 4: lambda_max dt = 2.15 (pec 1.07), and the runs diverged at t = 0.06-0.12 s.)"""
    make = getattr(sphcore.scenes, name)
    n = 20 if dim == 2 else 8
    none = make(dim=dim, n=n, xi=None, integrator=integrator)
    lattice = make(dim=dim, n=n, xi="lattice", integrator=integrator)
    limit = 2.0 if integrator == "symplectic" else 1.0
    for s in (none, lattice, make(dim=dim, n=n, xi=6.5, integrator=integrator)):
        nu = s.physics.viscosity / s.physics.rho0
        rate = _viscous_rate_max(dim, s.h / s.dx, s.xi) * nu / s.h**2
        print(f"xi = {s.physics.xi} (Scene.xi {s.xi:.5f}): lambda_max dt = {rate * s.run.dt:.3f} (limit {limit:g})")
        assert rate * s.run.dt <= limit, (s.physics.xi, s.xi, rate * s.run.dt)
    assert none.physics.xi is None                     # the Scene default is kept, not copied
    if dim == 2:
        assert none.run.dt == lattice.run.dt and none.xi == lattice.xi
        assert none == lattice.model_copy(update={"physics": lattice.physics.model_copy(update={"xi": None}),
                                                  "builder": none.builder})
    else:
        assert none.xi == sphcore.scene.XI_3D
    assert make(dim=dim, n=n, xi=None, dt=1e-4).run.dt == 1e-4      # a given step is kept


@pytest.mark.parametrize("name", ["couette", "poiseuille"])
@pytest.mark.parametrize("dim", [2, 3])
def test_channel_builds_over_the_whole_supported_h_over_dx_range(name, dim):
    """wall_gap='auto' resolves to -lattice_wall_offset, which passes -0.5 from h/dx = 3.9 (2D) / 3.8 (3D):
    the builders refused h/dx = 4 ('wall_gap: Input should be greater than or equal to -0.5 ...', a value
    the user never gave).  Every h/dx the builder's own parameter check accepts builds, its stored params
    pass that check again (a Scene JSON), and the effective no-slip planes -- the first wall rows plus the
    offset -- are the plates y = 0 and y = L."""
    entry = sphcore.scenes.get(name)
    props = entry.params_schema["properties"]
    lo, hi = props["h_over_dx"]["minimum"], props["h_over_dx"]["maximum"]
    gap_limits = next(a for a in props["wall_gap"]["anyOf"] if a.get("type") == "number")
    ratios = sorted({lo, 1.3, 2.0, 3.0, 3.8, 3.9, hi})
    for r in ratios:
        for layers in ((None, 1) if dim == 2 else (None,)):
            s = entry.make(dim=dim, n=20 if dim == 2 else 4, h_over_dx=r, layers=layers)
            p = s.builder.params
            assert gap_limits["minimum"] <= p["wall_gap"] <= gap_limits["maximum"], (r, p["wall_gap"])
            assert Scene.model_validate_json(s.model_dump_json()) == s
            a = s.make_particles()
            x, kind = a["x"], a["kind"]
            lower = (kind == 1) & (x[:, 1] < 0.5 * p["L"])
            upper = (kind == 1) & (x[:, 1] > 0.5 * p["L"])
            off = lattice_wall_offset(dim, r, p["layers"]) * s.dx
            assert x[lower, 1].max() - off == pytest.approx(0.0, abs=1e-12 * p["L"]), r
            assert x[upper, 1].min() + off == pytest.approx(p["L"], rel=1e-12), r
            assert len(np.unique(np.round(x[lower, 1] / s.dx, 6))) == p["layers"]
            assert x[kind == 0, 1].min() > x[lower, 1].max() and x[kind == 0, 1].max() < x[upper, 1].min()
    with pytest.raises(ValueError, match=f"scene {name!r}: h_over_dx:"):
        entry.make(dim=dim, h_over_dx=hi + 1e-9)


def test_dam_break_walls_start_at_the_hydrostatic_density_of_their_depth():
    """The walls the column rests on and against start as the fluid does, at the Tait-consistent
    hydrostatic density of their depth below the column's top H (hydrostatic_tank's start; the from_arrays
    advice): every wall particle within a kernel support (2h) of a fluid particle and below H -- found
    here by brute force, not by the builder's rule -- has p = rho0 g (H - z); walls above H or out of the
    column's reach are at rho0 (no fluid on them); every mass is rho dx^dim."""
    for s in (sphcore.scenes.dam_break(dim=2),
              sphcore.scenes.dam_break(dim=3, dx=0.025, a=0.1, tank_length=0.3)):
        a = s.make_particles()
        p, ph = s.builder.params, s.physics
        x, rho, kind = a["x"], a["rho"], a["kind"]
        H, z = p["column_height"], x[:, -1]
        fluid, wall = x[kind == 0], kind == 1
        d2 = ((x[wall][:, None, :] - fluid[None, :, :]) ** 2).sum(axis=2)
        seen = np.zeros(len(x), bool)
        seen[np.flatnonzero(wall)] = (d2 < (2 * s.h) ** 2).any(axis=1)
        pressure = ph.c0**2 * ph.rho0 / ph.gamma * ((rho / ph.rho0) ** ph.gamma - 1)
        wet = seen & (z < H)
        assert wet.sum() > 0
        assert np.allclose(pressure[wet], ref.hydrostatic_pressure(z[wet], H, ph.rho0, 9.81),
                           rtol=1e-9, atol=0)
        dry = wall & ~seen & ((z > H) | (x[:, 0] > p["a"] + 4 * s.h))   # well out of the column's reach
        assert dry.sum() > 0 and np.all(rho[dry] == ph.rho0)
        assert np.all(rho[wall] >= ph.rho0)
        assert np.allclose(pressure[kind == 0], ref.hydrostatic_pressure(z[kind == 0], H, ph.rho0, 9.81),
                           rtol=1e-9, atol=0)
        assert np.allclose(a["mass"], rho * s.dx**s.dim, rtol=1e-14, atol=0)


def test_poiseuille_body_force_and_still_walls():
    s = sphcore.scenes.poiseuille(dim=2, F=3e-4)
    assert s.physics.gravity == [3e-4, 0.0]
    a = s.make_particles()
    assert np.all(a["v"] == 0)


def test_lattice_calibration_constants():
    """The viscous lattice sum tends to its continuum value 1/(d+2) as h/dx grows; at h/dx = 1.3 the
    2D calibrated xi is close to the paper's 4.96333."""
    assert lattice_shear_factor(2, 4.0) == pytest.approx(1 / 4, rel=0.01)
    assert lattice_shear_factor(3, 4.0) == pytest.approx(1 / 5, rel=0.01)
    assert lattice_xi(2, 1.3) == pytest.approx(4.947, abs=2e-3)
    assert lattice_xi(3, 1.3) == pytest.approx(5.756, abs=2e-3)
    assert 0 < lattice_wall_offset(2, 1.3) < lattice_wall_offset(2, 2.0) < lattice_wall_offset(2, 3.0)


def test_hydrostatic_tank_initial_state():
    s = sphcore.scenes.hydrostatic_tank(dim=2, n=10)
    a = s.make_particles()
    p = s.builder.params
    fl = a["kind"] == 0
    assert fl.sum() == 10 * 10
    assert s.physics.gravity == [0.0, -9.81]
    assert s.physics.c0 == pytest.approx(10 * math.sqrt(9.81 * p["H"]))
    # Tait-consistent hydrostatic density, mass = rho dx^d
    b = s.physics.c0**2 * 1000.0 / 7.0
    pr = b * ((a["rho"][fl] / 1000.0) ** 7 - 1)
    assert np.allclose(pr, 1000 * 9.81 * (p["H"] - a["x"][fl, 1]), rtol=1e-10)
    assert np.allclose(a["mass"], a["rho"] * s.dx**2)


def test_taylor_green_initial_state():
    s = sphcore.scenes.taylor_green(n=16, Re=100)
    a = s.make_particles()
    assert s.periodic == [0, 1] and not (a["kind"] != 0).any()
    assert s.physics.viscosity == pytest.approx(1000 * 1.0 * 1.0 / 100)
    assert np.abs(a["v"]).max() <= 1.0 + 1e-12
    assert np.mean(a["v"], axis=0) == pytest.approx([0, 0], abs=1e-12)
    with pytest.raises(ValueError, match="dim"):
        sphcore.scenes.taylor_green(dim=3)


# ------------------------------------------------------------------------------ invalid values
def _dump(s):
    return s.model_dump()


def _expect(d, *words, context=None):
    with pytest.raises((pydantic.ValidationError, ValueError)) as ei:
        Scene.model_validate(d, context=context)
    msg = str(ei.value)
    print("error message:", msg.splitlines()[0], "|", " ".join(msg.split()[:40]))
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"


@pytest.mark.parametrize("dx", [0.0, -1e-3])
def test_dx_must_be_positive(dx):
    d = _dump(sphcore.scenes.couette())
    d["dx"] = dx
    _expect(d, "dx", "greater than 0")


@pytest.mark.parametrize("ratio", [0.3, 0.6, 5.0])
def test_h_over_dx_range(ratio):
    s = sphcore.scenes.couette()
    d = _dump(s)
    d["h"] = ratio * s.dx
    _expect(d, "h/dx", "[1.0, 4.0]")


@pytest.mark.parametrize("t_end", [0.0, -1.0])
def test_t_end_must_be_positive(t_end):
    d = _dump(sphcore.scenes.poiseuille())
    d["run"]["t_end"] = t_end
    _expect(d, "run.t_end", "greater than 0")


def test_unknown_strategy():
    d = _dump(sphcore.scenes.taylor_green(n=16))
    d["run"]["strategy"] = "magic"
    _expect(d, "run.strategy", "reftable")
    with pytest.raises(ValueError, match="strategy"):
        sphcore.Simulation(sphcore.scenes.taylor_green(n=16), strategy="magic")


def test_too_many_particles_for_the_context_limit():
    s = sphcore.scenes.hydrostatic_tank(n=10)
    _expect(s.model_dump(), "particles", "limit of 10", context={"max_particles": 10})
    with pytest.raises(pydantic.ValidationError, match="limit of 10"):
        Scene.model_validate_json(s.model_dump_json(), context={"max_particles": 10})
    Scene.model_validate_json(s.model_dump_json(), context={"max_particles": s.estimated_particles()})
    # a caller's setting named in the message (the job service's max_particles)
    with pytest.raises(pydantic.ValidationError,
                       match=rf"particles: {s.estimated_particles()} particles exceed the limit max_particles=10 "):
        Scene.model_validate_json(s.model_dump_json(), context={"max_particles": 10, "max_particles_name": "max_particles"})


@pytest.mark.parametrize("name, param, value, limit", [
    ("periodic_box", "n_side", 0, "greater than or equal to 1"),
    ("periodic_box", "n_side", 1.5, "valid integer"),
    ("periodic_box", "dx", float("nan"), "finite number"),
    ("periodic_box", "jitter", 5, "less than 1"),
    ("periodic_box", "seed", -1, "greater than or equal to 0"),
    ("periodic_box", "dim", 4, "2 or 3"),
    ("periodic_box", "c0", "fast", "valid number"),
    ("dam_break", "dx", -1, "greater than 0"),
    ("dam_break", "a", float("inf"), "finite number"),
    ("dam_break", "viscosity", -1e-3, "greater than or equal to 0"),
    ("poiseuille", "n", 1, "greater than or equal to 2"),
    ("poiseuille", "nu", 0, "greater than 0"),
    ("couette", "xi", "calibrated", "'lattice'"),
    ("couette", "wall_gap", "far", "'auto'"),
    ("hydrostatic_tank", "g", 0, "greater than 0"),
    ("taylor_green", "dim", 3, "2"),
    ("taylor_green", "Re", 0, "greater than 0"),
])
def test_builder_parameters_are_checked_by_name_against_their_limits(name, param, value, limit):
    # the builder call (Python, the CLI's --set, the trade sweep) ...
    with pytest.raises(ValueError) as exc:
        sphcore.scenes.build(name, **{param: value})
    msg = str(exc.value)
    assert "\n" not in msg and f"scene {name!r}" in msg and f"{param}:" in msg and limit in msg, msg
    # ... and a built Scene's stored parameters, as a Scene JSON sent to the service carries them
    data = json.loads(sphcore.scenes.build(name).model_dump_json())
    data["builder"]["params"][param] = value
    with pytest.raises(pydantic.ValidationError) as exc:
        Scene.model_validate(data)
    assert f"builder.params: {param}:" in str(exc.value) and limit in str(exc.value), str(exc.value)


def test_stored_builder_parameters_are_read_as_their_types():
    """A Scene JSON's builder params are read as the builder's signature types them, as the Scene's own
    fields are: "0.0125" for dx was checked against the other params as a string (a 422 reading "TypeError:
    '<' not supported between instances of 'float' and 'str'", naming no field)."""
    for name, param in (("dam_break", "dx"), ("dam_break", "a"), ("periodic_box", "n_side"), ("couette", "n")):
        base = sphcore.scenes.build(name)
        data = json.loads(base.model_dump_json())
        data["builder"]["params"][param] = str(data["builder"]["params"][param])
        s = Scene.model_validate(data)
        assert s.builder.params == base.builder.params and s == base, (name, param)
        assert type(s.builder.params[param]) is type(base.builder.params[param])
    data = json.loads(sphcore.scenes.build("dam_break").model_dump_json())
    data["builder"]["params"]["a"] = "0.001"      # a number, and below the one-row limit: that limit names it
    with pytest.raises(pydantic.ValidationError, match=r"builder.params: a = 0.001 must be >= dx = 0.0125"):
        Scene.model_validate(data)


@pytest.mark.parametrize("name", sorted(sphcore.scenes.BUILDERS))
def test_builder_parameters_refuse_booleans_for_numbers(name):
    """A boolean is not a number for a builder parameter, as it is not for a Scene's own fields: pydantic's
    lax mode read jitter=True as 1.0 (then its own limit failed, naming 1.0), dx=True as a 1 m spacing,
    and a Scene JSON's "seed": true as seed 1."""
    entry = sphcore.scenes.get(name)
    for param, default in entry.params.items():
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            continue
        with pytest.raises(ValueError, match=rf"{param}: expected a number, not a boolean \(got True\)"):
            sphcore.scenes.build(name, **{param: True})
        data = json.loads(sphcore.scenes.build(name).model_dump_json())
        data["builder"]["params"][param] = False
        with pytest.raises(pydantic.ValidationError, match=rf"builder.params: {param}: expected a number"):
            Scene.model_validate(data)


def test_unknown_builder_and_run_parameters_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown parameter"):
        sphcore.scenes.build("couette", nonsense=1)
    with pytest.raises(ValueError, match="nonsense"):
        sphcore.scenes.couette(nonsense=1)        # the builder's **run goes to Run, which knows no such field
    data = json.loads(sphcore.scenes.build("couette").model_dump_json())
    data["builder"]["params"]["nonsense"] = 1
    with pytest.raises(pydantic.ValidationError, match=r"builder.params: nonsense: not a parameter of this scene; known: \[.L., .V0.,"):
        Scene.model_validate(data)
    s = sphcore.scenes.build("couette")
    with pytest.raises(ValueError, match="with_run: nonsense: Extra inputs"):
        s.with_run(nonsense=1)
    assert s.with_run(cfl=0.1).run.cfl == 0.1


def _outside_scene():
    return sphcore.scenes.from_arrays(np.array([[0.5, 0.5], [2.0, 0.5]]), h=0.13, dx=0.1,
                                      domain=([0.0, 0.0], [1.0, 1.0]))


def test_fluid_outside_the_domain_is_rejected_by_the_simulation():
    with pytest.raises(ValueError, match=r"particles\.x.*outside the domain on axis 0.*\[0\.0, 1\.0\]"):
        sphcore.Simulation(_outside_scene())


def test_fluid_outside_the_domain_is_rejected_by_scene_validation():
    with pytest.raises((pydantic.ValidationError, ValueError), match="outside the domain"):
        _outside_scene()


@pytest.mark.parametrize("field, value, words", [
    ("mass", -0.1, ["particles.mass", "> 0", "-0.1"]),
    ("mass", 0.0, ["particles.mass", "> 0"]),
    ("rho", 0.0, ["particles.rho", "> 0"]),
    ("mass", np.nan, ["particles.mass", "finite"]),
    ("v", np.nan, ["particles.v", "finite"]),
    ("kind", 5, ["particles.kind", "0 (fluid) or 1 (wall)"]),
    ("kind", 300, ["particles.kind", "0 (fluid) or 1 (wall)"]),    # not an int8 overflow
    ("kind", -1, ["particles.kind", "0 (fluid) or 1 (wall)"]),
])
def test_bad_particle_values_are_refused_naming_the_field(field, value, words):
    x = np.array([[0.25, 0.25], [0.35, 0.25], [0.25, 0.35], [0.35, 0.35]])
    arrays = {"v": np.zeros((4, 2)), "rho": np.full(4, 1000.0), "mass": np.full(4, 0.01), "kind": np.zeros(4, int)}
    arrays[field] = np.full(arrays[field].shape, value)
    with pytest.raises(ValueError) as exc:   # from_arrays (v: the default c0 comes from |v|) or Simulation
        sphcore.Simulation(sphcore.scenes.from_arrays(x, h=0.13, dx=0.1, domain=([0.0, 0.0], [1.0, 1.0]), **arrays))
    for w in words:
        assert w in str(exc.value), (w, str(exc.value))


@pytest.mark.parametrize("name, params, words", [
    ("dam_break", {"a": 0.5, "tank_length": 0.3}, ["a = 0.5 must be <= tank_length = 0.3"]),
    ("dam_break", {"column_height": 1.0, "tank_height": 0.5}, ["column_height = 1 must be <= tank_height = 0.5"]),
    ("dam_break", {"dx": 0.3}, ["a = 0.25 must be >= dx = 0.3"]),
    ("dam_break", {"dim": 3, "dx": 0.05, "a": 0.1, "tank_width": 0.01}, ["tank_width = 0.01 must be >= dx = 0.05"]),
    ("hydrostatic_tank", {"tank_height": 0.5}, ["tank_height = 0.5 must be >= H = 1"]),
])
def test_a_fluid_that_does_not_fit_its_tank_is_refused_by_name(name, params, words):
    with pytest.raises(ValueError) as exc:      # was: fluid overlapping the walls, or "outside the domain"
        sphcore.scenes.build(name, **params)
    for w in ["builder.params", *words]:
        assert w in str(exc.value), str(exc.value)
    # the same check on a Scene JSON's stored parameters (the service's input)
    data = json.loads(sphcore.scenes.build(name, dim=params.get("dim", 2)).model_dump_json())
    data["builder"]["params"].update(params)
    with pytest.raises(pydantic.ValidationError, match=words[0].split(" must")[0]):
        Scene.model_validate(data)
    data = json.loads(sphcore.scenes.build(name).model_dump_json())
    del data["builder"]["params"]["dx" if name == "dam_break" else "H"]
    with pytest.raises(pydantic.ValidationError, match="needs the parameter"):
        Scene.model_validate(data)


def test_every_advertised_lower_limit_is_enforced():
    """The limits `sphcore scenes` and GET /scenes advertise (the JSON schema of each builder's parameters)
    are the ones a build enforces: for every bounded parameter, a value just past its bound is refused by
    name, and the default is accepted."""
    checked = 0
    for name, entry in sphcore.scenes.BUILDERS.items():
        for param, prop in entry.params_schema["properties"].items():
            for alt in prop.get("anyOf", [prop]):
                for key, past in (("minimum", -1e-9), ("exclusiveMinimum", 0.0), ("maximum", 1e-9),
                                  ("exclusiveMaximum", 0.0)):
                    if key not in alt:
                        continue
                    bound = alt[key]
                    value = bound + past if alt.get("type") == "number" else bound + (-1 if past <= 0 else 1)
                    if key.startswith("exclusive"):
                        value = bound
                    with pytest.raises(ValueError, match=f"scene {name!r}: {param}:"):
                        sphcore.scenes.build(name, **{param: value})
                    checked += 1
        sphcore.scenes.build(name)
    assert checked >= 40


@pytest.mark.parametrize("path", ["physics.viscosity", "physics.xi", "physics.rho0", "run.dt", "run.dt_floor",
                                  "run.t_end"])
def test_infinite_scene_values_are_refused(path):
    # JSON cannot hold inf: a Scene that accepted it was stored with null there, then failed at its
    # job's start or ran with the default instead (xi, dt)
    d = _dump(sphcore.scenes.dam_break(dim=2))
    section, key = path.split(".")
    d[section][key] = float("inf")
    _expect(d, section, key, "finite")


@pytest.mark.parametrize("change, words", [
    ({"dx": 0.01}, ["dx = 0.01 differs from what builder 'dam_break' makes of its params (0.0125)",
                    "sphcore run dam_break --set"]),
    ({"h": 0.02}, ["h = 0.02 differs"]),
    ({"params": {"dx": 0.02}}, ["dx = 0.0125 differs", "(0.02)"]),
    ({"params": {"dim": 3}}, ["dim = 2 differs", "(3)"]),
    ({"params": {"h_over_dx": 2.0}}, ["h = 0.01625 differs", "(0.025)"]),
    ({"domain_lo": [0.0, 0.0]}, ["particles.x", "outside the domain on axis 0", "does not hold the particles"]),
    ({"params": {"tank_height": 3.0}}, ["outside the domain on axis 1"]),
])
def test_a_built_scene_whose_fields_and_params_disagree_is_refused(change, words):
    d = _dump(sphcore.scenes.dam_break(dim=2))
    d["builder"]["params"].update(change.pop("params", {}))
    d.update(change)
    _expect(d, *words)


def test_a_built_scenes_periodic_length_is_its_lattices_period():
    # a longer period holds the particles but leaves a gap in the periodic lattice
    d = _dump(sphcore.scenes.periodic_box(dim=2, n_side=10))
    d["domain_hi"][0] *= 1.5
    _expect(d, "periodic axis 0: length 0.15 differs from the period 0.1")


def test_a_built_scene_may_have_a_larger_or_a_smaller_domain_that_holds_its_particles():
    # results files of an older builder version (the dam break's domain used to end at the tank's top)
    s = sphcore.scenes.dam_break(dim=2)
    for top in (0.76, 3.0):
        d = _dump(s)
        d["domain_hi"][1] = top
        assert Scene.model_validate(d).domain_hi[1] == top
    d = _dump(s)
    d["domain_hi"][1] = 0.4                    # below the column's top (0.5)
    _expect(d, "outside the domain on axis 1")


@pytest.mark.parametrize("name, params, words", [
    ("poiseuille", {"F": 0.0}, ["c0: the flow has no velocity scale (F = 0)", "give c0"]),
    ("couette", {"V0": 0.0}, ["c0: the flow has no velocity scale (V0 = 0)", "give c0"]),
    ("couette", {"wall_gap": 100.0}, ["wall_gap", "less than or equal to 1"]),
    ("periodic_box", {"dim": 2, "h_over_dx": 0.6}, ["h_over_dx", "greater than or equal to 1"]),
])
def test_builder_inputs_that_left_no_scale_or_no_geometry_are_refused_by_name(name, params, words):
    # they raised ZeroDivisionError (c0 = 0 in the viscous dt; 2D xi = 1 / 0 below h/dx = 1/sqrt(2)) or
    # built a negative spacing (wall_gap > n / 2)
    with pytest.raises(ValueError) as exc:
        sphcore.scenes.build(name, **params)
    for w in words:
        assert w in str(exc.value), str(exc.value)
    assert sphcore.scenes.build("poiseuille", F=0.0, c0=0.01).physics.c0 == 0.01     # at rest, c0 given


@pytest.mark.parametrize("name, param, value", [("dam_break", "tank_width", 5.0), ("hydrostatic_tank", "depth", 3.0),
                                                ("wave_tank", "width", 1.0)])
def test_a_3d_only_parameter_given_for_a_2d_scene_is_refused(name, param, value):
    """dam_break(dim=2, tank_width=5) was taken, stored and ignored (a 2D tank has no width)."""
    with pytest.raises(ValueError, match=rf"{param} = {value:g} is the .* extent along y, which a 2D scene does not "
                                         rf"have \(dim=2\)"):
        sphcore.scenes.build(name, dim=2, **{param: value})
    s = sphcore.scenes.build(name, dim=2)
    assert sphcore.Scene.model_validate_json(s.model_dump_json()) == s     # (its stored default passes)
    sphcore.scenes.build(name, dim=3, **{param: value})
