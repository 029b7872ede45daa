#!/usr/bin/env python
"""sphcore benchmark: strategies x threads x N x precision x dimension, per-module times, and the
speed-vs-accuracy trade.  It reports; it never fails on a slow machine.

    python bench/bench.py                                  # quick table (3D periodic box, 1e4 and 1e5)
    python bench/bench.py --scene dam_break --n 1e4,1e5,1e6 --strategies all --threads 1,2 --json out.json
    python bench/bench.py --yardstick /tmp/ys/build/sph_limit_d_x86-64 --lattice 47   # side by side, same input
    python bench/bench.py --pysph /path/to/venv/bin/pysph   # PySPH's 3D dam break beside sphcore's
    python bench/bench.py --reuse                           # neighbour-list reuse with a skin
    python bench/bench.py --physics                         # "model only what the scene needs"
    python bench/bench.py --trade --plot trade.png          # accuracy vs wall time, Pareto front

Effective GFLOP/s (as the paper reports it) = FLOP_PER_PAIR x unique pairs x evaluations / interaction
time, with FLOP_PER_PAIR counted on the reference-table pair kernel, _pairrow.h (fma = 2, sqrt = div
= 1, min-image and clamps not counted).  Phase 1 (the pair, once): r_ij 3, r^2 5, kernel gradient 6
(sqrt, scale, shift, cube), v_ij . r_ij 8, pressure 1, viscous 8 (mu sum, 3 products, r^2 + eta^2, a
product, the division, the add), the pair's scalars 5 (F/r, the continuity term, the pair mass and
their two products), its force 3, the i-side sums 4 -> 43; phase 2 (the j-side, through the table): r_ji
rebuilt 3, its force 3, the sums 4 -> 10.  53 with viscosity, 45 without.  Every strategy is credited
with this count, the reference-table method's own (6 of it, phase 2's r_ji and force, are that method's
choice of records: the others do not redo them), so `gather`'s doubled arithmetic shows as a lower
effective rate and `stencil`'s saving as a higher one.

Bad options are one line naming the option and its limit, exit code 2, before anything runs (every
scene of the sweep is built and validated first, its memory estimated against MemAvailable, a yardstick
build's precision probed; an option the chosen study would ignore is refused by name).  A configuration that cannot run (too many pairs
for the int32 index, say) is reported and skipped, the others go on, and the exit code is 1; Ctrl-C
keeps the configurations measured so far (table and --json, "interrupted": true; exit code 130).
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tracemalloc
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
# run from a checkout: its sphcore when built in place (python setup.py build_ext --inplace); otherwise the
# installed one (an unbuilt checkout's sphcore/ would hide it: No module named 'sphcore._openmp')
_ROOT = os.path.dirname(HERE)
if glob.glob(os.path.join(_ROOT, "sphcore", "_openmp.*.so")) or glob.glob(os.path.join(_ROOT, "sphcore", "_openmp.*.pyd")):
    sys.path.insert(0, _ROOT)

import sphcore  # noqa: E402

# the trade study sweeps c0 below 10 x the flow's speed on purpose: its errors are what it measures
warnings.filterwarnings("ignore", category=sphcore.CompressibilityWarning)
from sphcore.scene import DEFAULT_MAX_PARTICLES, INTEGRATORS, PRECISIONS, STRATEGIES  # noqa: E402
from sphcore.scenes import from_arrays  # noqa: E402

FLOP_PER_PAIR = {True: 53, False: 45}   # (module docstring: the count)
SCENES = ("periodic_box", "dam_break")   # make_scene's
STUDY_STRATEGIES = ("reftable", "stencil")   # the studies' default (_study_strategies)


# ----------------------------------------------------------------------------- scenes of a given size
def make_scene(name: str, dim: int, n: float, physics=None, **kw):
    """The bench's scene of about n fluid particles; physics: {Physics field: value} set on it afterwards."""
    sc = _make_scene(name, dim, n, **kw)
    return sc if not physics else sc.replace({f"physics.{k}": v for k, v in physics.items()})


def _make_scene(name: str, dim: int, n: float, **kw):
    n = int(n)
    if name == "periodic_box":
        side = max(6, int(round(n ** (1.0 / dim))))    # (the periodic length must hold 2 kernel supports)
        return sphcore.scenes.periodic_box(dim=dim, n_side=side, **kw)
    if name == "dam_break":
        # fluid a x 2a (x a in 3D); pick dx for ~n fluid particles, walls come on top
        a = 0.25
        vol = a * 2 * a * (a if dim == 3 else 1.0)
        dx = (vol / n) ** (1.0 / dim)
        return sphcore.scenes.dam_break(dim=dim, dx=dx, a=a, **kw)
    raise SystemExit(f"unknown bench scene {name!r} ({', '.join(SCENES)})")


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# ----------------------------------------------------------------------------- one configuration
def _rss_bytes():
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


def _maxrss_bytes():
    """The process's peak RSS since the last _reset_peak_rss (Linux VmHWM), else since its start."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _reset_peak_rss():
    """Reset the peak RSS to the current RSS (Linux: '5' to /proc/self/clear_refs), so each configuration's
    peak is its own -- a high-water mark that only rises undercounts every configuration after a bigger one.
    The earlier configurations' freed memory goes back to the system first (glibc's malloc_trim), or the next
    one would reuse it without raising the RSS.  The reset is the process's own high-water mark, the one the
    kernel reports to a parent too: `/usr/bin/time` or a scheduler then sees the last configuration's peak, not
    the run's largest (the records' rss_peak_bytes_per_particle hold each one's)."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _peak_bytes(scene, strategy, precision, threads, warmup):
    """Python-level allocation high-water mark of building the simulation and stepping it (a separate
    pass: tracemalloc slows every allocation, so it must not run while the timed steps do)."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    sim = sphcore.Simulation(scene, strategy=strategy, precision=precision, threads=threads)
    sim.step(warmup + 1)
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    del sim
    return peak


#: a configuration takes batches past `repeat` until each of its simulations has been timed this long (at
#: most MAX_BATCHES): a 3-step batch of a 1e4-particle 3D box lasts ~10 ms, and the best of two such
#: batches read 1.2-1.3x the 1e5 box's figure in the sweeps of BENCHMARKS 0.11, the best of ten the same
MIN_TIMED_S = 0.3
MAX_BATCHES = 50


def run_config(scene, strategy, precision, threads, steps, warmup=1, repeat=1):
    """Time `steps` steps after `warmup`; with repeat > 1, the fastest of `repeat` batches (the host's
    speed drifts; the best batch is the closest to what the code can do), and of more while a simulation has
    been timed for less than MIN_TIMED_S (at most MAX_BATCHES), so a small one is sampled as long as a large
    one.  `threads` and `precision` may be lists: then one simulation per (precision, thread count), their
    batches interleaved round by round, so the parallel efficiency and the float32 / float64 ratio are ratios
    of batches run side by side.  Returns one record, or a list (precision-major, then threads) when either is a list.

    The per-pair figures of every record of the call come from one pair count, of one state (see
    pairs_in_range): each simulation's best batch is another batch, and counting after each one gave T = 1 and
    T = 2 records of one configuration different pair counts (GF/s ratio 1.31 beside a time ratio of 1.26).
    The memory figures are measured afterwards, one simulation at a time with the timed ones freed
    (_memory_alone), so a record's RSS is its own configuration's, whatever else the sweep ran beside it."""
    many = isinstance(threads, (list, tuple)) or isinstance(precision, (list, tuple))
    tlist = list(threads) if isinstance(threads, (list, tuple)) else [threads]
    plist = list(precision) if isinstance(precision, (list, tuple)) else [precision]
    combos = [(p, T) for p in plist for T in tlist]
    sims = [sphcore.Simulation(scene, strategy=strategy, precision=p, threads=T) for p, T in combos]
    for sim in sims:
        sim.step(warmup)
    best = [None] * len(sims)
    timed = [0.0] * len(sims)
    batches = 0
    while batches < max(1, repeat) or (min(timed) < MIN_TIMED_S and batches < MAX_BATCHES):
        for q, sim in enumerate(sims):
            t0 = dict(sim.timings)
            e0 = sim.evaluations
            b0 = _builds(sim)
            w0 = time.perf_counter()
            sim.step(steps)
            wall = time.perf_counter() - w0
            timed[q] += wall
            tm = {k: sim.timings[k] - t0[k] for k in sim.timings}
            if best[q] is None or sum(tm.values()) < sum(best[q][0].values()):
                best[q] = (tm, sim.evaluations - e0, wall, _builds(sim) - b0)
        batches += 1
    # (untimed) every simulation ran the same batches in lockstep: one state, counted once, for all records
    npairs = pairs_in_range(sims[0])
    at_step = sims[0].steps
    recs = [_record(scene, sim, strategy, p, steps, batches, npairs, *bq, 0.0, 0.0)
            for sim, bq, (p, T) in zip(sims, best, combos)]
    for rec in recs:
        rec["pairs_step"] = at_step
        rec["pairs_state"] = (f"after step {at_step} (the end of the last of {batches} batches), one count for "
                              f"the {len(recs)} record(s) of this configuration")
    del sims, sim                    # (the timed simulations freed: the memory passes measure one at a time)
    for rec, (p, T) in zip(recs, combos):
        rss, peak = _memory_alone(scene, strategy, p, T, warmup)
        rec["peak_bytes_per_particle"] = peak / max(rec["n_particles"], 1)
        rec["rss_peak_bytes_per_particle"] = rss / max(rec["n_particles"], 1)
    return recs if many else recs[0]


def _memory_alone(scene, strategy, precision, threads, warmup):
    """(RSS growth, tracemalloc peak) of building one simulation and stepping it warmup + 1 steps, with no
    other simulation alive: the RSS pass first, with the freed memory returned and the high-water mark reset
    (_reset_peak_rss), then the tracemalloc pass (whose own bookkeeping would inflate the RSS).  Was the
    group's RSS shared out in proportion to the tracemalloc peaks: every record of a group had the same ratio,
    and one simulation read 495 B alone and 300 B beside three others."""
    _reset_peak_rss()
    rss0 = _rss_bytes()
    sim = sphcore.Simulation(scene, strategy=strategy, precision=precision, threads=threads)
    sim.step(warmup + 1)
    rss = max(_maxrss_bytes() - rss0, 0)
    del sim
    _reset_peak_rss()
    return rss, _peak_bytes(scene, strategy, precision, threads, warmup)


def pairs_in_range(sim):
    """The pairs (i < j, r < 2h, no wall-wall pair) of the simulation's state now, counted the same way for
    every strategy, from the cells of its last neighbour build (cells of >= 2h + skin; the particles have moved
    at most one update since, or less than skin / 2 with a skin).  gather and stencil keep no pair list, and a
    list strategy's own count is of its last build, with a skin of every pair within reach.  The per-pair
    figures of a record (ns per pair, neighbours, GFLOP/s) use the count of the state its configuration's
    simulations reached together, after their last batch (run_config; the record's pairs_step and
    pairs_state say which): a fixed count after the warm-up read 2 % from the list strategies' own after the 50
    batches of a 1e4 box (78.4 against 80.0 neighbours).  Configurations that ran different numbers of
    batches (the small-run rule, MIN_TIMED_S) count different states: compare their pairs_step."""
    L = sim._lists
    if L is None or sim.n == 0:
        return 0
    return sphcore.pairs.count_pairs(sim.x, sim.kind, L.ustart, L.nbr, L.nnb, L.nshift, sim.box, sim.periodic,
                                     sim.support, sim.threads_used)


def _builds(sim) -> int:
    """Neighbour builds (cell sorts, and pair lists for the list strategies) the simulation has made."""
    return int(sim._lists.builds) if sim._lists is not None else 0


def _record(scene, sim, strategy, precision, steps, repeat, pairs, tm, evals, wall, builds, peak, rss_peak):
    n = sim.n
    info = sim.info()
    total = tm["neighbour"] + tm["interaction"] + tm["update"]
    viscous = sim.consts["viscous"]
    return {
        "scene": scene.name, "dim": scene.dim, "n_particles": n, "n_pairs": int(pairs),
        "neighbours_per_particle": 2.0 * pairs / max(n, 1), "strategy": strategy, "precision": precision,
        "threads": sim.threads, "threads_used": sim.threads_used, "steps": steps, "evaluations": evals, "integrator": scene.run.integrator,
        "neighbour_s": tm["neighbour"], "interaction_s": tm["interaction"], "update_s": tm["update"],
        "total_s": total, "wall_s": wall,
        "ns_per_particle_step": 1e9 * total / max(n * steps, 1),
        "ns_per_particle_eval": 1e9 * total / max(n * evals, 1),
        "interaction_ns_per_particle_eval": 1e9 * tm["interaction"] / max(n * evals, 1),
        "neighbour_ns_per_particle_eval": 1e9 * tm["neighbour"] / max(n * evals, 1),
        "update_ns_per_particle_eval": 1e9 * tm["update"] / max(n * evals, 1),
        "ns_per_pair": 1e9 * tm["interaction"] / max(pairs * evals, 1),
        "gflops": FLOP_PER_PAIR[viscous] * pairs * evals / max(tm["interaction"], 1e-12) / 1e9,
        # tracemalloc high-water mark of one simulation at this precision and thread count
        "peak_bytes_per_particle": peak / max(n, 1),
        # the process's peak RSS over building and stepping this one simulation alone (run_config, _memory_alone;
        # reset before it) above the RSS before it: counts the C-level buffers too; at small N, where arrays
        # come from malloc's heap rather than their own pages, it can read low
        "rss_peak_bytes_per_particle": rss_peak / max(n, 1),
        # the builds of the batch the record times (was the count over the warm-up and every batch: 80 beside
        # steps 3)
        "viscous": viscous, "list_builds": builds, "repeat": repeat,
        "simd": info["simd"], "simd_rows": info["simd_rows"],
    }


def add_efficiency(records):
    base = {}
    for r in records:
        if r["threads"] == 1:
            base[(r["scene"], r["dim"], r["n_particles"], r["strategy"], r["precision"])] = r
    for r in records:
        b = base.get((r["scene"], r["dim"], r["n_particles"], r["strategy"], r["precision"]))
        if b is not None:
            r["parallel_efficiency_interaction"] = b["interaction_s"] / (r["threads"] * r["interaction_s"])
            r["parallel_efficiency_total"] = b["total_s"] / (r["threads"] * r["total_s"])


def add_precision_speedup(records):
    """float32 records get float32_speedup_interaction: the float64 interaction time of the same
    configuration (scene, dim, N, strategy, threads; measured in the same sweep) over theirs."""
    f64 = {(r["scene"], r["dim"], r["n_particles"], r["strategy"], r["threads"]): r
           for r in records if r["precision"] == "float64"}
    for r in records:
        b = f64.get((r["scene"], r["dim"], r["n_particles"], r["strategy"], r["threads"]))
        if r["precision"] == "float32" and b is not None and r["interaction_s"] > 0:
            r["float32_speedup_interaction"] = b["interaction_s"] / r["interaction_s"]


def print_precision_speedup(records, file=sys.stdout):
    rows = [r for r in records if "float32_speedup_interaction" in r]
    if rows:
        print("float32 vs float64, interaction time ratio (same round, the precisions' batches interleaved):", file=file)
        for r in rows:
            print(f"  {r['scene']} {r['dim']}D N={r['n_particles']} {r['strategy']} T={r['threads']}: "
                  f"{r['float32_speedup_interaction']:.2f}x", file=file)


def print_table(records, file=sys.stdout):
    cols = [("scene", "{:<12}"), ("dim", "{:>3}"), ("n_particles", "{:>9}"), ("strategy", "{:<8}"),
            ("precision", "{:<7}"), ("threads", "{:>2}"), ("neighbour_ns_per_particle_eval", "{:>8.0f}"),
            ("interaction_ns_per_particle_eval", "{:>8.0f}"), ("update_ns_per_particle_eval", "{:>8.0f}"),
            ("ns_per_particle_step", "{:>9.0f}"),
            ("ns_per_pair", "{:>6.1f}"), ("neighbours_per_particle", "{:>5.1f}"), ("gflops", "{:>6.2f}"),
            ("parallel_efficiency_interaction", "{:>5}"), ("peak_bytes_per_particle", "{:>7.0f}")]
    heads = ["scene", "dim", "N", "strategy", "prec", "T", "nb ns/pe", "int ns/pe", "upd ns/pe", "ns/p-step", "ns/pr",
             "nbrs", "GF/s", "eff", "B/part"]
    rows = []
    for r in records:
        out = []
        for (k, fmt) in cols:
            v = r.get(k)
            if k == "parallel_efficiency_interaction":   # (! above 1.05: the host's speed changed between
                # the batches; ? below 0.5: a loaded host?  A T = 1 row is its own reference: '-', not 1.00)
                out.append("-" if v is None or r.get("threads") == 1 else f"{v:.2f}" + _eff_mark(v))
            elif k == "precision":
                out.append(fmt.format(v.replace("float", "f")).strip())
            elif v is None:
                out.append("-")
            else:
                out.append(fmt.format(v).strip())
        rows.append(out)
    # each column as wide as its widest cell or heading; text left-aligned, numbers right-aligned
    widths = [max([len(h)] + [len(row[c]) for row in rows]) for c, h in enumerate(heads)]
    left = [fmt.startswith("{:<") for (_, fmt) in cols]
    line = lambda cells: "  ".join(x.ljust(w) if lft else x.rjust(w)
                                   for x, w, lft in zip(cells, widths, left)).rstrip()
    print(line(heads), file=file)
    for row in rows:
        print(line(row), file=file)
    print("(nb / int / upd ns/pe: neighbour / interaction / update ns per particle per force evaluation; eff: "
          "parallel efficiency of the interaction vs 1 thread;\n ns/pr, nbrs, GF/s: from one pair count per "
          "configuration, of the state its simulations reached after their last batch: pairs_step in --json)",
          file=file)
    effs = [r["parallel_efficiency_interaction"] for r in records
            if r.get("threads") != 1 and r.get("parallel_efficiency_interaction") is not None]
    if any(v > EFF_HIGH for v in effs):
        print("(eff!: above 1, so the machine's speed changed between the batches -- another process, a clock "
              "change: rerun with more --repeat or --sweep-rounds)", file=file)
    if any(v < EFF_LOW for v in effs):
        print(f"(eff?: below {EFF_LOW:g}: a loaded host? other processes on the cores stall every parallel region "
              f"(see the load average above; OMP_WAIT_POLICY=passive, fewer --threads, or rerun when idle)", file=file)


#: parallel efficiencies the table flags: above EFF_HIGH the host's speed changed between the batches, below
#: EFF_LOW other processes likely held the cores (0.22-0.69 appeared under load with no word)
EFF_HIGH, EFF_LOW = 1.05, 0.5


def _eff_mark(v) -> str:
    return "!" if v > EFF_HIGH else "?" if v < EFF_LOW else ""


# ----------------------------------------------------------------------------- yardstick side by side
def _run_yardstick(binary, lattice, threads, reps, dump=None):
    mask = 1 + 8 + 16 + 32 + 128
    cmd = [binary, "-l", str(lattice), "-t", str(threads), "-r", str(reps), "-v", str(mask)]
    out = subprocess.run(cmd + (["-dump", dump] if dump else []), capture_output=True, text=True, check=True).stdout
    ys, build = {}, "?"
    for line in out.splitlines():
        if line.startswith("RESULT,"):
            f = line.split(",")
            build = f[2]
            if YS_PRECISION.get(f[1], f[1]) != YS_WANT[0]:
                raise YardstickError(f"--yardstick {binary}: a {f[1]} build, but the run is {YS_WANT[0]}: pick "
                                     f"the {'_d_' if YS_WANT[0] == 'float64' else '_f_'} build (or --precision)")
            # the fastest repetition (min_s): the host's speed drifts, and slowdowns are one-sided
            ys[f[5]] = {"median_s": float(f[6]), "min_s": float(f[7]), "ns_per_particle": 1e9 * float(f[7]) / int(f[3]),
                        "median_ns_per_particle": float(f[9]), "pairs": int(f[12])}
    return ys, build


class YardstickError(ValueError):
    """A yardstick binary that does not fit the run (another precision, no input dump)."""


YS_PRECISION = {"double": "float64", "float": "float32"}
YS_WANT = ["float64"]    # the precision the current yardstick comparison runs in


def yardstick(binaries, lattice, threads, reps, precision, rounds=3):
    """Run the C yardstick(s), dump the input, time sphcore's modules on that identical input.
    The machine's speed drifts (shared host): yardstick and sphcore runs alternate for `rounds`
    rounds and every figure, on both sides, is the fastest repetition over all rounds, so the
    ratios compare like with like."""
    import shutil

    YS_WANT[0] = precision
    tmp = tempfile.mkdtemp()
    prefix = os.path.join(tmp, "ys")
    try:
        _run_yardstick(binaries[0], lattice, threads, 1, dump=prefix)
        meta = {}
        try:
            with open(prefix + ".txt") as fh:
                for line in fh:
                    if "=" in line:
                        k, v = line.split("=", 1)
                        meta[k.strip()] = v.strip()
            n = int(meta["n"])
            # the dump is float64 whatever the run's precision ("bin_float64 = x y z ...")
            raw = np.fromfile(prefix + ".bin", dtype=np.float64, count=13 * n).reshape(13, n)
        except (OSError, KeyError, ValueError):
            raise YardstickError(f"--yardstick {binaries[0]}: wrote no input dump ({prefix}.txt/.bin): not the "
                                 f"yardstick of ../shared/yardstick?") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    x = raw[0:3].T.astype(np.float64)
    v = raw[3:6].T.astype(np.float64)
    rho, m, mu = raw[6].astype(np.float64), raw[7].astype(np.float64), raw[8].astype(np.float64)
    ref_a = raw[9:12].T.astype(np.float64)
    h = float(meta["h"])
    L = float(meta["dx"]) * lattice
    g = [float(s) for s in meta["g"].split()]
    scene = from_arrays(x, v=v, rho=rho, mass=m, h=h, domain=([0.0] * 3, [L] * 3), c0=float(meta["c0"]),
                        rho0=float(meta["rho0"]), viscosity=mu, gravity=g, precision=precision)
    best_isa = sphcore.interaction.stencil_isa()
    res = {"yardsticks": {}, "n": n, "stencil_isa": best_isa, "rounds": rounds}
    # the cell walk (list build, stencil) picks its instruction set at run time; compare like with like:
    # the generic variant against the portable yardstick build, the best one against -march=native
    variants = _yardstick_variants()
    res["row_isa"] = sphcore.interaction.row_isa()
    sims = {}
    for strategy, isa in variants:
        sim = sphcore.Simulation(scene, strategy=strategy, precision=precision, threads=threads)
        if isa is not None and isa.startswith("rows="):
            sim.row_isa = isa[len("rows="):]
        else:
            sim.stencil_isa = isa
        a, _ = sim.evaluate()
        order = np.argsort(sim.state.id)
        key = strategy if isa is None else f"{strategy}/{isa}"
        sims[key] = sim
        res[key] = {"max_rel_diff_vs_yardstick": float(np.abs(a[order] - ref_a).max() / np.abs(ref_a).max()),
                    "pairs": pairs_in_range(sim), "neighbour_ns_per_particle": np.inf, "interaction_ns_per_particle": np.inf}
    for _ in range(rounds):
        for binary in binaries:
            ys, build = _run_yardstick(binary, lattice, threads, reps)
            cur = res["yardsticks"].setdefault(binary, {"build": build, "variants": {}})["variants"]
            for k, val in ys.items():
                if k not in cur or val["ns_per_particle"] < cur[k]["ns_per_particle"]:
                    cur[k] = val
        for key, sim in sims.items():
            nb, it = [], []
            for _ in range(reps):
                sim._lists = None
                tm = {k: 0.0 for k in sphcore.simulation.MODULES}
                sim._evaluate_rates(tm)
                nb.append(tm["neighbour"])
                it.append(tm["interaction"])
            r = res[key]
            # fastest repetition of each module, over all rounds (like the yardstick's min_s)
            r["neighbour_ns_per_particle"] = min(r["neighbour_ns_per_particle"], 1e9 * min(nb) / n)
            r["interaction_ns_per_particle"] = min(r["interaction_ns_per_particle"], 1e9 * min(it) / n)
    return res


def print_yardstick(res, file=sys.stdout):
    print(f"side by side on the yardstick's own input (N = {res['n']}), ns per particle, fastest repetition "
          f"over {res['rounds']} alternating rounds:", file=file)
    keys = [k for k in res if k in STRATEGIES or "/" in k]
    for s in keys:
        r = res[s]
        label = (f"stencil ({res['stencil_isa']})" if s == "stencil" else
                 f"reftable ({res['row_isa']} rows)" if s == "reftable" and res["row_isa"] != res["stencil_isa"]
                 else s)
        print(f"  sphcore   {label:<22} neighbour {r['neighbour_ns_per_particle']:8.1f}  interaction "
              f"{r['interaction_ns_per_particle']:8.1f}  (max rel diff vs yardstick forces {r['max_rel_diff_vs_yardstick']:.1e})",
              file=file)

    def total(k):
        return res[k]["neighbour_ns_per_particle"] + res[k]["interaction_ns_per_particle"]

    res["ratios"] = {}
    for binary, yb in res["yardsticks"].items():
        ys, build = yb["variants"], yb["build"]
        print(f"  yardstick {os.path.basename(binary)} (build {build}):", file=file)
        for k, v in ys.items():
            print(f"    {k:<16} {v['ns_per_particle']:8.1f}", file=file)
        rat = {}
        # like with like: against a portable build, sphcore's cell walk runs its generic variant
        portable = build != "native" and res["stencil_isa"] != "generic"
        ref = "reftable/generic" if portable else "reftable"
        if "B-half-ref" in ys:
            rat["reftable_interaction/B-half-ref"] = res[ref]["interaction_ns_per_particle"] / ys["B-half-ref"]["ns_per_particle"]
        if "B-list-build" in ys:
            rat["reftable_neighbour/B-list-build"] = res[ref]["neighbour_ns_per_particle"] / ys["B-list-build"]["ns_per_particle"]
        best_ys = min(v["ns_per_particle"] for k, v in ys.items() if k.startswith("C"))
        if portable:
            pool = [k for k in keys if k.endswith("/generic") or k == "gather"]
        else:
            pool = [k for k in keys if "/" not in k]
        fastest = min(pool, key=total)
        rat["fastest/best-C"] = total(fastest) / best_ys
        rat["fastest"] = fastest
        for k, v in rat.items():
            print(f"    ratio {k} = {v:.2f}" if not isinstance(v, str) else f"    fastest sphcore: {v}", file=file)
        res["ratios"][binary] = rat


# ----------------------------------------------------------------------------- PySPH side by side
# PySPH's own 3D dam break example (SPHERIC test 2: dx 0.02, h = 1.3 dx, 143,051 particles), run twice with
# --max-steps; the difference of the two run times over the difference of the steps is the time a step
# takes, with the set-up, the code generation and the first steps' warm-up cancelled.  The example
# integrates with EPEC (PySPH's EPECIntegrator: evaluate, predict, evaluate, correct), so a step is two
# acceleration evaluations, each with its neighbour update.
PYSPH_STEPS = (10, 50)
PYSPH_EVALUATIONS_PER_STEP = 2
PYSPH_DX = 0.02      # the example's own spacing and smoothing length, passed to it explicitly
PYSPH_HDX = 1.3


class PySPHError(ValueError):
    """A --pysph command that is not PySPH's `pysph` (no run time or particle count in its output)."""


def _run_pysph(exe, dx, threads, steps, workdir):
    """One run of PySPH's dam_break_3d at `dx` on `threads` OpenMP threads: (run seconds, particles)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    cmd = [exe, "run", "dam_break_3d", "--openmp", "--dx", repr(float(dx)), "--hdx", repr(PYSPH_HDX),
           "--max-steps", str(steps), "--disable-output", "-d", workdir]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True).stdout
    took = re.search(r"Run took:\s*([0-9.eE+-]+)\s*secs", out)
    total = re.search(r"Total:\s*([0-9]+)", out)
    if not took or not total:
        raise PySPHError(f"--pysph {exe}: printed no 'Run took: ... secs' and 'Total: N' lines: not PySPH's "
                         f"pysph command?")
    return float(took.group(1)), int(total.group(1))


def pysph_study(exe, scene, strategies, threads, steps, repeat, rounds, dx=PYSPH_DX, res=None):
    """PySPH's 3D dam break beside sphcore's (float64, `threads` threads each), alternating for `rounds`
    rounds; every figure is the fastest round's.  ns per particle per acceleration evaluation: PySPH's from
    the two runs' difference (PYSPH_STEPS), sphcore's the whole step (neighbour + interaction + update; the
    bench integrates with one evaluation a step).  `res` (a dict, filled in place) holds what the rounds
    so far measured, so an interrupted study keeps them."""
    res = {} if res is None else res
    res.update(pysph={"command": exe, "example": "dam_break_3d", "dx": dx, "hdx": PYSPH_HDX, "steps": list(PYSPH_STEPS),
                      "evaluations_per_step": PYSPH_EVALUATIONS_PER_STEP, "ns_per_particle_eval": math.inf,
                      "rounds": []},
               sphcore={}, threads=threads, rounds=0)
    short, long_ = PYSPH_STEPS
    tmp = tempfile.mkdtemp()
    try:
        for _ in range(rounds):
            runs = [_run_pysph(exe, dx, threads, s, os.path.join(tmp, str(s))) for s in PYSPH_STEPS]
            n_py = runs[1][1]
            ns = 1e9 * (runs[1][0] - runs[0][0]) / ((long_ - short) * PYSPH_EVALUATIONS_PER_STEP * n_py)
            res["pysph"]["rounds"].append({"run_s": [r[0] for r in runs], "ns_per_particle_eval": ns})
            res["pysph"]["n_particles"] = n_py
            if ns > 0:                      # (a run slowed by the host more than the step difference: no figure)
                res["pysph"]["ns_per_particle_eval"] = min(res["pysph"]["ns_per_particle_eval"], ns)
            py = res["pysph"]["ns_per_particle_eval"]
            for strategy in strategies:
                rec = run_config(scene, strategy, "float64", threads, steps, repeat=repeat)
                cur = res["sphcore"].get(strategy)
                if cur is None or rec["ns_per_particle_eval"] < cur["ns_per_particle_eval"]:
                    res["sphcore"][strategy] = cur = rec
                cur["speedup_vs_pysph"] = py / cur["ns_per_particle_eval"] if math.isfinite(py) else None
            res["rounds"] += 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


def print_pysph(res, file=sys.stdout):
    p = res["pysph"]
    print(f"side by side with PySPH's {p['example']} (dx {p['dx']:g}, h = {p['hdx']:g} dx, {p['evaluations_per_step']} "
          f"evaluations a step), float64, {res['threads']} thread(s), ns per particle per evaluation, fastest of "
          f"{res['rounds']} alternating round(s):", file=file)
    shown = f"{p['ns_per_particle_eval']:8.1f}" if math.isfinite(p["ns_per_particle_eval"]) else "     n/a"
    print(f"  PySPH            N = {p.get('n_particles', 0):>8}  {shown}  (steps {p['steps'][0]} and "
          f"{p['steps'][1]}, the difference timed)", file=file)
    for strategy, rec in res["sphcore"].items():
        sp = rec["speedup_vs_pysph"]
        print(f"  sphcore {strategy:<8} N = {rec['n_particles']:>8}  {rec['ns_per_particle_eval']:8.1f}  "
              + (f"{sp:.1f}x PySPH" if sp is not None else "(no PySPH figure)"), file=file)


# ----------------------------------------------------------------------------- list reuse
def reuse_study(scene, threads, steps, skins=(0.0, 0.1, 0.2, 0.4), strategy="reftable", precision="float64",
                rows=None, rounds=1):
    """One row per skin: the timed steps' list builds, evaluations and module times (the set-up evaluation
    and the force check after them excluded), the saving of the step time against skin 0, and the largest
    force difference against an exact-cutoff list on the final state.  Rows are appended to `rows`.

    `rounds` (--sweep-rounds): the skins run again, interleaved, each time from the set-up, and each row keeps
    its fastest round (one unrepeated run each read +32 %, -605 %, +22 % for three skins of a small box); the
    force check is the first round's (the same steps give the same state).  Its `rounds` field says how many."""
    rows = [] if rows is None else rows
    mine = {}
    for rnd in range(max(1, rounds)):
        for skin in skins:
            sc = scene.with_run(skin=skin)
            sim = sphcore.Simulation(sc, strategy=strategy, precision=precision, threads=threads)
            sim.step(1)                      # set-up: the first build and evaluation are not timed
            b0 = sim._lists.builds if sim._lists is not None else 0
            e0, t_0 = sim.evaluations, dict(sim.timings)
            t0 = time.perf_counter()
            sim.step(steps)
            wall = time.perf_counter() - t0
            builds, evals = (sim._lists.builds if sim._lists is not None else 0) - b0, sim.evaluations - e0
            tm = {k: sim.timings[k] - t_0[k] for k in ("neighbour", "interaction", "update")}
            total = sum(tm.values())
            times = {"neighbour_s": tm["neighbour"], "interaction_s": tm["interaction"], "update_s": tm["update"],
                     "total_s": total, "wall_s": wall, "ns_per_particle_step": 1e9 * total / max(sim.n * steps, 1)}
            if skin in mine:                 # a later round: the fastest counts
                row = mine[skin]
                row["rounds"] = rnd + 1
                if total < row["total_s"]:
                    row.update(times, builds=builds, evaluations=evals)
                continue
            pairs = None if strategy in ("gather", "stencil") else sim.n_pairs
            a_list, d_list = sim.evaluate()
            # the same state with an exact-cutoff list: forces must match to rounding
            exact = sphcore.Simulation(sc.with_run(skin=0.0), strategy=strategy, precision=precision, threads=threads)
            exact.restore_state(*_state_without_list(sim))
            a_ex, d_ex = exact.evaluate()
            oa, ob = np.argsort(sim.state.id), np.argsort(exact.state.id)
            diff = max(float(np.abs(a_list[oa] - a_ex[ob]).max() / max(np.abs(a_ex).max(), 1e-300)),
                       float(np.abs(d_list[oa] - d_ex[ob]).max() / max(np.abs(d_ex).max(), 1e-300)))
            del exact
            mine[skin] = row = {"scene": scene.name, "dim": scene.dim, "n_particles": sim.n, "strategy": strategy,
                                "precision": precision, "threads": sim.threads, "steps": steps, "skin": skin,
                                "builds": builds, "evaluations": evals, **times, "saving_vs_skin0": 0.0,
                                "n_pairs": pairs, "force_rel_diff_vs_exact_cutoff": diff,
                                "forces_match": diff <= REUSE_TOLERANCE[precision], "rounds": 1}
            rows.append(row)
            del sim
        base = mine[skins[0]]["total_s"]     # (after every round: an interrupted study's rows are whole)
        for row in mine.values():
            row["saving_vs_skin0"] = 1.0 - row["total_s"] / base if base > 0 else 0.0
    return rows


def _secs(x: float) -> str:
    """A module time for the --reuse table: 3 significant digits (3 decimals showed a small run as 0.000)."""
    return f"{x:.3g}" if x < 1 else f"{x:.3f}"


#: the list-reuse check: dv/dt and drho/dt on the reused list against an exact-cutoff list, the largest
#: difference relative to the largest value (the pairs are the same; only their summation order differs)
REUSE_TOLERANCE = {"float64": 1e-10, "float32": 1e-4}


def _state_without_list(sim):
    arrays, attrs = sim.checkpoint_state()
    arrays.pop("x_built", None)
    return arrays, attrs


# ----------------------------------------------------------------------------- physics switches
PHYSICS_CASES = [("periodic_box", "inviscid periodic", dict(viscosity=0.0)),
                 ("periodic_box", "viscous periodic", dict(viscosity=1e-3)),
                 ("dam_break", "dam break inviscid", dict(viscosity=0.0)),
                 ("dam_break", "dam break viscous", dict(viscosity=1e-3)),
                 ("dam_break", "dam break Adami walls", dict(viscosity=0.0, physics={"wall_model": "adami"}))]


def physics_study(scenes, threads, steps, strategies=("reftable", "stencil"), repeat=1, precision="float64",
                  into=None):
    """scenes: {label: Scene} of PHYSICS_CASES (built and validated by the caller).  The rows go into
    ``into`` (a list) as they are measured, so an interrupted study keeps them."""
    rows = [] if into is None else into
    for strategy in strategies:
        for _, label, _ in PHYSICS_CASES:
            rows.append({"case": f"{label} ({strategy})", **run_config(scenes[label], strategy, precision, threads,
                                                                       steps, repeat=repeat)})
    return rows


# ----------------------------------------------------------------------------- accuracy trade
def trade_study(threads, quick=False, into=None):
    """Error against exact or fine references vs wall time; see sphcore.tradeoff for the cases (the rows go
    into ``into`` as they are measured).  A run's CompressibilityWarning (filtered for the rest of the bench:
    the sweep lowers c0 on purpose) is recorded on its row (compressibility_warning), so the row is flagged
    (_not_accuracy); other warnings are shown as before."""
    from sphcore import tradeoff

    rows = [] if into is None else into
    seen = []          # (index of the row the run will append, message)
    with warnings.catch_warnings():
        warnings.simplefilter("always", sphcore.CompressibilityWarning)
        show = warnings.showwarning

        def hook(message, category, *a, **kw):
            if issubclass(category, sphcore.CompressibilityWarning):
                seen.append((len(rows), str(message)))
            else:
                show(message, category, *a, **kw)

        warnings.showwarning = hook
        try:
            return tradeoff.sweep(threads=threads, quick=quick, into=rows)
        finally:     # (a warning raised during a run belongs to the row it appends next)
            for i, msg in seen:
                if i < len(rows):
                    rows[i].setdefault("compressibility_warning", msg)


#: the rows docs/BENCHMARKS.md section 6 shows of a --trade run, per case: groups of knobs, one table row each
TRADE_DOC_ROWS = (
    ("couette 2D (L2 vs exact)", "Couette", (("baseline",), ("n=8", "n=32"), ("h/dx=1.1", "h/dx=1.7"),
                                             ("float32", "skin=0.2", "stencil strategy"))),
    ("poiseuille 2D (L2 vs exact)", "Poiseuille", (("baseline", "n=32", "h/dx=1.1", "skin=0.2"),)),
    ("dam break 2D (front vs fine run)", "dam break", (("baseline", "dx=0.025", "h/dx=1.7"),
                                                       ("cfl=0.1", "cfl=0.4", "pec integrator"),
                                                       ("c0 x5", "c0 x20", "skin=0.2", "float32"),
                                                       ("stencil strategy", "stencil + skin=0.2"),
                                                       ("delta-SPH 0.1",))),
    ("periodic box 2D (energy drift)", "energy drift", (("baseline", "cfl=0.1", "cfl=0.4"),
                                                        ("pec integrator", "float32", "skin=0.2", "stencil strategy"),
                                                        ("n=10", "n=40", "h/dx=1.1", "h/dx=1.7", "c0 x0.5", "c0 x2"))),
)


def trade_doc_table(rows) -> str:
    """docs/BENCHMARKS.md section 6's table, from a --trade run's rows (its JSON): the doc is written from the
    record, never copied by hand (a test holds the two equal)."""
    by = {(r["case"], r["label"]): r for r in rows}
    out = ["| case | knob | wall s | error | dam break: front vs Martin & Moyce |", "|---|---|---:|---:|---:|"]
    for case, name, groups in TRADE_DOC_ROWS:
        for labels in groups:
            rs = [by[case, lab] for lab in labels if (case, lab) in by]
            if not rs:
                continue
            knobs = " / ".join(r["label"] + (" (knee)" if r.get("knee") else "") for r in rs)
            vs = [r.get("front_vs_experiment") for r in rs]
            walls = " / ".join(f"{r['wall_s']:.2f}" for r in rs)
            errors = " / ".join(f"{r['error']:.1e}" for r in rs)
            fronts = " / ".join(f"{v:+.1%}" for v in vs if v is not None)
            out.append(f"| {name} | {knobs} | {walls} | {errors} | {fronts} |")
    return "\n".join(out)


def pareto(points, rtol=1e-6):
    """Indices of the non-dominated (time, error) points, by increasing time.  Errors within rtol of each
    other count as equal (runs whose answers differ in the last digits: the faster one dominates)."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best * (1 - rtol):
            front.append(i)
            best = points[i][1]
    return front


def knee(points, front):
    """The Pareto point farthest from the chord joining the front's ends in log-log space (front: indices from
    the fastest to the most accurate).  A front of one or two points has no bend: its most accurate point; if
    every interior point lies on the chord, the first of the farthest (the fastest).  A time or an error of 0
    counts as the smallest positive float (its log is finite)."""
    if len(front) < 3:
        return front[-1] if front else None
    p = np.log10(np.maximum(np.array([points[i] for i in front], dtype=float), np.finfo(float).tiny))
    a, b = p[0], p[-1]
    u, w = b - a, p - a
    d = np.abs(u[0] * w[:, 1] - u[1] * w[:, 0]) / max(np.linalg.norm(u), 1e-300)
    return front[int(np.argmax(d))]


# ----------------------------------------------------------------------------- main


JSON_LAYOUT = """\
JSON layout (--json): "machine" (cpu, nproc, python, sphcore, build, omp_wait_policy, omp_num_threads,
loadavg_start, loadavg_end), "command" (as invoked), and the rows under one key per study:
  the sweep   "records": one per configuration (scene, dim, n_particles, n_pairs, strategy, precision,
              threads, steps, neighbour_s, interaction_s, update_s, total_s, ns_per_particle_step,
              peak_bytes_per_particle, rss_peak_bytes_per_particle, pairs_step, pairs_state, ...);
              "failed" for the configurations that could not run
  --physics   "physics": the sweep's record fields plus "case", one per case and strategy ("records" is [])
  --pysph     "pysph": {"pysph": PySPH's runs, "sphcore": {strategy: a sweep record + speedup_vs_pysph}}
  --reuse     "reuse": one per strategy and skin: scene, dim, n_particles, strategy, precision, threads,
              steps, skin, builds, evaluations, neighbour_s, interaction_s, update_s, total_s, wall_s,
              ns_per_particle_step, saving_vs_skin0, n_pairs, force_rel_diff_vs_exact_cutoff, forces_match,
              rounds (no memory figures)
  --trade     "trade": one per run: case, label, wall_s, error, steps, n_particles, precision,
              front_vs_experiment (dam break), pareto, knee, not_accuracy (why its error is none, or null),
              wall_noisy, compressibility_warning (when it got one)
  --yardstick "yardstick": one per precision and thread count: n, rounds, yardsticks (per binary: build,
              variants), per sphcore variant neighbour/interaction_ns_per_particle, pairs and
              max_rel_diff_vs_yardstick, ratios
"""


class _Parser(argparse.ArgumentParser):
    """Bad input: one line naming the option and its limit, exit code 2, before anything runs."""

    def error(self, message):
        self.exit(2, f"bench: error: {message} (see {self.prog} --help)\n")


#: the defaults of the options a study may refuse: None in the parser, so "given" means typed (a study that
#: would ignore an option refuses it by name, and a typed value equal to the default is no exception)
OPTION_DEFAULTS = {"dim": "3", "strategies": "all", "precision": "float64,float32", "steps": "3", "repeat": "3",
                   "integrator": "pec", "sweep_rounds": "1", "rounds": "3", "reps": "5", "lattice": "47"}
#: the whole-number options (e-notation accepted, like --n: 1e3) and their upper limits
WHOLE_OPTIONS = {"steps": 10 ** 9, "repeat": 10 ** 6, "rounds": 10 ** 6, "sweep_rounds": 10 ** 6, "reps": 10 ** 6,
                 "lattice": None}
#: the yardstick lattice's largest side: lattice^3 particles within sphcore's particle limit
MAX_LATTICE = int(round(DEFAULT_MAX_PARTICLES ** (1.0 / 3.0)))
while MAX_LATTICE ** 3 > DEFAULT_MAX_PARTICLES:
    MAX_LATTICE -= 1
#: the options a study would take and silently ignore: refused by name (the sweep's own knobs)
IGNORED_BY = {
    "yardstick": (("scene", "dim", "n", "strategies", "steps", "repeat", "integrator", "sweep_rounds"),
                  "--yardstick times the yardstick's own input (it takes --lattice, --reps, --rounds, --threads, "
                  "--precision, --json)"),
    "pysph": (("sweep_rounds",), "--pysph alternates --rounds rounds"),
    "reuse": (("repeat",), "--reuse times each skin's --steps once a round from the same start (a second batch would "
                           "start from another state); give --sweep-rounds for the best of several rounds"),
}
#: the studies that run one thread count
ONE_THREAD_COUNT = ("reuse", "physics", "trade", "pysph")


def _options(ap, args, nproc):
    """Every list option parsed and checked up front, so a long sweep never stops on a typo."""

    def names(opt, text, allowed):
        got = [x.strip() for x in text.split(",") if x.strip()]
        if not got:
            ap.error(f"{opt}: empty list")
        for x in got:
            if x not in allowed:
                ap.error(f"{opt} {x!r}: must be one of {', '.join(allowed)}")
        return list(dict.fromkeys(got))      # each once (a repeat would be run and tabled twice)

    def ints(opt, text, lo, hi, what=""):
        got = []
        for x in (t.strip() for t in text.split(",")):
            if not x:
                continue
            try:
                v = float(x)
            except ValueError:
                ap.error(f"{opt} {x!r}: not a number")
            if not math.isfinite(v) or v != int(v):
                ap.error(f"{opt} {x}: must be a whole number")
            if not lo <= v <= hi:
                ap.error(f"{opt} {x}: must be in {lo}..{hi}{what}")
            got.append(int(v))
        if not got:
            ap.error(f"{opt}: empty list")
        return list(dict.fromkeys(got))

    given = {k for k in OPTION_DEFAULTS if getattr(args, k) is not None}
    for opt, hi in WHOLE_OPTIONS.items():       # (1e3 is a whole number, as --n takes it; was "invalid int value")
        flag = f"--{opt.replace('_', '-')}"
        text = getattr(args, opt) if getattr(args, opt) is not None else OPTION_DEFAULTS[opt]
        if not text.strip() or "," in text:
            ap.error(f"{flag} {text!r}: one whole number")
        try:
            v = float(text)
        except ValueError:
            ap.error(f"{flag} {text!r}: not a number")
        if not math.isfinite(v) or v != int(v):
            ap.error(f"{flag} {text}: must be a whole number")
        if v < 1:
            ap.error(f"{flag} {text}: must be >= 1")
        hi = MAX_LATTICE if opt == "lattice" else hi
        if v > hi:
            ap.error(f"{flag} {text}: must be <= {hi}" + (f" ({hi}^3 particles: sphcore's limit is "
                                                          f"{DEFAULT_MAX_PARTICLES:,})" if opt == "lattice" else ""))
        setattr(args, opt, int(v))
    for opt in ("dim", "strategies", "precision", "integrator"):
        if getattr(args, opt) is None:
            setattr(args, opt, OPTION_DEFAULTS[opt])
    modes = [m for m in ("yardstick", "pysph", "reuse", "physics", "trade") if getattr(args, m) not in (None, False)]
    if len(modes) > 1:
        ap.error(f"--{modes[0]} and --{modes[1]}: one study per run")
    for opt in ("yardstick", "pysph", "json", "plot", "threads"):
        if getattr(args, opt) is not None and not getattr(args, opt).strip():
            ap.error(f"--{opt}: empty value")
    if args.plot and not args.trade:
        ap.error("--plot: draws the --trade study's Pareto front; add --trade")
    if args.quick and args.n is not None and not args.trade:
        ap.error("--quick: runs N = 2000; drop --n (or --quick)")
    if args.trade:
        # the sweep runs its own cases (sphcore.tradeoff): these options were accepted and silently ignored
        for opt in ("scene", "dim", "n", "strategies", "precision", "steps", "repeat", "integrator", "sweep_rounds"):
            if opt in given or (opt in ("scene", "n") and getattr(args, opt) is not None):
                ap.error(f"--{opt.replace('_', '-')}: --trade sweeps its own cases and knobs (sphcore.tradeoff; "
                         f"it takes --threads, --quick, --json and --plot); drop --{opt.replace('_', '-')}")
    if args.physics and args.scene is not None:
        ap.error("--scene: --physics runs its own five cases (periodic box and dam break, with and without viscosity; the dam break with Adami walls)")
    # options a study would take and silently ignore (each was accepted)
    if args.quick and modes and modes[0] != "trade":
        ap.error(f"--quick: the smoke test of the sweep and of --trade; --{modes[0]} takes --n (drop --quick)")
    for opt, owners in (("lattice", ("yardstick",)), ("reps", ("yardstick",)), ("rounds", ("yardstick", "pysph"))):
        if opt in given and not any(getattr(args, m) for m in owners):
            whose = " and ".join("--" + m for m in owners) + (" studies'" if len(owners) > 1 else " study's")
            ap.error(f"--{opt}: sets the {whose} {opt}; add {' or '.join('--' + m for m in owners)}")
    if modes and modes[0] in IGNORED_BY:
        opts, why = IGNORED_BY[modes[0]]
        for opt in opts:
            if opt in given or (opt in ("scene", "n") and getattr(args, opt) is not None):
                ap.error(f"--{opt.replace('_', '-')}: {why}; drop --{opt.replace('_', '-')}")
    if args.integrator not in INTEGRATORS:
        ap.error(f"--integrator {args.integrator!r}: must be one of {', '.join(INTEGRATORS)}")
    o = argparse.Namespace(
        scenes=names("--scene", args.scene or ("dam_break" if args.pysph else "periodic_box"), SCENES),
        dims=ints("--dim", args.dim, 2, 3),
        # (--pysph: 52,000 fluid particles make 148,728 with the walls, against PySPH's 143,051; --reuse and
        # --physics run one count: the sweep's default list made them fail bare, blaming an --n not typed)
        ns=ints("--n", args.n or ("5.2e4" if args.pysph else "1e4" if args.reuse or args.physics else "1e4,1e5"),
                1, DEFAULT_MAX_PARTICLES),
        strategies=(list(STRATEGIES) if args.strategies == "all"
                    else names("--strategies", args.strategies, STRATEGIES)),
        precisions=names("--precision", args.precision, PRECISIONS),
        threads=(ints("--threads", args.threads, 1, nproc,
                      " (the threads available" + (f"; OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']})"
                                                   if os.environ.get("OMP_NUM_THREADS") else ")"))
                 if args.threads is not None else list(range(1, nproc + 1))),
        yardstick=[],
    )
    if modes and modes[0] in ONE_THREAD_COUNT and args.threads is not None and len(o.threads) > 1:
        # (it ran the last and tabled that alone)
        ap.error(f"--threads {args.threads}: --{modes[0]} runs one thread count; give one (default: {nproc}, "
                 f"the threads available)")
    for mode in ("reuse", "physics"):     # one configuration: the rest of a list was silently dropped
        if getattr(args, mode):
            for opt, got in (("--scene", o.scenes), ("--dim", o.dims), ("--n", o.ns)):
                if len(got) > 1:
                    what = {"--scene": "scene", "--dim": "dimension", "--n": "particle count"}[opt]
                    ap.error(f"{opt} {','.join(str(g) for g in got)}: --{mode} runs one {what}; give one")
    for name in (SCENES if args.physics else o.scenes):   # (the smallest --n named, not the builder's dx; no
        # 1.8-neighbour scene)
        for dim in o.dims:
            low = min_n(name, dim)
            for n in ([2000] if args.quick and not args.trade else o.ns):
                if n < low:
                    ap.error(f"--n {n}: the {dim}D {name}'s fluid column would be {_across(dim, n):.1f} particles "
                             f"across; the bench needs at least {DAM_BREAK_ACROSS} (a kernel support, 2h = 2.6 dx, "
                             f"and more than 2 neighbours a particle): --n >= {low}")
    if args.yardstick:
        for b in (x.strip() for x in args.yardstick.split(",")):
            if b and not (os.path.isfile(b) and os.access(b, os.X_OK)):
                ap.error(f"--yardstick {b}: not an executable file (build ../shared/yardstick first)")
            if b:
                o.yardstick.append(b)
        if not o.yardstick:
            ap.error("--yardstick: empty list")
        o.precisions = _yardstick_precisions(ap, o.yardstick, o.precisions, "precision" in given)
    if args.pysph_dx is not None:
        if not args.pysph:
            ap.error("--pysph-dx: sets the spacing of PySPH's dam break; add --pysph")
        if not (math.isfinite(args.pysph_dx) and args.pysph_dx > 0):
            ap.error(f"--pysph-dx {args.pysph_dx}: must be a finite spacing > 0")
    if args.pysph:
        if len(o.ns) > 1:
            ap.error(f"--pysph: one sphcore dam break at a time; --n {args.n} gives {len(o.ns)}")
        if not (os.path.isfile(args.pysph) and os.access(args.pysph, os.X_OK)):
            ap.error(f"--pysph {args.pysph}: not an executable file (PySPH's `pysph` command, e.g. "
                     f"a venv's bin/pysph)")
        if "float64" not in o.precisions:
            ap.error(f"--pysph: PySPH runs in float64, so the comparison does; --precision {args.precision} "
                     f"has no float64")
        if o.scenes != ["dam_break"] or o.dims != [3]:
            ap.error("--pysph: compares the 3D dam break; drop --scene / --dim (or give dam_break and 3)")
    from sphcore.cli import UsageError, _check_writable

    for opt in ("json", "plot"):
        if getattr(args, opt):
            try:
                _check_writable(f"--{opt}", getattr(args, opt), special=opt == "json")   # (JSON to a pipe)
            except UsageError as exc:
                ap.error(str(exc))
    from sphcore.io import _same_path   # (one file: the same inode, or the same real path if not yet made)

    if args.json:    # (the JSON replaced the PySPH command or yardstick binary it named, or the plot)
        for opt, paths in (("--plot", [args.plot] if args.plot else []), ("--pysph", [args.pysph] if args.pysph else []),
                           ("--yardstick", o.yardstick)):
            for p in paths:
                if _same_path(args.json, p):
                    ap.error(f"--json {args.json}: is the file {opt} names; write the records to another file")
    if args.plot:
        from sphcore.plot import check_image_path

        try:
            check_image_path(args.plot, "--plot")     # before the study runs (matplotlib takes the suffix)
        except ValueError as exc:
            ap.error(str(exc))
    if args.yardstick:
        n = args.lattice ** 3
        alive = _yardstick_variants()
        _check_memory(ap, f"--lattice {args.lattice}", n,
                      [(s, 3, o.precisions[0]) for s, _ in alive] + [("reftable", 3, o.precisions[0])],
                      f"the yardstick's {n:,} particles, {len(alive)} sphcore variants alive at once and the C "
                      f"yardstick's own", "give a smaller --lattice")
    return o


#: the dam break's fluid column at least this many particles across its width a (--n >= 2 x this^dim): --n 10
#: ran a 95-particle 2D scene with 1.8 neighbours a particle, --n 1 failed naming the builder's dx
DAM_BREAK_ACROSS = 4


def min_n(name: str, dim: int) -> int:
    """The smallest --n the bench takes for a scene (make_scene's rules): the dam break's column at least
    DAM_BREAK_ACROSS particles across (fluid a x 2a (x a): n = 2 across^dim); the periodic box rounds up to its
    6-a-side lattice itself."""
    return 2 * DAM_BREAK_ACROSS ** dim if name == "dam_break" else 1


def _across(dim: int, n: float) -> float:
    """Fluid particles across the dam break's column for --n n (a / dx of make_scene)."""
    return (n / 2.0) ** (1.0 / dim)


#: the memory a simulation takes, bytes per particle (float64, float32), by strategy and dimension: the
#: recorded peaks of docs/BENCHMARKS.md at >= 1e5 particles (tracemalloc; 3D periodic box, 80 neighbours:
#: reftable 1,424-1,479, gather 291-299, stencil 317-361, atomic 402, private 466; float32 1,036 / 186 / 196 /
#: 298 / 330; 2D reftable 582, gather 291, stencil 343; 2D atomic / private as 3D), before MEMORY_MARGIN
BYTES_PER_PARTICLE = {
    ("reftable", 3): (1480, 1040), ("atomic", 3): (410, 300), ("private", 3): (470, 330), ("gather", 3): (300, 190),
    ("stencil", 3): (360, 200),
    ("reftable", 2): (590, 450), ("atomic", 2): (410, 300), ("private", 2): (470, 330), ("gather", 2): (300, 230),
    ("stencil", 2): (350, 270),
}
#: what the RSS adds to those (C buffers, the heap's slack: 1.0-1.15x by the records' own rss_peak at 1e5-2e6)
MEMORY_MARGIN = 1.25


def bytes_per_particle(strategy: str, dim: int, precision: str) -> float:
    """The estimated RSS of one simulation per particle (BYTES_PER_PARTICLE x MEMORY_MARGIN)."""
    f64, f32 = BYTES_PER_PARTICLE[strategy, dim]
    return MEMORY_MARGIN * (f64 if precision == "float64" else f32)


def _mem_available():
    """MemAvailable of /proc/meminfo in bytes (what can be allocated without swapping), or None off Linux."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _check_memory(ap, opt, n, alive, what, fix):
    """Refuse (exit 2, before anything runs) a configuration whose estimated memory exceeds MemAvailable:
    `alive` lists the (strategy, dim, precision) of the simulations of n particles alive at once.  A 2e7
    particle box was accepted whatever the RAM, and on a host with no swap it risks the OOM killer."""
    avail = _mem_available()
    if avail is None:
        return
    need = sum(bytes_per_particle(s, d, p) for s, d, p in alive) * n
    if need > avail:
        ap.error(f"{opt}: needs ~{need / 1e9:.1f} GB ({what}; ~{need / max(n, 1) / len(alive):.0f} B a particle "
                 f"each), {avail / 1e9:.1f} GB available (MemAvailable): {fix}")


def _check_sweep_memory(ap, scenes, strategies, precisions, threads, alive_each=None, what=None):
    """_check_memory for every built scene: a configuration keeps one simulation per (precision, thread count)
    alive at once (run_config), of its largest strategy."""
    for (name, dim, n), sc in scenes.items():
        N = sc.estimated_particles()
        k = alive_each or len(precisions) * len(threads)
        worst = max(strategies, key=lambda s: max(bytes_per_particle(s, dim, p) for p in precisions))
        prec = max(precisions, key=lambda p: bytes_per_particle(worst, dim, p))
        _check_memory(ap, f"--n {n}", N, [(worst, dim, prec)] * k,
                      what or f"the {dim}D {name}'s {N:,} particles, {worst} {prec}, {k} simulation(s) alive at once "
                               f"({len(precisions)} precision(s) x {len(threads)} thread count(s))",
                      "give a smaller --n" + (" (or fewer --precision / --threads)" if k > 1 and alive_each is None else ""))


def _yardstick_precision(binary):
    """A yardstick build's precision ('float64' or 'float32'), from a tiny run's RESULT line (6^3 particles,
    milliseconds); None when it cannot tell (the full run then reports)."""
    try:
        out = subprocess.run([binary, "-l", "6", "-t", "1", "-r", "1", "-v", "8"], capture_output=True, text=True,
                             timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.splitlines():
        if line.startswith("RESULT,"):
            return YS_PRECISION.get(line.split(",")[1])
    return None


def _yardstick_precisions(ap, binaries, precisions, given):
    """The precisions a --yardstick run measures, checked against its builds before anything runs: a double
    build with the default float64,float32 measured every float64 thread count, then exited 2 on float32 and
    wrote no --json.  Not given: the builds' own (they must agree); given: each must be every build's."""
    have = {b: _yardstick_precision(b) for b in binaries}
    known = {p for p in have.values() if p is not None}
    if not given:
        if len(known) > 1:
            ap.error(f"--yardstick: {', '.join(f'{os.path.basename(b)} is {p}' for b, p in have.items() if p)}: "
                     f"give the builds of one precision (one run each)")
        return sorted(known) if known else precisions[:1]
    for b, p in have.items():
        bad = [q for q in precisions if p is not None and q != p]
        if bad:
            ap.error(f"--yardstick {b}: a {p} build, but --precision {','.join(precisions)} has {','.join(bad)}: "
                     f"pick the {'_d_' if bad[0] == 'float64' else '_f_'} build (or --precision {p})")
    return precisions


def _yardstick_variants():
    """The sphcore variants a --yardstick run times side by side, all alive at once: (strategy, instruction
    set or None) for every strategy, and on a CPU with a vector set above generic, the generic cell walks, the
    lower stencil sets and reftable's rows on the sets this CPU does not prefer for them."""
    isas = sphcore.interaction.STENCIL_ISAS
    best_isa = sphcore.interaction.stencil_isa()
    variants = [(s, None) for s in STRATEGIES]
    if best_isa != "generic":
        variants += [(s, "generic") for s in STRATEGIES if s != "gather"]
        variants += [("stencil", i) for i in isas[1: isas.index(best_isa)]]
        # reftable's rows on the vector sets this CPU does not prefer for them (row_isa(): AVX2 on AMD's
        # AVX-512 cores), beside the best cell walk: the measure of that rule
        variants += [("reftable", f"rows={i}") for i in isas[1: isas.index(best_isa) + 1]
                     if i != sphcore.interaction.row_isa()]
    return variants


def _scene_or_error(ap, name, dim, n, **kw):
    """make_scene, with a scene's validation error as one line naming the configuration."""
    from pydantic import ValidationError

    from sphcore.scene import validation_message

    try:
        return make_scene(name, dim, n, **kw)
    except ValidationError as exc:
        ap.error(f"--scene {name} --dim {dim} --n {n}: {validation_message(exc)}")
    except ValueError as exc:
        ap.error(f"--scene {name} --dim {dim} --n {n}: {exc}")


def main(argv=None):
    # `sphcore bench` runs this script with SPHCORE_BENCH_PROG set: its messages name that command
    ap = _Parser(prog=os.environ.get("SPHCORE_BENCH_PROG") or None, description=__doc__, epilog=JSON_LAYOUT,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=None, help="periodic_box | dam_break (comma list; default periodic_box)")
    ap.add_argument("--dim", default=None, help="dimensions, comma list (default 3)")
    ap.add_argument("--n", default=None, help="particle counts, comma list (default 1e4,1e5; --reuse and --physics "
                                              "1e4, --pysph 5.2e4; e.g. 1e4,1e5,2e6): the periodic box's particles "
                                              "(rounded to a lattice side, at least 6 per side), the dam break's "
                                              f"fluid particles (walls come on top; at least {DAM_BREAK_ACROSS} across "
                                              "its column: 32 in 2D, 128 in 3D).  A configuration whose estimated "
                                              "memory exceeds MemAvailable is refused before anything runs")
    ap.add_argument("--strategies", default=None,
                    help="comma list or 'all' (--pysph, --reuse, --physics: 'all' is reftable and stencil)")
    ap.add_argument("--threads", default=None, help="comma list (default 1..nproc); --reuse, --physics, --trade and "
                                                    "--pysph run one count (default: nproc)")
    ap.add_argument("--precision", default=None,
                    help="comma list (default float64,float32; --reuse, --physics: the first; --yardstick: the "
                         "builds' own)")
    ap.add_argument("--steps", default=None, help="timed steps per batch (default 3; 1e3 is a whole number)")
    ap.add_argument("--repeat", default=None,
                    help="(default 3) timed batches of --steps per configuration (the precisions and thread counts of one "
                         "configuration interleaved batch by batch); the fastest batch counts.  A small "
                         f"configuration takes more, until each simulation has been timed {MIN_TIMED_S:g} s "
                         f"(at most {MAX_BATCHES}); its records' 'repeat' says how many")
    ap.add_argument("--integrator", default=None, help="pec (1 evaluation/step, the default) or symplectic (2)")
    ap.add_argument("--json", default=None, help="write one record per configuration to this file (the studies' "
                                                 "rows: see the JSON layout below)")
    ap.add_argument("--yardstick", default=None,
                    help="built yardstick binaries, comma list (side-by-side run; e.g. the _x86-64 and _native builds)")
    ap.add_argument("--pysph", default=None,
                    help="PySPH's `pysph` command (e.g. a venv's bin/pysph): its dam_break_3d beside sphcore's 3D "
                         "dam break, float64, one --threads count, --rounds alternating rounds")
    ap.add_argument("--pysph-dx", type=float, default=None,
                    help="PySPH's dam_break_3d particle spacing (--pysph; default 0.02: 143,051 particles; sphcore's "
                         "side is --n, default 5.2e4 fluid particles, 148,728 with its walls)")
    ap.add_argument("--rounds", default=None,
                    help="alternating yardstick/sphcore (or PySPH/sphcore) rounds (best round counts; default 3)")
    ap.add_argument("--sweep-rounds", default=None,
                    help="(default 1) rounds over the whole configuration sweep (--physics: its cases, --reuse: "
                         "its skins), each configuration's fastest round counts "
                         "(the host's speed drifts over minutes: a sweep in increasing N would show the drift "
                         "as a trend in N)")
    ap.add_argument("--lattice", default=None, help=f"yardstick lattice side (default 47 -> 103,823 particles; at "
                                                    f"most {MAX_LATTICE})")
    ap.add_argument("--reps", default=None, help="yardstick repetitions per round (default 5)")
    ap.add_argument("--reuse", action="store_true", help="neighbour-list reuse study")
    ap.add_argument("--physics", action="store_true", help="inviscid vs viscous, walls vs periodic, dynamic vs Adami walls")
    ap.add_argument("--trade", action="store_true",
                    help="accuracy vs speed sweep over its own cases and knobs (sphcore.tradeoff); takes one --threads "
                         "count, --quick, --json, --plot.  The c0 rows of the dam break and the energy drift (and any "
                         "run below the WCSPH sound-speed rule) are flagged and kept out of the front and the knee")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: the sweep at N = 2000 (seconds); --trade with a quarter of each case's simulated "
                         "time (about 10 s on the recorded 2-core hosts; the full study about 30 s to a minute, "
                         "BENCHMARKS section 6)")
    ap.add_argument("--plot", default=None, help="PNG for the --trade Pareto plot")
    args = ap.parse_args(argv)

    nproc = sphcore.effective_threads(None)
    o = _options(ap, args, nproc)
    bad_simd = sphcore.build_info()["simd_env_error"]
    if bad_simd:                     # every configuration would refuse it: say so once
        ap.error(bad_simd)
    # the thread counts asked for are the ones measured: the library's small-run rule (fewer threads below
    # min_particles_per_thread particles each) would time N = 2,000 on one thread and table it as T = 2
    rule = sphcore.Simulation.min_particles_per_thread
    sphcore.Simulation.min_particles_per_thread = 0
    term = _sigterm_as_interrupt()
    try:
        return _main(ap, args, o, nproc, sys.argv[1:] if argv is None else list(argv))
    finally:
        sphcore.Simulation.min_particles_per_thread = rule
        if term is not None:
            signal.signal(signal.SIGTERM, term)


def _sigterm_as_interrupt():
    """SIGTERM (a batch scheduler's time limit) stops a study as Ctrl-C does, keeping what it measured: the
    sweep, --reuse and --physics died at once and wrote no JSON (a Simulation.run inside a study turns it
    into Cancelled itself).  Returns the handler to restore (None off the main thread)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    return signal.signal(signal.SIGTERM, interrupt)


def _command(argv) -> str:
    """The command as invoked: `sphcore bench ...` when run through it (SPHCORE_BENCH_PROG set; sys.argv[0] is
    then the script's path, which the field recorded), else the script as called; arguments shell-quoted."""
    import shlex

    prog = os.environ.get("SPHCORE_BENCH_PROG") or sys.argv[0]
    return " ".join([prog] + [shlex.quote(a) for a in argv])


def _loadavg():
    """The 1, 5 and 15 minute load averages (None where the OS has none): a loaded host's threads wait."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def _main(ap, args, o, nproc, argv=()) -> int:
    threads = o.threads
    # the host's state behind the timings: OpenMP's wait policy and the load change 2-thread times 3-8x (README)
    out = {"machine": {"cpu": cpu_model(), "nproc": os.cpu_count(), "python": platform.python_version(),
                       "sphcore": sphcore.__version__, "build": sphcore.build_info(),
                       "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                       "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "loadavg_start": _loadavg()},
           "command": _command(argv), "records": []}
    load = out["machine"]["loadavg_start"]
    print(f"sphcore {sphcore.__version__} on {out['machine']['cpu']} ({nproc} threads available), "
          f"OpenMP {'on' if sphcore.build_info()['openmp'] else 'off'}, OMP_WAIT_POLICY="
          f"{out['machine']['omp_wait_policy'] or '(unset)'}, load average "
          + ("n/a" if load is None else " / ".join(f"{x:.2f}" for x in load)))
    if load is not None and load[0] > 0.5:
        print(f"(the load average is {load[0]:.2f} before the run: other processes share the cores, so multi-thread "
              f"times can read slow; OMP_WAIT_POLICY=passive helps, README)")

    try:
        code = _study(ap, args, o, threads, out)
    except (KeyboardInterrupt, sphcore.Cancelled):   # (a study's Simulation.run turns SIGINT / SIGTERM into Cancelled)
        # Ctrl-C in a study: what it measured so far is kept in `out` (and written with --json)
        out["interrupted"] = True
        print("\nbench: interrupted; what was measured so far is kept", file=sys.stderr)
        code = 130
    out["machine"]["loadavg_end"] = _loadavg()
    if args.json:
        wrote = _write_json(out, args.json)
        code = code or wrote          # (an interrupted sweep keeps its 130, a failed check its 1)
    return code


def _finite_or_null(x):
    """The record tree with numpy scalars as Python numbers and inf / NaN as None."""
    if isinstance(x, dict):
        return {k: _finite_or_null(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, (list, tuple)):
        return [_finite_or_null(v) for v in x]
    if isinstance(x, (np.generic,)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _write_json(out, path) -> int:
    """--json, written at the end: a regular file (or a new one) atomically, through a temporary file beside
    it, so a failure leaves the old file whole; anything else (a device, a FIFO) directly.  When that fails (a
    full disk: /dev/full passes the check made before the sweep) the records go to a file in the temporary
    directory instead, named on stderr; exit code 1 either way."""
    # (to a terminal: no '}wrote' on one line); a non-finite number is null: JSON has no Infinity or NaN, and
    # strict parsers (jq, JavaScript) refused the file a failed PySPH run or a diverged trade run left
    text = json.dumps(_finite_or_null(out), indent=1, allow_nan=False) + "\n"
    try:
        if not os.path.lexists(path) or (os.path.isfile(path) and not os.path.islink(path)):
            tmp = f"{path}.{os.getpid()}.tmp"
            try:
                with open(tmp, "w") as f:
                    f.write(text)
                if os.path.exists(path):
                    shutil.copymode(path, tmp)        # (the file keeps its permissions)
                os.replace(tmp, path)
            finally:
                if os.path.exists(tmp):
                    os.remove(tmp)
        else:                 # a link (written through, kept), a FIFO, a device
            with open(path, "w") as f:
                f.write(text)
    except OSError as exc:
        why = f"--json {path}: cannot be written ({exc.strerror or exc})"
        try:
            fd, keep = tempfile.mkstemp(prefix="sphcore-bench-", suffix=".json")
            with os.fdopen(fd, "w") as f:
                f.write(text)
        except OSError as exc2:
            print(f"bench: error: {why}, nor a temporary file ({exc2.strerror or exc2}): the records are lost",
                  file=sys.stderr)
            return 1
        print(f"bench: error: {why}; the records are kept in {keep}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0


def _exited(opt, exc) -> str:
    """The one line for a measuring stick's command that failed: its exit code and its last word (stderr's
    last line, else stdout's)."""
    last = ((exc.stderr or "").strip() or (exc.stdout or "").strip()).splitlines()[-1:] or [""]
    code = f"{exc.returncode}"
    if exc.returncode < 0:      # (-11 said nothing: it is the signal that killed it)
        try:
            code += f" (killed by {signal.Signals(-exc.returncode).name})"
        except ValueError:
            code += f" (killed by signal {-exc.returncode})"
    return f"bench: error: {opt} {exc.cmd[0]}: exited with code {code}" + (f": {last[0]}" if last[0] else "")


def _study_strategies(args, o):
    """The strategies a --pysph / --reuse / --physics study runs: those --strategies names, or, left at 'all',
    `reftable` (the paper's method) and `stencil` (the fastest), not the whole set."""
    return list(STUDY_STRATEGIES) if args.strategies == "all" else o.strategies


def _study(ap, args, o, threads, out) -> int:
    if args.yardstick:
        for prec in o.precisions:
            for T in threads:
                try:
                    res = yardstick(o.yardstick, args.lattice, T, args.reps, prec, args.rounds)
                except subprocess.CalledProcessError as exc:
                    print(_exited("--yardstick", exc), file=sys.stderr)
                    return 1
                except YardstickError as exc:
                    # (after a measured configuration: exit 2 here lost its --json; the precision is checked
                    # before anything runs, _yardstick_precisions)
                    print(f"bench: error: {exc}", file=sys.stderr)
                    return 1
                res.update(precision=prec, threads=T)
                print(f"\n[{prec}, {T} thread(s)]")
                print_yardstick(res)
                out.setdefault("yardstick", []).append(res)
    elif args.pysph:
        sc = _scene_or_error(ap, "dam_break", 3, o.ns[0], integrator=args.integrator)
        strategies = _study_strategies(args, o)
        _check_sweep_memory(ap, {("dam_break", 3, o.ns[0]): sc}, strategies, ["float64"], [threads[-1]])
        out["pysph"] = res = {}      # (filled round by round: Ctrl-C keeps the rounds measured)
        try:
            pysph_study(args.pysph, sc, strategies, threads[-1], args.steps, args.repeat, args.rounds,
                        dx=args.pysph_dx if args.pysph_dx is not None else PYSPH_DX, res=res)
        except subprocess.CalledProcessError as exc:
            print(_exited("--pysph", exc), file=sys.stderr)
            return 1
        except PySPHError as exc:
            print(f"bench: error: {exc}", file=sys.stderr)
            return 1
        print_pysph(res)
    elif args.reuse:
        sc = _scene_or_error(ap, o.scenes[0], o.dims[0], o.ns[0], integrator=args.integrator)
        for skin in (0.1, 0.2, 0.4):       # the skins the study runs, checked before the first one
            try:
                sc.with_run(skin=skin)
            except ValueError as exc:
                ap.error(f"--reuse --scene {o.scenes[0]} --dim {o.dims[0]} --n {o.ns[0]}: skin {skin}: {exc}")
        strategies = _study_strategies(args, o)
        _check_sweep_memory(ap, {(o.scenes[0], o.dims[0], o.ns[0]): sc}, strategies, o.precisions[:1], [threads[-1]],
                            alive_each=2, what=f"the {o.dims[0]}D {o.scenes[0]}'s {sc.estimated_particles():,} "
                                               f"particles, the skinned and the exact-cutoff simulation alive at once")
        out["reuse"] = rows = []
        for strategy in strategies:
            reuse_study(sc, threads[-1], args.steps, strategy=strategy, precision=o.precisions[0], rows=rows,
                        rounds=args.sweep_rounds)
        print("strategy  skin  builds/evals  neighbour_s  interaction_s   total_s  saving      pairs  force diff vs "
              "exact cutoff")
        for r in rows:
            pairs = "(no list)" if r["n_pairs"] is None else r["n_pairs"]
            print(f"{r['strategy']:<9} {r['skin']:4.2f}  {r['builds']:>3}/{r['evaluations']:<5}  "
                  f"{_secs(r['neighbour_s']):>11}  {_secs(r['interaction_s']):>13}  {_secs(r['total_s']):>8}  "
                  f"{r['saving_vs_skin0']:+6.0%}  {pairs:>9}  {r['force_rel_diff_vs_exact_cutoff']:.1e}")
        rounds = args.sweep_rounds
        print(f"(timed steps only, seconds; saving: the step time against skin 0; "
              + (f"each row the fastest of {rounds} rounds)" if rounds > 1 else
                 "one run each: add --sweep-rounds for the best of several, a small run's saving is noise)"))
        bad = [r for r in rows if not r["forces_match"]]
        for r in bad:
            print(f"bench: error: --reuse {r['strategy']} skin {r['skin']:g}: the forces on the reused list differ "
                  f"from the exact-cutoff list's by {r['force_rel_diff_vs_exact_cutoff']:.2e} of the largest "
                  f"(tolerance {REUSE_TOLERANCE[r['precision']]:g}): the list missed pairs", file=sys.stderr)
        if bad:
            return 1
    elif args.physics:
        strategies = _study_strategies(args, o)
        scenes = {label: _scene_or_error(ap, name, o.dims[0], o.ns[0], integrator=args.integrator, **kw)
                  for name, label, kw in PHYSICS_CASES}
        _check_sweep_memory(ap, {(sc.name, o.dims[0], o.ns[0]): sc for sc in scenes.values()}, strategies,
                            o.precisions[:1], [threads[-1]])
        rows = None
        for _ in range(args.sweep_rounds):   # each case's fastest round counts (see --sweep-rounds)
            got = []
            try:
                physics_study(scenes, threads[-1], args.steps, strategies, args.repeat, precision=o.precisions[0],
                              into=got)
            finally:    # (an interrupted round keeps its cases: they were lost with the round)
                rows = got if rows is None else ([g if g["interaction_s"] < r["interaction_s"] else r
                                                  for r, g in zip(rows, got)] + rows[len(got):])
                out["physics"] = rows
        for r in rows:
            print(f"{r['case']:<34} N={r['n_particles']:>8}  interaction {r['interaction_ns_per_particle_eval']:7.0f} "
                  f"ns/particle/eval  ({r['ns_per_pair']:.1f} ns/pair)")
    elif args.trade:
        rows = out["trade"] = []     # (filled as the runs end: an interrupted study keeps them)
        try:
            trade_study(threads[-1], quick=args.quick, into=rows)
        finally:    # (interrupted: the summary, the marks and the plot of the runs measured; they were lost)
            _trade_summary(rows)
            if args.plot and rows:
                _plot_trade(rows, args.plot)
                print(f"wrote {args.plot}")
    else:
        strategies = o.strategies
        ns = o.ns if not args.quick else [2000]
        rounds = args.sweep_rounds
        # every scene built (and so validated) before the first timed step
        scenes = {}
        for name in o.scenes:
            for dim in o.dims:
                for n in ns:
                    sc = _scene_or_error(ap, name, dim, n, integrator=args.integrator)
                    # two --n values may round to one scene (one lattice side): it is measured once (it was
                    # run and tabled twice, and its second 1-thread record was the first's efficiency base)
                    twin = next((k for k, other in scenes.items() if other == sc), None)
                    if twin is not None:
                        print(f"bench: --n {n:g}: the same {name} {dim}D scene as --n {twin[2]:g}; measured once",
                              file=sys.stderr)
                        continue
                    scenes[(name, dim, n)] = sc
        _check_sweep_memory(ap, scenes, strategies, o.precisions, threads)    # (before the first timed step)
        best = {}     # configuration -> fastest record over the rounds
        ran = {}      # configuration -> rounds it completed
        failed = {}   # configuration -> why it could not run (reported, the others go on)
        try:
            for rnd in range(rounds):
                for (name, dim, n), sc in scenes.items():
                    for strategy in strategies:
                        key = (name, dim, n, strategy)
                        if key in failed:
                            continue
                        # all precisions and thread counts of one configuration side by side (their
                        # batches interleaved); the fastest round of the group counts, so its parallel
                        # efficiency and its float32 / float64 ratio stay same-moment ratios
                        try:
                            recs = run_config(sc, strategy, o.precisions, threads, args.steps, repeat=args.repeat)
                        except (ValueError, MemoryError, sphcore.SimulationDiverged) as exc:
                            failed[key] = f"{type(exc).__name__}: {exc}"
                            print(f"bench: error: {name} {dim}D N={n} {strategy}: {failed[key]} "
                                  f"(skipped; the other configurations go on)", file=sys.stderr, flush=True)
                            continue
                        ran[key] = ran.get(key, 0) + 1
                        if key not in best or (sum(r["total_s"] for r in recs)
                                               < sum(r["total_s"] for r in best[key])):
                            best[key] = recs
                        for rec in recs:
                            print(f"  [{rnd + 1}/{rounds}] {name} {dim}D N={rec['n_particles']} {strategy} "
                                  f"{rec['precision']} T={rec['threads']}: {rec['ns_per_particle_step']:.0f} "
                                  f"ns/particle-step", flush=True)
        except KeyboardInterrupt:
            # Ctrl-C: the configurations measured so far are kept, tabled and written
            out["interrupted"] = True
            print("\nbench: interrupted; the configurations measured so far follow", file=sys.stderr)
        for key, recs in best.items():
            for rec in recs:
                rec["rounds"] = ran[key]
                out["records"].append(rec)
        if failed:
            out["failed"] = [{"scene": k[0], "dim": k[1], "n": k[2], "strategy": k[3], "error": v}
                             for k, v in failed.items()]
        add_efficiency(out["records"])
        add_precision_speedup(out["records"])
        print()
        print_table(out["records"])
        print_precision_speedup(out["records"])
    if out.get("interrupted"):
        return 130
    return 1 if out.get("failed") else 0


#: --trade rows whose error is no measure of accuracy, by case: the c0 knobs.  The dam break's c0 rows move the
#: front by about the discretisation error itself, in either direction (BENCHMARKS section 6: a slower sound
#: speed lets the column compress and the toe run ahead, which happens to offset the coarse run's lag); the
#: energy case's change the model whose drift is measured (c0 sets the acoustic waves the step resolves).  The
#: channel flows' c0 rows are inert (their fixed viscous dt has no c0): their errors are the baseline's.
TRADE_NOT_ACCURACY = {
    "dam break 2D (front vs fine run)": "c0 row: error cancellation, not accuracy (the sound speed moves the front by "
                                        "about the discretisation error; BENCHMARKS section 6)",
    "periodic box 2D (energy drift)": "c0 row: another model (c0 sets the acoustic waves the step resolves), not an "
                                      "accuracy setting",
}
#: a --trade run shorter than this is start-up and timer noise (the quick channel and energy runs: 0.00-0.05 s)
TRADE_NOISE_S = 0.05


def _not_accuracy(row):
    """Why a --trade row's error is no accuracy (a string), or None: a c0 knob of TRADE_NOT_ACCURACY's cases, or
    any run that got a CompressibilityWarning (bench filters it: the sweep lowers c0 on purpose)."""
    if row.get("label", "").startswith("c0 ") and row.get("case") in TRADE_NOT_ACCURACY:
        return TRADE_NOT_ACCURACY[row["case"]]
    if row.get("compressibility_warning"):
        return "below the WCSPH sound-speed rule (CompressibilityWarning): " + row["compressibility_warning"][:80]
    return None


def _trade_marks(rows):
    """Per case: the flags (not_accuracy, wall_noisy), then the Pareto front and the knee of the rows that
    measure accuracy, marked on the rows.  Returns {case: (rows, front rows, knee row or None)}."""
    by = {}
    for case in sorted({r["case"] for r in rows}):
        sub = [r for r in rows if r["case"] == case]
        for r in sub:
            r["not_accuracy"] = _not_accuracy(r)
            r["wall_noisy"] = bool(r["wall_s"] < TRADE_NOISE_S)
        ok = [r for r in sub if r["not_accuracy"] is None]
        pts = [(r["wall_s"], r["error"]) for r in ok]
        front = pareto(pts)
        k = knee(pts, front)
        for r in sub:
            r["pareto"] = False          # (was set only where a knee was found)
            r["knee"] = False
        for i in front:
            ok[i]["pareto"] = True
        if k is not None:
            ok[k]["knee"] = True
        by[case] = (sub, [ok[i] for i in front], ok[k] if k is not None else None)
    return by


def _trade_summary(rows):
    """Per case: the runs, the Pareto front (*) and the knee (K) printed, and marked on the rows; rows whose
    error is no accuracy (!) kept out of both, and a caveat where the wall times are noise."""
    for case, (sub, front, k) in _trade_marks(rows).items():
        print(f"\n{case}: error vs wall time ({len(sub)} runs)")
        for r in sub:
            mark = ("*" if r["pareto"] else "!" if r["not_accuracy"] else " ") + ("K" if r["knee"] else " ")
            vs = r.get("front_vs_experiment")
            print(f" {mark} {r['label']:<40} wall {r['wall_s']:8.2f} s  error {r['error']:.3e}"
                  + ("" if vs is None else f"  front vs Martin & Moyce {vs:+.1%}"))
        if k is not None:
            print(f"  knee: {k['label']}")
        flagged = [r for r in sub if r["not_accuracy"]]
        for r in flagged:
            print(f"  ! {r['label']}: {r['not_accuracy']}; kept out of the front and the knee")
        noisy = [r for r in sub if r["wall_noisy"]]
        if noisy:
            print(f"  (noise: {len(noisy)} of the {len(sub)} runs took under {TRADE_NOISE_S:g} s, below the useful "
                  f"resolution of a wall time (start-up, the timer, the host): this front and knee are noise there; "
                  f"read the errors)")


def _log_ticks(axis, lo, hi):
    """Log-axis ticks that do not overlap: labelled majors at 1, 2, 5 x 10^k (1 and 10^k only over more than
    two decades), unlabelled minors (matplotlib's '3x10^-1' minor labels ran into each other)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    decades = math.log10(max(hi, 1e-300) / max(lo, 1e-300)) if hi > 0 and lo > 0 else 3
    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0,) if decades > 2 else (1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_locator(LogLocator(base=10.0, subs=tuple(np.arange(2, 10, dtype=float))))
    axis.set_minor_formatter(NullFormatter())


def _trade_figure(rows):
    """The --trade Pareto plot (a matplotlib Figure): per case the runs (grey), the front numbered point by
    point with the numbers in the legend (only the knee was named: a grey point could not be told from
    another), the knee (star) and the rows that measure no accuracy (x, named, off the front)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    marks = _trade_marks(rows)
    fig, axes = plt.subplots(1, len(marks), figsize=(5.5 * len(marks), 4.6), squeeze=False)
    for ax, (case, (sub, front, k)) in zip(axes[0], marks.items()):
        fin = [r for r in sub if math.isfinite(r["error"]) and r["error"] > 0 and r["wall_s"] > 0]
        ok = [r for r in fin if not r["not_accuracy"] and not r["pareto"]]
        bad = [r for r in fin if r["not_accuracy"]]
        ax.loglog([r["wall_s"] for r in ok], [r["error"] for r in ok], "o", color="0.6", label="runs")
        ax.loglog([r["wall_s"] for r in front], [r["error"] for r in front], "-o", color="C0", label="Pareto front")
        for j, r in enumerate(front, 1):
            ax.annotate(str(j), (r["wall_s"], r["error"]), textcoords="offset points", xytext=(4, 4), fontsize=7,
                        color="C0")
            ax.plot([], [], " ", label=f"{j}: {r['label']}")
        if bad:
            ax.loglog([r["wall_s"] for r in bad], [r["error"] for r in bad], "x", ms=8, color="C1",
                      label="not accuracy (c0): off the front")
            for r in bad:
                ax.annotate(r["label"], (r["wall_s"], r["error"]), textcoords="offset points", xytext=(4, -9),
                            fontsize=6, color="C1")
        if k is not None:
            ax.loglog([k["wall_s"]], [k["error"]], "*", ms=16, color="C3", label=f"knee: {k['label']}")
        if fin:
            _log_ticks(ax.xaxis, min(r["wall_s"] for r in fin), max(r["wall_s"] for r in fin))
            _log_ticks(ax.yaxis, min(r["error"] for r in fin), max(r["error"] for r in fin))
        ax.set_xlabel("wall time [s]")
        ax.set_ylabel("error")
        noisy = any(r["wall_noisy"] for r in sub)
        ax.set_title(case + (f"\n(walls under {TRADE_NOISE_S:g} s: timer noise)" if noisy else ""), fontsize=9)
        ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def _plot_trade(rows, path):
    import matplotlib.pyplot as plt

    fig = _trade_figure(rows)
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
