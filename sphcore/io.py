"""Results files: one HDF5 file per run (h5py), an XDMF sidecar for ParaView, checkpoints, a lazy reader.

Layout of ``out.h5``::

    /                      attrs: format, format_version, sphcore_version, scene_json, scene, dim,
                           n_particles and n_fluid (at the start), strategy, precision, integrator,
                           threads (and threads_used: fewer for a small run),
                           provenance (JSON), status, reason, created, finished, steps, time, frames,
                           resumes (JSON list: step, time, threads, at; a resume into a new file also "from",
                           the source's absolute path), compression (of the datasets written last: a resume
                           keeps it unless given another, which it records)
    /frames/000000/        one group per output frame ("%06d", numeric order); attrs time [s], step, hash
                           (sha256), diagnostic (the last state of a diverged run), stop (a cancel's state,
                           off the output grid: a resume drops it), resume_start (only in the first frame of
                           a resume into a new file: the checkpoint's state, which the source file holds
                           already -- as its stop frame, as a grid frame, or not at all when the checkpoint
                           fell between frames -- so a concatenation leaves it out)
        x (N, dim) float64 absolute positions [m]; v (N, dim) [m/s], rho (N,) [kg/m^3], p (N,) [Pa] in the
        run precision; kind (N,) int8 (0 fluid, 1 wall); id (N,) int64 -- all in input (id) order (fewer
        rows than n_particles, and gaps in id, after particles were excluded)
    /diagnostics/<col>     1-D series, resizable, attr per = "step" or "frame": per step t [s], dt [s], step,
                           ke [E], vmax [m/s], rho_min, rho_max [kg/m^3] (NaN with no fluid left)[, front [m]]
                           [, e_internal, e_potential, e_total [E]]; per frame frame_t, frame_step,
                           wall_penetrations (fluid particles closer than dx/2 to a wall particle).
                           A per-step row describes the state at its t, after `step` steps (the frame of
                           that step has the same ke), and dt is the step taken from there -- except front,
                           recorded after that step: the state at t + dt, step + 1 (attr time = "t + dt")
    /timings               attrs: seconds per module (neighbour, interaction, update, output)
    /checkpoints/000000/   the arrays of Simulation.checkpoint_state(), its attrs, and a sha256 checksum
    /excluded/             fluid particles removed after leaving the domain (run.max_out_fraction), one row
                           each: id, step, t, x (k, dim), v (k, dim) at removal; absent when none left
    /xdmf/connectivity     (N, 1) int64 0..N-1, the Polyvertex topology the sidecar points at (and
                           connectivity_<n> for frames of n < N particles, after exclusions)

Units are SI, and every dataset of a physical quantity the writer creates says its own in an attribute
``units`` ("m", "m/s", "kg/m^3", "Pa", "s", "J" or "J/m"; counts, kind and id have none).  In 2D a particle
stands for a column of unit depth: its mass rho dx^2 is in kg per metre of depth, so the energies ([E]
above: ke, e_internal, e_potential, e_total) are in J/m in 2D and J in 3D; densities and pressures are the
same in both.  e_potential is measured from the domain's lower corner (-sum m g . (x - domain_lo), see
Simulation.energy), not from the origin.

Crash safety: the file uses the HDF5 default (earliest) format -- with ``libver="latest"`` a file whose
writer was killed refuses to open ("file is already open for write ... h5clear") -- and it is flushed
after every frame and every checkpoint (the series and /excluded rows up to a checkpoint are written
before it), so a SIGKILL leaves a file holding every completed frame, resumable from its last checkpoint
without a gap in the series.  Reading a file while a run writes it is not safe (no SWMR): the reader
may fail, with ResultsFileError; the writer is not harmed.
Space freed by deleting an old checkpoint is flushed out of the metadata at once, before anything
new can reuse it.
The XDMF sidecar is written when the writer closes the file; a killed run has none (``sphcore info --xdmf``
writes it, also for a file a run is still writing: the frames complete so far).  It is not refreshed at
every frame: each rewrite walks every frame group (1.3 s for a 1,000-frame file on the development host), so
a run's sidecars would cost the square of its frame count (10 min over those 1,000 frames), and a reader of
stock HDF5 (ParaView) cannot open a file a run holds open anyway (the writer's lock).

Compression: ``ResultWriter(..., compression="gzip")`` / ``"gzip:4"`` / ``"lzf"``, or the environment
variable ``SPHCORE_COMPRESSION`` (what the CLI's ``--compress`` sets).  gzip (deflate) is in every HDF5
build; LZF is h5py's own filter, which stock HDF5 does not have: an LZF file is readable with h5py
(sphcore.load, Python) only -- not by ParaView / VTK's XDMF reader, HDFView, h5dump, or C, Fortran and
MATLAB readers (see LZF_NOTE).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import platform
import signal
import sys
import threading
import time as _time
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Optional

import h5py
import numpy as np

FORMAT = "sphcore-results"
FORMAT_VERSION = 1
FIELDS = ("x", "v", "rho", "p", "kind", "id")
MODULES = ("neighbour", "interaction", "update", "output")
STATUSES = ("running", "done", "diverged", "cancelled", "failed", "checkpoint")
#: checkpoints kept in a file (the newest ones; at least 2 so a corrupt last one has a fallback)
KEEP_CHECKPOINTS = 2
COMPRESSION_ENV = "SPHCORE_COMPRESSION"
FINAL_CHECKPOINT_ENV = "SPHCORE_FINAL_CHECKPOINT"
#: what an LZF file means for its readers (the CLI's --compress help, its closing line and `sphcore info`)
LZF_NOTE = ("LZF is h5py's own filter: only h5py (sphcore.load, Python) reads LZF datasets -- ParaView / VTK's "
            "XDMF reader, HDFView, h5dump and C, Fortran or MATLAB readers cannot (use gzip for them)")

#: the ``units`` attribute of each dataset of a physical quantity ("E": energy, J in 3D and J per metre of
#: depth in 2D, where a particle's mass rho dx^2 is per metre of depth); counts, kind and id have none
_UNITS = {"x": "m", "v": "m/s", "rho": "kg/m^3", "p": "Pa", "t": "s", "dt": "s", "ke": "E", "vmax": "m/s",
          "rho_min": "kg/m^3", "rho_max": "kg/m^3", "front": "m", "e_internal": "E", "e_potential": "E",
          "e_total": "E", "frame_t": "s"}


def units(name: str, dim: int) -> Optional[str]:
    """The SI unit of a frame field or a diagnostics column (None: a count, kind, id, or a column not known
    here): energies are J in 3D and J/m (per metre of depth) in 2D."""
    u = _UNITS.get(name)
    if u == "E":
        return "J" if int(dim) == 3 else "J/m"
    return u


def _series_attrs(col: str, per: str, dim: int) -> dict:
    """The attributes of a /diagnostics dataset: per, units, and when a column is not of its row's state."""
    a = {"per": per}
    u = units(col, dim)
    if u is not None:
        a["units"] = u
    if col == "front":   # (Simulation records it after the step; the row's other columns are before it)
        a["time"] = "t + dt"
        a["about"] = ("the fluid's largest x after the row's step: the state at t + dt (step + 1), one step after "
                      "the row's other columns")
    return a


class CheckpointError(RuntimeError):
    """No usable checkpoint in a file."""


class ResultsFileError(ValueError):
    """A file that is not (or no longer) a readable sphcore results file."""


def check_writable(path, name: str = "output", special: bool = False, results: bool = False) -> str:
    """A file about to be written: refused by name (ValueError) when it cannot be created or opened for
    writing -- a directory, a parent directory that is missing or not writeable, a file system that takes no
    new files (/proc), a read-only file, a FIFO or a device (unless ``special``: a stream such as the
    benchmark's --json may go to one) -- before any work is done; a results file (``results``) may not be named
    .xmf, its sidecar's suffix.  Returns str(path)."""
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"{name} must be a file path, got {type(path).__name__}")
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{name} {path}: is a directory")
    if str(path).endswith(("/", os.sep)):   # (Path drops the slash; HDF5 then failed on the string, a traceback)
        raise ValueError(f"{name} {path}: names a directory (trailing '/'): give a file's path")
    if results and p.suffix.lower() == ".xmf":
        # (the XDMF sidecar of out.h5 is out.xmf: written next to a results file named .xmf it replaced it)
        raise ValueError(f"{name} {path}: the suffix .xmf is the XDMF sidecar's, which would be written over "
                         f"the results: give an .h5 name")
    d = p.resolve().parent
    if not d.is_dir() or not os.access(d, os.W_OK):
        raise ValueError(f"{name} {path}: directory {d} does not exist or is not writeable")
    # the directory's permission bits are not the whole story (/proc takes no new file, root passes any
    # access test): a new file is created and removed -- only the one this call made (O_EXCL) --, an
    # existing regular file opened for appending; a FIFO, a device or a dangling link is not touched (opening
    # a FIFO blocks, or ends its reader's input; creating through a link would leave its target behind)
    if os.path.exists(p) and not os.path.isfile(p) and not special:
        raise ValueError(f"{name} {path}: not a regular file (a FIFO or a device): give a file's path")
    if results:
        for target, what in ((p, "a sphcore results file"), (p.with_suffix(".xmf"), "a sphcore XDMF sidecar")):
            other = _foreign(target, sidecar=target is not p)
            if other:    # (a user's CSV, script or own HDF5 was replaced without a word, and the .xmf beside it)
                raise ResultsFileError(f"{name} {path}: {target} exists and is not {what} ({other}); sphcore "
                                       f"writes over only its own kind of file: remove it or give another path")
    try:
        if not os.path.lexists(p):
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            os.close(fd)
            os.remove(p)
        elif os.path.isfile(p):
            with open(p, "ab"):
                pass
    except FileExistsError:      # (made by someone else just now: theirs, left alone)
        pass
    except OSError as exc:
        raise ValueError(f"{name} {path}: cannot be written ({exc.strerror or exc})") from None
    return str(path)


def _foreign(path: Path, sidecar: bool) -> Optional[str]:
    """What ``path`` is, when it is a non-empty file a run must not replace -- not a sphcore results file
    (``sidecar``: not an XDMF file of sphcore's layout) --, else None (no file, an empty one, or ours)."""
    try:
        if not path.is_file() or path.stat().st_size == 0:
            return None
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return None             # (unreadable: the writability check names it)
    if sidecar:
        ours = head.lstrip().startswith(b"<?xml") and b"<Xdmf" in head and b'Name="particles"' in head
        return None if ours else "not an XDMF file of sphcore's"
    if not head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "not an HDF5 file"
    try:
        with h5py.File(str(path), "r") as f:
            fmt = f.attrs.get("format")
    except OSError as exc:
        if _is_lock_error(exc):
            return None   # (a process writes it: the writer's own check names that, ResultWriter._check_not_locked)
        return "an HDF5 file that cannot be read"
    return None if fmt == FORMAT else "an HDF5 file without sphcore's format attribute"


# ---------------------------------------------------------------------------------------------- helpers
def _hash_update(hsh, name: str, a) -> None:
    a = np.ascontiguousarray(a)
    hsh.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
    hsh.update(a.tobytes())


def frame_hash(fields: dict, time: float, step: int) -> str:
    """sha256 of one frame's state: time, step and the fields (name, dtype, shape, bytes) in FIELDS order.
    Two runs are bitwise identical at a frame iff the hashes are equal."""
    hsh = hashlib.sha256()
    hsh.update(np.float64(time).tobytes())
    hsh.update(np.int64(step).tobytes())
    for name in FIELDS:
        _hash_update(hsh, name, fields[name])
    return hsh.hexdigest()


def _plain(v):
    """h5py attribute value -> plain Python."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def checkpoint_checksum(arrays: dict, attrs: dict) -> str:
    """sha256 over every array (sorted by name: name, dtype, shape, bytes) and the attrs as sorted JSON."""
    hsh = hashlib.sha256()
    for name in sorted(arrays):
        _hash_update(hsh, name, arrays[name])
    hsh.update(json.dumps({k: _plain(v) for k, v in attrs.items()}, sort_keys=True).encode())
    return hsh.hexdigest()


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance() -> dict:
    """Where and how a run was made: build flags + OpenMP (sphcore.build_info()), CPU, platform, versions."""
    import sphcore

    try:
        build = sphcore.build_info()
    except Exception as exc:  # pragma: no cover - broken build
        build = {"error": repr(exc)}
    return {
        "build": build,
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "h5py": h5py.__version__,
        "hdf5": h5py.version.hdf5_version,
        "sphcore": sphcore.__version__,
    }


def _compression_opts(compression) -> dict:
    """'gzip' | 'gzip:N' | 'lzf' | None/'none' -> h5py create_dataset keywords."""
    if compression is None:
        compression = os.environ.get(COMPRESSION_ENV) or None
    if compression in (None, "", "none", "no", "0", False):
        return {}
    c = str(compression).lower()
    if c.startswith("gzip"):
        level = 4
        if ":" in c:
            try:
                level = int(c.split(":", 1)[1])
            except ValueError:
                raise ValueError(f"compression: bad gzip level in {compression!r}") from None
            if not 0 <= level <= 9:
                raise ValueError(f"compression: gzip level must be 0..9, got {level}")
        return {"compression": "gzip", "compression_opts": level, "shuffle": True}
    if c == "lzf":
        return {"compression": "lzf", "shuffle": True}
    raise ValueError(f"compression: expected 'gzip', 'gzip:N', 'lzf' or 'none', got {compression!r}")


def compression_env_error() -> Optional[str]:
    """The SPHCORE_COMPRESSION variable's error, or None: the CLI and the service check it before a run
    (every ResultWriter would refuse it, after the run was set up)."""
    try:
        _compression_opts(None)
    except ValueError as exc:
        return f"{COMPRESSION_ENV}: {exc}"
    return None


def _compression_name(comp: dict) -> str:
    """The text _compression_opts reads back: 'none', 'lzf' or 'gzip:N'."""
    if not comp:
        return "none"
    return "lzf" if comp["compression"] == "lzf" else f"gzip:{comp['compression_opts']}"


def _create(group, name, data, comp: dict, unit: Optional[str] = None):
    data = np.ascontiguousarray(data)
    if comp and data.size:
        ds = group.create_dataset(name, data=data, chunks=data.shape, **comp)
    else:
        ds = group.create_dataset(name, data=data)
    if unit is not None:
        ds.attrs["units"] = unit
    return ds


@contextlib.contextmanager
def _deferred_signals():
    """Hold SIGINT/SIGTERM until the block is done, so Ctrl-C never leaves a half-written frame or
    checkpoint in the open file (the signal's handler runs right after).  Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    old = {}
    for sig in (signal.SIGINT, getattr(signal, "SIGTERM", None)):
        if sig is None:
            continue
        try:
            old[sig] = signal.signal(sig, lambda n, frame: got.append((n, frame)))
        except (ValueError, OSError):  # pragma: no cover - embedded interpreters
            pass
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        for n, frame in got:
            h = old.get(n)
            if callable(h):
                h(n, frame)
            elif h == signal.SIG_DFL:
                os.kill(os.getpid(), n)


def _is_lock_error(exc) -> bool:
    """HDF5's file lock: another process has the file open for writing (not "bad superblock ... sblock",
    a damaged file, which also says "lock")."""
    return "unable to lock file" in str(exc).lower()


def _open_read(path):
    """h5py.File(path, "r"); a file another process is still writing (and so holds locked) is opened
    without file locking.  HDF5 has no safe concurrent reader outside SWMR mode (which cannot add a group per
    frame), so such a read may see half-written metadata and fail: Result then raises ResultsFileError
    ("damaged, or a run is writing it"); read the file once the run has ended."""
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path} is a directory, not a results file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        if not _is_lock_error(exc):
            raise
        return h5py.File(path, "r", locking=False)


def _unreadable(path, exc) -> ResultsFileError:
    return ResultsFileError(f"{path}: cannot be read ({type(exc).__name__}: {exc}): the file is damaged, or a "
                            f"run is writing it now")


@contextlib.contextmanager
def _reading(path):
    """_open_read for the lazy reads after load() (frame fields, diagnostics, excluded rows): h5py's errors on
    a file that is mid-write, damaged or rewritten since (a frame group gone) become ResultsFileError."""
    try:
        with _open_read(path) as f:
            yield f
    except (FileNotFoundError, IsADirectoryError):
        raise
    except (KeyError, RuntimeError, OSError) as exc:
        raise _unreadable(path, exc) from None


def _now() -> str:
    return _time.strftime("%Y-%m-%dT%H:%M:%SZ", _time.gmtime())


def _same_path(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def _sorted_groups(g) -> list:
    """Frame / checkpoint group names in numeric order ("%06d": "1000000" comes after "999999")."""
    return sorted(g.keys(), key=lambda k: (len(k), k)) if g is not None else []


def _xmf_path(path) -> Path:
    return Path(path).with_suffix(".xmf")


def _check_format(f, path):
    if f.attrs.get("format") != FORMAT:
        raise ResultsFileError(f"{path}: not a sphcore results file (attribute 'format' missing)")


# ---------------------------------------------------------------------------------------------- checkpoints
def _write_checkpoint_group(f, sim, comp: dict, frames_written: Optional[int] = None) -> str:
    arrays, attrs = sim.checkpoint_state()
    attrs = dict(attrs)
    attrs["threads"] = int(sim.threads)
    attrs["threads_used"] = int(sim.threads_used)   # (a stencil resume on another count is warned of)
    attrs["written"] = _now()
    simd = sim._simd_used()
    if simd is not None:         # (a resume on another instruction set is warned of: not bit for bit)
        attrs["simd"] = simd
    rows = sim._row_simd_used()
    if rows is not None:
        attrs["simd_rows"] = rows
    if frames_written is not None:
        attrs["frames_written"] = int(frames_written)
    cps = f.require_group("checkpoints")
    names = _sorted_groups(cps)
    index = int(names[-1]) + 1 if names else 0
    name = f"{index:06d}"
    g = cps.create_group(name)
    for k, a in arrays.items():
        _create(g, k, a, comp)
    for k, v in attrs.items():
        g.attrs[k] = v
    # the checksum goes last: a group without it is an incomplete checkpoint
    g.attrs["sha256"] = checkpoint_checksum(arrays, attrs)
    f.flush()
    old = names[: max(0, len(names) + 1 - KEEP_CHECKPOINTS)]
    if old:
        for n in old:
            del cps[n]
        f.flush()
    return name


def _read_checkpoint_group(g):
    """(arrays, attrs) of one checkpoint group; raises ValueError naming what is wrong."""
    if "sha256" not in g.attrs:
        raise ValueError("no checksum (incomplete write)")
    want = _plain(g.attrs["sha256"])
    attrs = {k: _plain(v) for k, v in g.attrs.items() if k != "sha256"}
    arrays = {}
    for k in g.keys():
        try:
            arrays[k] = g[k][()]
        except Exception as exc:
            raise ValueError(f"dataset {k!r} unreadable: {exc}") from None
    for req in ("x", "v", "rho", "id"):
        if req not in arrays:
            raise ValueError(f"dataset {req!r} missing")
    if "scene_json" not in attrs:
        raise ValueError("attribute 'scene_json' missing")
    got = checkpoint_checksum(arrays, attrs)
    if got != want:
        raise ValueError("checksum mismatch")
    return arrays, attrs


def _valid_checkpoint(f, path, warn=True):
    """(name, arrays, attrs) of the newest checkpoint that verifies, warning about newer corrupt ones."""
    cps = f.get("checkpoints")
    names = _sorted_groups(cps)
    if not names:
        raise CheckpointError(f"{path}: no checkpoint in the file (run with checkpoint_every=K, or call "
                              f"sim.checkpoint(path))")
    bad = []
    for name in reversed(names):
        try:
            arrays, attrs = _read_checkpoint_group(cps[name])
        except Exception as exc:
            bad.append(f"checkpoint {name}: {exc}")
            continue
        if bad and warn:
            warnings.warn(f"{path}: {'; '.join(bad)} -- using checkpoint {name} (step {attrs.get('steps')})",
                          RuntimeWarning, stacklevel=3)
        return name, arrays, attrs
    raise CheckpointError(f"{path}: no valid checkpoint ({'; '.join(bad)})")


def read_checkpoint(path):
    """(scene_json, arrays, attrs) of the newest checkpoint in ``path`` whose checksum verifies.  A corrupt
    or truncated newest checkpoint is skipped with a warning; CheckpointError if none is usable."""
    path = str(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    try:
        f = _open_read(path)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot open as HDF5 ({exc})") from None
    with f:
        _name, arrays, attrs = _valid_checkpoint(f, path)
    scene_json = attrs.pop("scene_json")
    return scene_json, arrays, attrs


def _init_file_attrs(f, sim, status):
    import sphcore

    a = f.attrs
    a["format"] = FORMAT
    a["format_version"] = FORMAT_VERSION
    a["sphcore_version"] = sphcore.__version__
    a["scene_json"] = sim.scene.model_dump_json()
    a["scene"] = sim.scene.name
    a["dim"] = int(sim.dim)
    a["n_particles"] = int(sim.n_initial)
    a["n_fluid"] = int(sim.n_fluid_initial)
    a["strategy"] = sim.strategy
    a["precision"] = sim.precision
    a["threads"] = int(sim.threads)
    a["threads_used"] = int(sim.threads_used)
    a["integrator"] = sim.scene.run.integrator
    a["provenance"] = json.dumps(provenance(), sort_keys=True, default=str)
    a["created"] = _now()
    a["status"] = status
    a["reason"] = ""
    a["resumes"] = "[]"
    a["steps"] = int(sim.steps)
    a["time"] = float(sim.time)
    a["frames"] = 0


def write_checkpoint_file(sim, path, compression=None):
    """Write a checkpoint of ``sim`` into the results file ``path`` (created if missing; frames kept)."""
    path = check_writable(path, "checkpoint path", results=True)
    comp = _compression_opts(compression)
    if os.path.exists(path):
        try:
            f = h5py.File(path, "a")
        except OSError as exc:
            raise ResultsFileError(f"{path}: cannot open for writing ({exc})") from None
        with f:
            _check_format(f, path)
            if (int(f.attrs.get("n_particles", sim.n_initial)) != sim.n_initial
                    or f.attrs.get("precision") != sim.precision):
                raise ResultsFileError(f"{path}: holds a different run (particles/precision differ)")
            why = _other_run(f.attrs, sim)
            if why:   # (was accepted: a resume then mixed two runs' frames in one file, status "done")
                raise ResultsFileError(f"{path}: holds a different run ({why}); checkpoint into a new file")
            n = len(f["frames"]) if "frames" in f else 0
            _write_checkpoint_group(f, sim, comp, frames_written=n)
        return path
    with h5py.File(path, "w") as f:
        _init_file_attrs(f, sim, "checkpoint")
        f.create_group("frames")
        _write_checkpoint_group(f, sim, comp, frames_written=0)
    return path


#: run settings that may change between a run and its resumes (Simulation.resume); Simulation.run records
#: t_end, every and checkpoint_every in the file's scene, so they are no sign of another run
RESUMABLE = ("t_end", "every", "checkpoint_every", "max_steps")


def same_run_key(scene) -> dict:
    """What two scenes must share to be one run continued: everything but the resumable run settings."""
    d = scene.model_dump()
    d["run"] = {k: v for k, v in d["run"].items() if k not in RESUMABLE}
    return d


def _other_run(attrs, sim) -> str:
    """'' when a file's run (its scene and strategy) is the one ``sim`` continues, else what differs."""
    from .scene import Scene

    if _plain(attrs.get("strategy", sim.strategy)) != sim.strategy:
        return f"strategy {_plain(attrs.get('strategy'))}, this simulation's {sim.strategy}"
    text = attrs.get("scene_json")
    if text is None:
        return ""
    try:
        theirs = same_run_key(Scene.model_validate_json(_plain(text)))
    except Exception as exc:    # (a scene this version cannot read: not this run's)
        return f"its scene cannot be read: {type(exc).__name__}"
    ours = same_run_key(sim.scene)
    diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
    return f"the scenes differ in {', '.join(diff)}" if diff else ""


# ---------------------------------------------------------------------------------------------- writer
class ResultWriter:
    """Incremental writer of one run's results file (see the module docstring for the layout)."""

    def __init__(self, path, sim, *, append: bool = False, compression=None, final_checkpoint=None):
        self.path = check_writable(path, results=True)
        self.comp = _compression_opts(compression)
        if final_checkpoint is None:
            final_checkpoint = os.environ.get(FINAL_CHECKPOINT_ENV, "1") not in ("0", "false", "no", "")
        self.final_checkpoint = bool(final_checkpoint)
        self.frames_written = 0
        self.last_frame_step: Optional[int] = None
        self.last_checkpoint_step: Optional[int] = None
        self.closed = False
        self._diag_base = {}      # rows kept from before a resume, per column
        self._diag_sim = {}       # rows of sim.diagnostics already written, per column
        self._timings_base = {k: 0.0 for k in MODULES}
        self._excl_sim = 0        # rows of sim.excluded already in the file
        self._resume_start = False    # the next frame is a new file's first of a resume (its checkpoint's state)
        if append:
            self.f = self._open(self.path, "a")
            try:
                if compression is None and not os.environ.get(COMPRESSION_ENV):
                    # a resumed run keeps the file's compression unless told otherwise
                    self.comp = _compression_opts(_plain(self.f.attrs.get("compression", "none")))
                else:   # told otherwise: the new frames' compression, which a later resume keeps (the
                    # attribute kept the old one, and the next plain resume went back to it)
                    self.f.attrs["compression"] = _compression_name(self.comp)
                self._open_append(sim)
            except Exception:
                self.f.close()
                raise
        else:
            self._check_not_locked(self.path)
            self.f = self._open(self.path, "w")
            _init_file_attrs(self.f, sim, "running")
            src = getattr(sim, "resumed_from", None)
            if src is not None:   # a resume into a new file: its frames start at the checkpoint; say from where
                # (absolute: the path as given named another file from any other directory)
                self.f.attrs["resumes"] = json.dumps([{"step": int(sim.steps), "time": float(sim.time),
                                                       "threads": int(sim.threads), "at": _now(),
                                                       "from": os.path.abspath(str(src))}])
                # its first frame is the checkpoint's state, which the source holds already (as its stop frame,
                # or a grid frame): flagged, or a concatenation of the two files held it twice
                self._resume_start = True
            self.f.attrs["compression"] = _compression_name(self.comp)
            self.f.create_group("frames")
            self.f.create_group("diagnostics")
            tg = self.f.create_group("timings")
            for k in MODULES:
                tg.attrs[k] = 0.0
            self.f.flush()

    @staticmethod
    def _check_not_locked(path):
        """A file another process writes is refused before mode "w" opens it: HDF5 truncates the file
        before it finds the lock taken (a second run to a running run's output emptied it)."""
        if not os.path.isfile(path):
            return
        try:
            h5py.File(path, "r+").close()
        except OSError as exc:
            if _is_lock_error(exc):
                raise ResultsFileError(f"{path}: open in another process that writes it (a run or a resume "
                                       f"still going?); wait for it to end, or write to another file") from None
            # not HDF5, or damaged: check_writable refused it already unless it is an empty or a results file

    @staticmethod
    def _open(path, mode):
        try:
            return h5py.File(path, mode)
        except OSError as exc:   # HDF5's file lock: another process (a run, a resume) has it open for writing
            if _is_lock_error(exc):
                raise ResultsFileError(f"{path}: open in another process that writes it (a run or a resume "
                                       f"still going?); wait for it to end, or write to another file") from None
            if "already open" in str(exc).lower():   # (this process: h5py's raw "unable to truncate a file
                # which is already open" for two Simulations in two threads writing one file)
                raise ResultsFileError(f"{path}: open in this process (another Simulation's run writes it, or "
                                       f"an h5py handle holds it); write to another file") from None
            raise

    @classmethod
    def for_simulation(cls, sim, path, compression=None, **kw):
        """Create/truncate ``path``; a simulation resumed from this same file appends to it instead."""
        src = getattr(sim, "resumed_from", None)
        append = src is not None and os.path.exists(str(path)) and _same_path(src, path)
        return cls(path, sim, append=append, compression=compression, **kw)

    # ------------------------------------------------------------------ resume
    def _open_append(self, sim):
        f = self.f
        _check_format(f, self.path)
        if int(f.attrs["n_particles"]) != sim.n_initial or f.attrs["precision"] != sim.precision:
            raise ResultsFileError(f"{self.path}: holds a different run (particles/precision differ)")
        step = int(sim.steps)
        frames = f.require_group("frames")
        # frames written after the checkpoint we resume from (a killed run) are recomputed: drop them
        names = _sorted_groups(frames)
        kept, drop = [], []
        for n in names:
            g = frames[n]
            fstep = int(g.attrs["step"])
            if (fstep > step or bool(g.attrs.get("diagnostic", False))
                    or (fstep == step and bool(g.attrs.get("stop", False)))):
                drop.append(n)
            else:
                kept.append(n)
        # renumber nothing: kept frames are a prefix of the numbering (steps grow with the index) -- checked
        # before anything is deleted (was: the newer frames deleted, then the refusal)
        if kept != [f"{i:06d}" for i in range(len(kept))]:
            missing = sorted(set(f"{i:06d}" for i in range(len(kept))) - set(kept))
            raise ResultsFileError(f"{self.path}: frame numbering has gaps (frames/{missing[0] if missing else '?'} "
                                   f"missing); cannot append -- resume into a new file (-o)")
        for n in drop:
            del frames[n]
        f.flush()   # freed space must leave the on-disk metadata before anything can reuse it
        self.frames_written = len(kept)
        if kept:
            self.last_frame_step = int(frames[kept[-1]].attrs["step"])
        cps = f.get("checkpoints")
        for n in _sorted_groups(cps):
            if int(cps[n].attrs.get("steps", -1)) > step or "sha256" not in cps[n].attrs:
                del cps[n]
        if cps is not None and len(cps):   # (a run with nothing left to do writes no second final checkpoint)
            self.last_checkpoint_step = max(int(cps[n].attrs["steps"]) for n in cps)
        f.flush()
        # diagnostics rows from steps the resumed run will redo are dropped too: per-step series keep
        # the rows of steps < step (the resumed run records step `step` again), per-frame series the
        # rows of frames at steps <= step (those frames are kept)
        dg = f.require_group("diagnostics")
        keep_step = int(np.count_nonzero(dg["step"][()] < step)) if "step" in dg else 0
        # one per-frame row per regular frame (emit() writes both); diagnostic and stop frames were dropped
        keep_frame = self.frames_written
        # rows the Simulation holds in memory that the file has already (a resumed one running again into a file
        # it wrote, or back into its source after another file) count in the base, not again: per step the rows
        # whose step the file's kept rows hold; per frame all of them -- this writer adds only new frames, and
        # a frame row in memory is this file's kept frame, another file's, or one this append dropped
        mem_d = getattr(sim, "diagnostics", None)
        cols_mem, frames_mem = getattr(mem_d, "cols", {}), getattr(mem_d, "frames", {})
        kept_steps = dg["step"][:keep_step] if "step" in dg else np.zeros(0, np.int64)
        step_in = int(np.count_nonzero(np.isin(np.asarray(cols_mem.get("step", []), dtype=np.int64), kept_steps)))
        for col in list(dg.keys()):
            ds = dg[col]
            per = _plain(ds.attrs.get("per", "frame" if col.startswith("frame_") else "step"))
            m = min(keep_frame if per == "frame" else keep_step, ds.shape[0])
            if ds.maxshape[0] is None:
                ds.resize((m,))
            else:
                data = ds[:m]
                del dg[col]
                ds = dg.create_dataset(col, data=data, maxshape=(None,), chunks=(1024,))
                for k, v in _series_attrs(col, per, int(f.attrs["dim"])).items():
                    ds.attrs[k] = v
            n_in = len(frames_mem.get(col, ())) if per == "frame" else min(step_in, len(cols_mem.get(col, ())))
            self._diag_base[col] = m - n_in      # (negative when some of them are not this file's: skipped)
            self._diag_sim[col] = n_in
        f.flush()
        # particles excluded in steps the resumed run redoes are dropped (it excludes them again)
        eg = f.get("excluded")
        if eg is not None and "step" in eg:
            m = int(np.count_nonzero(eg["step"][()] < step))
            for col in eg:
                eg[col].resize((m,) + eg[col].shape[1:])
        else:
            m = 0
        # a resumed Simulation holds the rows kept (Simulation.resume reads them back): only newer ones are
        # written (one restored otherwise holds none: all of its rows are new)
        self._excl_sim = min(m, len(getattr(sim, "excluded", {"id": []})["id"]))
        f.flush()
        tg = f.require_group("timings")
        for k in MODULES:
            # the file's, plus what the Simulation spends from now on (its timings so far are the file's already,
            # or another file's)
            self._timings_base[k] = float(tg.attrs.get(k, 0.0)) - float(getattr(sim, "timings", {}).get(k, 0.0))
        resumes = json.loads(_plain(f.attrs.get("resumes", "[]")) or "[]")
        resumes.append({"step": step, "time": float(sim.time), "threads": int(sim.threads), "at": _now()})
        f.attrs["resumes"] = json.dumps(resumes)
        f.attrs["scene_json"] = sim.scene.model_dump_json()
        f.attrs["threads"] = int(sim.threads)
        f.attrs["threads_used"] = int(sim.threads_used)
        f.attrs["status"] = "running"
        f.attrs["reason"] = ""
        f.attrs["frames"] = self.frames_written
        f.flush()

    # ------------------------------------------------------------------ frames
    def write_frame(self, sim, diagnostic: bool = False, stop: bool = False):
        """One frame.  diagnostic: the last state of a diverged run; stop: the state at a clean stop
        (cancel, Ctrl-C), off the output grid -- a resume from the checkpoint at that step drops it, so a
        stopped-and-resumed run holds exactly the frames of the continuous run."""
        fields = sim.frame_fields()
        with _deferred_signals():
            return self._write_frame(sim, fields, diagnostic, stop)

    def _write_frame(self, sim, fields, diagnostic, stop=False):
        name = f"{self.frames_written:06d}"
        frames = self.f["frames"]
        if name in frames:   # left over from a write cut short by an exception
            del frames[name]
            self.f.flush()
        g = frames.create_group(name)
        for k in FIELDS:
            _create(g, k, fields[k], self.comp, units(k, sim.dim))
        g.attrs["time"] = float(sim.time)
        g.attrs["step"] = int(sim.steps)
        g.attrs["diagnostic"] = bool(diagnostic)
        g.attrs["stop"] = bool(stop)
        if self._resume_start and self.frames_written == 0:
            g.attrs["resume_start"] = True
        g.attrs["hash"] = frame_hash(fields, sim.time, sim.steps)
        conn = _connectivity_name(sim.n, int(self.f.attrs["n_particles"]))
        if conn not in self.f.get("xdmf", {}):
            self.f.require_group("xdmf").create_dataset(
                conn, data=np.arange(sim.n, dtype=np.int64).reshape(-1, 1))
        self.frames_written += 1
        self._resume_start = False
        self.last_frame_step = int(sim.steps)
        self.f.flush()
        self._write_series(sim)
        self.f.flush()
        return name

    def _write_series(self, sim):
        f = self.f
        f.attrs["frames"] = self.frames_written
        f.attrs["steps"] = int(sim.steps)
        f.attrs["time"] = float(sim.time)
        tg = f["timings"]
        for k in MODULES:
            tg.attrs[k] = self._timings_base[k] + float(sim.timings.get(k, 0.0))
        self._write_excluded(sim)
        dg = f["diagnostics"]
        # which series are per frame rather than per step (Diagnostics.frames in the core)
        per_frame = set(getattr(sim.diagnostics, "frames", None) or ())
        series = {**sim.diagnostics.cols, **sim.diagnostics.frames}
        for col, rows in series.items():
            # only the rows not yet written are converted (the whole list at every checkpoint and frame made
            # a long run's output cost grow with the square of its steps)
            done = self._diag_sim.get(col, 0)
            base = self._diag_base.get(col, 0)
            if len(rows) <= done:
                continue
            new = np.asarray(rows[done:])
            if new.ndim != 1:
                continue
            if new.dtype == object:
                new = new.astype(np.float64)
            if col not in dg:
                ds = dg.create_dataset(col, shape=(max(base, 0),), maxshape=(None,), chunks=(1024,),
                                       dtype=np.int64 if new.dtype.kind in "iub" else np.float64)
                for k, v in _series_attrs(col, "frame" if col in per_frame else "step", sim.dim).items():
                    ds.attrs[k] = v
            ds = dg[col]
            ds.resize((base + len(rows),))
            ds[base + done:] = new
            self._diag_sim[col] = len(rows)

    def _write_excluded(self, sim):
        ex = getattr(sim, "excluded", None)
        if not ex or len(ex["id"]) <= self._excl_sim:
            return
        d = int(sim.dim)
        eg = self.f.get("excluded")
        if eg is None:
            eg = self.f.create_group("excluded")
            eg.attrs["about"] = ("fluid particles removed from the run after leaving the domain through a "
                                 "non-periodic face (run.max_out_fraction): id, step, t, and x, v at removal")
        new = {"id": np.asarray(ex["id"][self._excl_sim:], np.int64),
               "step": np.asarray(ex["step"][self._excl_sim:], np.int64),
               "t": np.asarray(ex["t"][self._excl_sim:], np.float64),
               "x": np.asarray(ex["x"][self._excl_sim:], np.float64).reshape(-1, d),
               "v": np.asarray(ex["v"][self._excl_sim:], np.float64).reshape(-1, d)}
        for col, data in new.items():
            if col not in eg:
                ds = eg.create_dataset(col, shape=(0,) + data.shape[1:], maxshape=(None,) + data.shape[1:],
                                       chunks=(256,) + data.shape[1:], dtype=data.dtype)
                if units(col, d) is not None:
                    ds.attrs["units"] = units(col, d)
            ds = eg[col]
            m = ds.shape[0]
            ds.resize((m + len(data),) + data.shape[1:])
            ds[m:] = data
        self._excl_sim = len(ex["id"])

    # ------------------------------------------------------------------ checkpoints
    def write_checkpoint(self, sim):
        with _deferred_signals():
            # the per-step series and the excluded particles up to this step go out first: a resume from this
            # checkpoint keeps the rows before its step (and checks the excluded count against it), so a
            # SIGKILL before the next frame would otherwise lose the rows since the last frame for good
            self._write_series(sim)
            self.f.flush()
            name = _write_checkpoint_group(self.f, sim, self.comp, frames_written=self.frames_written)
        self.last_checkpoint_step = int(sim.steps)
        return name

    # ------------------------------------------------------------------ close
    def close(self, sim=None, status: str = "done", reason: Optional[str] = None):
        """Final attributes, timings, diagnostics; then the XDMF sidecar.  Idempotent and safe after an
        exception (an unexpected exception in flight turns status 'done' into 'failed')."""
        if self.closed:
            return
        with _deferred_signals():
            self._close(sim, status, reason, sys.exc_info()[1])

    def _close(self, sim, status, reason, exc):
        self.closed = True
        if status == "done" and exc is not None and not _is_expected(exc):
            status, reason = "failed", f"{type(exc).__name__}: {exc}"
        try:
            if self.f.id.valid:
                if sim is not None:
                    try:
                        self._write_series(sim)
                    except Exception:
                        pass
                    if (status == "done" and self.final_checkpoint
                            and self.last_checkpoint_step != int(sim.steps)):
                        try:
                            self.write_checkpoint(sim)
                        except Exception as e:  # pragma: no cover - disk full etc.
                            warnings.warn(f"{self.path}: final checkpoint not written: {e}", RuntimeWarning)
                self.f.attrs["status"] = status
                self.f.attrs["reason"] = "" if reason is None else str(reason)
                self.f.attrs["finished"] = _now()
                self.f.flush()
        finally:
            try:
                self.f.close()
            except Exception:
                pass
        try:
            write_xdmf(self.path)
        except Exception as e:
            warnings.warn(f"{self.path}: XDMF sidecar not written: {e}", RuntimeWarning)

    def __enter__(self):
        return self

    def __exit__(self, et, ev, tb):
        self.close(status="done" if et is None else ("cancelled" if _is_cancel(ev) else "failed"),
                   reason=None if ev is None else str(ev))


def _is_cancel(exc) -> bool:
    from .simulation import Cancelled

    return isinstance(exc, (Cancelled, KeyboardInterrupt))


def _is_expected(exc) -> bool:
    from .simulation import SimulationDiverged

    return _is_cancel(exc) or isinstance(exc, SimulationDiverged)


# ---------------------------------------------------------------------------------------------- XDMF
_XDMF_TYPES = {"f8": ("Float", "8"), "f4": ("Float", "4"), "i8": ("Int", "8"), "i4": ("Int", "4"),
               "i1": ("Int", "1"), "u1": ("UInt", "1")}


def _connectivity_name(n: int, n_initial: int) -> str:
    """The Polyvertex topology 0..n-1 of a frame of n particles: 'connectivity', or with particles
    removed from the run (excluded: they left the domain) one dataset per smaller count."""
    return "connectivity" if n == n_initial else f"connectivity_{n}"


def _data_item(parent, h5name, path, ds):
    kind, prec = _XDMF_TYPES[ds.dtype.str[1:]]
    item = ET.SubElement(parent, "DataItem", Dimensions=" ".join(str(s) for s in ds.shape), DataType=kind,
                         Precision=prec, Format="HDF")
    item.text = f"{h5name}:{path}"
    return item


def write_xdmf(path, xmf_path=None) -> Path:
    """Write the XDMF 3 sidecar (``out.h5`` -> ``out.xmf``): a temporal collection of Polyvertex grids,
    one per frame, whose geometry and attributes point at the HDF5 datasets.  Written atomically.
    The file is read as sphcore.load reads it: one a run is still writing (whose lock refused a plain open)
    without locking, its frames cut off mid-write (no hash yet) left out; such a read may meet half-written
    metadata and fail (ResultsFileError: try again, or once the run has ended, which rewrites the sidecar)."""
    path = Path(path)
    xmf = _xmf_path(path) if xmf_path is None else Path(xmf_path)
    rel = os.path.relpath(path.resolve(), xmf.resolve().parent)
    if ":" in rel:
        raise ValueError(f"{path}: XDMF names a dataset 'file:path', and its readers (ParaView, meshio) split "
                         f"at the first ':', so they cannot open {rel!r}: rename the file without ':'")
    root = ET.Element("Xdmf", Version="3.0")
    dom = ET.SubElement(root, "Domain")
    coll = ET.SubElement(dom, "Grid", Name="particles", GridType="Collection", CollectionType="Temporal")
    with _reading(path) as f:
        dim = int(f.attrs["dim"])
        frames = f.get("frames")
        n0 = int(f.attrs.get("n_particles", 0))
        for name in _sorted_groups(frames):
            g = frames[name]
            if "x" not in g or "hash" not in g.attrs:   # (a frame cut off mid-write: its hash goes last)
                continue
            n = g["x"].shape[0]
            grid = ET.SubElement(coll, "Grid", Name=f"frame_{name}", GridType="Uniform")
            ET.SubElement(grid, "Time", Value=repr(float(g.attrs["time"])))
            topo = ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n),
                                 NodesPerElement="1")
            conn = f.get(f"xdmf/{_connectivity_name(n, n0)}")
            if conn is not None and conn.shape[0] == n:
                _data_item(topo, rel, conn.name, conn)
            geo = ET.SubElement(grid, "Geometry", GeometryType="XYZ" if dim == 3 else "XY")
            _data_item(geo, rel, f"/frames/{name}/x", g["x"])
            for fld in FIELDS[1:]:
                if fld not in g:
                    continue
                ds = g[fld]
                att = ET.SubElement(grid, "Attribute", Name=fld, Center="Node",
                                    AttributeType="Vector" if ds.ndim == 2 else "Scalar")
                _data_item(att, rel, f"/frames/{name}/{fld}", ds)
    ET.indent(root)
    # (a name of this process's own: `sphcore info --xdmf` and the run's writer may write it at once)
    tmp = xmf.with_name(f"{xmf.stem}.{os.getpid()}.xmf.tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write('<?xml version="1.0" ?>\n')
            fh.write(ET.tostring(root, encoding="unicode"))
            fh.write("\n")
        os.replace(tmp, xmf)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    return xmf


# ---------------------------------------------------------------------------------------------- reader
class Frame:
    """One output frame; the fields (x, v, rho, p, kind, id) are read from disk on first access."""

    __slots__ = ("_path", "_group", "index", "time", "step", "hash", "diagnostic", "stop", "resume_start", "_cache")

    def __init__(self, path, group, index, time, step, hash, diagnostic, stop=False, resume_start=False):
        self._path, self._group, self.index = path, group, index
        self.time, self.step, self.hash, self.diagnostic = time, step, hash, diagnostic
        #: a cancelled run's last state, off the output grid (a resume drops it); diagnostic: a diverged run's
        self.stop = stop
        #: the first frame of a resume into a new file: the checkpoint's state, which the source file holds
        #: already (its stop frame or a grid frame) -- leave it out when joining the two files
        self.resume_start = resume_start
        self._cache = {}

    def _group_checked(self, f):
        """The frame's group, if it is still the frame this object was made for: a file rewritten by another
        run since load() served the new run's fields under the old frame's time."""
        g = f[self._group]
        if _plain(g.attrs.get("hash")) != self.hash:
            raise ResultsFileError(f"{self._path}: frame {self.index} (t = {self.time:.6g}) changed on disk since "
                                   f"the file was opened (rewritten by another run?); load() it again")
        return g

    def __getattr__(self, name):
        if name in FIELDS:
            cache = object.__getattribute__(self, "_cache")
            if name not in cache:
                with _reading(object.__getattribute__(self, "_path")) as f:
                    cache[name] = self._group_checked(f)[name][()]
            return cache[name]
        raise AttributeError(f"Frame has no attribute {name!r}: a frame has the fields {', '.join(FIELDS)} (read "
                             f"from disk), time [s], step, index, hash, diagnostic, stop and resume_start; masses "
                             f"are Result.initial_mass()")

    def fields(self) -> dict:
        """All fields at once (one file open)."""
        missing = [k for k in FIELDS if k not in self._cache]
        if missing:
            with _reading(self._path) as f:
                g = self._group_checked(f)
                for k in missing:
                    self._cache[k] = g[k][()]
        return {k: self._cache[k] for k in FIELDS}

    def verify(self) -> bool:
        """True if the stored hash matches the stored fields."""
        return frame_hash(self.fields(), self.time, self.step) == self.hash

    def __repr__(self):
        return (f"<Frame {self.index} step={self.step} t={self.time:.6g}{' diagnostic' if self.diagnostic else ''}"
                f"{' stop' if self.stop else ''}{' resume_start' if self.resume_start else ''}>")


class Result:
    """A results file opened for reading.  Small metadata is read at once; frames, diagnostics and
    checkpoints stay on disk until asked for.  The file is not held open between accesses (``with
    sphcore.load(p) as res`` and ``res.close()`` work as with h5py, and release nothing).  ``res[k]`` a frame,
    ``res[a:b]`` / ``res[[i, j]]`` a list of them, ``res.at(t)`` the frame nearest a time.  A read after another
    run rewrote the file (a frame's fields, the diagnostics, the excluded rows) is a ResultsFileError."""

    def __init__(self, path):
        self.path = str(path)
        try:
            f = _open_read(self.path)
        except FileNotFoundError:
            raise
        except OSError as exc:
            raise ResultsFileError(f"{self.path}: cannot open as HDF5 ({exc})") from None
        try:
            self._read_metadata(f)
        except (KeyError, RuntimeError, OSError) as exc:   # h5py on metadata that is mid-write or damaged
            raise _unreadable(self.path, exc) from None
        self.times = np.array([fr[1] for fr in self._frames], dtype=np.float64)
        self.steps = np.array([fr[2] for fr in self._frames], dtype=np.int64)
        self.hashes = [fr[3] for fr in self._frames]
        self._diagnostics = None
        self._scene = None
        self._mass = None

    def _read_metadata(self, f):
        with f:
            _check_format(f, self.path)
            self.attrs = {k: _plain(v) for k, v in f.attrs.items()}
            frames = f.get("frames")
            self._frames = []
            for i, name in enumerate(_sorted_groups(frames)):
                a = frames[name].attrs
                if "hash" not in a:   # a frame cut off mid-write
                    continue
                self._frames.append((f"/frames/{name}", float(a["time"]), int(a["step"]), _plain(a["hash"]),
                                     bool(a.get("diagnostic", False)), bool(a.get("stop", False)),
                                     bool(a.get("resume_start", False))))
            tg = f.get("timings")
            self.timings = {k: float(v) for k, v in tg.attrs.items()} if tg is not None else {}
            cps = f.get("checkpoints")
            self.checkpoints = [(n, int(cps[n].attrs.get("steps", -1)), float(cps[n].attrs.get("time", np.nan)))
                                for n in _sorted_groups(cps)]

    # metadata
    status = property(lambda self: self.attrs.get("status"))
    reason = property(lambda self: self.attrs.get("reason") or None)
    strategy = property(lambda self: self.attrs.get("strategy"))
    precision = property(lambda self: self.attrs.get("precision"))
    threads = property(lambda self: self.attrs.get("threads"))
    dim = property(lambda self: self.attrs.get("dim"))
    n_particles = property(lambda self: self.attrs.get("n_particles"))
    version = property(lambda self: self.attrs.get("sphcore_version"))

    def _json_attr(self, name: str, default: str):
        try:
            return json.loads(self.attrs.get(name) or default)
        except (TypeError, ValueError) as exc:    # (a damaged attribute was a JSONDecodeError, `info` a traceback)
            raise ResultsFileError(f"{self.path}: attribute {name!r} is not valid JSON ({exc})") from None

    @property
    def provenance(self) -> dict:
        return self._json_attr("provenance", "{}")

    @property
    def resumes(self) -> list:
        return self._json_attr("resumes", "[]")

    @property
    def scene(self):
        if self._scene is None:
            from .scene import Scene

            if "scene_json" not in self.attrs:
                raise ResultsFileError(f"{self.path}: attribute 'scene_json' missing (a damaged file)")
            try:
                self._scene = Scene.model_validate_json(self.attrs["scene_json"])
            except ValueError as exc:    # (pydantic's multi-line text reached `sphcore probe`)
                from .scene import validation_message

                why = validation_message(exc) if hasattr(exc, "errors") else str(exc)
                raise ResultsFileError(f"{self.path}: attribute 'scene_json' is not a valid scene ({why})") from None
        return self._scene

    def _check_same_run(self, f, what: str):
        """The file ``f`` still holds the run this Result was opened on: its ``created`` stamp and its last frame
        (the frames' own check: that frame's hash) are the ones load() read.  A file rewritten by another run
        since served that run's series under this Result's frames and times (a frame read was refused, the
        diagnostics and excluded rows were not).  A run that appends (a resume) keeps both, unless it
        recomputed that frame."""
        created = self.attrs.get("created")
        now = _plain(f.attrs.get("created"))
        changed = created is not None and now != created
        if not changed and self._frames:
            group, *_rest = self._frames[-1]
            g = f.get(group)
            changed = g is None or _plain(g.attrs.get("hash")) != self.hashes[-1]
        if changed:
            raise ResultsFileError(f"{self.path}: changed on disk since the file was opened (rewritten by another "
                                   f"run?), so its {what} are not this Result's frames'; load() it again")

    @property
    def diagnostics(self) -> dict:
        """The /diagnostics series as arrays (see the module docstring: a row's front is one step later than
        its other columns); read once, then kept.  ResultsFileError if the file changed since load()."""
        if self._diagnostics is None:
            with _reading(self.path) as f:
                self._check_same_run(f, "diagnostics")
                dg = f.get("diagnostics")
                self._diagnostics = {k: dg[k][()] for k in dg.keys()} if dg is not None else {}
        return self._diagnostics

    @property
    def excluded(self) -> dict:
        """The fluid particles removed from the run after leaving the domain (run.max_out_fraction):
        id (k,), step (k,), t (k,), x (k, dim), v (k, dim) at removal; k = 0 when none left.  A particle
        leaves in the step after `step`: (step, t, x, v) is the last state that held it, so the frame of
        that step (if one was written) still shows it, just outside the domain."""
        if self.dim not in (2, 3):
            raise ResultsFileError(f"{self.path}: attribute 'dim' is {self.dim!r}, not 2 or 3 (a damaged file)")
        d = int(self.dim)
        with _reading(self.path) as f:
            self._check_same_run(f, "excluded particles")
            eg = f.get("excluded")
            if eg is not None and "id" in eg:
                return {k: eg[k][()] for k in ("id", "step", "t", "x", "v")}
        return {"id": np.zeros(0, np.int64), "step": np.zeros(0, np.int64), "t": np.zeros(0),
                "x": np.zeros((0, d)), "v": np.zeros((0, d))}

    def initial_mass(self) -> np.ndarray:
        """Particle masses by id, from the stored scene (they do not change during a run)."""
        if self._mass is None:
            self._mass = np.asarray(self.scene.make_particles()["mass"], dtype=np.float64)
        return self._mass

    def probe(self, points=None, fields=("p",), *, kinds="fluid", heights=None, axis=None, frames=None) -> dict:
        """Gauge time series (see sphcore.probe): ``points`` (P, dim) read ``fields`` (p, rho, v) by SPH
        interpolation; ``heights`` (G, dim - 1) locations read the free surface's height.  Returns {"t":
        (F,), field: (F, P[, dim]), "support": (F, P), "height": (F, G)} over ``frames`` (default: all)."""
        from .probe import series

        return series(self, points, fields, kinds=kinds, heights=heights, axis=axis, frames=frames)

    # frames
    def __len__(self):
        return len(self._frames)

    def frame(self, k: int) -> Frame:
        n = len(self._frames)
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise TypeError(f"frame index must be an int (or, with [], a slice), got {type(k).__name__}")
        k = int(k)
        if not -n <= k < n:
            raise IndexError(f"frame {k} out of range: the file has {n} frames")
        k %= n
        group, t, s, h, diag, stop, start = self._frames[k]
        return Frame(self.path, group, k, t, s, h, diag, stop, start)

    def __getitem__(self, k):
        """``result[k]`` one frame (negative counts from the end); ``result[a:b:c]``, ``result[[1, 2]]`` or
        ``result[np.array([...])]`` (integers; probe's ``frames`` takes the same) a list of frames."""
        if isinstance(k, slice):
            return [self.frame(i) for i in range(*k.indices(len(self)))]
        if isinstance(k, (list, tuple)) or (isinstance(k, np.ndarray) and k.ndim == 1):
            items = list(k)
            for i in items:   # (each checked before any Frame is made: a bool mask is not an index list)
                if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
                    raise TypeError(f"frame indices must be ints, got {type(i).__name__} {i!r} in the list")
            return [self.frame(i) for i in items]
        return self.frame(k)

    def at(self, t: float) -> Frame:
        """The frame nearest to time ``t`` [s] (the earlier one of two equally near): frame times sit just off the
        output grid (0.100019, not 0.1), which an exact lookup would miss.  ValueError for a t that is not a
        finite number or lies outside the file's frames, t_first .. t_last (by more than half the largest gap
        between two frames); IndexError for a file without frames."""
        n = len(self)
        if n == 0:
            raise IndexError(f"{self.path}: the file holds no frames")
        if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise ValueError(f"t must be a time in s, got {type(t).__name__} {t!r}")
        t = float(t)
        lo, hi = float(self.times[0]), float(self.times[-1])
        slack = 0.5 * float(np.max(np.diff(self.times))) if n > 1 else 0.0
        if not (math.isfinite(t) and lo - slack <= t <= hi + slack):
            raise ValueError(f"t = {t!r} s is outside the file's frames: t = {lo:.6g} .. {hi:.6g} s ({n} frame"
                             f"{'s' if n != 1 else ''})")
        return self.frame(int(np.argmin(np.abs(self.times - t))))

    def __iter__(self):
        return (self.frame(k) for k in range(len(self)))

    def verify(self) -> list:
        """Indices of frames whose stored hash does not match their stored data (empty = all good)."""
        return [fr.index for fr in self if not fr.verify()]

    def summary(self) -> dict:
        return {
            "path": self.path, "scene": self.attrs.get("scene"), "dim": self.dim, "n_particles": self.n_particles,
            "strategy": self.strategy, "precision": self.precision, "threads": self.threads,
            "threads_used": self.attrs.get("threads_used", self.threads),
            "status": self.status, "reason": self.reason, "frames": len(self),
            "t_first": float(self.times[0]) if len(self) else None,
            "t_last": float(self.times[-1]) if len(self) else None,
            "steps": self.attrs.get("steps"), "time": self.attrs.get("time"),
            "checkpoints": [{"name": n, "step": s, "time": t} for n, s, t in self.checkpoints],
            "timings": self.timings, "version": self.version, "created": self.attrs.get("created"),
            "finished": self.attrs.get("finished"), "resumes": self.resumes,
            "cpu": self.provenance.get("cpu"),
            "n_fluid": self.attrs.get("n_fluid"), "integrator": self.attrs.get("integrator"),
            "compression": self.attrs.get("compression", "none"),
            **self._scene_summary(),
            **self._excluded_summary(),
        }

    def _scene_summary(self) -> dict:
        """The stored scene's h, dx, c0, rho0 and output interval (None each where the scene cannot be read:
        the rest of the summary still holds)."""
        try:
            sc = self.scene
        except ResultsFileError:
            return {"h": None, "dx": None, "c0": None, "rho0": None, "every": None, "t_end": None,
                    "wall_model": None}
        run = sc.run
        every = run.every if run.every is not None else run.t_end / 20.0    # (Simulation.run's default)
        return {"h": sc.h, "dx": sc.dx, "c0": sc.physics.c0, "rho0": sc.physics.rho0, "every": every,
                "t_end": run.t_end, "wall_model": sc.physics.wall_model}

    def _excluded_summary(self) -> dict:
        ex = self.excluded
        return {"excluded": int(len(ex["id"])), "excluded_first_t": float(ex["t"][0]) if len(ex["t"]) else None}

    def __repr__(self):
        return f"<sphcore.Result {self.path!r}: {len(self)} frames, status {self.status}>"

    # (h5py users write `with h5py.File(...)`: the same works here.  The file is opened for each read and
    # closed after it, so there is nothing to release; close() is there for code written against h5py)
    def close(self) -> None:
        """Nothing to do: the file is not held open between reads (each read opens and closes it).  The
        Result stays usable after it."""

    def __enter__(self):
        return self

    def __exit__(self, et, ev, tb):
        self.close()
        return False


def load(path) -> Result:
    """Open a results file lazily (see Result)."""
    if isinstance(path, bytes):
        path = os.fsdecode(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    return Result(path)


__all__ = ["CheckpointError", "FIELDS", "Frame", "Result", "ResultWriter", "ResultsFileError", "frame_hash",
           "load", "provenance", "read_checkpoint", "same_run_key", "write_checkpoint_file", "write_xdmf"]
