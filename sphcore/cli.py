"""The ``sphcore`` command.

    sphcore run SCENE|scene.json [--set key=value ...] [--t-end T] [--strategy S] [--precision P]
                [--threads N] [--every DT] [-o out.h5] [--resume out.h5] [--checkpoint-every K]
    sphcore scenes                  builders with their parameters and defaults
    sphcore info [out.h5]           a results file's summary (without a file: how sphcore was built)
    sphcore plot out.h5 [--frame K] [--field p] [-o frame.png] [--size WxH] | --series
    sphcore serve [--host H] [--port P] [--data-dir DIR]
    sphcore bench ...               bench/bench.py with the remaining arguments

Exit codes: 0 success, 2 bad input (the message names the field), 3 the run diverged, 130 interrupted,
1 anything else.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import time as _time
import warnings
from pathlib import Path

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_DIVERGED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class UsageError(Exception):
    """Bad input: printed as one line, exit code 2."""


def _err(msg: str):
    print(f"sphcore: error: {msg}", file=sys.stderr)


def _check_writable(opt: str, path, special: bool = False, results: bool = False, reads=None) -> None:
    """A file the command will write: refused before any work when it cannot be created (see
    sphcore.io.check_writable; ``special``: a FIFO or a device will do; ``results``: a results file, not
    named .xmf) or when it is the file the command reads (``reads``: `probe x.h5 -o x.h5` replaced the
    results with the CSV)."""
    from .io import check_writable

    try:
        check_writable(path, opt, special, results)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if reads is not None and Path(path).exists() and Path(reads).exists() and Path(path).samefile(reads):
        raise UsageError(f"{opt} {path}: is the file this command reads; write to another file")


# ---------------------------------------------------------------------------------------------- scenes
_NONFINITE = re.compile(r"(?<![\w.])([+-]?)(nan|inf|infinity)(?![\w.])", re.IGNORECASE)


def _parse_value(text: str):
    try:
        return json.loads(text)
    except ValueError:
        pass
    if text.lstrip().startswith(("[", "{")):
        # a list with nan or inf in it ("[0,nan]") is not JSON: read it with JSON's NaN / Infinity, so that the
        # field's own check names the non-finite entry (it said "Input should be a valid list")
        try:
            return json.loads(_NONFINITE.sub(lambda m: m[1] + ("NaN" if m[2].lower() == "nan" else "Infinity"),
                                             text))
        except ValueError:
            pass
    return text


def parse_sets(items) -> dict:
    """['dim=2', 'dx=0.01', 'physics.c0=20'] -> {'dim': 2, 'dx': 0.01, 'physics.c0': 20}."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"--set {item!r}: expected key=value")
        k, v = item.split("=", 1)
        k = k.strip()
        if not k:
            raise UsageError(f"--set {item!r}: empty key")
        out[k] = _parse_value(v.strip())
    return out


def _apply_dotted(data: dict, dotted: dict) -> dict:
    """physics.c0=30 sets data["physics"]["c0"]; a list's items by index, motion.0.amplitude=0.03."""
    for key, value in dotted.items():
        parts = key.split(".")
        node = data
        for p in parts[:-1]:
            if isinstance(node, list):
                if not (p.isdecimal() and int(p) < len(node)):
                    raise UsageError(f"--set {key}: {p!r} is not an index of its list (0..{len(node) - 1})")
                node = node[int(p)]
            elif isinstance(node.get(p), (dict, list)):
                node = node[p]
            else:
                raise UsageError(f"--set {key}: {p!r} is not a section of the scene")
            if not isinstance(node, (dict, list)):
                raise UsageError(f"--set {key}: {p!r} is not a section of the scene")
        last = parts[-1]
        if isinstance(node, list):
            if not (last.isdecimal() and int(last) < len(node)):
                raise UsageError(f"--set {key}: {last!r} is not an index of its list (0..{len(node) - 1})")
            node[int(last)] = value
        else:
            node[last] = value
    return data


def _reparameterised(data: dict, plain: dict, dotted: dict) -> dict:
    """A builder-made Scene JSON with builder parameters in --set (``dx=0.03`` or ``builder.params.dx=0.03``;
    both are taken out of ``plain`` / ``dotted``): the scene its builder makes of the new parameters, with the
    file's own edits kept (sphcore.scene.remade_with_params).  (A changed dx was refused: "differs from what
    builder 'dam_break' makes of its params", and --set builder.params.dx so too, the other way round.)
    Other files pass unchanged."""
    import sphcore
    from .scene import remade_with_params

    b = data.get("builder")
    name = b.get("name") if isinstance(b, dict) else None
    if name not in sphcore.scenes.BUILDERS or not isinstance(b.get("params"), dict):
        return data
    entry = sphcore.scenes.BUILDERS[name]
    new = {k: plain.pop(k) for k in list(plain) if k in entry.params}
    prefix = "builder.params."
    new.update({k[len(prefix):]: dotted.pop(k) for k in list(dotted) if k.startswith(prefix)})
    if not new:
        return data
    try:
        return remade_with_params(data, new)
    except ValueError as exc:
        msg = str(exc).replace("edit the motion (motion.K.<field>)", "edit the motion with --set motion.K.<field>=...")
        raise UsageError(f"--set {msg}") from None


def load_scene(spec: str, sets: dict):
    """A Scene from a builder name or a Scene JSON file, with --set overrides.  Builder parameters, Run
    fields and ``diagnostics`` are plain keys (dim=2, t_end=0.5, diagnostics='["front","energy"]'); any
    scene field can be set by its dotted path (physics.c0=20, run.cfl=0.1).  For a JSON file a plain Run
    field goes to run.<key>; a builder-made file takes its builder's parameters too (dx=0.03, or
    builder.params.dx=0.03), and is made again from them, its own edits kept."""
    from pydantic import ValidationError

    import sphcore
    from sphcore.scene import Run, Scene

    plain = {k: v for k, v in sets.items() if "." not in k}
    dotted = {k: v for k, v in sets.items() if "." in k}
    try:
        if spec in sphcore.scenes.BUILDERS:
            entry = sphcore.scenes.BUILDERS[spec]
            scene_level = {"diagnostics"} - set(entry.params)   # a Scene field a builder does not take
            allowed = set(entry.params) | set(Run.model_fields) | scene_level
            unknown = sorted(set(plain) - allowed)
            if unknown:
                raise UsageError(f"--set {unknown[0]}: unknown parameter of scene {spec!r}; known: "
                                 f"{', '.join(sorted(allowed))}")
            dotted = {**{k: plain.pop(k) for k in scene_level & set(plain)}, **dotted}
            scene = sphcore.scenes.build(spec, **plain)
            # run.<field> also goes to the builder as the plain Run field, which it may derive from (couette
            # and poiseuille make their fixed step for the integrator given: a run.integrator edit afterwards
            # kept the symplectic step, 1.74x pec's viscous limit); checked first by its dotted path, so that
            # a bad value is named as it was given
            run_keys = sphcore.scenes.run_fields_of(dotted, plain)
            if run_keys:
                Scene.model_validate(_apply_dotted(json.loads(scene.model_dump_json()), dotted))
                scene = sphcore.scenes.build(spec, **plain, **run_keys)
                dotted = {k: v for k, v in dotted.items() if not (k.startswith("run.") and k[4:] in run_keys)}
        else:
            p = Path(spec)
            if p.is_dir():
                raise UsageError(f"scene: {spec!r} is a directory; give a scene name or a Scene JSON file")
            if not p.exists():
                if p.suffix.lower() == ".json":
                    raise UsageError(f"scene: file {spec!r} not found")
                raise UsageError(f"scene: unknown scene {spec!r}; known: {', '.join(sorted(sphcore.scenes.BUILDERS))} "
                                 f"(or a Scene JSON file)")
            try:
                data = json.loads(p.read_text())
            except ValueError as exc:
                raise UsageError(f"scene: {spec} is not valid JSON ({exc})") from None
            if not isinstance(data, dict):
                raise UsageError(f"scene: {spec} must hold a JSON object")
            data = _reparameterised(data, plain, dotted)
            for k, v in plain.items():
                if k in Run.model_fields:
                    data.setdefault("run", {})[k] = v
                else:
                    data[k] = v
            scene = Scene.model_validate(data)
        if dotted:
            scene = Scene.model_validate(_apply_dotted(json.loads(scene.model_dump_json()), dotted))
        return scene
    except ValidationError as exc:
        from .scene import validation_message

        raise UsageError(f"scene: {validation_message(exc)}") from None
    except TypeError as exc:
        raise UsageError(f"scene {spec!r}: {exc}") from None
    except (ValueError, KeyError) as exc:
        raise UsageError(str(exc).strip("'\"")) from None


# ---------------------------------------------------------------------------------------------- progress
class _Progress:
    """tqdm bar over simulated time on a terminal, plain log lines (at most one per second) otherwise."""

    def __init__(self, t_end, t0=0.0, tty=None, quiet=False, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.tty = self.stream.isatty() if tty is None else tty
        self.quiet = quiet
        self.t_end = t_end
        self.bar = None
        self.last_log = 0.0
        self.last_step = None
        if self.tty and not quiet:
            from tqdm import tqdm

            self.bar = tqdm(total=t_end, initial=min(t0, t_end), unit="s(sim)", unit_scale=False,
                            file=self.stream, dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]")

    def __call__(self, info):
        if self.quiet:
            return True
        if self.bar is not None:
            self.bar.n = min(info["time"], self.t_end)
            self.bar.set_postfix_str(f"step {info['step']}, {info['steps_per_s']:.1f} steps/s", refresh=False)
            self.bar.refresh()
        else:
            now = _time.monotonic()
            if info["step"] == self.last_step:
                return True
            if now - self.last_log >= 1.0 or info["time"] >= self.t_end:
                self.last_step = info["step"]
                self.last_log = now
                eta = info.get("eta")
                eta_s = f"{eta:.1f} s" if eta is not None and math.isfinite(eta) else "?"
                print(f"step {info['step']}  t = {info['time']:.6g} / {self.t_end:.6g} s  "
                      f"({100 * info['fraction']:.1f}%)  {info['steps_per_s']:.1f} steps/s  ETA {eta_s}",
                      file=self.stream, flush=True)
        return True

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


#: `sphcore info`'s word on an LZF file (sphcore.io.LZF_NOTE, shorter)
LZF_TEXT = "readable with h5py (sphcore.load) only: not by ParaView/VTK's XDMF reader, HDFView, h5dump, C or MATLAB"


def _threads_text(sim):
    text = f"{sim.threads} thread{'s' if sim.threads != 1 else ''}"
    if sim.threads_used != sim.threads:
        text += f", {sim.threads_used} used (fewer than {sim.particles_per_thread} particles per thread)"
    return text


def _used(s) -> str:
    u = s.get("threads_used")
    return "" if u is None or u == s["threads"] else f" ({u} used: a small run)"


def _excluded_text(k, n_fluid, t_first):
    return (f"excluded: {k} fluid particle{'s' if k != 1 else ''} ({100 * k / max(n_fluid, 1):.3g} % of the fluid) "
            f"left the domain and were removed, the first at t = {t_first:.6g} s (run.max_out_fraction)")


def _summary(sim, out, wall, steps0, status):
    steps = sim.steps - steps0
    t = sim.timings
    total = sum(t.values()) or 1e-30
    count = f"{sim.n_initial} particles, {sim.n} at the end" if sim.n_excluded else f"{sim.n} particles"
    lines = [f"{status}: {sim.scene.name} ({sim.dim}D, {count}, {sim.strategy}, {sim.precision}, "
             f"{_threads_text(sim)})",
             f"  {steps} steps to t = {sim.time:.6g} s in {wall:.2f} s wall"
             f" ({steps / wall if wall > 0 else 0.0:.1f} steps/s), "
             + (f"no pair list ({sim.strategy} finds the pairs in its cell walk)"
                if sim.strategy in ("gather", "stencil") else f"{sim.n_pairs} pairs")]
    lines.append("  timings: " + ", ".join(f"{k} {v:.3f} s ({100 * v / total:.0f}%)" for k, v in t.items()))
    if sim.n_excluded:
        lines.append(f"  {_excluded_text(sim.n_excluded, sim.n_fluid_initial, sim.excluded['t'][0])}")
    if out:
        xmf = Path(out).with_suffix(".xmf")
        if not xmf.exists():
            lines.append(f"  results: {out}")
        elif _compression(out) == "lzf":   # (the sidecar points ParaView at datasets it cannot decompress)
            lines.append(f"  results: {out} (XDMF sidecar {xmf}; LZF-compressed: {LZF_TEXT}; use --compress "
                         f"gzip for them)")
        else:
            lines.append(f"  results: {out} (ParaView: {xmf})")
    return "\n".join(lines)


def _compression(path) -> str:
    """The results file's compression attribute ('none', 'lzf', 'gzip:N'; 'none' if it cannot be read): the
    one attribute (load() would read every frame's metadata for it)."""
    from .io import _open_read, _plain

    try:
        with _open_read(path) as f:
            return str(_plain(f.attrs.get("compression", "none")))
    except OSError:
        return "none"


def _interrupted_text(out, sim) -> str:
    """What an interrupted run left in ``out``, read back from the file: a stop comes with a checkpoint (and a
    stop frame, unless a grid frame holds the state already) at the step it stopped at, but a second Ctrl-C
    while they were being written, or one that cut a step off half-way, skips them (it said "finalised"
    with a checkpoint that was an older one)."""
    import warnings as _w

    from .io import CheckpointError, ResultsFileError, load, read_checkpoint

    try:
        with _w.catch_warnings():
            _w.simplefilter("ignore")
            attrs = read_checkpoint(out)[2]
        ck = (int(attrs.get("steps", -1)), float(attrs.get("time", math.nan)))
    except (CheckpointError, OSError, ValueError):
        ck = None
    try:
        res = load(out)
        framed = len(res) > 0 and int(res.steps[-1]) == sim.steps
    except (ResultsFileError, OSError):
        framed = False
    if ck is not None and ck[0] == sim.steps:
        return f"{out} finalised with a checkpoint at this step (continue with: sphcore run --resume {out})"
    skipped = "its final checkpoint " + ("was" if framed else "and stop frame were")
    why = ("the step under way was cut off half-way" if getattr(sim, "_mid_step", False)
           else f"a second interrupt came before {'it was' if framed else 'they were'} written")
    if ck is None:
        return (f"{out} finalised, but {skipped} skipped ({why}): it holds no checkpoint, so it cannot be "
                f"resumed; its frames are kept")
    return (f"{out} finalised, but {skipped} skipped ({why}); its newest checkpoint is at step {ck[0]}, "
            f"t = {ck[1]:.6g} s (continue with: sphcore run --resume {out}, which recomputes the steps after it)")


def _picture(out) -> None:
    try:
        from .plot import plot_frame

        png = plot_frame(out)
        print(f"  picture: {png}")
    except Exception as exc:  # matplotlib missing / no frames: the run itself succeeded
        print(f"  (no picture: {exc}; --no-plot skips it)", file=sys.stderr)


def cmd_run(args) -> int:
    import sphcore

    if args.compress:
        from .io import _compression_opts

        try:
            _compression_opts(args.compress)
        except ValueError as exc:
            raise UsageError(f"--compress: {exc}") from None
        os.environ["SPHCORE_COMPRESSION"] = args.compress
    else:
        from .io import compression_env_error

        if compression_env_error():     # (was a traceback from the writer, after the run was set up)
            raise UsageError(f"{compression_env_error()} (or give --compress)")
    for name in ("t_end", "every"):
        v = getattr(args, name)
        if v is not None and not (v > 0 and math.isfinite(v)):
            raise UsageError(f"--{name.replace('_', '-')}: must be a finite number > 0, got {v}")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads: must be >= 1, got {args.threads}")
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise UsageError(f"--checkpoint-every: must be >= 1, got {args.checkpoint_every}")
    if args.max_steps is not None and args.max_steps < 1:
        raise UsageError(f"--max-steps: must be >= 1, got {args.max_steps}")
    if args.resume:
        if args.scene is not None or args.set:
            raise UsageError("--resume: the scene comes from the checkpoint; drop SCENE and --set (run settings "
                             "that may change on a resume have their own options: --t-end, --every, --max-steps, "
                             "--checkpoint-every)")
        if args.precision is not None:
            raise UsageError("--precision: cannot change on resume")
        if not Path(args.resume).exists():
            raise UsageError(f"--resume: file {args.resume!r} not found")
        if args.output == "":
            raise UsageError("-o: empty path: give a file's path (or leave -o out)")
        out = args.output or args.resume
        _check_writable("-o", out, results=True)   # (before the particles are loaded)
        from .io import CheckpointError, ResultsFileError

        try:
            sim = sphcore.Simulation.resume(args.resume, threads=args.threads, t_end=args.t_end, every=args.every,
                                            strategy=args.strategy)
        except (CheckpointError, ResultsFileError) as exc:
            raise UsageError(f"--resume: {exc}") from None
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    else:
        if args.scene is None:
            raise UsageError("scene: give a scene name or a Scene JSON file (see `sphcore scenes`), or --resume")
        scene = load_scene(args.scene, parse_sets(args.set))
        if args.output == "":   # (was: the default name, silently)
            raise UsageError("-o: empty path: give a file's path (or leave -o out)")
        out = args.output or f"{Path(args.scene).stem if scene.name == 'custom' else scene.name}.h5"
        if Path(args.scene).is_file() and Path(out).exists() and Path(out).samefile(args.scene):
            raise UsageError(f"-o {out}: is the scene file itself; the results go to an HDF5 file of their own")
        _check_writable("-o", out, results=True)   # (before the particles are built)
        try:
            sim = sphcore.Simulation(scene, strategy=args.strategy, precision=args.precision, threads=args.threads)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if args.threads is not None and sim.threads < args.threads and not args.quiet:
        print(f"sphcore: --threads {args.threads}: OpenMP offers {sim.threads} here; running {sim.threads}",
              file=sys.stderr)
    t_end = sim.scene.run.t_end if args.t_end is None else args.t_end
    if sim.time >= t_end and args.max_steps is None:
        if not (args.resume and args.t_end is None and out == args.resume and _status(args.resume) == "running"):
            raise UsageError(f"--t-end: the run is already at t = {sim.time:.6g} >= t_end = {t_end:.6g}")
        # its last checkpoint is at the end, but the file was never finalised (the writer was killed while
        # closing it): the run below has no step to make and only finalises the file
        print(f"sphcore: {out} reached t_end = {t_end:.6g} s but was not finalised (its writer was stopped while "
              f"closing it); finalising it", file=sys.stderr)
    steps0 = sim.steps
    bar = _Progress(t_end, t0=sim.time, quiet=args.quiet)
    if not args.quiet:
        what = f"resuming {args.resume} at step {sim.steps}, t = {sim.time:.6g} s" if args.resume else \
            f"running {sim.scene.name}"
        print(f"{what}: {sim.n} particles, {sim.dim}D, {sim.strategy}/{sim.precision}, {_threads_text(sim)}, "
              f"t_end = {t_end:.6g} s -> {out}", file=sys.stderr, flush=True)

    # Ctrl-C / SIGTERM ask the run to stop at the next step boundary (a consistent state for the final
    # frame and checkpoint); a second one interrupts at once.
    stop = []

    def _on_signal(signum, frame):
        if stop:
            raise KeyboardInterrupt("interrupted twice")
        stop.append(signum)
        print("\nsphcore: stopping after this step (again to abort)", file=sys.stderr, flush=True)

    old = {}
    for sig in (signal.SIGINT, getattr(signal, "SIGTERM", None)):
        if sig is not None:
            try:
                old[sig] = signal.signal(sig, _on_signal)
            except ValueError:  # pragma: no cover - not the main thread
                pass
    from .io import ResultsFileError

    wall0 = _time.perf_counter()
    code, status = EXIT_OK, "done"
    try:
        sim.run(t_end=t_end, output=out, every=args.every, progress=bar, max_steps=args.max_steps,
                checkpoint_every=args.checkpoint_every, cancel=lambda: bool(stop))
    except sphcore.SimulationDiverged as exc:
        bar.close()
        print(f"sphcore: diverged: {exc}", file=sys.stderr)
        code, status = EXIT_DIVERGED, "diverged"
    except ResultsFileError as exc:       # the output cannot be opened or appended to: nothing was run
        bar.close()
        opt = "-o" if args.output and str(exc).startswith(str(args.output)) else "--resume" if args.resume else "-o"
        raise UsageError(f"{opt}: {exc}") from None
    except (KeyboardInterrupt, sphcore.Cancelled):
        bar.close()
        print(f"\nsphcore: interrupted at step {sim.steps}, t = {sim.time:.6g} s; {_interrupted_text(out, sim)}",
              file=sys.stderr)
        code, status = EXIT_INTERRUPTED, "interrupted"
    finally:
        bar.close()
        for sig, h in old.items():
            signal.signal(sig, h)
    wall = _time.perf_counter() - wall0
    if code == EXIT_OK and sim.time < t_end:
        # (was "done", with the progress bar at 100 %: the step limit, not t_end, ended the run)
        limit = args.max_steps if args.max_steps is not None else sim.scene.run.max_steps
        status = f"stopped at max_steps = {limit}"
    print(_summary(sim, out, wall, steps0, status))
    if status.startswith("stopped at max_steps"):
        print(f"  short of t_end = {t_end:.6g} s; continue with: sphcore run --resume {out}")
    if not args.no_plot and Path(out).exists():
        _picture(out)
    return code


# ---------------------------------------------------------------------------------------------- others
def cmd_scenes(args) -> int:
    import sphcore

    if args.json:
        print(json.dumps({name: {"params": e.params, "limits": e.limits, "doc": e.doc}
                          for name, e in sphcore.scenes.BUILDERS.items()}, indent=2, default=str))
        return EXIT_OK
    for name in sorted(sphcore.scenes.BUILDERS):
        e = sphcore.scenes.BUILDERS[name]
        print(name)
        for line in (e.doc or "").splitlines():
            print(f"    {line}")
        limits = e.limits
        for k, v in e.params.items():
            print(f"    --set {f'{k}={json.dumps(v)}':28s} {limits.get(k, '')}".rstrip())
        print()
    from sphcore.scene import Run

    print("run settings (any scene): " + ", ".join(f"{k}={json.dumps(f.default)}" for k, f in Run.model_fields.items()))
    return EXIT_OK


def _status(path):
    from .io import ResultsFileError, load

    try:
        return load(path).status
    except (ResultsFileError, OSError):
        return None


def _open_result(path):
    from .io import ResultsFileError, load

    if not Path(path).exists():
        raise UsageError(f"file {path!r} not found")
    try:
        return load(path)
    except ResultsFileError as exc:
        raise UsageError(str(exc)) from None


def cmd_info(args) -> int:
    import sphcore

    if args.file is None:
        info = sphcore.build_info()
        print(json.dumps({"sphcore": sphcore.__version__, **info}, indent=2, default=str))
        if info["simd_env_error"]:      # shown in full, then refused as a run would refuse it
            raise UsageError(f"info: {info['simd_env_error']} (a run refuses to start)")
        return EXIT_OK
    res = _open_result(args.file)
    if args.xdmf:
        from .io import write_xdmf

        try:
            print(f"wrote {write_xdmf(args.file)}")
        except ValueError as exc:       # (a name XDMF cannot refer to)
            raise UsageError(str(exc)) from None
    s = res.summary()
    if args.json:
        print(json.dumps(s, indent=2, default=str))
        return EXIT_OK
    count = f"{s['n_particles']} particles"
    if s["excluded"] and len(res):
        count += f", {len(res[-1].id)} in the last frame"
    if s.get("n_fluid") is not None:
        count += f", {s['n_fluid']} fluid"
    threads = s["threads"]
    print(f"{s['path']}: {s['scene']} ({s['dim']}D, {count}), {s['strategy']}/{s['precision']}, "
          f"{threads} thread{'' if threads == 1 else 's'}{_used(s)}, sphcore {s['version']}")
    if s.get("h") is not None:
        print(f"  h = {s['h']:.6g} m, dx = {s['dx']:.6g} m, c0 = {s['c0']:.6g} m/s, rho0 = {s['rho0']:.6g} kg/m^3; "
              f"{s['integrator'] or '?'} integrator; a frame every {s['every']:.6g} s to t_end = {s['t_end']:.6g} s")
        if s.get("wall_model") == "adami":
            print("  walls: Adami's pressure from the fluid (physics.wall_model = adami)")
    comp = s.get("compression") or "none"
    print(f"  compression: {comp}" + (f" ({LZF_TEXT})" if comp == "lzf" else ""))
    status = s["status"]
    if status == "running":
        status += " (not finalised: the writer was killed or is still running)"
    print(f"  status: {status}" + (f" -- {s['reason']}" if s["reason"] and s["reason"] != s["status"] else ""))
    if len(res):
        print(f"  frames: {len(res)}, t = {s['t_first']:.6g} .. {s['t_last']:.6g} s, steps {int(res.steps[0])} .. "
              f"{int(res.steps[-1])}")
    else:
        print("  frames: none")
    if s["checkpoints"]:
        print("  checkpoints: " + ", ".join(f"step {c['step']} (t = {c['time']:.6g})" for c in s["checkpoints"]))
    if s["resumes"]:
        def resumed(r):   # (a resume into a new file names its source: its first frame repeats that state)
            src = r.get("from")
            return str(r["step"]) + (f" (from {src}: frame 0, flagged resume_start, is that file's state)" if src
                                     else "")

        print("  resumed at steps: " + ", ".join(resumed(r) for r in s["resumes"]))
    if s["excluded"]:
        print(f"  {_excluded_text(s['excluded'], int(res.attrs.get('n_fluid', 0)), s['excluded_first_t'])}")
    try:
        motion, damping = res.scene.motion, res.scene.damping
    except Exception:   # (a scene this version cannot read: the rest of the summary still prints)
        motion, damping = [], []
    for k, z in enumerate(damping):
        beyond = "everywhere beyond" if z.overlimit is None else f"{z.overlimit:g} m beyond"
        print(f"  damping[{k}]: from {z.start} to {z.end} ({z.length():g} m, full {beyond}), redumax "
              f"{z.redumax:g} 1/s" + (f", factor {z.factor}" if z.factor is not None else ""))
    for k, m in enumerate(motion):
        where = (f"along {m.direction}" if m.kind == "translate"
                 else f"about {m.center}" + (f", axis {m.axis}" if m.axis is not None else ""))
        print(f"  motion[{k}]: {m.kind} {where}, {m.describe()}, from t = {m.start:g} s; the walls starting in "
              f"{m.select_lo} .. {m.select_hi}")
    from .io import MODULES

    t = {k: s["timings"][k] for k in MODULES if k in s["timings"]}
    total = sum(t.values()) or 1e-30
    print("  timings: " + ", ".join(f"{k} {v:.3f} s ({100 * v / total:.0f}%)" for k, v in t.items()))
    print(f"  created {s['created']}, finished {s['finished'] or '-'}, cpu {s['cpu']}")
    return EXIT_OK


def _slab(text):
    """'LO,HI' -> (lo, hi) for plot --slab (checked by plot_frame), or None."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--slab: expected LO,HI in m (e.g. 0.1,0.2), got {text!r}") from None


def cmd_plot(args) -> int:
    from .plot import parse_size, plot_frame, plot_series

    res = _open_result(args.file)
    if args.output:
        _check_writable("-o", args.output, reads=args.file)
        from .plot import check_image_path

        try:
            check_image_path(args.output, "-o")
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    try:
        size = parse_size(args.size) if args.size else None
        if args.series:
            if args.field is not None:
                raise UsageError("--field: --series draws the diagnostics over time, not a field; drop one")
            if args.frame is not None:   # was drawn over all frames, the --frame silently dropped
                raise UsageError("--frame: --series draws the diagnostics over all frames; drop one")
            for opt, val in (("--kinds", args.kinds), ("--slab", args.slab)):
                if val is not None:
                    raise UsageError(f"{opt}: --series draws the diagnostics over time, not particles; drop one")
            png = plot_series(res, out=args.output, **({"size": size} if size else {}))
        else:
            n = len(res)
            if n == 0:
                raise UsageError(f"{args.file}: the file holds no frames")
            if args.frame is None:
                args.frame = -1
            if not -n <= args.frame < n:
                raise UsageError(f"--frame: {args.frame} out of range, the file has {n} frames (0..{n - 1})")
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                png = plot_frame(res, frame=args.frame, field=args.field or "p", out=args.output,
                                 kinds=args.kinds or "all", slab=_slab(args.slab),
                                 **({"size": size} if size else {}))
            for w in caught:     # (non-finite values not drawn): one line, not Python's warning format
                print(f"sphcore: warning: {w.message}", file=sys.stderr)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print(png)
    return EXIT_OK


def _coords(opt: str, text: str) -> list:
    try:
        return [float(c) for c in text.split(",")]
    except ValueError:
        raise UsageError(f"{opt} {text}: expected comma-separated numbers, e.g. {opt} 0.5,0.1") from None


def cmd_probe(args) -> int:
    from .probe import column_names, table

    res = _open_result(args.file)
    if not args.at and not args.height:
        raise UsageError("probe: give at least one gauge: --at X,Y[,Z] (a point) or --height X[,Y] (a surface height)")
    if args.output:
        _check_writable("-o", args.output, reads=args.file)
    if args.plot:
        _check_writable("--plot", args.plot, reads=args.file)
        from .plot import check_image_path

        try:
            check_image_path(args.plot, "--plot")
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if len(res) == 0:
        raise UsageError(f"{args.file}: the file holds no frames")
    dim = res.dim

    def gauges(opt, texts, names):   # each gauge's coordinates, as many as the scene needs
        out = []
        for text in texts:
            q = _coords(opt, text)
            if len(q) != len(names):
                raise UsageError(f"{opt} {text}: a {dim}D scene needs {len(names)} coordinate"
                                 f"{'s' if len(names) > 1 else ''} ({','.join(names)})")
            out.append(q)
        return out or None

    points = gauges("--at", args.at, "XYZ"[:dim])
    heights = gauges("--height", args.height, "XY"[:dim - 1])
    fields = tuple(dict.fromkeys(args.field or ["p"]))      # each field once (a repeated one, one column)
    try:
        s = res.probe(points, fields, kinds=args.kinds, heights=heights)
    except ValueError as exc:
        msg = str(exc)
        for arr, opt in (("points", "--at"), ("heights", "--height")):
            if msg.startswith(arr):
                msg = opt + msg[len(arr):]
        raise UsageError(msg) from None
    # CSV: names without commas (numpy.genfromtxt(names=True) reads no quoted field: "p@(0.1,0.05)" made 9
    # columns of 5), locations and values as the shortest text that reads back as the same float64 (%.9g and
    # :g did not), and each frame's flags: a diverged run's last (diagnostic) frame, a cancel's stop frame
    cols = ["t"] + column_names(dim, points, fields, heights, sep=";")
    data = table(s, dim, fields, has_points=points is not None, has_heights=heights is not None)
    flags = [(int(fr.diagnostic), int(fr.stop)) for fr in res]
    out = open(args.output, "w") if args.output else sys.stdout
    try:
        out.write(",".join(cols + ["diagnostic", "stop"]) + "\n")
        for row, (diag, stop) in zip(data, flags):
            out.write(",".join(repr(float(v)) for v in row) + f",{diag},{stop}\n")
    finally:
        if args.output:
            out.close()
    if args.output:
        print(args.output)
    if args.plot:
        from .plot import plot_gauges

        print(plot_gauges(cols, data, args.plot, title=f"{res.attrs.get('scene', '')}: gauges, {args.file}"),
              file=sys.stderr if not args.output else sys.stdout)
    return EXIT_OK


def cmd_serve(args) -> int:
    try:
        from service.main import ServiceConfigError, serve
    except ImportError as exc:
        _err(f"the job service is not available ({exc})")
        return EXIT_ERROR
    try:
        serve(host=args.host, port=args.port, data_dir=args.data_dir)
    except ServiceConfigError as exc:
        _err(f"serve: {exc}")
        return EXIT_USAGE
    return EXIT_OK


def cmd_bench(rest) -> int:
    import runpy

    # the checkout's bench/bench.py (source tree, editable install), else the copy a wheel carries
    here = Path(__file__).resolve().parent
    tree, wheel = here.parent / "bench" / "bench.py", here / "_bench" / "bench.py"
    script = Path(os.environ.get("SPHCORE_BENCH_SCRIPT") or (tree if tree.exists() else wheel))
    if not script.exists():
        _err(f"bench: {script} not found (neither the source tree's bench/bench.py nor the installed copy)")
        return EXIT_USAGE
    argv, prog = sys.argv, os.environ.get("SPHCORE_BENCH_PROG")
    sys.argv = [str(script)] + list(rest)
    os.environ["SPHCORE_BENCH_PROG"] = "sphcore bench"    # (its usage and error lines name this command)
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = argv
        if prog is None:
            os.environ.pop("SPHCORE_BENCH_PROG", None)
        else:
            os.environ["SPHCORE_BENCH_PROG"] = prog
    return EXIT_OK


# ---------------------------------------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own format prints usage first)
        if message.endswith("expected one argument") and any(a in message for a in ("--at", "--height")):
            message += " (a negative coordinate needs the = form, e.g. --at=-0.01,0.1)"
        self.exit(EXIT_USAGE, f"sphcore: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    import sphcore
    from sphcore.scene import PRECISIONS, STRATEGIES

    p = _Parser(prog="sphcore", description="Weakly-compressible SPH (Cython/OpenMP): run scenes, look at results.")
    p.add_argument("--version", action="version", version=f"sphcore {sphcore.__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    r = sub.add_parser("run", help="run a scene and write an HDF5 results file")
    r.add_argument("scene", nargs="?", help="a builder name (see `sphcore scenes`) or a Scene JSON file")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="builder parameter or run setting (JSON literal), e.g. --set dim=2 --set dx=0.01; "
                        "dotted paths reach any scene field, e.g. --set physics.c0=30")
    r.add_argument("--t-end", type=float, help="end time [s] (default: the scene's run.t_end)")
    r.add_argument("--strategy", choices=STRATEGIES)
    r.add_argument("--precision", choices=PRECISIONS)
    r.add_argument("--threads", type=int, help="OpenMP threads (default: all cores)")
    r.add_argument("--every", type=float, help="output interval in simulated time (default t_end / 20)")
    r.add_argument("--max-steps", type=int, help="stop after this many steps")
    r.add_argument("-o", "--output", help="results file (default <scene>.h5; with --resume the resumed file)")
    r.add_argument("--resume", metavar="OUT.H5", help="continue from the last checkpoint in this file")
    r.add_argument("--checkpoint-every", type=int, metavar="K", help="write a restart checkpoint every K steps")
    r.add_argument("--compress", metavar="gzip[:N]|lzf",
                   help="compress the datasets: gzip (level N 0..9, default 4) is read by every HDF5 reader; "
                        f"lzf is faster but {LZF_TEXT}")
    r.add_argument("--no-plot", action="store_true", help="do not write <out>.png")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("scenes", help="list scene builders with their parameters and defaults")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_scenes)

    i = sub.add_parser("info", help="summary of a results file (without one: build information)")
    i.add_argument("file", nargs="?")
    i.add_argument("--json", action="store_true")
    i.add_argument("--xdmf", action="store_true",
                   help="(re)write the XDMF sidecar, e.g. after a crash, or for the frames so far of a file a run "
                        "is still writing (read without locking, as sphcore.load reads it)")
    i.set_defaults(func=cmd_info)

    pl = sub.add_parser("plot", help="picture of a frame (or of the diagnostics with --series)")
    pl.add_argument("file")
    pl.add_argument("--frame", type=int, default=None,
                    help="frame index (default: the last; negative from the end; not with --series)")
    pl.add_argument("--field", default=None,
                    help="p | rho | v (|v|) | vx | vy | vz | x | y | z | kind | id (default p; not with --series)")
    pl.add_argument("--kinds", choices=("all", "fluid"), default=None,
                    help="particles drawn: all (walls grey; the default) or fluid only")
    pl.add_argument("--slab", metavar="LO,HI", default=None,
                    help="3D: draw only the particles with LO <= y <= HI [m] (a slice through the x-z view's "
                         "depth, e.g. to see an obstacle behind the side wall)")
    pl.add_argument("--series", action="store_true", help="diagnostics over time instead of a frame")
    pl.add_argument("-o", "--output", help="PNG file (default <file>.png / <file>_series.png)")
    pl.add_argument("--size", help="WIDTHxHEIGHT in pixels (default 1200x800; series 1200x900)")
    pl.set_defaults(func=cmd_plot)

    pr = sub.add_parser("probe", help="gauges: fields at points and free-surface heights over time, as CSV",
                        description="CSV columns, SI units: t [s]; p [Pa] (relative to the rho0 state: 0 on a free "
                                    "surface); rho [kg/m^3]; v_x, v_y, v_z [m/s]; support, the kernel sum (no unit; "
                                    "~1 in the fluid, 0 in air, where the values are NaN); height [m] (the free "
                                    "surface's vertical coordinate). Gauge locations (--at, --height) in m. A "
                                    "column is named QUANTITY@(X;Y[;Z]), the gauge's coordinates as given, joined "
                                    "by ';' (no comma: numpy.genfromtxt(names=True) reads it); the last two "
                                    "columns, diagnostic and stop, are 1 on a diverged run's last frame and on a "
                                    "cancel's stop frame, else 0. Values read back as the same float64.")
    pr.add_argument("file")
    pr.add_argument("--at", action="append", default=[], metavar="X,Y[,Z]",
                    help="a point gauge (repeat for more); reads --field by SPH interpolation of the fluid "
                         "(a negative first coordinate needs the = form: --at=-0.01,0.1)")
    pr.add_argument("--field", action="append", choices=("p", "rho", "v"),
                    help="field read at the --at points (repeat for more; default p)")
    pr.add_argument("--height", action="append", default=[], metavar="X[,Y]",
                    help="a free-surface height gauge at this horizontal location (repeat for more)")
    pr.add_argument("--kinds", choices=("fluid", "all"), default="fluid",
                    help="particles the point gauges read (default fluid; all: walls too)")
    pr.add_argument("-o", "--output", help="CSV file (default: standard output)")
    pr.add_argument("--plot", metavar="PNG", help="also draw the series: one panel per quantity, a line per gauge")
    pr.set_defaults(func=cmd_probe)

    sv = sub.add_parser("serve", help="start the HTTP job service")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument("--data-dir", default=None)
    sv.set_defaults(func=cmd_serve)

    sub.add_parser("bench", help="run bench/bench.py with the remaining arguments", add_help=False)
    return p


def _cli_warning(message, category, filename, lineno, file=None, line=None):
    print(f"sphcore: warning: {message}", file=sys.stderr)


#: commands that only read a results file (a damaged or mid-write file is their input's fault)
_READERS = ("cmd_info", "cmd_plot", "cmd_probe")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "bench":
        return cmd_bench(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return EXIT_USAGE
    with warnings.catch_warnings():      # (restored on return: main may be called from Python)
        warnings.showwarning = _cli_warning    # one line, not Python's "path:line: Category: ..." and source
        try:
            return args.func(args)
        except UsageError as exc:
            _err(str(exc))
            return EXIT_USAGE
        except BrokenPipeError:  # `sphcore scenes | head`
            return EXIT_OK
        except KeyboardInterrupt:   # Ctrl-C before a run's own handler is in place (it was a traceback)
            print("\nsphcore: interrupted (SIGINT)", file=sys.stderr)
            return EXIT_INTERRUPTED
        except ValueError as exc:    # a results file read after it changed, or while a run writes it
            io = sys.modules.get("sphcore.io")           # (not imported: no ResultsFileError was raised)
            if io is None or not isinstance(exc, io.ResultsFileError):
                raise
            _err(str(exc))
            return EXIT_USAGE
        except (KeyError, OSError, RuntimeError) as exc:
            return _file_error(args, exc)


def _file_error(args, exc) -> int:
    """A file the command cannot read or write, as one line: an output it writes (-o, --plot, the .xmf), or
    the results file a reading command was given, which h5py finds damaged or mid-write (HDF5 has no safe
    concurrent reader without SWMR).  Anything else is raised: a bug is not a damaged file."""
    outputs = {str(p) for p in (getattr(args, "output", None), getattr(args, "plot", None)) if p}
    name = getattr(exc, "filename", None)
    if isinstance(exc, OSError) and name and not _from_h5py(exc):
        if str(name) in outputs or str(name).endswith((".xmf", ".xmf.tmp")):
            _err(f"{name}: cannot be written ({exc.strerror or exc})")
        else:
            _err(f"{name}: {exc.strerror or exc}")
        return EXIT_ERROR
    f = getattr(args, "file", None)
    if f is None or getattr(args.func, "__name__", "") not in _READERS or not _from_h5py(exc):
        raise exc
    _err(f"{f}: cannot be read ({type(exc).__name__}: {str(exc).strip(chr(34) + chr(39))[:200]}): the file "
         f"is damaged, or a run is writing it now (read it once the run has ended, or read a copy)")
    return EXIT_USAGE      # (an input that cannot be read, like one that is missing or not a results file)


def _from_h5py(exc) -> bool:
    """Whether an exception was raised inside h5py (its traceback passes through the h5py package)."""
    tb = exc.__traceback__
    while tb is not None:
        if "h5py" in tb.tb_frame.f_code.co_filename.replace("\\", "/").split("/"):
            return True
        tb = tb.tb_next
    return False


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
