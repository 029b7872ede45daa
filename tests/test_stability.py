"""Issue 7: numerical stability at the extremes -- detected early, failed clearly, nothing lost."""
import math
import os
import sys
import warnings

import numpy as np
import pytest

import sphcore
from sphcore.scenes import from_arrays

#: CFL numbers up to which the 2D dam break (dx = 0.025, h = 1.3 dx) stays stable, per integrator
#: (measured: symplectic diverges at 0.8, pec at 0.6); documented in the README
STABLE_CFL = {"symplectic": 0.6, "pec": 0.4}
UNSTABLE_CFL = 2.0
DT_CONDITION_TOL = 1e-9          # the adaptive dt equals its governing condition to rounding
FLOAT32_SHIFT_TOL = 1e-4         # positions equal within this fraction of dx after the run
HYDROSTATIC_KE_BOUND = 1e-4      # kinetic energy / (m g H) of the tank at rest after 1e5 steps
#: energy: the inviscid periodic box conserves kinetic + internal energy up to the time integration's
#: error, which falls by more than this factor per halving of dt (order > 1.8; measured 6.6-7.2x, order
#: ~2.8, both integrators), and is below ENERGY_DRIFT_TOL of the total at dt = 1e-5 (measured 6.4e-7
#: symplectic, 1.2e-6 pec) while 29 % of the kinetic energy turns into internal energy
ENERGY_HALVING_FACTOR = 3.5
ENERGY_DRIFT_TOL = 5e-6
LARGE_N = 2_000_000
LARGE_N_BYTES_PER_PARTICLE = 2048


def dam(dx=0.025, **kw):
    return sphcore.scenes.dam_break(dim=2, dx=dx, **kw)


# ----------------------------------------------------------------------------- CFL
@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_beyond_the_cfl_limit_divergence_is_detected(integrator):
    sim = sphcore.Simulation(dam(cfl=UNSTABLE_CFL, integrator=integrator), threads=1)
    with pytest.raises(sphcore.SimulationDiverged) as err:
        sim.run(t_end=0.4)
    e = err.value
    print(f"{integrator} cfl={UNSTABLE_CFL}: {e}")
    assert e.step > 0 and e.time > 0 and e.reason and e.ids
    assert "step" in str(e) and "t =" in str(e)


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_stable_up_to_the_documented_cfl(integrator):
    sim = sphcore.Simulation(dam(cfl=STABLE_CFL[integrator], integrator=integrator), threads=1)
    sim.run(t_end=0.4)
    st = sim.check()
    print(f"{integrator} cfl={STABLE_CFL[integrator]}: {sim.steps} steps, front {sim.front():.3f}, "
          f"rho [{st['rho_min']:.1f}, {st['rho_max']:.1f}]")
    assert st["nonfinite"] == 0 and sim.time >= 0.4


# ----------------------------------------------------------------------------- sound speed
def _cfl_dt(sim):
    st = sim._stats()
    ph = sim.scene.physics
    c = ph.c0 * (st["rho_max"] / ph.rho0) ** 3
    dt = sim.scene.run.cfl * sim.scene.h / (c + math.sqrt(st["vmax2"]))
    if st["amax2"] > 0:
        dt = min(dt, sim.scene.run.cfl * math.sqrt(sim.scene.h / math.sqrt(st["amax2"])))
    return dt


@pytest.mark.parametrize("c0_factor", [100.0, 3.0])
def test_stiff_and_soft_fluids_are_stable_with_the_dt_they_demand(c0_factor):
    # c0 = c0_factor x sqrt(2 g H), the largest velocity of the collapse
    sim = sphcore.Simulation(dam(dx=0.05, c0_factor=c0_factor, integrator="pec"), threads=1)
    sim.run(t_end=0.15)
    st = sim.check()
    vmax = math.sqrt(st["vmax2"])
    # dt of the next step equals the CFL/force condition
    assert abs(sim._time_step(st) - _cfl_dt(sim)) <= DT_CONDITION_TOL * _cfl_dt(sim)
    dts = sim.diagnostics.arrays()["dt"]
    print(f"c0 = {c0_factor} x: {sim.steps} steps, dt {dts.min():.2e}..{dts.max():.2e}, vmax {vmax:.2f}, "
          f"rho [{st['rho_min']:.1f}, {st['rho_max']:.1f}]")
    assert st["nonfinite"] == 0


@pytest.mark.parametrize("mu", [0.0, 1e-3, 10.0, 1e4])
def test_viscosity_from_zero_to_creeping_flow(mu):
    sim = sphcore.Simulation(dam(dx=0.05, viscosity=mu, integrator="pec"), threads=1)
    sim.run(t_end=0.05)
    st = sim.check()
    h = sim.scene.h
    dt_visc = sphcore.simulation.VISCOUS_DT_FACTOR * h * h * 1000.0 / mu if mu > 0 else math.inf
    re = 1000.0 * math.sqrt(2 * 9.81 * 0.5) * 0.25 / mu if mu > 0 else math.inf
    print(f"mu = {mu}: Re = {re:.3g}, dt {sim.dt:.3e} (viscous limit {dt_visc:.3e}), vmax {math.sqrt(st['vmax2']):.3f}")
    assert st["nonfinite"] == 0
    assert sim.dt <= dt_visc * (1 + 1e-12)
    if mu >= 1e4:
        assert sim.dt == pytest.approx(dt_visc, rel=1e-12)   # the viscous condition governs
        assert math.sqrt(st["vmax2"]) < math.sqrt(2 * 9.81 * 0.5)   # creeping: slower than free fall


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_the_adaptive_viscous_step_scales_with_a_large_xi(integrator):
    """The viscous term, and its stability limit, grow with xi: the adaptive step's h^2 / nu factor is scaled
    by 4.96333 / xi above the paper's value.  (Was a fixed 0.04: xi = 15 with pec diverged at step 453, xi = 30
    with symplectic blew the velocity up 4350-fold and ended "done".)  Checked against Couette's exact start-up
    solution: the plate speed bounds the fluid's."""
    xi = 30.0
    s = sphcore.scenes.couette(dim=2, n=20, xi=xi).with_run(dt=None, integrator=integrator)
    sim = sphcore.Simulation(s, threads=1)
    sim.run(t_end=0.02, max_steps=20000)
    nu, v0 = s.builder.params["nu"], s.builder.params["V0"]
    limit = sphcore.simulation.VISCOUS_DT_FACTOR * (4.96333 / xi) * s.h ** 2 / nu
    assert sim.dt <= limit * (1 + 1e-12)
    assert np.abs(sim.state.v[:, 0]).max() <= v0 * (1 + 1e-6)


def test_a_velocity_blow_up_inside_the_density_band_stops_as_diverged():
    """Fluid faster than c0 breaks the weakly-compressible model even when the density stays in its band (the
    viscous instability of a too-large fixed step grows the velocity, not the density): the run stops, naming
    the speed, c0 and the fixed step.  (Was: "done" with |v| = 4350 V0.)"""
    xi = 30.0
    s = sphcore.scenes.couette(dim=2, n=20, xi=xi)
    nu = s.builder.params["nu"]
    s = s.with_run(dt=0.04 * s.h ** 2 / nu)          # the old adaptive factor: over the limit at this xi
    sim = sphcore.Simulation(s, threads=1)
    with pytest.raises(sphcore.SimulationDiverged, match=r"fluid speed .* m/s exceeds the sound speed c0 = "
                                                         r".*the fixed run.dt") as e:
        sim.run(t_end=0.05, max_steps=4000)
    c0 = s.physics.c0
    assert e.value.values and min(e.value.values) > c0
    assert (np.abs(sim.state.v[:, 0]) <= c0 * 1e3).all()    # stopped early, before any overflow


# ----------------------------------------------------------------------------- close particles
@pytest.mark.parametrize("strategy", ["reftable", "atomic", "private", "gather", "stencil"])
@pytest.mark.parametrize("gap", [0.0, 1e-12, 1e-6])
def test_coincident_particles_give_finite_forces(strategy, gap):
    rng = np.random.default_rng(3)
    x = 0.5 + 0.05 * rng.random((40, 3))
    x[1] = x[0] + gap
    x[2] = x[0]
    v = rng.uniform(-1, 1, x.shape)
    # (a Scene refuses coincident input: the kernels' r = 0 guard is for pairs that meet during a run, so the
    # particles go in as a state reached by integration would, through restore_state; domain_lo is 0)
    far = x.copy()
    far[1:3] += [[0.3, 0, 0], [0.4, 0, 0]]
    s = from_arrays(far, v=v, h=0.02, dx=0.02 / 1.3, domain=([0.0] * 3, [1.0] * 3), c0=10.0, viscosity=1e-3)
    sim = sphcore.Simulation(s, strategy=strategy)
    arrays, attrs = sim.checkpoint_state()
    arrays["x"] = x[arrays["id"]]
    sim.restore_state(arrays, attrs)
    assert np.array_equal(sim.state.by_id().x, x)
    a, d = sim.evaluate()
    assert np.isfinite(a).all() and np.isfinite(d).all()
    sim.step(3)
    assert np.isfinite(sim.state.x).all()


# ----------------------------------------------------------------------------- float32 far away
def test_float32_far_from_the_origin_matches_the_unshifted_run():
    base = dam(dx=0.05, precision="float32", integrator="pec")
    arr = base.make_particles()
    lo, hi = np.array(base.domain_lo), np.array(base.domain_hi)
    shift = 1e4 * (hi - lo)

    def explicit(offset):
        return from_arrays(arr["x"] + offset, v=arr["v"], rho=arr["rho"], mass=arr["mass"], kind=arr["kind"],
                           h=base.h, dx=base.dx, domain=(lo + offset, hi + offset), c0=base.physics.c0,
                           gravity=base.physics.gravity, precision="float32", integrator="pec")

    runs = []
    for offset in (np.zeros(2), shift):
        sim = sphcore.Simulation(explicit(offset), threads=1)
        sim.step(60)
        st = sim.state.by_id()
        runs.append((st.x - offset, st.v, st.rho))
    dxmax = np.abs(runs[0][0] - runs[1][0]).max() / base.dx
    dvmax = np.abs(runs[0][1] - runs[1][1]).max()
    print(f"shift {shift}: max position difference {dxmax:.2e} dx, velocity {dvmax:.2e} m/s")
    assert dxmax <= FLOAT32_SHIFT_TOL
    # and the naive alternative really would have failed: float32 cannot even hold the shifted positions
    naive = (arr["x"] + shift).astype(np.float32).astype(np.float64) - shift
    assert np.abs(naive - arr["x"]).max() / base.dx > 10 * FLOAT32_SHIFT_TOL


# ----------------------------------------------------------------------------- degenerate sizes
@pytest.mark.slow
def test_more_than_2_31_pairs_is_a_clear_error_not_an_overflow():
    n = 66_000                                    # all in one cell: n (n - 1) / 2 = 2.18e9 pairs
    rng = np.random.default_rng(0)
    x = 0.5 + 1e-3 * rng.random((n, 3))
    s = from_arrays(x, h=0.1, dx=0.1 / 1.3, domain=([0.0] * 3, [1.0] * 3), c0=10.0)
    sim = sphcore.Simulation(s)
    with pytest.raises(MemoryError, match=r"int32 index limit .*, or strategy 'stencil' \(or 'gather'\), which keeps no"):
        sim.evaluate()
    sim_g = sphcore.Simulation(s, strategy="gather")     # no list: gather still works
    assert sim_g.total_cells >= 1


# ----------------------------------------------------------------------------- long and large runs
@pytest.mark.slow
def test_hydrostatic_tank_stays_at_rest_for_1e5_steps():
    if "hydrostatic_tank" not in sphcore.scenes.BUILDERS:
        pytest.skip("hydrostatic_tank scene not available")
    sc = sphcore.scenes.build("hydrostatic_tank", dim=2)
    sc = sc.with_run(integrator="pec")
    sim = sphcore.Simulation(sc, threads=1)
    n_f = int((sim.kind == 0).sum())
    m0 = sim.state.by_id().mass
    depth = float(sim.state.x[sim.kind == 0, -1].max() - sim.state.x[sim.kind == 0, -1].min())
    steps = 100_000
    sim.run(t_end=1e9, max_steps=steps)
    diag = sim.diagnostics.arrays()
    e_ref = float(sim.mass[sim.kind == 0].sum()) * 9.81 * depth
    ke = diag["ke"] / e_ref
    late = ke[len(ke) // 2:]
    print(f"hydrostatic tank, {n_f} fluid particles, {steps} steps to t = {sim.time:.3f}: KE/(mgH) max "
          f"{ke.max():.2e}, second half max {late.max():.2e}, final {ke[-1]:.2e}")
    assert sim.steps == steps
    assert late.max() < HYDROSTATIC_KE_BOUND
    # every particle keeps its mass (the total as a float sum depends on the cell order the particles
    # are in, which the run changes: it failed by one ulp once the trajectory did)
    assert np.array_equal(sim.state.by_id().mass, m0)


@pytest.mark.slow
def test_two_million_particles_run_within_the_benchmarked_memory():
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
    import bench

    sc = bench.make_scene("periodic_box", 3, LARGE_N, integrator="pec", viscosity=0.0)
    rec = bench.run_config(sc, "reftable", "float64", None, steps=2, warmup=1)
    print(f"N = {rec['n_particles']}: {rec['steps']} steps, {rec['ns_per_particle_step']:.0f} ns/particle-step, "
          f"peak {rec['peak_bytes_per_particle']:.0f} B/particle")
    assert rec["n_particles"] >= LARGE_N
    assert rec["peak_bytes_per_particle"] <= LARGE_N_BYTES_PER_PARTICLE


# ----------------------------------------------------------------------------- energy
def _box(viscosity=0.0, dt=2e-5, integrator="symplectic", **kw):
    return sphcore.scenes.periodic_box(dim=2, n_side=20, viscosity=viscosity, v_scale=0.5, t_end=0.02, dt=dt,
                                       integrator=integrator, **kw)


@pytest.mark.parametrize("integrator", ["symplectic", "pec"])
def test_energy_is_conserved_to_the_integrators_order(integrator):
    """Without viscosity, walls or delta-SPH the paper's pressure and continuity terms conserve kinetic plus
    the Tait equation's internal energy exactly in time-continuous form: what the run loses or gains is the
    time integration's error, which must fall at more than first order in dt."""
    drift, exchange = [], 0.0
    for dt in (4e-5, 2e-5, 1e-5):
        sim = sphcore.Simulation(_box(dt=dt, integrator=integrator), threads=1)
        e0 = sim.energy()
        sim.run(t_end=0.02)
        e1 = sim.energy()
        drift.append(abs(e1["total"] / e0["total"] - 1))
        exchange = 1 - e1["kinetic"] / e0["kinetic"]
        assert e0["potential"] == e1["potential"] == 0.0
    print(f"{integrator}: |dE/E| at dt = 4e-5 / 2e-5 / 1e-5: " + " / ".join(f"{d:.2e}" for d in drift)
          + f"; kinetic energy turned internal: {exchange:.1%}")
    assert exchange > 0.1                       # the budget is not trivially conserved term by term
    assert drift[0] / drift[1] > ENERGY_HALVING_FACTOR and drift[1] / drift[2] > ENERGY_HALVING_FACTOR
    assert drift[2] < ENERGY_DRIFT_TOL


def test_viscosity_only_dissipates_and_the_series_is_recorded(tmp_path):
    """With the viscous term (Eq. 3) the total falls at every step; Scene.diagnostics 'energy' records the
    budget per step beside the kinetic energy, in memory and in the results file."""
    sc = _box(viscosity=1e-2).model_copy(update={"diagnostics": ["energy"]})
    sim = sphcore.Simulation(sc, threads=1)
    e0 = sim.energy()
    sim.run(t_end=0.01, output=str(tmp_path / "e.h5"), every=0.005)
    d = sim.diagnostics.arrays()
    assert len(d["e_total"]) == len(d["ke"]) == sim.steps
    assert d["e_total"][0] == pytest.approx(e0["total"], rel=1e-14)
    assert np.allclose(d["e_total"], d["ke"] + d["e_internal"] + d["e_potential"], rtol=1e-12)
    assert np.all(np.diff(d["e_total"]) < 0)
    assert d["e_total"][-1] < (1 - 1e-3) * e0["total"]
    assert np.array_equal(sphcore.load(tmp_path / "e.h5").diagnostics["e_total"], d["e_total"])


def test_potential_energy_is_measured_from_the_domain_floor():
    """m g (z - z_lo) summed over the fluid, against the state in absolute coordinates; walls left out."""
    sim = sphcore.Simulation(dam(dx=0.05), threads=1)
    st, sc = sim.state, sim.scene
    fl = st.kind == 0
    g = np.asarray(sc.physics.gravity)
    want = -np.sum(st.mass[fl] * ((st.x[fl] - np.asarray(sc.domain_lo)) @ g))
    e = sim.energy()
    assert e["potential"] == pytest.approx(want, rel=1e-12) and e["potential"] > 0
    assert e["kinetic"] == 0.0 and e["internal"] > 0           # hydrostatic start: compressed under its head


def test_a_body_force_along_a_periodic_axis_adds_its_work_to_the_total():
    """A force-driven periodic flow: the force's components on periodic axes have no potential (a particle
    wrapping changed it by m g L, so the total jumped by 0.06 J at each wrap).  The total then grows by the
    force's work, W(t) = g . P0 t + M |g|^2 t^2 / 2 (the momentum P = P0 + M g t exactly), to the time
    integration's error (5.5e-5 J of W = 2.5 J at dt = 5e-5; 4.4e-4 at 1e-4)."""
    b = sphcore.scenes.periodic_box(dim=2, n_side=12, viscosity=0, v_scale=0.2, rho_jitter=0, jitter=0.1)
    a = b.make_particles()
    g = np.array([5.0, 0.0])
    s = sphcore.scenes.from_arrays(a["x"], v=a["v"], rho=a["rho"], mass=a["mass"], h=b.h, dx=b.dx,
                                   domain=(b.domain_lo, b.domain_hi), periodic=(0, 1), c0=10.0,
                                   gravity=list(g)).with_run(dt=5e-5)
    sim = sphcore.Simulation(s, threads=1)
    e0 = sim.energy()
    M, P0 = float(sim.state.mass.sum()), (sim.state.mass[:, None] * sim.state.v).sum(0)
    L = b.domain_hi[0] - b.domain_lo[0]
    x0 = sim.state.x[:, 0].copy()
    for t in (0.04, 0.08, 0.12):
        sim.run(t_end=t)
        e = sim.energy()
        W = g @ P0 * sim.time + 0.5 * M * (g @ g) * sim.time ** 2
        assert e["potential"] == 0.0
        assert abs(e["total"] - e0["total"] - W) < 1e-4 * W, (sim.time, e["total"] - e0["total"], W)
    moved = x0 + P0[0] / M * sim.time + 0.5 * g[0] * sim.time ** 2     # (the mean drift: past a period)
    assert moved.max() > b.domain_hi[0] + 0.2 * L    # particles wrapped during the run


def test_the_internal_energy_at_gamma_1_is_the_limit_of_the_tait_integral():
    """e(rho) = integral of p / rho^2 from rho0, against a quadrature, for gamma = 7 and 1 (allowed: the
    closed form's (s^(gamma-1) - 1) / (gamma - 1) was 0/0, NaN)."""
    for gamma in (7.0, 1.0):
        sc = _box(rho_jitter=0.05)
        sc = sc.model_copy(update={"physics": sc.physics.model_copy(update={"gamma": gamma})})
        sim = sphcore.Simulation(sc, threads=1)
        st, ph = sim.state, sc.physics
        B = ph.c0 ** 2 * ph.rho0 / gamma
        want = 0.0
        for m, rho in zip(st.mass, st.rho):
            r = np.linspace(ph.rho0, rho, 2001)
            f = B * ((r / ph.rho0) ** gamma - 1) / r ** 2
            want += m * float(np.sum((f[1:] + f[:-1]) * np.diff(r)) / 2)
        got = sim.energy()["internal"]
        assert np.isfinite(got) and got == pytest.approx(want, rel=1e-6), (gamma, got, want)


def test_unknown_diagnostics_are_refused_by_name():
    with pytest.raises(ValueError, match="diagnostics"):
        sphcore.Scene.model_validate({**_box().model_dump(), "diagnostics": ["enrgy"]})


# ----------------------------------------------------------------------------- a fixed run.dt
def test_a_fixed_step_above_the_viscous_limit_is_warned_of_and_does_diverge():
    """couette builds its fixed step for its integrator (0.1 (4 / xi) h^2 / nu symplectic, half for pec);
    a copy switched to pec keeps the symplectic step, 1.74x the pec stability limit: warned of by name at
    the start, and it diverges (measured within 33 steps), where the builder's own pec step runs."""
    sym = sphcore.scenes.couette(dim=2)
    switched = sym.with_run(integrator="pec")
    with pytest.warns(sphcore.TimeStepWarning, match=r"run.dt = .* above the viscous stability limit 0.0575 "
                                                     r"\(4 / xi\) h\^2 / nu \(pec.*\(1.7\dx\).*--set integrator=pec"):
        sim = sphcore.Simulation(switched, threads=1)
    with pytest.raises(sphcore.SimulationDiverged):
        sim.step(300)
    for scene in (sym, sphcore.scenes.couette(dim=2, integrator="pec")):
        with warnings.catch_warnings():
            warnings.simplefilter("error", sphcore.TimeStepWarning)
            ok = sphcore.Simulation(scene, threads=1)
        ok.step(300)
        assert np.isfinite(ok.state.v).all()


@pytest.mark.parametrize("factor, warned", [(0.9, False), (1.0, False), (2.0, True)])
def test_a_fixed_step_is_warned_of_above_the_adaptive_acoustic_bound(factor, warned):
    s = sphcore.scenes.periodic_box(dim=2, n_side=10, viscosity=0.0, v_scale=0.5)
    sim = sphcore.Simulation(s, threads=1)
    vmax = float(np.sqrt((sim.state.v.astype(float) ** 2).sum(1)).max())
    bound = s.run.cfl * s.h / (s.physics.c0 + vmax)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sphcore.Simulation(s.with_run(dt=factor * bound), threads=1)
    got = [str(x.message) for x in w if issubclass(x.category, sphcore.TimeStepWarning)]
    assert len(got) == int(warned), got
    if warned:
        assert "the adaptive step's acoustic bound run.cfl h / (c0 + max |v|)" in got[0] and "(2x)" in got[0]


def test_a_fixed_step_coarser_than_a_motion_law_is_warned_of():
    s = sphcore.scenes.wave_tank(dim=2)
    period = min(m.period for m in s.motion if getattr(m, "period", None))
    with pytest.warns(sphcore.TimeStepWarning, match="the motion bound"):
        sphcore.Simulation(s.with_run(dt=period / 10), threads=1)
