"""from_arrays' inputs and the run precision's range: every bad argument a one-line ValueError naming it
(never a bare TypeError from numpy, a truncated value, or a run on inf and zeros that ends "done")."""
import json
import warnings

import numpy as np
import pydantic
import pytest

import sphcore
from sphcore.scenes import from_arrays

X = np.random.default_rng(0).random((4, 2)) * 0.5
D = ([0.0, 0.0], [1.0, 1.0])


@pytest.mark.parametrize("kwargs, words", [
    ({"domain": (0, 1)}, "domain lo must have 2 numbers"),
    ({"domain": 5}, "domain must be (lo, hi)"),
    ({"gravity": -9.81}, "gravity must be a sequence of 2 numbers"),
    ({"periodic": 0}, "periodic must be a sequence of axis indices"),
    ({"periodic": (True, False)}, "periodic must list distinct axis indices in [0, 1]"),
    ({"periodic": (0.0,)}, "periodic must list distinct axis indices"),
    ({"periodic": (2,)}, "periodic must list distinct axis indices in [0, 1]"),      # (was IndexError)
    ({"periodic": (0, 0)}, "periodic must list distinct axis indices"),
    ({"h": np.array([0.05])}, "h must be one number, got shape (1,)"),
    ({"h": "big"}, "h: expected numbers"),
    ({"x": [[0.1, 0.2], [0.3]]}, "x: expected a regular array of numbers"),
    ({"x": X + 0.3j}, "x: complex values are not accepted"),
    ({"kind": [0, None, 0, 0]}, "kind: expected numbers"),
    ({"kind": [0.9, 0, 0, 0]}, "particles.kind must be 0 (fluid) or 1 (wall) (particle 0 has 0.9)"),
    ({"kind": [0, 0, 1.5, 0]}, "(particle 2 has 1.5)"),
    ({"viscosity": "a"}, "viscosity: expected numbers"),
    ({"viscosity": [1e-3, np.nan, 1e-3, 1e-3]}, "viscosity must be finite (particle 1 has nan)"),
    ({"v": [[0, 0], [0, 0], [0, 0]]}, "v must have shape (4, 2)"),
    ({"rho": [1000.0, -1.0, 1000.0, 1000.0]}, "from_arrays: particles.rho must be > 0 (particle 1"),
    ({"cfl": -1}, "from_arrays: cfl: Input should be greater than 0 (got -1)"),
    # (h = 0 was "particles 0 and 1 lie at the same position"; a periodic axis of length <= 0 warned first)
    ({"h": 0.0}, "from_arrays: h: Input should be greater than 0 (got 0.0)"),
    ({"h": -0.05}, "from_arrays: h: Input should be greater than 0 (got -0.05)"),
    ({"h": np.inf}, "from_arrays: h: Input should be a finite number"),
    ({"domain": ([0.0, 0.0], [0.0, 1.0]), "periodic": (0,)}, "from_arrays: domain_hi[0] must be > domain_lo[0]"),
    ({"domain": ([0.0, 0.0], [1.0, -1.0]), "periodic": (0, 1)}, "from_arrays: domain_hi[1] must be > domain_lo[1]"),
])
def test_bad_arguments_are_one_line_naming_the_argument(kwargs, words):
    args = {"x": X, "h": 0.05, "dx": 0.04, "domain": D, **kwargs}
    x = args.pop("x")
    with pytest.raises(ValueError) as e, warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)    # (the field's error, not numpy's warning on the way)
        from_arrays(x, **args)
    msg = str(e.value)
    assert words in msg and "\n" not in msg and "errors.pydantic.dev" not in msg, msg


def test_whole_number_kinds_of_any_dtype_are_taken():
    for kind in ([0, 1, 0, 1], np.array([0.0, 1.0, 0.0, 1.0]), np.array([0, 1, 0, 1], np.int8),
                 np.array([False, True, False, True])):          # (a wall mask)
        assert from_arrays(X, kind=kind, h=0.05, dx=0.04, domain=D).particles.kind == [0, 1, 0, 1]


def test_a_scene_json_with_boolean_periodic_axes_is_refused():
    d = json.loads(sphcore.scenes.periodic_box(dim=2, n_side=8).model_dump_json())
    assert d["periodic"] == [0, 1]
    sphcore.Scene.model_validate_json(json.dumps(d))
    d["periodic"] = [True]
    with pytest.raises(pydantic.ValidationError) as e:
        sphcore.Scene.model_validate_json(json.dumps(d))
    assert sphcore.scene.validation_message(e.value) == "periodic: axis indices (0 = x, 1 = y, 2 = z) expected, got True (a boolean)"
    for bad in (["0"], [0.0]):          # (lax int parsing read them as axis 0)
        d["periodic"] = bad
        with pytest.raises(pydantic.ValidationError, match="axis indices"):
            sphcore.Scene.model_validate_json(json.dumps(d))
    d["periodic"] = [np.int64(0), np.int64(1)]        # numpy ints are axis numbers (Python input)
    assert sphcore.Scene.model_validate(d).periodic == [0, 1]


def test_builder_errors_from_run_fields_are_one_line():
    with pytest.raises(ValueError) as e:
        sphcore.scenes.periodic_box(dim=2, n_side=8, cfl=0)
    assert str(e.value).startswith("scene 'periodic_box': cfl: Input should be greater than 0 (got 0)")
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("make, precision, words", [
    # dx = 1e20 m: mass rho0 dx^2 = 1e43 (float32 ran on inf masses and zero forces, status done)
    (lambda: sphcore.scenes.periodic_box(dim=2, n_side=8, dx=1e20), "float32",
     "particles.mass = 1e+43 exceeds float32's range (magnitudes up to 3.4e+38): use float64"),
    (lambda: from_arrays(X, mass=np.full(4, 1e39), h=0.05, dx=0.04, domain=D), "float32", "particles.mass = 1e+39"),
    (lambda: from_arrays(X, mass=np.full(4, 1e-40), h=0.05, dx=0.04, domain=D), "float32",
     "particles.mass = 1e-40 is below float32's smallest normal number"),
    # 3D h = 1e-9 m: the kernel gradient constant ~1e45
    (lambda: from_arrays(np.random.default_rng(1).random((8, 3)) * 3e-9, h=1e-9, dx=1e-9 / 1.3,
                         domain=([0] * 3, [4e-9] * 3)),
     "float32", "kernel gradient constant 5 norm / h^2"),
    (lambda: from_arrays(X * 1e-100, h=1e-100, dx=1e-100 / 1.3, domain=([0, 0], [1e-100, 1e-100])), "float64",
     "kernel gradient constant 5 norm / h^2 = inf exceeds float64's range (magnitudes up to 1.8e+308): use units"),
    (lambda: from_arrays(X, h=0.05, dx=0.04, domain=D, c0=1e200), "float64", "Tait stiffness B = rho0 c0^2 / gamma = inf"),
    # dx = 1e9 m with the periodic box's dynamics scaled up (v, c0 x 1e11, mu x 1e22): every value fits float32
    # but the viscous pair product ~1e55 before its division, and step 0 was NaN ("diverged")
    (lambda: sphcore.scenes.periodic_box(dim=2, n_side=10, dx=1e9, v_scale=1e10, c0=1e12, viscosity=1e19),
     "float32", "the viscous pair product xi4 (mu / rho)^2 |v_ij| |r_ij| at |v_ij| = 2 c0, |r_ij| = 2h = 1.05e+55 "
                "exceeds float32's range"),
])
def test_values_beyond_the_run_precision_are_refused_by_name(make, precision, words):
    scene = make()
    with pytest.raises(ValueError) as e:
        sphcore.Simulation(scene, precision=precision)
    assert words in str(e.value), str(e.value)
    if precision == "float32" and "1e-9" not in words:
        sphcore.Simulation(scene, precision="float64").evaluate()     # float64 holds them


def test_a_second_run_to_the_same_file_is_refused_and_the_file_kept(tmp_path):
    out = tmp_path / "tw.h5"
    sim = sphcore.Simulation(sphcore.scenes.periodic_box(dim=2, n_side=8), threads=1)
    sim.run(t_end=1e-3, output=str(out), every=5e-4)
    steps = list(sphcore.load(out).steps)
    assert steps[0] == 0
    with pytest.raises(ValueError, match="holds this simulation's earlier frames, which a new run"):
        sim.run(t_end=2e-3, output=str(out), every=5e-4)
    assert list(sphcore.load(out).steps) == steps and sphcore.load(out).status == "done"
    sim.run(t_end=2e-3, output=str(tmp_path / "next.h5"), every=5e-4)     # another file: fine
    assert sphcore.load(tmp_path / "next.h5").steps[0] == steps[-1]


@pytest.mark.parametrize("path", [("physics", "rho0"), ("physics", "c0"), ("run", "cfl"), ("run", "dt"), ("h",)])
def test_a_scene_json_boolean_is_not_a_number(path):
    d = json.loads(sphcore.scenes.periodic_box(dim=2, n_side=8).model_dump_json())
    t = d
    for p in path[:-1]:
        t = t[p]
    t[path[-1]] = True          # pydantic's lax mode read it as 1
    with pytest.raises(pydantic.ValidationError) as e:
        sphcore.Scene.model_validate_json(json.dumps(d))
    assert sphcore.scene.validation_message(e.value) == f"{'.'.join(path)}: expected a number, not a boolean (got True)"
    d["physics"]["wall_rho_floor"] = False          # a boolean field still takes one
    t[path[-1]] = 0.2 if path[-1] in ("cfl", "dt") else 1000.0 if path[-1] == "rho0" else 0.013 if path == ("h",) else 20.0
    sphcore.Scene.model_validate_json(json.dumps(d))


def test_a_huge_fixed_time_step_or_a_subnormal_t_end_stops_by_name():
    # (next_output_time raised OverflowError: t / every was inf)
    s = sphcore.scenes.periodic_box(dim=2, n_side=8)
    with pytest.raises(sphcore.SimulationDiverged, match="at step 1"):
        sphcore.Simulation(s.with_run(dt=1e308), threads=1).run(t_end=0.02)
    sim = sphcore.Simulation(s, threads=1)
    sim.run(t_end=1e-320)
    assert sim.steps == 1


def test_the_default_mass_needs_the_spacing():
    # (was: dx = h / 1.3 silently, so a lattice laid out at h = 1.5 dx got masses (1.5 / 1.3)^2 = 1.33 x too large)
    g = (np.arange(10) + 0.5) * 0.02
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    with pytest.raises(ValueError, match=r"dx or mass: the default mass rho0 dx\^dim needs the spacing"):
        from_arrays(x, h=0.03, domain=D)
    m = from_arrays(x, h=0.03, dx=0.02, domain=D).make_particles()["mass"]
    assert np.allclose(m, 1000.0 * 0.02 ** 2, rtol=1e-15)
    from_arrays(x, h=0.03, mass=np.full(100, 0.4), domain=D)      # (mass given: dx not needed)


@pytest.mark.parametrize("dim", [2, 3])
def test_with_mass_given_the_spacing_is_the_one_the_masses_imply(dim):
    """dx (which sets the 2D viscous constant xi and the h/dx check) defaults to the spacing the masses imply,
    dx^dim = m / rho, over the fluid.  (Was h / 1.3 whatever the masses: a 2D lattice at h = 2 dx ran with xi
    = 4.947 for 4.170, 19 % too much viscosity.)"""
    dx, h, k = 0.02, 0.04, 9
    g = (np.arange(k) + 0.5) * dx
    x = np.stack(np.meshgrid(*[g] * dim, indexing="ij"), -1).reshape(-1, dim)
    dom = ([0.0] * dim, [k * dx] * dim)
    given = from_arrays(x, h=h, dx=dx, domain=dom, periodic=tuple(range(dim)))
    implied = from_arrays(x, mass=np.full(len(x), 1000.0 * dx**dim), h=h, domain=dom, periodic=tuple(range(dim)))
    assert implied.dx == pytest.approx(dx, rel=1e-12) and implied.xi == pytest.approx(given.xi, rel=1e-12)
    if dim == 2:
        assert abs(implied.xi - from_arrays(x, h=h, dx=h / 1.3, domain=dom, periodic=(0, 1)).xi) > 0.5
    # the hydrostatic start's m = rho dx^dim, with walls of other masses left out of the median
    rho = 1000.0 * (1 + 0.01 * np.random.default_rng(1).random(len(x)))
    kind = np.zeros(len(x), int)
    kind[:k] = 1
    mass = rho * dx**dim
    mass[:k] *= 3.0
    s = from_arrays(x, rho=rho, mass=mass, kind=kind, h=h, domain=dom, periodic=tuple(range(dim)))
    assert s.dx == pytest.approx(dx, rel=1e-12)
    with pytest.raises(ValueError, match=r"mass: the masses imply a spacing dx = .* so h/dx = 0\.0\d+, outside the "
                                         r"supported range \[1\.0, 4\.0\]: give dx="):
        from_arrays(x, mass=np.full(len(x), 1.0e6), h=h, domain=dom, periodic=tuple(range(dim)))


def test_coincident_particles_are_refused_by_index():
    x = X.copy()
    x[3] = x[1]
    with pytest.raises(ValueError, match=r"x: particles 1 and 3 lie at the same position .* \(1 coincident pair"):
        from_arrays(x, h=0.05, dx=0.04, domain=D)
    # a periodic image is the same position (was: accepted); and many at one point cost no O(N^2) memory
    y = np.array([[0.05, 0.5], [1.05, 0.5], [0.3, 0.3]])
    with pytest.raises(ValueError, match=r"particles 0 and 1 lie at the same position .* \(as periodic images\)"):
        from_arrays(y, h=0.05, dx=0.04, domain=D, periodic=(0,))
    from_arrays(y, h=0.05, dx=0.04, domain=([0, 0], [1.1, 1.0]), periodic=(0,))    # 1.05 is inside: distinct
    z = np.array([[0.0, 0.5], [np.nextafter(1.0, 0.0), 0.5]])     # 1e-16 apart through the periodic face
    with pytest.raises(ValueError, match="as periodic images"):
        from_arrays(z, h=0.05, dx=0.04, domain=D, periodic=(0,))
    with pytest.raises(ValueError, match=r"\(99999 coincident pairs"):
        from_arrays(np.full((100_000, 2), 0.5), h=0.05, dx=0.04, domain=D)



def test_a_scene_json_with_coincident_particles_is_refused_as_from_arrays_refuses_it():
    """A Scene JSON's explicit particles (POST /jobs, `sphcore run scene.json`) took two particles at one
    position, and the run went on with their 0/0 pair; the Scene checks what from_arrays checks."""
    data = json.loads(from_arrays(X, h=0.05, dx=0.04, domain=D).model_dump_json())
    data["particles"]["x"][3] = data["particles"]["x"][1]
    with pytest.raises(pydantic.ValidationError, match=r"particles.x: particles 1 and 3 lie at the same position"):
        sphcore.Scene.model_validate(data)
    y = json.loads(from_arrays([[0.05, 0.5], [0.3, 0.3]], h=0.05, dx=0.04, domain=D, periodic=(0,)).model_dump_json())
    y["particles"]["x"][1] = [1.05, 0.5]       # outside [0, 1] on the periodic axis: the image of particle 0
    with pytest.raises(pydantic.ValidationError, match=r"particles 0 and 1 lie at the same position .* \(as periodic"):
        sphcore.Scene.model_validate(y)


def test_the_default_sound_speed_covers_the_fall_height():
    # still water 0.5 m deep under gravity: c0 = 10 sqrt(2 g H) (was: 10 m/s, 8.6 % compression at rest);
    # H is the 25 rows' height, 25 dx (the centres' spread and one dx: each particle fills its cell)
    g = (np.arange(25) + 0.5) * 0.02
    x = np.stack(np.meshgrid(g[:10], g, indexing="ij"), -1).reshape(-1, 2)
    H = x[:, 1].max() - x[:, 1].min() + 0.02
    assert H == pytest.approx(0.5)
    s = from_arrays(x, h=0.026, dx=0.02, domain=([0, 0], [0.2, 1.0]), gravity=[0, -9.81])
    assert s.physics.c0 == pytest.approx(10 * np.sqrt(2 * 9.81 * H), rel=1e-12)
    kind = np.zeros(len(x), int)
    kind[x[:, 1] < 0.06] = 1                     # walls do not count in the height
    s = from_arrays(x, kind=kind, h=0.026, dx=0.02, domain=([0, 0], [0.2, 1.0]), gravity=[0, -9.81])
    Hf = x[kind == 0, 1].max() - x[kind == 0, 1].min() + 0.02
    assert s.physics.c0 == pytest.approx(10 * np.sqrt(2 * 9.81 * Hf), rel=1e-12)
    v = np.zeros_like(x)
    v[0] = [30.0, 40.0]                          # a faster particle: 10 |v|max = 500
    assert from_arrays(x, v=v, h=0.026, dx=0.02, domain=([0, 0], [0.2, 1.0]),
                       gravity=[0, -9.81]).physics.c0 == pytest.approx(500.0)
    assert from_arrays(x, h=0.026, dx=0.02, domain=([0, 0], [0.2, 1.0])).physics.c0 == 10.0   # no gravity, at rest


def test_hydrostatic_helpers_are_public():
    assert sphcore.scenes.wall_layers(0.026, 0.02) == 3
    rho = sphcore.scenes.hydrostatic_density(np.array([0.0, 1.0]), 1000.0, 50.0, 7.0, 9.81)
    b = 1000.0 * 50.0 ** 2 / 7.0
    assert rho[0] == 1000.0 and b * ((rho[1] / 1000.0) ** 7 - 1) == pytest.approx(1000.0 * 9.81, rel=1e-12)


def test_a_low_sound_speed_is_warned_of_with_the_expected_density_variation():
    g = (np.arange(25) + 0.5) * 0.02
    x = np.stack(np.meshgrid(g[:10], g, indexing="ij"), -1).reshape(-1, 2)
    s = from_arrays(x, h=0.026, dx=0.02, domain=([0, 0], [0.2, 1.0]), gravity=[0, -9.81], c0=3.0)
    gH = 9.81 * (x[:, 1].max() - x[:, 1].min() + 0.02)     # (the column: 25 rows, 0.5 m)
    with pytest.warns(sphcore.CompressibilityWarning, match=r"physics.c0 = 3 m/s is below 10 x the flow's velocity "
                                                            r"scale \(sqrt\(g H\) = 2.21 m/s\): density will vary by "
                                                            r"about 55 %"):
        sphcore.Simulation(s)
    assert 100 * gH / 9 == pytest.approx(54.5, abs=0.5)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", sphcore.CompressibilityWarning)
        sphcore.Simulation(from_arrays(x, h=0.026, dx=0.02, domain=([0, 0], [0.2, 1.0]), gravity=[0, -9.81]))
        sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05))      # the builders' defaults: no warning
        sphcore.Simulation(sphcore.scenes.hydrostatic_tank(n=10))


def test_a_body_force_along_a_periodic_axis_is_no_fall_height():
    # a channel driven along its periodic axis: no column, no warning, no inflated c0
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", sphcore.CompressibilityWarning)
        sphcore.Simulation(sphcore.scenes.poiseuille(dim=2, periodic_cells=200))     # (warned "9.9 %")
    g = (np.arange(10) + 0.5) * 0.02
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    s = from_arrays(x, h=0.026, dx=0.02, domain=([0, 0], [0.2, 0.2]), periodic=(0,), gravity=[9.81, 0.0])
    assert s.physics.c0 == 10.0


def _moving_block(D, dx=0.01):
    xs = np.arange(dx / 2, 0.2, dx)
    x0 = np.stack(np.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2)
    v = np.random.default_rng(1).uniform(-0.1, 0.1, x0.shape)
    return from_arrays(x0 + D / 2 - 0.1, v=v, h=1.3 * dx, dx=dx, domain=((0, 0), (D, D)), c0=10.0, viscosity=1e-3)


def test_float32_positions_too_coarse_for_the_domain_are_warned_of():
    """A moving block at the centre of a 100 m domain, dx = 1 cm: float32 holds its positions to 7.6e-6 m,
    21 % of a step's move, and the run drifts from float64's by more than 1e-3 dx in 0.02 s (measured: 0.012 dx;
    in a 1 m domain 7e-5 dx, and no warning).  The warning names float64."""
    import warnings

    drift = {}
    for D in (1.0, 100.0):
        out = {}
        for prec in ("float64", "float32"):
            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always")
                sim = sphcore.Simulation(_moving_block(D), threads=1, precision=prec)
            said = [str(m.message) for m in w if issubclass(m.category, sphcore.PrecisionWarning)]
            if D == 100.0 and prec == "float32":
                assert len(said) == 1 and "precision float32" in said[0] and "float64" in said[0], said
                assert "of a step's move" in said[0] and "21 %" in said[0], said[0]
            else:
                assert said == [], (D, prec, said)
            sim.run(t_end=0.02)
            out[prec] = sim.frame_fields()["x"]     # (id order)
        drift[D] = np.abs(out["float32"] - out["float64"]).max() / 0.01
    assert drift[1.0] < 1e-3 < drift[100.0], drift


def test_a_scene_without_particles_is_refused():
    """An empty particle set ran (39 steps of nothing, 21 empty frames)."""
    with pytest.raises(ValueError, match=r"particles.x: at least one particle is needed, got none"):
        from_arrays(np.zeros((0, 2)), h=0.026, dx=0.02, domain=([0, 0], [1, 1]))
    import json

    d = json.loads(from_arrays(np.array([[0.5, 0.5]]), h=0.026, dx=0.02, domain=([0, 0], [1, 1])).model_dump_json())
    d["particles"]["x"] = []
    for k in ("v", "rho", "mass", "kind", "mu"):
        if d["particles"].get(k) is not None:
            d["particles"][k] = []
    with pytest.raises(ValueError, match=r"at least one particle is needed"):
        sphcore.Scene.model_validate(d)


@pytest.mark.parametrize("call, words", [
    (lambda: sphcore.scenes.wall_layers(-1, 0.01), "h must be a finite number > 0, got -1"),      # was -200
    (lambda: sphcore.scenes.wall_layers(0.013, 0.0), "dx must be a finite number > 0, got 0.0"),
    (lambda: sphcore.scenes.wall_layers(0.013, float("nan")), "dx must be a finite number > 0"),
    (lambda: sphcore.scenes.hydrostatic_density(0.1, 1000.0, -10.0, 7.0, 9.81), "c0 must be a finite number > 0"),
    (lambda: sphcore.scenes.hydrostatic_density(0.1, 1000.0, 10.0, 0.5, 9.81), "gamma must be >= 1"),
    (lambda: sphcore.scenes.hydrostatic_density(0.1, 1000.0, 10.0, 7.0, -9.81), "g must be a finite number > 0"),
    (lambda: sphcore.scenes.hydrostatic_density([0.1, np.nan], 1000.0, 10.0, 7.0, 9.81), "depth must be finite"),
])
def test_the_public_geometry_helpers_check_their_arguments(call, words):
    with pytest.raises(ValueError, match=words):
        call()


def test_hydrostatic_density_is_taits_and_rho0_above_the_surface_or_without_gravity():
    rho = sphcore.scenes.hydrostatic_density(np.array([-0.1, 0.0, 0.5]), 1000.0, 20.0, 7.0, 9.81)
    b = 20.0 ** 2 * 1000.0 / 7.0
    assert rho[0] == rho[1] == 1000.0 and rho[2] == pytest.approx(1000.0 * (1 + 1000.0 * 9.81 * 0.5 / b) ** (1 / 7))
    assert sphcore.scenes.hydrostatic_density(0.5, 1000.0, 20.0, 7.0, 0.0) == 1000.0
    assert sphcore.scenes.wall_layers(0.013, 0.01) == 3
