"""physics.wall_model = "adami": the wall particles' pressure from the fluid around them (Adami, Hu & Adams
2012), against a numpy evaluation of the formula, at rest (hydrostatics) and in free sloshing (linear
theory), where the dynamic boundary's dry walls push the rising fluid back."""
import contextlib
import math

import numpy as np
import pytest

import sphcore
from sphcore import update as _update
from bruteforce import adami_wall_pressure as _want


def _with(scene, **physics):
    return scene.replace({f"physics.{k}": v for k, v in {"wall_model": "adami", **physics}.items()})


def _lists(sim):
    sim._neighbour()
    return sim._lists


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("floor", [True, False])
@pytest.mark.parametrize("path", ["cells", "table"])
def test_the_wall_pressure_kernel_is_the_formula(dim, periodic, moving, floor, path):
    rng = np.random.default_rng(7 + dim)
    n, dx = 400 if dim == 2 else 900, 0.1
    L = 1.0
    x = rng.uniform(0, L, (n, dim))
    kind = (rng.uniform(size=n) < 0.35).astype(np.int8)
    rho = np.where(kind == 0, 1000.0 * (1 + 0.02 * rng.uniform(-1, 1, n)), 1000.0)
    g = [0.0] * (dim - 1) + [-9.81]
    scene = _with(sphcore.scenes.from_arrays(x, kind=kind, rho=rho, dx=dx, h=1.3 * dx, c0=20.0, gravity=g,
                                             domain=([0.0] * dim, [L] * dim), periodic=(0,) if periodic else ()),
                  wall_rho_floor=floor)
    with pytest.warns(UserWarning, match="wall_rho_floor = False") if not floor else contextlib.nullcontext():
        sim = sphcore.Simulation(scene, threads=2)
    lists = _lists(sim)
    sim._eos()
    xs = sim.x.astype(np.float64)
    kd = sim.kind
    gw = None
    g3 = np.zeros(3)
    g3[:dim] = g
    if moving:
        gw = np.tile(g3, (sim.n, 1)) + rng.normal(0, 5.0, (sim.n, 3)) * (np.arange(3) < dim)
    rho_f = sim.rho.astype(np.float64).copy()
    p_f = sim.p.astype(np.float64).copy()
    B = 1000.0 * 20.0 ** 2 / 7.0
    box = sim.box[:dim]
    per = [0] if periodic else []
    want = _want(xs[:, :dim], rho_f, p_f, kd, sim.scene.h, g3[:dim], None if gw is None else gw[:, :dim],
                  box, per, floor)
    state = (sim.x, sim.rho, sim.p, sim.pr, sim.qm, sim.mu, sim.kind)
    model = (sim.box, sim.periodic, float(sim.scene.h), 1000.0, 20.0, 7.0, floor, True, g3, gw, 2)
    if path == "cells":
        _update.wall_pressure(*state, lists.ustart, lists.nbr, lists.nnb, *model)
    else:
        _update.wall_pressure_table(*state, lists.off, lists.pj, lists.roff, lists.rev, lists.own, *model)
    got = {w: float(sim.p[w]) for w in want}
    assert len(want) > 50
    assert any(v > 0 for v in want.values()) and (floor or any(v < 0 for v in want.values()))
    for w, v in want.items():
        assert got[w] == pytest.approx(v, rel=1e-10, abs=1e-9), w
        r = sim.rho[w]
        assert r == pytest.approx(1000.0 * (1 + v / B) ** (1 / 7), rel=1e-12)
        assert sim.pr[w] == pytest.approx(v / r**2, rel=1e-10, abs=1e-15)
        assert sim.qm[w] == pytest.approx(sim.mu[w] / r, rel=1e-12)
    fluid = kd == 0
    assert np.array_equal(sim.rho[fluid], rho_f[fluid]) and np.array_equal(sim.p[fluid], p_f[fluid])


def test_a_periodic_axis_of_two_cells_counts_each_fluid_neighbour_once():
    # 2 cells along the periodic axis: the other cell is listed twice (directly and across the face)
    dx, h = 0.1, 0.13
    L = 4 * h * 1.0 + 1e-9          # the shortest periodic length: two cells of 2h
    rng = np.random.default_rng(3)
    x = np.c_[rng.uniform(0, L, 300), rng.uniform(0, 1.0, 300)]
    kind = (x[:, 1] < 0.2).astype(np.int8)
    rho = np.where(kind == 0, 1000.0 + rng.uniform(0, 5, 300), 1000.0)
    scene = _with(sphcore.scenes.from_arrays(x, kind=kind, rho=rho, dx=dx, h=h, c0=20.0, gravity=[0.0, -9.81],
                                             domain=([0.0, 0.0], [L, 1.0]), periodic=(0,)))
    sim = sphcore.Simulation(scene, threads=1)
    lists = _lists(sim)
    assert sim.ncell[0] == 2
    sim._eos()
    want = _want(sim.x[:, :2].astype(float), sim.rho.astype(float), sim.p.astype(float), sim.kind, h,
                  np.array([0.0, -9.81]), None, sim.box[:2], [0], True)
    model = (sim.box, sim.periodic, h, 1000.0, 20.0, 7.0, True, False, np.array([0.0, -9.81, 0.0]), None, 1)
    state = (sim.x, sim.rho, sim.p, sim.pr, sim.qm, sim.mu, sim.kind)
    for call in (lambda: _update.wall_pressure(*state, lists.ustart, lists.nbr, lists.nnb, *model),
                 lambda: _update.wall_pressure_table(*state, lists.off, lists.pj, lists.roff, lists.rev, lists.own,
                                                     *model)):
        sim.p[sim.kind != 0] = -1.0
        call()
        for w, v in want.items():
            assert sim.p[w] == pytest.approx(v, rel=1e-10, abs=1e-9)


def test_the_kernel_refuses_bad_arguments_by_name():
    sim = sphcore.Simulation(_with(sphcore.scenes.hydrostatic_tank(n=6)), threads=1)
    L = _lists(sim)
    args = [sim.x, sim.rho, sim.p, sim.pr, sim.qm, sim.mu, sim.kind, L.ustart, L.nbr, L.nnb, sim.box,
            sim.periodic, 0.1, 1000.0, 20.0, 7.0, True, False, np.zeros(3), None, 1]
    bad = list(args)
    bad[0] = None
    with pytest.raises(TypeError, match="wall_pressure: argument 'x'"):
        _update.wall_pressure(*bad)
    bad = list(args)
    bad[3] = sim.pr[:-1]
    with pytest.raises(ValueError, match="wall_pressure.*pr"):
        _update.wall_pressure(*bad)
    bad = list(args)
    bad[19] = np.zeros((3, 3))
    with pytest.raises(ValueError, match="wall_pressure.*gw"):
        _update.wall_pressure(*bad)
    bad = list(args)
    bad[12] = -1.0
    with pytest.raises(ValueError, match="wall_pressure: h"):
        _update.wall_pressure(*bad)


def _tank(dim, **kw):
    return sphcore.scenes.hydrostatic_tank(dim=dim, n=10, t_end=1.0, tank_height=1.6, **kw)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_tank_at_rest_keeps_its_hydrostatic_pressure(dim):
    scene = _with(_tank(dim))
    sim = sphcore.Simulation(scene, threads=2)
    sim.run(t_end=0.5 if dim == 2 else 0.3)
    st = sim.state
    f = st.kind == 0
    z = st.x[:, dim - 1]
    H = scene.builder.params["H"]
    deep = f & (z < 0.7 * H)
    ratio = st.p[deep] / (1000.0 * 9.81 * (H - z[deep]))
    # the fluid's pressure is hydrostatic to 5 % below 0.3 H from the surface, and it stays at rest
    assert np.median(ratio) == pytest.approx(1.0, abs=0.03) and np.percentile(np.abs(ratio - 1), 90) < 0.08
    assert np.abs(st.v[f]).max() < 0.02 * math.sqrt(9.81 * H)
    # the floor under the fluid carries its weight: its pressure, extrapolated across the gap, is rho g H to 5 %
    floor = (st.kind != 0) & (z < 0) & (z > -scene.dx) & (st.x[:, 0] > 0.2 * H) & (st.x[:, 0] < 0.8 * H)
    assert floor.sum() > 3
    assert np.median(st.p[floor]) == pytest.approx(1000.0 * 9.81 * (H - z[floor].mean()), rel=0.05)
    # and the walls above the water are dry: no pressure
    dry = (st.kind != 0) & (z > H + 2.2 * scene.h)
    assert dry.sum() > 0 and np.all(st.p[dry] == 0.0)


def _sloshing_period(dim, wall_model, width_rows=4):
    """A 0.5 m tank with 0.25 m of water (8 rows), shaken for one linear period by a table law, then left
    to slosh: the period of the fluid's mean x from its peaks."""
    L, d = 0.5, 0.25
    kw = {"depth": width_rows * d / 8} if dim == 3 else {}
    sc = sphcore.scenes.hydrostatic_tank(dim=dim, n=8, H=d, width=L, nu=0.003, t_end=3.0, **kw)
    k = math.pi / L
    T = 2 * math.pi / math.sqrt(9.81 * k * math.tanh(k * d))
    tt = np.linspace(0, T, 41)
    vals = 0.01 * np.sin(2 * np.pi * tt / T)
    vals[0] = 0.0
    m = sphcore.Motion(kind="translate", select_lo=sc.domain_lo, select_hi=sc.domain_hi,
                       direction=[1] + [0] * (dim - 1), law="table", times=tt.tolist(), values=vals.tolist())
    lo, hi = list(sc.domain_lo), list(sc.domain_hi)
    lo[0] -= 0.05
    hi[0] += 0.05
    sim = sphcore.Simulation(sc.replace({"physics.wall_model": wall_model}, domain_lo=lo, domain_hi=hi,
                                        motion=[m]), threads=2)
    ts, xs = [], []
    while sim.time < 2.8:
        sim.step(10)
        st = sim.state
        ts.append(sim.time)
        xs.append(st.x[st.kind == 0, 0].mean())
    ts, xs = np.array(ts), np.array(xs)
    free = ts > T + 0.1
    y = xs[free] - xs[free].mean()
    t = ts[free]
    peaks = [i for i in range(1, len(y) - 1) if y[i] > y[i - 1] and y[i] >= y[i + 1] and y[i] > 0.1 * y.max()]
    assert len(peaks) >= 2
    return float(np.mean(np.diff(t[peaks]))), T


@pytest.mark.slow
@pytest.mark.parametrize("dim", [2, 3])
def test_free_sloshing_has_the_linear_period_with_adamis_walls(dim):
    # linear theory 0.836 s.  Measured: Adami 0.83 (2D) and 0.84-0.85 s (3D, side walls 4 rows apart); the
    # dynamic boundary 0.77 (2D) and 0.63-0.65 s (3D): its dry walls, compressed by the fluid rising along
    # them (14 kg/m^3 above rho0 here, 1.4 x the floor's hydrostatic pressure), push the fluid back down
    adami, T = _sloshing_period(dim, "adami")
    dynamic, _ = _sloshing_period(dim, "dynamic")
    assert adami == pytest.approx(T, rel=0.04)
    assert dynamic < 0.94 * T if dim == 2 else dynamic < 0.85 * T


def test_a_dry_wall_is_left_without_pressure_and_no_wall_means_no_work(monkeypatch):
    # a fluid block in free fall far from a floor: the floor's pressure stays 0, as the dynamic boundary's
    dx = 0.05
    g = np.mgrid[0:6, 0:6].reshape(2, -1).T * dx + [0.5, 0.8]
    w = np.c_[np.arange(30) * dx, np.zeros(30)]
    x = np.r_[g, w]
    kind = np.r_[np.zeros(len(g)), np.ones(30)].astype(np.int8)
    sc = _with(sphcore.scenes.from_arrays(x, kind=kind, dx=dx, h=1.3 * dx, c0=20.0, gravity=[0.0, -9.81],
                                          domain=([-0.1, -0.1], [1.6, 1.2])))
    sim = sphcore.Simulation(sc, threads=1)
    sim.step(20)
    st = sim.state
    assert np.all(st.p[st.kind != 0] == 0.0) and np.all(st.rho[st.kind != 0] == 1000.0)
    # without walls the Adami pass is never called
    calls = []
    monkeypatch.setattr(_update, "wall_pressure", lambda *a: calls.append(a))
    monkeypatch.setattr(_update, "wall_pressure_table", lambda *a: calls.append(a))
    box = _with(sphcore.scenes.periodic_box(dim=2, n_side=8))
    for strategy in ("reftable", "stencil"):
        sphcore.Simulation(box, strategy=strategy, threads=1).step(3)
    assert calls == []


@pytest.mark.parametrize("strategy", ["atomic", "private", "gather", "stencil"])
def test_every_strategy_and_thread_count_gives_the_reftable_result(strategy):
    sc = _with(sphcore.scenes.dam_break(dim=2, dx=0.04))
    ref = sphcore.Simulation(sc, strategy="reftable", threads=1).step(30)
    sim = sphcore.Simulation(sc, strategy=strategy, threads=2).step(30)
    a, b = ref.frame_fields(), sim.frame_fields()
    for k in ("x", "v", "rho", "p"):
        assert np.allclose(a[k], b[k], rtol=1e-10, atol=1e-9 * (np.abs(a[k]).max() + 1)), k
    two = sphcore.Simulation(sc, strategy="reftable", threads=2).step(30).frame_fields()
    for k in ("x", "v", "rho", "p"):
        assert np.array_equal(a[k], two[k]), k      # each wall row is summed by one thread, in a fixed order


def test_a_rotating_groups_acceleration_is_its_laws(monkeypatch):
    # a tank pitching about an axis through its floor's middle: each wall row gets s'' k x r - s'^2 r_perp,
    # against the second difference of the law's positions at the midpoint (to the chord's O(dt^2))
    sc = _with(sphcore.scenes.hydrostatic_tank(dim=2, n=8, t_end=1.0))
    lo, hi = list(sc.domain_lo), list(sc.domain_hi)
    lo = [v - 0.3 for v in lo]
    hi = [v + 0.3 for v in hi]
    m = sphcore.Motion(kind="rotate", select_lo=sc.domain_lo, select_hi=sc.domain_hi, center=[0.5, 0.0],
                       amplitude=0.1, period=0.5, phase=0.7)
    sim = sphcore.Simulation(sc.replace(domain_lo=lo, domain_hi=hi, motion=[m]), threads=1)
    got = []
    real = _update.wall_pressure_table
    monkeypatch.setattr(_update, "wall_pressure_table",
                        lambda *args: (got.append((args[0].astype(float).copy(), args[-2].copy(), args[6].copy())),
                                       real(*args))[1])
    sim.step(25)
    x, gw, kind = got[-1]
    t, e = sim.time - 0.5 * sim.dt, 1e-4
    th = [m.coordinate(t + k * e) for k in (-1, 0, 1)]
    c = np.array([0.5, 0.0]) - np.asarray(sim.origin[:2])
    r = x[:, :2] - c
    rot = lambda a: np.c_[np.cos(a - th[1]) * r[:, 0] - np.sin(a - th[1]) * r[:, 1],
                          np.sin(a - th[1]) * r[:, 0] + np.cos(a - th[1]) * r[:, 1]]
    want = (rot(th[2]) - 2 * rot(th[1]) + rot(th[0])) / e**2
    walls = kind != 0
    a = np.array([0.0, -9.81]) - gw[walls, :2]
    assert np.abs(a).max() > 1.0
    assert np.allclose(a, want[walls], rtol=1e-3, atol=1e-3 * np.abs(want).max())


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
@pytest.mark.parametrize("moving", [False, True])
def test_a_resumed_or_looked_at_run_is_the_uninterrupted_one(tmp_path, integrator, moving):
    # (moving walls: their acceleration was the state of the last step, lost in a checkpoint: 1.7e-8 m apart)
    sc = _with(sphcore.scenes.dam_break(dim=2, dx=0.04, integrator=integrator))
    if moving:
        lo, hi = list(sc.domain_lo), list(sc.domain_hi)
        sc = sc.replace(domain_lo=[lo[0] - 0.1, lo[1]], domain_hi=[hi[0] + 0.1, hi[1]], motion=[sphcore.Motion(
            kind="translate", select_lo=lo, select_hi=hi, direction=[1, 0], amplitude=0.02, period=0.2)])
    ref = sphcore.Simulation(sc, threads=1).step(24)
    sim = sphcore.Simulation(sc, threads=1).step(12)
    sim.check()                # an evaluation outside a step (also evaluate()) leaves the state as it was
    sim.evaluate()
    path = tmp_path / "ck.h5"
    sim.checkpoint(path)
    again = sphcore.Simulation.resume(path, threads=1).step(12)
    a, _ = ref.checkpoint_state()
    b, _ = again.checkpoint_state()
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def test_the_walls_rates_are_zero_and_float32_runs():
    sc = _with(sphcore.scenes.dam_break(dim=2, dx=0.04))
    sim = sphcore.Simulation(sc, threads=1).step(5)     # (moving: at rest every rate of continuity is 0)
    acc, drho = sim.evaluate()
    walls = sim.state.kind != 0          # (evaluate's rows are in the order of a state read after it)
    assert np.all(drho[walls] == 0.0) and np.any(drho[~walls] != 0.0)
    a = sphcore.Simulation(sc, threads=1).step(40).frame_fields()
    b = sphcore.Simulation(sc, threads=1, precision="float32").step(40).frame_fields()
    assert np.abs(a["x"] - b["x"]).max() < 1e-4 * 0.04 * 40
    assert np.abs(a["p"] - b["p"]).max() < 0.02 * np.abs(a["p"]).max()


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_a_moving_walls_acceleration_enters_its_pressure(integrator):
    # a 2D tank accelerated upwards at g / 2 (a table law s = a t^2 / 2) carries its water, whose effective
    # gravity is then 1.5 g: the floor's pressure, averaged over the column's ringing (t = 0.2-0.5 s), is
    # 1.5 rho g (H + dx / 2) to 5 % (measured +1.6 %; the dynamic boundary's +5 %)
    # (the state's wall pressure is the step's last evaluation's: pec's frames kept the start's before)
    sc = _with(sphcore.scenes.hydrostatic_tank(dim=2, n=10, t_end=1.0, integrator=integrator))
    H, a = sc.builder.params["H"], 9.81 / 2
    tt = np.linspace(0.0, 0.6, 601)
    hi = list(sc.domain_hi)
    hi[1] += 1.0
    m = sphcore.Motion(kind="translate", select_lo=sc.domain_lo, select_hi=sc.domain_hi, direction=[0, 1],
                       law="table", times=tt.tolist(), values=(0.5 * a * tt**2).tolist())
    sim = sphcore.Simulation(sc.replace(domain_hi=hi, motion=[m]), threads=2)
    seen = []
    while sim.time < 0.5:
        sim.step(5)
        st = sim.state
        z = st.x[:, 1] - 0.5 * a * sim.time ** 2
        floor = (st.kind != 0) & (z < 0) & (z > -sc.dx) & (np.abs(st.x[:, 0] - 0.5 * H) < 0.3 * H)
        if sim.time > 0.2:
            seen.append(np.median(st.p[floor]))
    assert np.mean(seen) == pytest.approx(1000.0 * 1.5 * 9.81 * (H + 0.5 * sc.dx), rel=0.05)


def test_the_wall_pressure_sees_each_groups_acceleration(monkeypatch):
    # what the kernel is given: g - a_w for the rows of a moving group (a sine law: a = -A w^2 sin(w t)),
    # g elsewhere
    sc = _with(sphcore.scenes.hydrostatic_tank(dim=2, n=8, t_end=1.0))
    A, T = 0.01, 0.5
    w = 2 * math.pi / T
    lo, hi = list(sc.domain_lo), list(sc.domain_hi)
    lo[0] -= 0.05
    hi[0] += 0.05
    m = sphcore.Motion(kind="translate", select_lo=[-1.0, -1.0], select_hi=[-0.001, 2.0], direction=[1, 0],
                       amplitude=A, period=T)
    sim = sphcore.Simulation(sc.replace(domain_lo=lo, domain_hi=hi, motion=[m]), threads=1)
    got = []
    for name in ("wall_pressure", "wall_pressure_table"):      # (gw is the last but one argument of both)
        real = getattr(_update, name)
        monkeypatch.setattr(_update, name, lambda *args, real=real: (got.append((name, args[-2].copy())),
                                                                     real(*args))[1])
    sim.step(40)
    t = sim.time - 0.5 * sim.dt       # the last evaluation: the last step's midpoint
    _, gw = got[-1]
    assert len(got) == 80
    moving = np.isin(sim.id, sim._motion[0]["ids"])
    ax = -A * w * w * math.sin(w * t)
    assert np.allclose(gw[moving, 0], -ax, rtol=1e-12, atol=1e-12 * A * w * w)   # the law's own s''
    got.clear()
    sphcore.Simulation(sc.replace(domain_lo=lo, domain_hi=hi, motion=[m]), threads=1).step(1)
    assert np.all(got[0][1][:, 0] == 0.0)   # at t = 0 a sine from rest has s'' = 0 (was v(0) / dt: a spike)
    assert np.allclose(gw[moving, 1], -9.81) and np.allclose(gw[~moving], [0.0, -9.81, 0.0])
    assert abs(ax) > 0.3 * A * w * w


def test_the_cli_runs_adamis_walls_and_info_says_so(tmp_path, capsys):
    from sphcore import cli

    out = tmp_path / "ht.h5"
    assert cli.main(["run", "hydrostatic_tank", "--set", "n=6", "--set", "physics.wall_model=adami", "--t-end",
                     "0.02", "-o", str(out), "--no-plot"]) == 0
    assert sphcore.load(out).scene.physics.wall_model == "adami"
    capsys.readouterr()
    assert cli.main(["info", str(out)]) == 0
    assert "walls: Adami's pressure" in capsys.readouterr().out
    assert cli.main(["run", "hydrostatic_tank", "--set", "physics.wall_model=adamy", "-o",
                     str(tmp_path / "b.h5")]) != 0
    assert "physics.wall_model: Input should be 'dynamic' or 'adami'" in capsys.readouterr().err


def test_the_start_shows_adamis_walls_and_tension_is_warned_of():
    # frame 0 (the state before a step) showed the builder's hydrostatic wall densities: the deepest floor
    # row, with no fluid within 2h, read 3.3 kPa
    sc = _with(sphcore.scenes.hydrostatic_tank(dim=2, n=8, t_end=1.0))
    st = sphcore.Simulation(sc, threads=1).state
    walls, fluid = st.kind != 0, st.kind == 0
    d = np.sqrt(((st.x[walls][:, None, :] - st.x[fluid][None, :, :]) ** 2).sum(-1)).min(axis=1)
    dry = d >= 2 * sc.h
    assert dry.sum() > 10 and np.all(st.p[walls][dry] == 0.0)
    assert np.median(st.p[walls][~dry]) > 0.0
    ref = sphcore.Simulation(sc.replace({"physics.wall_model": "dynamic"}), threads=1).state
    assert np.any(ref.p[ref.kind != 0] > 1000.0)       # (the builder's own, which the dynamic boundary keeps)
    with pytest.warns(UserWarning, match="tension"):
        sphcore.Simulation(_with(sc, wall_rho_floor=False), threads=1)


def test_the_laws_rate_and_acceleration_are_its_derivatives():
    e = 1e-5
    for m in (sphcore.Motion(select_lo=[0, 0], select_hi=[1, 1], direction=[1, 0], amplitude=0.03, period=0.7,
                             phase=0.4, start=0.1),
              sphcore.Motion(select_lo=[0, 0], select_hi=[1, 1], direction=[1, 0], law="table",
                             times=[0.0, 0.3, 0.5, 1.0], values=[0.0, 0.06, 0.02, 0.02])):
        for t in (0.05, 0.2, 0.37, 0.61, 0.9, 1.4):
            s = [m.coordinate(t + k * e) for k in (-1, 0, 1)]
            assert m.rate(t) == pytest.approx((s[2] - s[0]) / (2 * e), rel=1e-6, abs=1e-9)
            assert m.acceleration(t) == pytest.approx((s[2] - 2 * s[1] + s[0]) / e**2, rel=1e-4, abs=1e-4)
