"""bench/bench.py: its options, and the figures it derives (threads measured, list-reuse rows, memory, the
precision and integrator of --physics).  It reports; nothing here times anything against a limit."""
import json
import os

import numpy as np

import pytest

import sphcore
from benchload import load_bench


def _bench():
    return load_bench("sphcore_bench_opts")


@pytest.mark.parametrize("args, words", [
    (["--threads", ""], "--threads: empty value"),
    (["--yardstick", ","], "--yardstick: empty list"),
    (["--json", ""], "--json: empty value"),
    (["--reuse", "--physics"], "--reuse and --physics: one study per run"),
    (["--plot", "p.png"], "--plot: draws the --trade study's Pareto front"),
    (["--trade", "--quick", "--plot", "x.txt"], "--plot x.txt: the picture's format comes from its suffix"),
    (["--quick", "--n", "5e4"], "--quick: runs N = 2000"),
    (["--reuse", "--quick"], "--quick: the smoke test of the sweep and of --trade; --reuse takes --n"),
    (["--physics", "--dim", "2,3"], "--dim 2,3: --physics runs one dimension; give one"),
    (["--reuse", "--n", "1e3,2e3"], "--n 1000,2000: --reuse runs one particle count; give one"),
    (["--trade", "--rounds", "7"], "--rounds: sets the --yardstick and --pysph studies' rounds"),
    (["--lattice", "5"], "--lattice: sets the --yardstick study's lattice; add --yardstick"),
    (["--trade", "--quick", "--json", "same.png", "--plot", "./same.png"], "--json same.png: is the file --plot names"),
    (["--trade", "--n", "5e4"], "--n: --trade sweeps its own cases and knobs"),
    (["--trade", "--quick", "--scene", "dam_break"], "--scene: --trade sweeps its own cases"),
    (["--trade", "--strategies", "stencil"], "--strategies: --trade sweeps its own cases"),
    (["--trade", "--precision", "float32"], "--precision: --trade sweeps its own cases"),
    (["--trade", "--sweep-rounds", "2"], "--sweep-rounds: --trade sweeps its own cases"),
    (["--physics", "--scene", "dam_break"], "--scene: --physics runs its own five cases"),
    (["--physics", "--dim", "2", "--n", "1", "--threads", "1"], "--n 1: the 2D dam_break's fluid column would be 0.7 "
                                                                 "particles across; the bench needs at least 4"),
    (["--reuse", "--dim", "2", "--n", "36", "--threads", "1"], "skin 0.2: periodic axis 0: domain length 0.06"),
    (["--pysph", "/nonexistent/pysph"], "--pysph /nonexistent/pysph: not an executable file"),
    (["--pysph", "/bin/sh", "--precision", "float32"], "--pysph: PySPH runs in float64"),
    (["--pysph", "/bin/sh", "--scene", "periodic_box"], "--pysph: compares the 3D dam break"),
    (["--pysph", "/bin/sh", "--dim", "2"], "--pysph: compares the 3D dam break"),
    (["--pysph", "/bin/sh", "--pysph-dx", "0"], "--pysph-dx 0.0: must be a finite spacing > 0"),
    (["--pysph", "/bin/sh", "--reuse"], "--pysph and --reuse: one study per run"),
    (["--pysph", "/bin/sh", "--n", "1e4,2e4"], "--pysph: one sphcore dam break at a time; --n 1e4,2e4 gives 2"),
    (["--pysph-dx", "0.03"], "--pysph-dx: sets the spacing of PySPH's dam break; add --pysph"),
])
def test_bad_options_are_one_line_naming_the_option(capsys, args, words):
    with pytest.raises(SystemExit) as e:
        _bench().main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err


def test_a_bad_simd_variable_is_one_error_before_any_configuration(capsys, monkeypatch):
    """SPHCORE_SIMD_ROWS=<unknown>: every Simulation would refuse it, so bench says so once, exit 2,
    rather than once per configuration."""
    monkeypatch.setenv("SPHCORE_SIMD_ROWS", "sse9")
    with pytest.raises(SystemExit) as e:
        _bench().main(["--dim", "2", "--n", "1e3,2e3", "--threads", "1", "--steps", "1"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "SPHCORE_SIMD_ROWS must be one of" in err, err


def test_repeated_list_entries_run_once(tmp_path):
    out = tmp_path / "b.json"
    assert _bench().main(["--quick", "--dim", "2", "--strategies", "stencil,stencil", "--threads", "1,1",
                          "--precision", "float64,float64", "--steps", "1", "--repeat", "1", "--json", str(out)]) == 0
    assert len(json.loads(out.read_text())["records"]) == 1


def test_the_thread_counts_asked_for_are_the_ones_measured(tmp_path, monkeypatch):
    # the library runs 2,000 particles on one thread (min_particles_per_thread); the bench must not, or its
    # T = 2 rows are 1-thread times and their parallel efficiency ~0.5
    if sphcore.effective_threads(2) < 2:
        pytest.skip("one thread here")
    out = tmp_path / "b.json"
    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 3000)   # the library's rule (tests: 0)
    rule = sphcore.Simulation.min_particles_per_thread
    assert _bench().main(["--quick", "--dim", "2", "--strategies", "reftable", "--threads", "1,2",
                          "--precision", "float64", "--steps", "1", "--repeat", "1", "--json", str(out)]) == 0
    recs = json.loads(out.read_text())["records"]
    assert [(r["threads"], r["threads_used"]) for r in recs] == [(1, 1), (2, 2)]
    assert sphcore.Simulation.min_particles_per_thread == rule          # restored


def test_small_configurations_take_batches_until_timed_long_enough(monkeypatch):
    # the fastest of a few 10 ms batches read small runs slow (BENCHMARKS 0.11): a configuration takes batches
    # past --repeat until each simulation has been timed MIN_TIMED_S, at most MAX_BATCHES
    bench = _bench()
    sc = bench.make_scene("periodic_box", 2, 400, integrator="pec")
    monkeypatch.setattr(bench, "MAX_BATCHES", 7)
    monkeypatch.setattr(bench, "MIN_TIMED_S", 1e9)                 # never long enough: the cap decides
    recs = bench.run_config(sc, "stencil", ["float64", "float32"], 1, 1, repeat=2)
    assert [r["repeat"] for r in recs] == [7, 7] and all(r["steps"] == 1 for r in recs)
    monkeypatch.setattr(bench, "MIN_TIMED_S", 0.0)                 # long enough at once: --repeat decides
    assert bench.run_config(sc, "stencil", "float64", 1, 1, repeat=3)["repeat"] == 3
    assert bench.run_config(sc, "stencil", "float64", 1, 1, repeat=0)["repeat"] == 1


def _brute_pairs(sim):
    """Pairs i < j with r < 2h and not both walls, by a k-d tree over the state (minimum image on the
    periodic axes): the reference for the bench's count."""
    from scipy.spatial import cKDTree
    x = np.asarray(sim.x, dtype=np.float64)[:, :sim.scene.dim]
    lo = np.asarray(sim.scene.domain_lo, dtype=np.float64)
    if sim.scene.periodic:
        assert sorted(sim.scene.periodic) == list(range(sim.scene.dim))      # these scenes: all or none
        L = np.asarray(sim.scene.domain_hi, dtype=np.float64) - lo
        tree = cKDTree(np.mod(x - lo, L), boxsize=L)
    else:
        tree = cKDTree(x)
    ij = tree.query_pairs(np.nextafter(sim.support, 0.0), output_type="ndarray")
    wall = np.asarray(sim.kind) != 0
    return int(np.count_nonzero(~(wall[ij[:, 0]] & wall[ij[:, 1]])))


@pytest.mark.parametrize("name, dim, n, strategy", [
    ("periodic_box", 3, 1728, "stencil"), ("periodic_box", 3, 1728, "reftable"), ("periodic_box", 2, 900, "gather"),
    ("dam_break", 3, 1500, "gather"), ("dam_break", 2, 800, "private"), ("dam_break", 2, 800, "stencil"),
])
def test_pairs_are_counted_at_the_state_reached_the_same_way_for_every_strategy(name, dim, n, strategy):
    # every strategy's pairs come from one count of the state it reached (gather and stencil keep no list;
    # a fixed count after the warm-up read 2 % from the list strategies' own after 50 batches)
    bench = _bench()
    sim = sphcore.Simulation(bench.make_scene(name, dim, n, integrator="pec"), strategy=strategy, threads=1)
    sim.step(6)
    assert bench.pairs_in_range(sim) == _brute_pairs(sim) > 0


def test_a_records_pairs_are_those_of_its_own_timed_state(monkeypatch):
    bench = _bench()
    monkeypatch.setattr(bench, "MIN_TIMED_S", 0.0)
    sc = bench.make_scene("periodic_box", 3, 1728, integrator="pec")
    one = {s: bench.run_config(sc, s, "float64", 1, 4, repeat=1)["n_pairs"] for s in ("reftable", "stencil", "gather")}
    assert len(set(one.values())) == 1          # the same 1 + 4 steps: the same state up to rounding
    sim = sphcore.Simulation(sc, strategy="stencil", threads=1)
    sim.step(5)
    assert one["stencil"] == _brute_pairs(sim)
    sim.step(40)
    assert _brute_pairs(sim) != one["stencil"]  # the count drifts as the box relaxes: a later batch counts anew
    rec = bench.run_config(sc, "stencil", "float64", 1, 44, repeat=1)   # 1 + 44 steps
    assert rec["n_pairs"] == _brute_pairs(sim)


def test_reuse_rows_count_the_timed_steps_and_the_saving():
    bench = _bench()
    sc = bench.make_scene("dam_break", 2, 800, integrator="pec")       # one evaluation per step
    rows = bench.reuse_study(sc, 1, 6, skins=(0.0, 0.4), strategy="reftable")
    r0, r4 = rows      # the set-up step and the force check after the timed steps are not counted
    assert r0["builds"] == r0["evaluations"] == 6 and r4["evaluations"] == 6 and r4["builds"] < 6
    assert r0["saving_vs_skin0"] == 0.0
    assert r4["saving_vs_skin0"] == pytest.approx(1 - r4["total_s"] / r0["total_s"])
    for r in rows:
        assert r["total_s"] == pytest.approx(r["neighbour_s"] + r["interaction_s"] + r["update_s"])
        assert r["force_rel_diff_vs_exact_cutoff"] < 1e-12
    assert bench.reuse_study(sc, 1, 2, skins=(0.0,), strategy="stencil")[0]["n_pairs"] is None


def test_the_reuse_check_fails_when_the_reused_list_misses_pairs(tmp_path, monkeypatch, capsys):
    """The forces on the reused list are checked against an exact-cutoff list with a tolerance: a list that
    is never rebuilt (particles moved past half the skin) fails the study, exit code 1, naming the skin."""
    bench = _bench()
    sc = bench.make_scene("dam_break", 2, 2000, integrator="pec")
    ok = bench.reuse_study(sc, 1, 300, skins=(0.0, 0.1), strategy="reftable")
    assert all(r["forces_match"] for r in ok) and ok[1]["builds"] >= 1    # (300 steps: the list is rebuilt)

    def stale(self):       # never rebuild once built
        return self._lists is not None and self.skin > 0 and self._lists.x_built is not None

    monkeypatch.setattr(sphcore.Simulation, "_lists_valid", stale)
    out = tmp_path / "r.json"
    assert bench.main(["--reuse", "--scene", "dam_break", "--dim", "2", "--n", "2000", "--steps", "300",
                       "--threads", "1", "--precision", "float64", "--strategies", "reftable",
                       "--json", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--reuse reftable skin 0.1: the forces on the reused list differ" in err, err
    rows = json.loads(out.read_text())["reuse"]
    assert rows[0]["forces_match"] and not rows[1]["forces_match"]     # (skin 0 builds every step)


def test_a_json_file_that_cannot_be_written_is_refused_first_or_kept_elsewhere(tmp_path, monkeypatch, capsys):
    bench = _bench()
    with pytest.raises(SystemExit) as e:      # the directory's bits say writeable; the file system takes no file
        bench.main(["--quick", "--json", "/proc/x.json"])
    assert e.value.code == 2 and "--json /proc/x.json: cannot be written" in capsys.readouterr().err
    monkeypatch.setattr(bench.tempfile, "tempdir", str(tmp_path))
    args = ["--quick", "--dim", "2", "--strategies", "stencil", "--threads", "1", "--precision", "float64",
            "--steps", "1", "--repeat", "1", "--json", "/dev/full"]       # (passes the check; the write fails)
    assert bench.main(args) == 1
    err = capsys.readouterr().err
    assert "--json /dev/full: cannot be written (No space left on device); the records are kept in" in err
    kept = list(tmp_path.glob("sphcore-bench-*.json"))
    assert len(kept) == 1 and len(json.loads(kept[0].read_text())["records"]) == 1
    # a regular file is replaced atomically and keeps its mode; a link is written through and kept
    import os

    out = tmp_path / "o.json"
    out.write_text("old")
    os.chmod(out, 0o600)
    link = tmp_path / "l.json"
    os.symlink(out, link)
    assert bench._write_json({"records": [1]}, str(out)) == 0
    assert json.loads(out.read_text()) == {"records": [1]} and (os.stat(out).st_mode & 0o777) == 0o600
    assert bench._write_json({"records": [2]}, str(link)) == 0
    assert os.path.islink(link) and json.loads(out.read_text()) == {"records": [2]}


def test_physics_study_runs_the_precision_and_integrator_asked_for(tmp_path):
    out = tmp_path / "p.json"
    assert _bench().main(["--physics", "--dim", "2", "--n", "2000", "--steps", "2", "--repeat", "1", "--threads", "1",
                          "--strategies", "stencil", "--precision", "float32", "--integrator", "symplectic",
                          "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["physics"]
    assert [r["case"] for r in rows] == [f"{label} (stencil)" for _, label, _ in _bench().PHYSICS_CASES]
    assert len(rows) == 5 and rows[-1]["case"] == "dam break Adami walls (stencil)"
    adami = _bench().make_scene("dam_break", 2, 2000, **_bench().PHYSICS_CASES[-1][2])
    assert adami.physics.wall_model == "adami" and adami.physics.viscosity == 0.0
    assert {(r["precision"], r["integrator"], r["evaluations"]) for r in rows} == {("float32", "symplectic", 4)}


def test_pareto_counts_errors_equal_to_rounding_as_ties():
    bench = _bench()
    pts = [(0.0098, 2.05771e-3), (0.0082, 2.05771e-3 * (1 + 3e-15)), (0.02, 1e-3)]
    assert bench.pareto(pts) == [1, 2]           # the slower run with the same error is dominated


def test_peak_rss_is_each_configurations_own():
    # the process's lifetime high-water mark credited a smaller configuration run after a bigger one with the
    # bigger one's peak (or, from a heap it reused, with nearly nothing): its RSS peak must be its own, near
    # the Python-level peak (tracemalloc) it includes
    bench = _bench()
    big = bench.make_scene("periodic_box", 3, 1e5)
    small = bench.make_scene("periodic_box", 3, 3e4)
    bench.run_config(big, "reftable", "float64", 1, steps=1)
    rec = bench.run_config(small, "reftable", "float64", 1, steps=1)
    assert 0.5 < rec["rss_peak_bytes_per_particle"] / rec["peak_bytes_per_particle"] < 2.0


def test_each_thread_count_gets_its_own_memory_figure():
    # `private` keeps one accumulator set per thread: its 2-thread record must not carry the 1-thread
    # figure (both used to be the last thread count's)
    if sphcore.effective_threads(2) < 2:
        pytest.skip("one thread here")
    bench = _bench()
    r1, r2 = bench.run_config(bench.make_scene("periodic_box", 3, 3e4), "private", "float64", [1, 2], steps=1)
    assert (r1["threads"], r2["threads"]) == (1, 2)
    assert r2["peak_bytes_per_particle"] > r1["peak_bytes_per_particle"] * 1.01


def test_the_table_columns_line_up_under_their_headings():
    import io

    rec = dict(scene="periodic_box", dim=3, n_particles=2_000_000, strategy="reftable", precision="float64",
               threads=2, neighbour_ns_per_particle_eval=123.4, interaction_ns_per_particle_eval=12345.6,
               ns_per_particle_step=400.0, ns_per_pair=6.5, neighbours_per_particle=80.0, gflops=7.5,
               parallel_efficiency_interaction=None, peak_bytes_per_particle=1400.0)
    buf = io.StringIO()
    _bench().print_table([rec, dict(rec, scene="dam_break", n_particles=10_000, precision="float32",
                                    parallel_efficiency_interaction=0.93)], file=buf)
    head, *rows = buf.getvalue().splitlines()[:3]
    # every heading's right end (numbers) or left end (text) is where its column's cells end or start
    for word, cell_right in (("N", "2000000"), ("int ns/pe", "12346"), ("B/part", "1400"), ("eff", "-")):
        end = head.index(word) + len(word)
        assert rows[0][:end].endswith(cell_right), (word, head, rows[0])
    for word, cell in (("strategy", "reftable"), ("prec", "f64"), ("scene", "periodic_box")):
        assert rows[0][head.index(word):].startswith(cell), (word, head, rows[0])
    assert rows[1][head.index("prec"):].startswith("f32") and rows[1].rstrip().endswith("1400")
    assert "0.93" in rows[1]


def test_the_recorded_trade_table_is_the_one_the_record_gives():
    """docs/BENCHMARKS.md section 6's table is written from docs/bench/trade.json, never by hand (a hand-copied
    table once named other knees and older wall times than the record beside it)."""
    import os

    root = os.path.join(os.path.dirname(__file__), "..")
    rows = json.load(open(os.path.join(root, "docs", "bench", "trade.json")))["trade"]
    doc = open(os.path.join(root, "docs", "BENCHMARKS.md")).read()
    assert _bench().trade_doc_table(rows) in doc


def _fake_pysph(tmp_path, body):
    """A stand-in for PySPH's `pysph` command: a Python script; `body` sees argv, steps and the log file."""
    import sys

    exe = tmp_path / "pysph"
    exe.write_text(f"#!{sys.executable}\nimport os, sys, json\nargv = sys.argv[1:]\n"
                   f"steps = int(argv[argv.index('--max-steps') + 1])\n"
                   f"with open({str(tmp_path / 'calls.jsonl')!r}, 'a') as f:\n"
                   f"    f.write(json.dumps([argv, os.environ.get('OMP_NUM_THREADS')]) + '\\n')\n" + body)
    exe.chmod(0o755)
    return exe


def test_pysph_side_by_side_times_the_difference_of_two_runs(tmp_path):
    """PySPH's figure is (run time at 50 steps - at 10) / (40 steps x 2 evaluations x particles): a fake
    `pysph` whose run time is 0.7 s + 0.012 s a step, with 1,000 particles, gives exactly 6,000 ns; its
    set-up part (0.7 s) must cancel.  sphcore's side is a real run, and the ratio is PySPH's over it."""
    exe = _fake_pysph(tmp_path, "print('Total: 1000')\nprint(f'Run took: {0.7 + 0.012 * steps:.6f} secs')\n")
    out = tmp_path / "p.json"
    bench = _bench()
    assert bench.main(["--pysph", str(exe), "--n", "2000", "--threads", "1", "--rounds", "2", "--steps", "1",
                       "--repeat", "1", "--strategies", "stencil", "--pysph-dx", "0.05", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["pysph"]
    assert res["pysph"]["ns_per_particle_eval"] == pytest.approx(6000.0, rel=1e-9)
    assert res["pysph"]["n_particles"] == 1000 and len(res["pysph"]["rounds"]) == 2
    rec = res["sphcore"]["stencil"]
    assert rec["precision"] == "float64" and rec["threads"] == 1 and rec["scene"] == "dam_break" and rec["dim"] == 3
    assert rec["speedup_vs_pysph"] == pytest.approx(6000.0 / rec["ns_per_particle_eval"], rel=1e-12)
    calls = [json.loads(line) for line in (tmp_path / "calls.jsonl").read_text().splitlines()]
    assert [c[0][c[0].index("--max-steps") + 1] for c in calls] == ["10", "50", "10", "50"]
    for argv, omp in calls:       # the example, its spacing, OpenMP on the thread count asked for, no output
        assert argv[:2] == ["run", "dam_break_3d"] and "--openmp" in argv and "--disable-output" in argv
        assert argv[argv.index("--dx") + 1] == "0.05" and argv[argv.index("--hdx") + 1] == "1.3" and omp == "1"


def test_a_failing_or_foreign_pysph_command_is_one_line_and_exit_code_1(tmp_path, capsys):
    bench = _bench()
    args = ["--n", "2000", "--threads", "1", "--rounds", "1", "--steps", "1", "--repeat", "1", "--strategies", "stencil"]
    bad = _fake_pysph(tmp_path, "sys.stderr.write('no module named compyle\\n')\nsys.exit(3)\n")
    assert bench.main(["--pysph", str(bad)] + args) == 1
    assert capsys.readouterr().err.strip() == f"bench: error: --pysph {bad}: exited with code 3: no module named compyle"
    foreign = _fake_pysph(tmp_path, "print('hello')\n")
    assert bench.main(["--pysph", str(foreign)] + args) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"bench: error: --pysph {foreign}: printed no 'Run took: ... secs'") and len(err.splitlines()) == 1


def test_an_interrupted_pysph_study_keeps_its_rounds(tmp_path, monkeypatch, capsys):
    """Ctrl-C in the second round: the first round's PySPH and sphcore figures are in --json."""
    exe = _fake_pysph(tmp_path, "print('Total: 1000')\nprint(f'Run took: {0.7 + 0.012 * steps:.6f} secs')\n")
    bench = _bench()
    real, calls = bench.run_config, []

    def run_config(*a, **kw):
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(bench, "run_config", run_config)
    out = tmp_path / "p.json"
    assert bench.main(["--pysph", str(exe), "--n", "2000", "--threads", "1", "--rounds", "3", "--steps", "1",
                       "--repeat", "1", "--strategies", "stencil", "--json", str(out)]) == 130
    d = json.loads(out.read_text())
    assert d["interrupted"] is True and d["pysph"]["rounds"] == 1
    assert len(d["pysph"]["pysph"]["rounds"]) == 2          # (the second round's PySPH runs came before Ctrl-C)
    assert d["pysph"]["sphcore"]["stencil"]["speedup_vs_pysph"] > 0


def test_an_interrupted_physics_or_trade_study_keeps_what_it_measured(tmp_path, monkeypatch, capsys):
    """Ctrl-C in --physics lost the round's cases (0 rows, though it said they were kept); in --trade the
    Simulation's Cancelled (its run() turns SIGINT and SIGTERM into it) was a traceback, exit code 1, no JSON."""
    bench = _bench()
    real, calls = bench.run_config, []

    def run_config(*a, **kw):
        calls.append(1)
        if len(calls) > 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(bench, "run_config", run_config)
    out = tmp_path / "ph.json"
    assert bench.main(["--physics", "--n", "1e4", "--threads", "1", "--precision", "float64", "--steps", "1",
                       "--repeat", "1", "--json", str(out)]) == 130
    d = json.loads(out.read_text())
    assert d["interrupted"] is True and len(d["physics"]) == 2, d.get("physics")
    assert [r["case"] for r in d["physics"]] == [f"{label} (reftable)" for _, label, _ in bench.PHYSICS_CASES[:2]]

    from sphcore import tradeoff

    def sweep(threads=None, quick=False, into=None):
        into.append({"case": "couette 2D (L2 vs exact)", "label": "baseline", "wall_s": 0.1, "error": 1e-3,
                     "steps": 10, "n_particles": 100, "precision": "float64"})
        raise sphcore.Cancelled("interrupted (SIGINT)")

    monkeypatch.setattr(tradeoff, "sweep", sweep)
    out = tmp_path / "t.json"
    assert bench.main(["--trade", "--quick", "--threads", "1", "--json", str(out)]) == 130
    d = json.loads(out.read_text())
    assert d["interrupted"] is True and [r["label"] for r in d["trade"]] == ["baseline"]
    assert "Traceback" not in capsys.readouterr().err

    # the summary, its marks and the plot of the runs measured (were skipped: no pareto / knee, no PNG)
    def sweep2(threads=None, quick=False, into=None):
        for label, wall, err in (("a", 1.0, 1e-2), ("b", 2.0, 1e-3), ("c", 4.0, 1e-3), ("d", 8.0, 1e-4)):
            into.append({"case": "couette 2D (L2 vs exact)", "label": label, "wall_s": wall, "error": err,
                         "steps": 10, "n_particles": 100, "precision": "float64"})
        into.append({"case": "couette 2D (L2 vs exact)", "label": "diverged", "wall_s": 0.5,
                     "error": float("inf"), "steps": 3, "n_particles": 100, "precision": "float64"})
        raise KeyboardInterrupt

    monkeypatch.setattr(tradeoff, "sweep", sweep2)
    png = tmp_path / "t.png"
    assert bench.main(["--trade", "--quick", "--threads", "1", "--json", str(out), "--plot", str(png)]) == 130

    def strict(c):
        raise ValueError(f"not JSON: {c}")

    d = json.loads(out.read_text(), parse_constant=strict)       # (Infinity was written: jq refused the file)
    rows = {r["label"]: r for r in d["trade"]}
    assert rows["diverged"]["error"] is None
    assert [k for k, r in rows.items() if r["pareto"]] == ["a", "b", "d"] and rows["b"]["knee"]
    assert png.stat().st_size > 10_000 and "knee: b" in capsys.readouterr().out


def test_the_json_never_replaces_the_programs_it_runs(tmp_path, capsys):
    """--json naming the --pysph command (or a --yardstick binary) replaced it with the records."""
    exe = tmp_path / "pysph"
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    for args in (["--pysph", str(exe)], ["--yardstick", f"{exe},{exe}"]):
        with pytest.raises(SystemExit) as e:
            _bench().main([*args, "--json", str(tmp_path / "." / "pysph"), "--threads", "1"])
        assert e.value.code == 2
        opt = args[0]
        assert f"is the file {opt} names" in capsys.readouterr().err
    assert exe.read_text() == "#!/bin/sh\nexit 0\n"


def test_sigterm_stops_the_sweep_keeping_what_it_measured(tmp_path, monkeypatch):
    """SIGTERM (a batch scheduler's limit) killed the sweep, --reuse and --physics at once: no JSON.  Now it
    stops them as Ctrl-C does; each record's list_builds is its own batch's (it counted over the warm-up and
    every batch: 80 beside steps 3)."""
    import signal

    bench = _bench()
    real, calls = bench.run_config, []

    def run_config(*a, **kw):
        calls.append(1)
        if len(calls) > 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*a, **kw)

    monkeypatch.setattr(bench, "run_config", run_config)
    before = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "s.json"
    assert bench.main(["--quick", "--dim", "2", "--threads", "1", "--strategies", "reftable,gather",
                       "--precision", "float64", "--steps", "2", "--repeat", "1", "--json", str(out)]) == 130
    assert signal.getsignal(signal.SIGTERM) is before              # restored
    d = json.loads(out.read_text())
    assert d["interrupted"] is True and [r["strategy"] for r in d["records"]] == ["reftable"]
    assert d["records"][0]["list_builds"] == d["records"][0]["steps"] == 2     # skin 0: one build a step


def test_two_n_values_of_one_scene_are_measured_once(capsys):
    """--n 1000,1100 both give the 10^3 box: it ran twice, and the second 1-thread record became the first's
    efficiency base (1.02 for a record against itself)."""
    bench = _bench()
    recs = []
    real = bench.run_config

    def run_config(*a, **kw):
        got = real(*a, **kw)
        recs.extend(got)
        return got

    bench.run_config = run_config
    try:
        assert bench.main(["--n", "1000,1100,3000", "--strategies", "stencil", "--threads", "1", "--precision",
                           "float64", "--steps", "1", "--repeat", "1", "--sweep-rounds", "1"]) == 0
    finally:
        bench.run_config = real
    assert sorted(r["n_particles"] for r in recs) == [1000, 2744]
    assert "bench: --n 1100: the same periodic_box 3D scene as --n 1000; measured once" in capsys.readouterr().err
