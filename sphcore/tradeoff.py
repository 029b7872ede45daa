"""The speed-vs-accuracy trade, measured: one knob at a time around a baseline, error against an exact
solution (Couette, Poiseuille: Morris et al. 1997 series), a fine run (dam-break front) or a conservation
law (the inviscid periodic box's energy), and the wall time of each run.  Used by ``python bench/bench.py --trade``.  A dam-break row also gives its front
against the measured one (Martin & Moyce 1952), so the discretisation error can be read against the
model's own distance from the experiment.

Knobs: precision, resolution, CFL number, h/dx, sound-speed factor, neighbour-list reuse (skin), the
stencil strategy (same forces, less time), integrator and, for the dam break, delta-SPH's density
diffusion.  Each case is small enough that the whole sweep takes about 30 s to a minute on two cores.
"""
from __future__ import annotations

import time

import numpy as np

from . import reference, scenes
from .simulation import Simulation, SimulationDiverged


def _channel_error(sim, kind):
    p = sim.scene.builder.params
    st = sim.state
    fl = st.kind == 0
    y = st.x[fl, 1]
    vx = st.v[fl, 0]
    if kind == "couette":
        exact = reference.couette_velocity(y, sim.time, L=p["L"], V0=p["V0"], nu=p["nu"])
    else:
        exact = reference.poiseuille_velocity(y, sim.time, L=p["L"], F=p["F"], nu=p["nu"])
    return reference.relative_l2(vx, exact)


def _channel_case(name, t_end):
    builder = scenes.BUILDERS[name].make
    base = dict(dim=2, n=16, h_over_dx=1.3, c0_factor=10.0)
    knobs = [
        ("baseline", {}, {}),
        ("float32", {}, {"precision": "float32"}),
        ("n=8", {"n": 8}, {}),
        ("n=32", {"n": 32}, {}),
        ("h/dx=1.1", {"h_over_dx": 1.1}, {}),
        ("h/dx=1.7", {"h_over_dx": 1.7}, {}),
        ("c0 x5", {"c0_factor": 5.0}, {}),
        ("c0 x20", {"c0_factor": 20.0}, {}),
        # (the adaptive step of a slow shear flow is its viscous limit, 0.04 h^2/nu, ~50x below the CFL one:
        # CFL 0.2 and 0.4 were two rows of one run, step for step)
        ("adaptive dt", {}, {"dt": None}),
        ("skin=0.2", {}, {"skin": 0.2}),
        ("pec integrator", {}, {"integrator": "pec"}),
        ("stencil strategy", {}, {"strategy": "stencil"}),
    ]
    for label, params, run in knobs:
        # run settings go through the builder, which picks its fixed dt for the integrator
        scene = builder(**{**base, **params}, t_end=t_end, **{k: v for k, v in run.items() if k != "dt"})
        if "dt" in run:
            scene = scene.with_run(dt=run["dt"])
        yield label, scene, (lambda sim, _n=name: _channel_error(sim, _n))


def front_at(sim, t: float) -> float:
    """The dam-break front (largest x of the fluid) at time t, linear between the steps around it, from the
    run's per-step 'front' diagnostic (recorded after each step, at t + dt of its row)."""
    d = sim.diagnostics.cols
    after = np.asarray(d["t"], dtype=np.float64) + np.asarray(d["dt"], dtype=np.float64)
    front = np.asarray(d["front"], dtype=np.float64)
    m = min(len(after), len(front))
    if m == 0 or not after[0] <= t <= after[m - 1]:
        return sim.front()
    return float(np.interp(t, after[:m], front[:m]))


def _dam_case(t_end):
    a = 0.25
    # the reference: the baseline at half the spacing, same integrator (was pec, against symplectic rows)
    fine = scenes.dam_break(dim=2, dx=0.00625, a=a)
    base = dict(dim=2, dx=0.0125, a=a)
    knobs = [
        ("baseline", {}, {}),
        ("float32", {}, {"precision": "float32"}),
        ("dx=0.025", {"dx": 0.025}, {}),
        ("cfl=0.1", {}, {"cfl": 0.1}),
        ("cfl=0.4", {}, {"cfl": 0.4}),
        ("h/dx=1.7", {"h_over_dx": 1.7}, {}),
        ("c0 x5", {"c0_factor": 5.0}, {}),
        ("c0 x20", {"c0_factor": 20.0}, {}),
        ("skin=0.2", {}, {"skin": 0.2}),
        ("pec integrator", {}, {"integrator": "pec"}),
        ("stencil strategy", {}, {"strategy": "stencil"}),
        ("stencil + skin=0.2", {}, {"strategy": "stencil", "skin": 0.2}),
        ("delta-SPH 0.1", {}, {}, {"delta": 0.1}),
    ]
    ref = {}

    def error(sim):
        # the fluid's edge, half a spacing beyond the outermost particle centre (as front_vs_experiment
        # reads it: the centres of runs at different dx sit dx/2 apart for the same edge), at t_end exactly
        # (each run stops on its own last step past t_end: read between the steps' fronts)
        if "front" not in ref:
            s = Simulation(fine, threads=sim.threads)
            s.run(t_end=t_end)
            ref["front"] = front_at(s, t_end) + 0.5 * fine.dx
        return abs(front_at(sim, t_end) + 0.5 * sim.scene.dx - ref["front"]) / a

    fine = fine.model_copy(update={"diagnostics": ["front"]})
    for label, params, run, *physics in knobs:
        scene = scenes.dam_break(**{**base, **params}, t_end=t_end)
        scene = scene.model_copy(update={"diagnostics": ["front"]})     # (per step: front_at reads it)
        if run:
            scene = scene.with_run(**run)
        if physics:     # a Physics field (delta-SPH's density diffusion: the usual DualSPHysics setting)
            scene = scene.model_copy(update={"physics": scene.physics.model_copy(update=physics[0])})
        yield label, scene, error


def _energy_case(t_end):
    """The inviscid periodic box (random velocities, no walls): the paper's equations conserve kinetic plus
    internal energy, so the relative drift of the total measures the time integration -- the knob the
    channel flows hardly feel (CFL, integrator)."""
    base = dict(dim=2, n_side=20, viscosity=0.0, v_scale=0.5)
    knobs = [
        ("baseline", {}, {}),
        ("float32", {}, {"precision": "float32"}),
        ("n=10", {"n_side": 10, "dx": 0.02}, {}),
        ("n=40", {"n_side": 40, "dx": 0.005}, {}),
        ("h/dx=1.1", {"h_over_dx": 1.1}, {}),
        ("h/dx=1.7", {"h_over_dx": 1.7}, {}),
        ("c0 x0.5", {"c0": 5.0}, {}),
        ("c0 x2", {"c0": 20.0}, {}),
        ("cfl=0.1", {}, {"cfl": 0.1}),
        ("cfl=0.4", {}, {"cfl": 0.4}),
        ("skin=0.2", {}, {"skin": 0.2}),
        ("pec integrator", {}, {"integrator": "pec"}),
        ("stencil strategy", {}, {"strategy": "stencil"}),
    ]

    def error(sim):
        e0 = Simulation(sim.scene, threads=1).energy()["total"]      # the scene's start, rebuilt
        return abs(sim.energy()["total"] / e0 - 1)

    for label, params, run in knobs:
        yield label, scenes.periodic_box(**{**base, **params}, t_end=t_end, **run), error


def front_vs_experiment(sim, source="martin_moyce_2.25in"):
    """model front / measured front - 1 at the run's time, for a dam break of column height 2a (None for
    other scenes, or before the first measurement); front = the largest x of the fluid plus dx / 2."""
    b = sim.scene.builder
    if b is None or b.name != "dam_break" or not np.isclose(b.params["column_height"], 2 * b.params["a"]):
        return None
    a = b.params["a"]
    g = -sim.scene.physics.gravity[-1]
    t_exp, z_exp = reference.dam_break_front_experiment(source)
    T = sim.time * np.sqrt(2 * g / a)
    if not t_exp[0] <= T <= t_exp[-1]:
        return None
    return float((sim.front() + sim.scene.dx / 2) / a / np.interp(T, t_exp, z_exp) - 1)


def cases(quick=False):
    scale = 0.25 if quick else 1.0
    out = []
    if "couette" in scenes.BUILDERS:
        out.append(("couette 2D (L2 vs exact)", _channel_case("couette", 0.1 * scale)))
    if "poiseuille" in scenes.BUILDERS:
        out.append(("poiseuille 2D (L2 vs exact)", _channel_case("poiseuille", 0.1 * scale)))
    out.append(("dam break 2D (front vs fine run)", _dam_case(0.2 * scale)))
    out.append(("periodic box 2D (energy drift)", _energy_case(0.02 * scale)))
    return out


def sweep(threads=None, quick=False, into=None):
    """Run every case; one record per run: case, label, wall_s, error, steps, n_particles (and for the dam
    break front_vs_experiment), appended to ``into`` (a list, returned) as each run ends."""
    rows = [] if into is None else into
    for case, runs in cases(quick):
        for label, scene, error in runs:
            sim = Simulation(scene, threads=threads)
            t0 = time.perf_counter()
            try:
                sim.run()
                wall = time.perf_counter() - t0
                err = float(error(sim))
            except SimulationDiverged as exc:
                wall, err = time.perf_counter() - t0, float("inf")
                label = f"{label} (diverged: {exc.reason[:40]})"
            rec = {"case": case, "label": label, "wall_s": wall, "error": err, "steps": sim.steps,
                   "n_particles": sim.n, "precision": sim.precision}
            vs_exp = front_vs_experiment(sim) if np.isfinite(err) else None
            if vs_exp is not None:
                rec["front_vs_experiment"] = vs_exp
            rows.append(rec)
            print(f"  {case}: {label:<24} {wall:7.2f} s  error {err:.3e}"
                  + ("" if vs_exp is None else f"  front vs Martin & Moyce {vs_exp:+.1%}"), flush=True)
    return rows
