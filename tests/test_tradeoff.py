"""The accuracy trade (`bench.py --trade`, sphcore.tradeoff): its Pareto front and knee against brute force,
one quick sweep through the bench (each knob's effect checked against what it must do), and the dam break's
comparison with the measured front."""
import json
import math
import os

import numpy as np
import pytest

import sphcore
from sphcore import reference, tradeoff

from benchload import load_bench


def _bench():
    return load_bench("sphcore_bench_trade")


@pytest.mark.parametrize("seed", range(5))
def test_pareto_front_and_knee_against_brute_force(seed):
    bench = _bench()
    rng = np.random.default_rng(seed)
    t = 10 ** rng.uniform(-2, 1, 30)
    pts = [(float(a), float(b)) for a, b in zip(t, 1e-3 / t * 10 ** rng.uniform(0, 1.5, 30))]  # a trade-off
    front = bench.pareto(pts)
    dominated = {i for i, (t, e) in enumerate(pts) for j, (u, f) in enumerate(pts) if j != i and u <= t and f <= e}
    assert sorted(front) == sorted(set(range(len(pts))) - dominated)
    assert [pts[i][0] for i in front] == sorted(pts[i][0] for i in front)       # by increasing time
    # the knee: the front point farthest from the chord between its ends, in log-log
    (t0, e0), (t1, e1) = (np.log10(pts[front[0]]), np.log10(pts[front[-1]]))

    def dist(i):
        t, e = np.log10(pts[i])
        return abs((t1 - t0) * (e - e0) - (e1 - e0) * (t - t0)) / math.hypot(t1 - t0, e1 - e0)

    assert len(front) >= 3
    assert bench.knee(pts, front) == max(front, key=dist)


def test_quick_trade_sweep_through_the_bench(tmp_path):
    bench = _bench()
    out, png = tmp_path / "trade.json", tmp_path / "trade.png"
    assert bench.main(["--trade", "--quick", "--threads", "1", "--json", str(out), "--plot", str(png)]) == 0
    rows = json.loads(out.read_text())["trade"]
    assert png.stat().st_size > 1000
    by = {}
    for r in rows:
        by.setdefault(r["case"], {})[r["label"]] = r
    assert len(by) == 4 and all(len(c) >= 12 for c in by.values())
    for case, runs in by.items():
        assert sum(r["knee"] for r in runs.values()) == 1 and any(r["pareto"] for r in runs.values())
        base = runs["baseline"]["error"]
        assert all(r["wall_s"] > 0 and math.isfinite(r["error"]) for r in runs.values()), case
        # neighbour-list reuse and the stencil strategy compute the same forces: the same error to rounding
        for label in ("skin=0.2", "stencil strategy"):
            assert runs[label]["error"] == pytest.approx(base, rel=1e-6), (case, label)
        # float32 moves the error by a fraction of it at most
        assert runs["float32"]["error"] == pytest.approx(base, rel=0.05), case
    dam = by["dam break 2D (front vs fine run)"]    # delta-SPH is a different model: it must move the front
    assert dam["delta-SPH 0.1"]["error"] != pytest.approx(dam["baseline"]["error"], rel=1e-3)
    energy = by["periodic box 2D (energy drift)"]   # the time step: third order in CFL (measured 7.5-8.3x
    e1, e2, e4 = (energy[k]["error"] for k in ("cfl=0.1", "baseline", "cfl=0.4"))   # per doubling)
    assert e2 / e1 > 3 and e4 / e2 > 3, (e1, e2, e4)
    assert energy["pec integrator"]["error"] > energy["baseline"]["error"]      # measured 2.1x
    for case in ("couette 2D (L2 vs exact)", "poiseuille 2D (L2 vs exact)"):
        runs = by[case]     # resolution (n = 8, 16, 32): about second order against the exact series
        e8, e16, e32 = (runs[k]["error"] for k in ("n=8", "baseline", "n=32"))
        assert e8 / e16 > 2.5 and e16 / e32 > 2.5, (case, e8, e16, e32)


def test_the_dam_break_front_against_the_measured_one():
    a, dx = 0.25, 0.025
    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=dx, a=a), threads=1)
    scale = math.sqrt(2 * 9.81 / a)
    sim.run(t_end=0.5 / scale)
    assert tradeoff.front_vs_experiment(sim) is None       # before the first measurement (T = 0.83)
    sim.run(t_end=1.8 / scale)
    t_exp, z_exp = reference.dam_break_front_experiment("martin_moyce_2.25in")
    expected = (sim.front() + dx / 2) / a / np.interp(sim.time * scale, t_exp, z_exp) - 1
    got = tradeoff.front_vs_experiment(sim)
    assert got == pytest.approx(expected, rel=1e-12)
    assert 0.0 < got < 0.25            # ahead of the measurement (gate, friction), as tests/test_validation.py
    box = sphcore.Simulation(sphcore.scenes.build("periodic_box", dim=2, n_side=12), threads=1)
    assert tradeoff.front_vs_experiment(box) is None
    tall = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=dx, a=a, column_height=0.25), threads=1)
    assert tradeoff.front_vs_experiment(tall.run(t_end=0.2)) is None      # n^2 = 1: no measurement
    with pytest.raises(ValueError, match="source must be one of"):
        reference.dam_break_front_experiment("nope")


def test_the_dam_break_error_compares_edges_with_a_fine_run_of_the_same_integrator():
    # (was: the fine reference ran pec against symplectic rows, and particle centres were compared, which
    # sit dx/2 from the edge: a dx-dependent offset in every row)
    label, scene, error = next(iter(tradeoff._dam_case(0.01)))
    assert label == "baseline"
    sim = sphcore.Simulation(scene, threads=1)
    sim.run()
    got = error(sim)
    fine = sphcore.scenes.dam_break(dim=2, dx=0.00625, a=0.25, t_end=0.01).model_copy(update={"diagnostics": ["front"]})
    assert fine.run.integrator == scene.run.integrator == "symplectic" and scene.diagnostics == ["front"]
    ref = sphcore.Simulation(fine, threads=1)
    ref.run()
    def at(run, t):     # the front between the two steps around t (each run ends past t on its own step)
        d = run.diagnostics.arrays()
        return float(np.interp(t, d["t"] + d["dt"], d["front"]))

    assert sim.time > 0.01 and ref.time > 0.01 and sim.time != ref.time
    want = abs((at(sim, 0.01) + scene.dx / 2) - (at(ref, 0.01) + fine.dx / 2)) / 0.25
    assert got == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_the_knee_of_a_front_with_a_zero_error_is_finite():
    bench = _bench()
    pts = [(0.1, 1e-2), (0.2, 1e-3), (1.0, 0.0)]          # an exact result (error 0): log10 was -inf, all NaN
    front = bench.pareto(pts)
    assert bench.knee(pts, front) == 1
    assert bench.knee(pts, [0, 2]) == 2 and bench.knee(pts, []) is None
