"""bench/bench.py after the QA report on the benchmark (/tmp/qa_bench/REPORT.md, findings 1-16): the memory
figure of one configuration, the trade study's flags, one pair count per configuration, the list-reuse
rounds, the yardstick's precision, the memory check, the options a study would ignore, and what the JSON and
the table record of the host.  Tiny configurations; nothing is timed against a limit."""
import io
import json
import os
import subprocess
import sys

import pytest

import sphcore
from benchload import load_bench


def _bench():
    return load_bench("sphcore_bench_qa")


def _refused(capsys, args, bench=None):
    """main(args) must exit 2 with one line on stderr; returns the line."""
    with pytest.raises(SystemExit) as e:
        (bench or _bench()).main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def _parsed(monkeypatch, args):
    """The options main(args) resolves, without running the study (_study replaced)."""
    bench = _bench()
    got = {}

    def study(ap, a, o, threads, out):
        got.update(args=a, o=o)
        return 0

    monkeypatch.setattr(bench, "_study", study)
    assert bench.main(args) == 0
    return got["args"], got["o"]


def _two_threads():
    return [1, 2] if sphcore.effective_threads(2) >= 2 else [1]


# ---------------------------------------------------------------------------- 1. memory of one configuration
def test_a_configurations_rss_does_not_depend_on_what_ran_beside_it(monkeypatch):
    """The group's RSS was shared out pro rata of the tracemalloc peaks: every record of a group had one
    RSS / tracemalloc ratio, and the same simulation read 495 B alone, 300 B beside three others."""
    bench = _bench()
    monkeypatch.setattr(bench, "MIN_TIMED_S", 0.0)
    sc = bench.make_scene("periodic_box", 3, 2.2e4)
    alone = bench.run_config(sc, "gather", "float64", 1, 1, repeat=1)
    group = bench.run_config(sc, "gather", ["float64", "float32"], _two_threads(), 1, repeat=1)
    first = group[0]
    assert (first["precision"], first["threads"]) == ("float64", 1)
    assert 0.8 < first["rss_peak_bytes_per_particle"] / alone["rss_peak_bytes_per_particle"] < 1.25
    ratios = {round(r["rss_peak_bytes_per_particle"] / r["peak_bytes_per_particle"], 6) for r in group}
    assert len(ratios) == len(group)          # each measured on its own, not one share of a total


# ---------------------------------------------------------------------------- 3. one pair count per configuration
def test_the_records_of_one_configuration_share_one_pair_count_of_one_state(monkeypatch):
    bench = _bench()
    monkeypatch.setattr(bench, "MIN_TIMED_S", 0.0)
    sc = bench.make_scene("periodic_box", 3, 1728, integrator="pec")
    recs = bench.run_config(sc, "reftable", ["float64", "float32"], _two_threads(), 4, repeat=3)
    assert len({r["n_pairs"] for r in recs}) == 1
    assert {r["pairs_step"] for r in recs} == {1 + 3 * 4}         # the warm-up and the three batches
    assert all("after step 13" in r["pairs_state"] for r in recs)
    sim = sphcore.Simulation(sc, strategy="reftable", threads=1)
    sim.step(13)
    assert recs[0]["n_pairs"] == bench.pairs_in_range(sim)
    # so the per-pair figures of the thread counts are in the ratio of their interaction times
    if len(recs) > 2:
        r1, r2 = recs[0], recs[1]
        assert r2["gflops"] / r1["gflops"] == pytest.approx(
            (r1["interaction_s"] / r1["evaluations"]) / (r2["interaction_s"] / r2["evaluations"]), rel=1e-9)


# ---------------------------------------------------------------------------- 2, 13. the trade study's flags and plot
def _fake_trade(monkeypatch, rows, warn_for=()):
    """tradeoff.sweep replaced: appends `rows`, with a CompressibilityWarning during the runs named."""
    import warnings

    from sphcore import tradeoff

    def sweep(threads=None, quick=False, into=None):
        for r in rows:
            if r["label"] in warn_for:
                warnings.warn("physics.c0 = 1 m/s is below 10 x the flow's velocity scale", sphcore.CompressibilityWarning)
            into.append(dict(r, steps=10, n_particles=100, precision="float64"))
        return into

    monkeypatch.setattr(tradeoff, "sweep", sweep)


DAM = "dam break 2D (front vs fine run)"
COU = "couette 2D (L2 vs exact)"


def test_trade_rows_that_measure_no_accuracy_are_flagged_and_kept_off_the_front(tmp_path, monkeypatch, capsys):
    """The dam-break knee was `c0 x5`, whose accuracy BENCHMARKS calls error cancellation; the
    CompressibilityWarning that says so is filtered for the whole bench."""
    rows = [{"case": DAM, "label": lab, "wall_s": w, "error": e} for lab, w, e in
            (("baseline", 1.0, 1e-1), ("dx=0.025", 0.2, 1.6e-1), ("cfl=0.4", 0.4, 8e-2), ("c0 x5", 0.42, 2.6e-3),
             ("h/dx=1.7", 0.7, 1.2e-1))]
    rows += [{"case": COU, "label": lab, "wall_s": w, "error": e} for lab, w, e in
             (("baseline", 0.01, 5e-4), ("n=8", 0.004, 2e-3), ("n=32", 0.2, 1e-4), ("odd", 0.003, 1e-5))]
    _fake_trade(monkeypatch, rows, warn_for=("odd",))
    out, png = tmp_path / "t.json", tmp_path / "t.png"
    assert _bench().main(["--trade", "--quick", "--threads", "1", "--json", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    got = {(r["case"], r["label"]): r for r in json.loads(out.read_text())["trade"]}
    c0 = got[DAM, "c0 x5"]
    assert c0["not_accuracy"] and "error cancellation" in c0["not_accuracy"]
    assert not c0["pareto"] and not c0["knee"]
    assert got[DAM, "cfl=0.4"]["knee"]                     # the knee of the rows that measure accuracy
    odd = got[COU, "odd"]                                  # a CompressibilityWarning: recorded and flagged
    assert "below 10 x" in odd["compressibility_warning"] and odd["not_accuracy"] and not odd["pareto"]
    assert got[COU, "baseline"]["not_accuracy"] is None and "compressibility_warning" not in got[COU, "baseline"]
    assert " !  c0 x5" in text and "c0 x5: c0 row: error cancellation" in text
    # the noise caveat: three of the channel case's walls are under 0.05 s, none of the dam break's
    assert got[COU, "n=8"]["wall_noisy"] and not got[DAM, "baseline"]["wall_noisy"]
    parts = {p.split(":")[0]: p for p in text.split("\n\n") if ":" in p}
    assert "(noise:" not in parts[DAM]
    assert "(noise: 3 of the 4 runs took under 0.05 s" in parts[COU]
    assert png.stat().st_size > 10_000


def test_the_trade_plot_names_every_front_point_and_its_tick_labels_do_not_overlap():
    """Only the knee was named (a grey point could not be told from another), and the log axes' minor labels
    ran into each other ('3x10^-1 4x10^-1'), also in docs/bench/trade.png."""
    bench = _bench()
    root = os.path.join(os.path.dirname(__file__), "..")
    rows = json.load(open(os.path.join(root, "docs", "bench", "trade.json")))["trade"]
    rows = [dict(r) for r in rows if r["error"] is not None]
    fig = bench._trade_figure(rows)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    marks = bench._trade_marks([dict(r) for r in rows])
    for ax, (case, (sub, front, k)) in zip(fig.axes, marks.items()):
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        for j, r in enumerate(front, 1):
            assert f"{j}: {r['label']}" in legend, (case, legend)
        assert {t.get_text() for t in ax.texts} >= {str(j) for j in range(1, len(front) + 1)}
        for axis, lo, hi in ((ax.xaxis, *ax.get_xlim()), (ax.yaxis, *ax.get_ylim())):
            boxes = [t.get_window_extent(renderer) for t in axis.get_ticklabels(minor=False) + axis.get_ticklabels(minor=True)
                     if t.get_visible() and t.get_text() and lo <= t.get_position()[0 if axis is ax.xaxis else 1] <= hi]
            for i, a in enumerate(boxes):
                for b in boxes[i + 1:]:
                    assert not a.overlaps(b), (case, axis.axis_name, [t.get_text() for t in axis.get_ticklabels(minor=True)])
    import matplotlib.pyplot as plt

    plt.close(fig)


# ---------------------------------------------------------------------------- 4. --reuse rounds, decimals
def test_reuse_takes_the_best_of_its_rounds_and_prints_small_times(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert _bench().main(["--reuse", "--dim", "2", "--n", "2e3", "--steps", "2", "--threads", "1", "--precision",
                          "float64", "--strategies", "stencil", "--sweep-rounds", "2", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["reuse"]
    assert len(rows) == 4 and {r["rounds"] for r in rows} == {2}
    text = capsys.readouterr().out
    table = [line for line in text.splitlines() if line.startswith("stencil ")]
    assert len(table) == 4 and not any(" 0.000 " in line for line in table), table
    assert "each row the fastest of 2 rounds" in text
    for r in rows:
        assert r["total_s"] == pytest.approx(r["neighbour_s"] + r["interaction_s"] + r["update_s"])
    base = rows[0]["total_s"]
    assert rows[2]["saving_vs_skin0"] == pytest.approx(1 - rows[2]["total_s"] / base)
    assert _bench()._secs(0.000123) == "0.000123" and _bench()._secs(12.3456) == "12.346"


def test_reuse_refuses_repeat(capsys):
    err = _refused(capsys, ["--reuse", "--repeat", "2"])
    assert err.startswith("bench: error: --repeat: --reuse times each skin's --steps once a round") and \
        "--sweep-rounds" in err


# ---------------------------------------------------------------------------- 5. --yardstick's precision, its JSON
def _fake_yardstick(tmp_path, prec="double"):
    exe = tmp_path / "sph_limit_x"
    exe.write_text(f"#!{sys.executable}\nimport sys\nopen({str(tmp_path / 'calls.txt')!r}, 'a').write(' '.join(sys.argv[1:]) + '\\n')\n"
                   f"print('RESULT,{prec},x86-64,216,1,B-list-build,0.1,0.1,0.1,1,1,0,4971,1')\n")
    exe.chmod(0o755)
    return exe


def test_a_yardstick_build_of_another_precision_is_refused_before_anything_runs(tmp_path, capsys):
    """A double build with the default --precision measured every float64 thread count, then exited 2 on
    float32 and wrote no --json."""
    exe = _fake_yardstick(tmp_path)
    err = _refused(capsys, ["--yardstick", str(exe), "--lattice", "6", "--threads", "1", "--precision",
                            "float64,float32", "--json", str(tmp_path / "y.json")])
    assert f"--yardstick {exe}: a float64 build, but --precision float64,float32 has float32" in err
    assert not (tmp_path / "y.json").exists()
    calls = (tmp_path / "calls.txt").read_text().splitlines()
    assert calls and all("-dump" not in c and c.startswith("-l 6 ") for c in calls)     # only the probe ran


def test_a_yardstick_run_takes_its_builds_precision_and_keeps_what_it_measured(tmp_path, monkeypatch, capsys):
    bench = _bench()
    exe = _fake_yardstick(tmp_path, "float")
    got = []

    def yardstick(binaries, lattice, threads, reps, precision, rounds=3):
        got.append(precision)
        if len(got) > 1:
            raise bench.YardstickError("--yardstick x: the second configuration failed")
        return {"yardsticks": {}, "n": 216, "stencil_isa": "generic", "rounds": 1, "row_isa": "generic"}

    monkeypatch.setattr(bench, "yardstick", yardstick)
    monkeypatch.setattr(bench, "print_yardstick", lambda res, file=None: None)
    out = tmp_path / "y.json"
    args = ["--yardstick", str(exe), "--lattice", "6", "--reps", "1", "--rounds", "1", "--json", str(out)]
    assert bench.main(args + ["--threads", "1"]) == 0 and got == ["float32"]     # (the default list: the build's)
    got.clear()
    if sphcore.effective_threads(2) >= 2:
        assert bench.main(args + ["--threads", "1,2"]) == 1
        assert "the second configuration failed" in capsys.readouterr().err
        d = json.loads(out.read_text())
        assert [(r["precision"], r["threads"]) for r in d["yardstick"]] == [("float32", 1)]


def test_a_child_killed_by_a_signal_is_named():
    bench = _bench()
    line = bench._exited("--yardstick", subprocess.CalledProcessError(-11, ["ys"], "", ""))
    assert line == "bench: error: --yardstick ys: exited with code -11 (killed by SIGSEGV)"


# ---------------------------------------------------------------------------- 6. memory up front
def test_a_configuration_that_cannot_fit_is_refused_before_anything_runs(monkeypatch, capsys):
    bench = _bench()
    monkeypatch.setattr(bench, "_mem_available", lambda: 10_000_000)          # 10 MB

    def run_config(*a, **kw):
        raise AssertionError("ran")

    monkeypatch.setattr(bench, "run_config", run_config)
    err = _refused(capsys, ["--dim", "2", "--n", "1e4", "--strategies", "reftable", "--threads", "1",
                            "--precision", "float64,float32"], bench)
    assert err.startswith("bench: error: --n 10000: needs ~") and "GB available (MemAvailable)" in err
    assert "2 simulation(s) alive at once" in err and "give a smaller --n" in err
    # what was estimated: the documented bytes per particle times the simulations alive at once
    sc = bench.make_scene("periodic_box", 2, 1e4)
    need = 2 * bench.bytes_per_particle("reftable", 2, "float64") * sc.estimated_particles()
    assert f"~{need / 1e9:.1f} GB" in err
    monkeypatch.setattr(bench, "_mem_available", lambda: 1_000_000)           # 1 MB: one simulation cannot fit
    for args in (["--reuse", "--dim", "2", "--n", "1e4", "--threads", "1"],
                 ["--physics", "--dim", "2", "--n", "1e4", "--threads", "1"]):
        assert "--n 10000: needs ~" in _refused(capsys, args, bench)


def test_the_yardstick_lattice_has_an_upper_bound(tmp_path, monkeypatch, capsys):
    bench = _bench()
    err = _refused(capsys, ["--yardstick", "/bin/true", "--lattice", "400"], bench)
    assert f"--lattice 400: must be <= {bench.MAX_LATTICE}" in err and bench.MAX_LATTICE ** 3 <= 20_000_000
    monkeypatch.setattr(bench, "_mem_available", lambda: 10_000_000)
    err = _refused(capsys, ["--yardstick", str(_fake_yardstick(tmp_path)), "--lattice", "60", "--threads", "1"], bench)
    assert "--lattice 60: needs ~" in err and "give a smaller --lattice" in err


# ---------------------------------------------------------------------------- 7, 8. defaults and ignored options
@pytest.mark.parametrize("mode", ["--reuse", "--physics"])
def test_reuse_and_physics_run_bare(monkeypatch, mode):
    """--help shows them bare; they failed on the sweep's default --n list, blaming an --n not typed."""
    args, o = _parsed(monkeypatch, [mode])
    assert o.ns == [10000] and len(o.threads) >= 1


@pytest.mark.parametrize("args, words", [
    (["--yardstick", "/bin/true", "--n", "5"], "--n: --yardstick times the yardstick's own input"),
    (["--yardstick", "/bin/true", "--strategies", "stencil"], "--strategies: --yardstick times"),
    (["--yardstick", "/bin/true", "--steps", "7"], "--steps: --yardstick times"),
    (["--yardstick", "/bin/true", "--scene", "dam_break"], "--scene: --yardstick times"),
    (["--yardstick", "/bin/true", "--integrator", "symplectic"], "--integrator: --yardstick times"),
    (["--yardstick", "/bin/true", "--sweep-rounds", "2"], "--sweep-rounds: --yardstick times"),
    (["--yardstick", "/bin/true", "--dim", "2"], "--dim: --yardstick times"),
    (["--yardstick", "/bin/true", "--repeat", "3"], "--repeat: --yardstick times"),   # (even at the default value)
    (["--pysph", "/bin/sh", "--sweep-rounds", "2"], "--sweep-rounds: --pysph alternates --rounds rounds"),
    (["--trade", "--steps", "3"], "--steps: --trade sweeps its own cases"),
])
def test_options_a_study_would_ignore_are_refused_by_name(capsys, args, words):
    assert words in _refused(capsys, args)


@pytest.mark.parametrize("mode", [["--reuse"], ["--physics"], ["--trade"], ["--pysph", "/bin/sh"]])
def test_one_thread_count_studies_refuse_several(capsys, mode):
    if sphcore.effective_threads(2) < 2:
        pytest.skip("one thread here")
    err = _refused(capsys, mode + ["--threads", "1,2"])
    assert f"--threads 1,2: {mode[0]} runs one thread count; give one" in err


# ---------------------------------------------------------------------------- 9, 10. small scenes, whole numbers
@pytest.mark.parametrize("args, words", [
    (["--scene", "dam_break", "--dim", "2", "--n", "1"], "--n 1: the 2D dam_break's fluid column would be 0.7 particles "
                                                          "across; the bench needs at least 4"),
    (["--scene", "dam_break", "--dim", "2", "--n", "10"], "--n >= 32"),
    (["--scene", "dam_break", "--dim", "3", "--n", "100"], "--n >= 128"),
    (["--physics", "--dim", "2", "--n", "10"], "--n >= 32"),
    (["--steps", "1.5"], "--steps 1.5: must be a whole number"),
    (["--repeat", "0"], "--repeat 0: must be >= 1"),
    (["--yardstick", "/bin/true", "--lattice", "abc"], "--lattice 'abc': not a number"),
])
def test_small_scenes_and_bad_whole_numbers_name_the_option(capsys, args, words):
    assert words in _refused(capsys, args)


def test_whole_number_options_take_e_notation(monkeypatch):
    args, o = _parsed(monkeypatch, ["--steps", "1e3", "--repeat", "2e0", "--sweep-rounds", "1e1", "--dim", "2",
                                    "--n", "32", "--scene", "dam_break"])
    assert (args.steps, args.repeat, args.sweep_rounds) == (1000, 2, 10) and o.ns == [32]
    args, o = _parsed(monkeypatch, ["--yardstick", "/bin/true", "--lattice", "1e1", "--reps", "1e0", "--rounds", "2e0",
                                    "--precision", "float64"])
    assert (args.lattice, args.reps, args.rounds) == (10, 1, 2)


# ---------------------------------------------------------------------------- 11. docs
def test_the_docs_commands_write_no_records_and_say_the_trade_duration():
    root = os.path.join(os.path.dirname(__file__), "..")
    doc = open(os.path.join(root, "docs", "BENCHMARKS.md")).read()
    block = doc[doc.index("Commands (all from the repository root"):]
    block = block[:block.index("```", block.index("```") + 3)]
    assert "python bench/bench.py --trade" in block
    for line in block.splitlines():
        if "bench.py" in line:            # copied, a command must not write over the records in docs/bench
            assert "--json docs/bench" not in line and "--plot docs/bench" not in line, line
    buf = io.StringIO()
    with pytest.raises(SystemExit):
        import contextlib

        with contextlib.redirect_stdout(buf):
            _bench().main(["--help"])
    help_text = " ".join(buf.getvalue().split())
    assert "the full study about 30 s to a minute" in help_text and "takes minutes" not in help_text
    assert "the full `--trade` takes about 30 s" in " ".join(doc.split()).lower()
    for key in ('"records"', '"physics"', '"pysph"', '"reuse"', '"trade"', '"yardstick"'):
        assert key in help_text


def test_the_documented_row_fields_are_the_rows_fields(tmp_path, monkeypatch):
    """--help's JSON layout lists the fields of the studies' rows (DESIGN's list is the sweep's records only)."""
    bench = _bench()
    layout = " ".join(bench.JSON_LAYOUT.split())
    out = tmp_path / "r.json"
    assert bench.main(["--reuse", "--dim", "2", "--n", "2e3", "--steps", "1", "--threads", "1", "--precision",
                       "float64", "--strategies", "stencil", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for k in d["reuse"][0]:
        assert k in layout, k
    for k in d["machine"]:
        assert k in layout, k
    _fake_trade(monkeypatch, [{"case": COU, "label": "baseline", "wall_s": 0.1, "error": 1e-3}])
    assert bench.main(["--trade", "--quick", "--threads", "1", "--json", str(out)]) == 0
    for k in json.loads(out.read_text())["trade"][0]:
        assert k in layout, k


# ---------------------------------------------------------------------------- 12, 14, 16. command, eff, host state
_TINY = ["--quick", "--dim", "2", "--strategies", "stencil", "--threads", "1", "--precision", "float64",
         "--steps", "1", "--repeat", "1"]


def test_the_json_records_the_command_as_invoked_and_the_hosts_state(tmp_path, monkeypatch, capsys):
    out = tmp_path / "b.json"
    monkeypatch.setenv("SPHCORE_BENCH_PROG", "sphcore bench")
    monkeypatch.setenv("OMP_WAIT_POLICY", "passive")
    assert _bench().main(_TINY + ["--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["command"] == "sphcore bench " + " ".join(_TINY + ["--json", str(out)])
    m = d["machine"]
    assert m["omp_wait_policy"] == "passive"
    assert len(m["loadavg_start"]) == 3 and len(m["loadavg_end"]) == 3
    head = capsys.readouterr().out.splitlines()[0]
    assert "OMP_WAIT_POLICY=passive" in head and "load average" in head


def test_the_table_prints_no_efficiency_for_one_thread_and_flags_a_low_one():
    rec = dict(scene="periodic_box", dim=3, n_particles=10_000, strategy="reftable", precision="float64",
               threads=1, neighbour_ns_per_particle_eval=12.0, interaction_ns_per_particle_eval=120.0,
               ns_per_particle_step=200.0, ns_per_pair=3.0, neighbours_per_particle=80.0, gflops=7.5,
               parallel_efficiency_interaction=1.0, peak_bytes_per_particle=1400.0)
    buf = io.StringIO()
    _bench().print_table([rec, dict(rec, threads=2, parallel_efficiency_interaction=0.31)], file=buf)
    head, r1, r2 = buf.getvalue().splitlines()[:3]
    end = head.index("eff") + len("eff")
    assert r1[:end].endswith("-") and "1.00" not in r1
    assert r2[:end].endswith("0.31?")
    assert "eff?: below 0.5: a loaded host?" in buf.getvalue()
