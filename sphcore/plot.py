"""Pictures of results files (matplotlib, Agg; no pyplot global state, safe in servers and threads).

    plot_frame("out.h5", frame=-1, field="p", out="frame.png", size=(1200, 800))
    plot_series("out.h5", out="series.png")

Fluid particles are coloured by the field; walls (kind 1) are drawn in grey underneath.  2D runs are
shown as they are, 3D runs projected onto the x-z plane (gravity points along the last axis).
"""
from __future__ import annotations

import numbers
import warnings
from pathlib import Path
from typing import Union

import numpy as np

#: field name (and aliases) -> (label, function of a Frame giving one value per particle)
FIELD_ALIASES = {"pressure": "p", "density": "rho", "velocity": "v", "speed": "v", "|v|": "v"}
#: a picture's width and height in pixels, each side (the CLI's --size has the same limits: parse_size)
SIZE_RANGE = (50, 20000)
#: dots per inch: the picture is ``size`` pixels whatever the dpi, which scales the text and the lines
#: against it (a 10-point label is 10 x dpi / 72 pixels high: 1.4 at 10 dpi, 139 at 1000; FreeType
#: fails below 4, and at 1e5 the renderer ran out of memory)
DPI_RANGE = (10, 1000)


def check_size(size, name: str = "size") -> tuple:
    """(width, height) in whole pixels, each in SIZE_RANGE, or a one-line ValueError naming ``name``."""
    lo, hi = SIZE_RANGE
    try:
        w, h = size
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (width, height) in pixels, e.g. (1200, 800), got {size!r}") from None
    for v in (w, h):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real) or not float(v).is_integer():
            raise ValueError(f"{name}: width and height must be whole numbers of pixels in {lo}..{hi}, got {size!r}")
    w, h = int(w), int(h)
    if not (lo <= w <= hi and lo <= h <= hi):
        raise ValueError(f"{name}: {w}x{h} pixels is outside {lo}..{hi}")
    return w, h


def check_dpi(dpi, name: str = "dpi") -> float:
    """Dots per inch in DPI_RANGE, or a one-line ValueError naming ``name`` (0 was a ZeroDivisionError)."""
    lo, hi = DPI_RANGE
    if isinstance(dpi, (bool, np.bool_)) or not isinstance(dpi, numbers.Real) or not lo <= float(dpi) <= hi:
        raise ValueError(f"{name}: expected a number of dots per inch in {lo}..{hi}, got {dpi!r}")
    return float(dpi)


def _check_out(out: Path, res=None, name: str = "out") -> Path:
    """The picture's path, before any drawing: not the results file it is drawn from, and a file that can be
    written (a missing or read-only directory was matplotlib's FileNotFoundError after the drawing)."""
    from .io import check_writable

    if res is not None:
        _not_the_results(out, res, name)
    check_writable(out, name)
    return out


def check_image_path(path, name: str = "out") -> Path:
    """A picture's path whose suffix matplotlib can write (png, pdf, svg, ...), checked before any work."""
    from matplotlib.backend_bases import FigureCanvasBase

    path = Path(path)
    kinds = FigureCanvasBase.get_supported_filetypes()
    ext = path.suffix.lower().lstrip(".")
    if ext not in kinds:
        raise ValueError(f"{name} {path}: the picture's format comes from its suffix, one of "
                         f"{', '.join('.' + k for k in sorted(kinds))} (got {path.suffix or 'none'!r})")
    return path


def _not_the_results(out: Path, res, name: str = "out") -> Path:
    """A picture is never written over the results file it is drawn from (`sphcore run -o pic.png` made the
    picture pic.png too, replacing the results)."""
    src = Path(res.path)
    if out.exists() and src.exists() and out.samefile(src):
        raise ValueError(f"{name} {out}: is the results file the picture is drawn from; give the picture another "
                         "name")
    return out


def _field_values(frame, field: str):
    f = FIELD_ALIASES.get(field, field)
    if f in ("p", "rho", "kind", "id"):
        labels = {"p": "pressure p [Pa]", "rho": "density rho [kg/m^3]", "kind": "kind", "id": "id"}
        return np.asarray(getattr(frame, f), dtype=np.float64), labels[f]
    if f == "v":
        return np.linalg.norm(np.asarray(frame.v, dtype=np.float64), axis=1), "|v| [m/s]"
    if len(f) == 2 and f[0] == "v" and f[1] in "xyz":
        axis = "xyz".index(f[1])
        v = np.asarray(frame.v, dtype=np.float64)
        if axis >= v.shape[1]:
            raise ValueError(f"field: {field!r} needs a {axis + 1}D run, this one is {v.shape[1]}D")
        return v[:, axis], f"{f} [m/s]"
    if len(f) == 1 and f in "xyz":
        axis = "xyz".index(f)
        x = np.asarray(frame.x)
        if axis >= x.shape[1]:
            raise ValueError(f"field: {field!r} needs a {axis + 1}D run, this one is {x.shape[1]}D")
        return x[:, axis], f"{f} [m]"
    raise ValueError(f"field: unknown field {field!r}; use one of {', '.join(FIELDS)}")


FIELDS = ("p", "rho", "v", "vx", "vy", "vz", "x", "y", "z", "kind", "id")


def _figure(size, dpi, layout=None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = check_size(size)
    dpi = check_dpi(dpi)
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out, dpi):
    """savefig; a constrained layout that cannot fit a tiny picture (50 px) keeps matplotlib's default
    positions without its UserWarning: the picture is still made at the size asked for."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="constrained_layout not applied", category=UserWarning)
        fig.savefig(out, dpi=dpi)


def _open(result):
    if isinstance(result, (str, Path)):
        from .io import load

        return load(result)
    return result


def parse_size(text: str) -> tuple:
    """'1200x800' -> (1200, 800)."""
    try:
        w, h = (int(s) for s in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"size: expected WIDTHxHEIGHT in pixels (e.g. 1200x800), got {text!r}") from None
    return check_size((w, h))


def _check_slab(slab):
    """None, or (lo, hi) finite with lo < hi: the depth range (y, the axis the 3D x-z view looks along)."""
    if slab is None:
        return None
    try:
        lo, hi = (float(v) for v in slab)
    except (TypeError, ValueError):
        raise ValueError(f"slab must be two numbers (lo, hi) [m] of y, the depth axis, got {slab!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ValueError(f"slab must be finite with lo < hi, got ({lo}, {hi})")
    return lo, hi


def plot_frame(result, frame: int = -1, field: str = "p", out: Union[str, Path, None] = None,
               size=(1200, 800), dpi: int = 100, cmap: str = "viridis", *, kinds: str = "all",
               slab=None) -> Path:
    """Particles of one frame coloured by ``field`` (p, rho, v = |v|, vx, vy, vz, kind, id); walls grey
    (``kinds="fluid"``: not drawn).  A 3D frame is drawn as its x-z projection, the far side first; ``slab``
    = (lo, hi) keeps the particles with lo <= y <= hi [m] (a slice through the depth: an obstacle inside the
    tank, hidden behind the side wall in the full projection).  Writes a PNG of exactly ``size`` pixels
    (each side 50..20000) and returns its path; ``dpi`` (10..1000) scales the text and lines against them."""
    size, dpi = check_size(size), check_dpi(dpi)     # all before any drawing (was: errors after it, or none)
    from .probe import check_kinds      # (the gauges' own: 'fluid' or 'all')

    kinds, slab = check_kinds(kinds), _check_slab(slab)
    if out is not None:
        out = check_image_path(out, "out")
    res = _open(result)
    if slab is not None and res.dim != 3:
        raise ValueError(f"slab: a depth range is for a 3D frame's x-z view; this file is {res.dim}D")
    if len(res) == 0:
        raise ValueError(f"{res.path}: the file holds no frames")
    # (the default path is named as the picture: "out x.png" named a parameter the CLI's user never set)
    out = (_check_out(Path(out), res) if out is not None
           else _check_out(Path(res.path).with_suffix(".png"), res, name="picture"))
    fr = res.frame(frame)
    values, label = _field_values(fr, field)
    x = np.asarray(fr.x, dtype=np.float64)
    kind = np.asarray(fr.kind)
    dim = x.shape[1]
    keep = np.ones(len(x), bool)
    if kinds == "fluid":
        keep &= kind == 0
    if slab is not None:
        keep &= (x[:, 1] >= slab[0]) & (x[:, 1] <= slab[1])
    if not keep.any():
        raise ValueError(f"{res.path} frame {fr.index}: no particles to draw"
                         + (f" with y in [{slab[0]:g}, {slab[1]:g}]" if slab is not None else "")
                         + (" among the fluid" if kinds == "fluid" else ""))
    if not keep.all():
        x, kind, values = x[keep], kind[keep], values[keep]
    ax_h = 1 if dim == 2 else 2
    scene = None
    try:
        scene = res.scene
    except Exception:  # pragma: no cover - a file with an unreadable scene still plots
        pass
    fig = _figure(size, dpi)
    ax_box, cax_box = _frame_boxes(size, dpi)
    ax = fig.add_axes(ax_box)
    cax = fig.add_axes(cax_box)
    if scene is not None:
        lo, hi = scene.domain_lo, scene.domain_hi
        xlim, ylim = (lo[0], hi[0]), (lo[ax_h], hi[ax_h])
    else:
        xlim = (x[:, 0].min(), x[:, 0].max())
        ylim = (x[:, ax_h].min(), x[:, ax_h].max())
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    # marker diameter ~ particle spacing in screen points
    dx = scene.dx if scene is not None else (xlim[1] - xlim[0]) / max(np.sqrt(len(x)), 1)
    bbox = ax.get_position()
    sx = bbox.width * size[0] / (xlim[1] - xlim[0])
    sy = bbox.height * size[1] / (ylim[1] - ylim[0])
    pts = max(0.5, 0.9 * dx * min(sx, sy) * 72.0 / dpi)
    s = pts**2
    wall = kind != 0
    # 3D, the x-z projection: x to the right and z up make y point into the picture (right-handed), so the
    # viewer looks along +y from y = -inf; the far side (large y) is drawn first and the near side (small y)
    # over it (was: ascending y, the far side drawn over the near one).  Walls and fluid are drawn in two
    # layers, each in this order.
    order = np.argsort(-x[:, 1], kind="stable") if dim == 3 else slice(None)
    xs, vals, walls = x[order], values[order], wall[order]
    if walls.any():
        ax.scatter(xs[walls, 0], xs[walls, ax_h], s=s, c="0.6", marker="s", linewidths=0, label="walls")
    fl = ~walls
    if fl.any():
        vf = vals[fl]
        finite = np.isfinite(vf)
        vmin, vmax = (float(vf[finite].min()), float(vf[finite].max())) if finite.any() else (0.0, 1.0)
        bad = int(np.count_nonzero(~finite))
        if bad:   # (a diverged run's last frame): not drawn, and said so on the colour bar and as a warning
            label += f" ({bad} of {len(vf)} non-finite, not drawn)"
            warnings.warn(f"{res.path} frame {fr.index}: {bad} of {len(vf)} fluid particles have a non-finite "
                          f"{field}; they are not drawn", RuntimeWarning, stacklevel=2)
        if vmin == vmax:
            vmin, vmax = vmin - 0.5, vmax + 0.5
        sc = ax.scatter(xs[fl, 0], xs[fl, ax_h], s=s, c=vf, cmap=cmap, vmin=vmin, vmax=vmax, linewidths=0)
        fig.colorbar(sc, cax=cax, label=label)
    else:
        cax.set_axis_off()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]" if dim == 2 else "z [m] (x-z projection)")
    name = res.attrs.get("scene", "")
    tag = " (diagnostic: last state of a diverged run)" if fr.diagnostic else ""
    if slab is not None:
        tag = f"  y in [{slab[0]:g}, {slab[1]:g}] m" + tag
    # the title is centred on the figure, in the top margin (over the axes alone it overlapped the colour bar
    # in small pictures), and shrunk to fit its width
    title = fig.text(0.5, 1.0 - 0.5 * (1.0 - ax_box[1] - ax_box[3]), f"{name}  t = {fr.time:.4g} s  step {fr.step}"
                     f"  frame {fr.index}/{len(res) - 1}{tag}", ha="center", va="center", fontsize="large")
    _fit_title(fig, title)
    _save(fig, out, dpi)
    return out


#: plot_frame's margins in pixels at 100 dpi (text scales with dpi): left (y ticks and label), right (the
#: colour bar's ticks and label), bottom (x ticks and label), top (title), the bar's width and gap
_MARGINS = {"left": 80, "right": 90, "bottom": 50, "top": 35, "bar": 15, "gap": 12}


def _frame_boxes(size, dpi):
    """plot_frame's axes and colour-bar boxes (figure fractions) from margins in pixels, so the labels fit at
    any size (fixed fractions clipped the axis labels and the colour bar's ticks below about 600 px).  At
    sizes too small for the text the margins shrink in proportion, to at most 60 % of each side."""
    w, h = size
    k = dpi / 100.0
    m = {key: v * k for key, v in _MARGINS.items()}
    horiz = m["left"] + m["gap"] + m["bar"] + m["right"]
    vert = m["bottom"] + m["top"]
    fx = min(1.0, 0.6 * w / horiz)
    fy = min(1.0, 0.6 * h / vert)
    left, gap, bar, right = (m[key] * fx / w for key in ("left", "gap", "bar", "right"))
    bottom, top = m["bottom"] * fy / h, m["top"] * fy / h
    ax_w = 1.0 - left - gap - bar - right
    ax_h = 1.0 - bottom - top
    return [left, bottom, ax_w, ax_h], [left + ax_w + gap, bottom, bar, ax_h]


def _fit_title(fig, title, smallest: float = 6.0):
    """Shrink the title's font until it fits the figure's width (it was clipped at both ends in small
    pictures), down to ``smallest`` points."""
    renderer = fig.canvas.get_renderer()
    width = fig.bbox.width

    def out():
        ext = title.get_window_extent(renderer)
        return ext.x0 < 0.01 * width or ext.x1 > 0.99 * width

    while title.get_fontsize() > smallest and out():
        title.set_fontsize(max(smallest, title.get_fontsize() * 0.9))


#: the panels of plot_series: column, axis label ("{E}": the energy unit, J in 3D and J/m in 2D, where a
#: particle's mass is per metre of depth -- sphcore.io.units)
SERIES = (("ke", "kinetic energy [{E}]"), ("energy", "energy [{E}]"), ("vmax", "max |v| [m/s]"),
          ("rho", "density [kg/m^3]"), ("dt", "dt [s]"), ("front", "front x [m]"))


def plot_series(result, out: Union[str, Path, None] = None, size=(1200, 900), dpi: int = 100) -> Path:
    """Diagnostics over simulated time: kinetic energy, the energy budget (if recorded; potential energy from
    the domain's lower corner), max |v|, density range, dt, front (if any; drawn at t + dt, when it was
    recorded).  Energies are in J in 3D and J/m (per metre of depth) in 2D.  ``size`` in pixels (each side
    50..20000), ``dpi`` 10..1000, as plot_frame."""
    size, dpi = check_size(size), check_dpi(dpi)
    if out is not None:
        out = check_image_path(out, "out")
    res = _open(result)
    d = res.diagnostics
    if "t" not in d or len(d["t"]) == 0:
        raise ValueError(f"{res.path}: the file holds no diagnostics")
    out = _check_out(Path(out) if out is not None
                     else Path(res.path).with_name(Path(res.path).stem + "_series.png"), res)
    t = np.asarray(d["t"])
    from .io import units

    energy = units("ke", res.dim if res.dim in (2, 3) else 3)
    panels = [(k, lab.format(E=energy)) for k, lab in SERIES
              if k in d or (k == "rho" and "rho_min" in d) or (k == "energy" and "e_total" in d)]
    fig = _figure(size, dpi, layout="constrained")     # (labels fit at any size: fixed margins clipped them)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (k, lab) in zip(axes, panels):
        if k == "rho":
            ax.plot(t, d["rho_min"], label="min")
            ax.plot(t, d["rho_max"], label="max")
            ax.legend(loc="best", fontsize="small")
        elif k == "energy":   # Scene.diagnostics 'energy': the budget's terms and their total
            for col, name in (("e_total", "total"), ("ke", "kinetic"), ("e_internal", "internal"),
                              ("e_potential", "potential (from domain_lo)")):
                ax.plot(t, d[col], label=name)
            ax.legend(loc="best", fontsize="small")
        elif k == "front":
            y = np.asarray(d["front"])   # recorded after each step: at t + dt
            m = min(len(y), len(t))
            tt = t[:m] + (np.asarray(d["dt"])[:m] if "dt" in d and len(d["dt"]) >= m else 0.0)
            ax.plot(tt, y[:m])
        else:
            ax.plot(t, d[k])
        ax.set_ylabel(lab, fontsize="small")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{res.attrs.get('scene', '')}: {len(t)} steps, status {res.status}")
    _save(fig, out, dpi)
    return out


#: a gauge column's quantity -> its axis label, with the unit (see sphcore.probe: SI, as the scene)
GAUGE_UNITS = {"p": "p [Pa]", "rho": "rho [kg/m^3]", "v_x": "v_x [m/s]", "v_y": "v_y [m/s]", "v_z": "v_z [m/s]",
               "support": "support (kernel sum)", "height": "height [m]"}


def _gauge_label(qty: str) -> str:
    return GAUGE_UNITS.get(qty, qty)


def plot_gauges(columns: list, data: np.ndarray, out: Union[str, Path], title: str = "", size=(1200, 800),
                dpi: int = 100) -> Path:
    """Gauge series over time (``sphcore probe --plot``): one panel per quantity (p, rho, v_x, ..., support,
    height), one line per gauge; ``columns`` and ``data`` as sphcore.probe.column_names / table give them.
    ``size`` and ``dpi`` as plot_frame's."""
    size, dpi = check_size(size), check_dpi(dpi)
    out = _check_out(check_image_path(out, "out"))
    data = np.asarray(data, dtype=np.float64)
    t = data[:, 0]
    groups: dict = {}
    for k, name in enumerate(columns[1:], start=1):
        qty, _, where = name.partition("@")
        groups.setdefault(qty, []).append((where, k))
    fig = _figure(size, dpi, layout="constrained")     # (labels fit at any size: fixed margins clipped them)
    axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (qty, cols) in zip(axes, groups.items()):
        for where, k in cols:
            ax.plot(t, data[:, k], label=where)   # NaN (a dry gauge) leaves a gap
        ax.set_ylabel(_gauge_label(qty), fontsize="small")
        ax.grid(True, alpha=0.3)
        if len(cols) > 1:
            ax.legend(loc="best", fontsize="x-small")
    axes[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    _save(fig, out, dpi)
    return out


__all__ = ["DPI_RANGE", "FIELDS", "SIZE_RANGE", "check_dpi", "check_size", "parse_size", "plot_frame", "plot_gauges",
           "plot_series"]
