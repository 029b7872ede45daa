"""Pictures (sphcore.plot): the 3D x-z projection draws the near side over the far side, and size, dpi and the
output path are checked, as the CLI checks them, before anything is drawn."""
import struct

import numpy as np
import pytest

import sphcore
from sphcore import plot


def _png_size(path):
    with open(path, "rb") as fh:
        head = fh.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def small_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("plot") / "o.h5"
    sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), threads=1).run(t_end=0.005, output=str(path))
    return path


# -- P3: depth order of the 3D projection ----------------------------------------------------------------
@pytest.mark.parametrize("ys", [(0.3, 0.7), (0.7, 0.3)])
def test_the_3d_projection_shows_the_near_particle_over_the_far_one(tmp_path, ys):
    """Two fluid particles at the same x and z, one behind the other along y, coloured by id (0: the first
    colour of the map, 1: the last).  The picture has x to the right and z up, so in a right-handed frame y
    points into the picture and the viewer looks along +y: the particle at the smaller y is the near one, and
    its colour is what shows where the two discs overlap; the far one's colour must not show at all.  Both
    orders of the ids are drawn, so the answer cannot come from the order the particles are stored in."""
    from matplotlib import colormaps
    from matplotlib.image import imread

    x = np.array([[0.5, ys[0], 0.5], [0.5, ys[1], 0.5]])
    scene = sphcore.scenes.from_arrays(x, h=0.13, dx=0.1, domain=([0, 0, 0], [1, 1, 1]), c0=20.0)
    sphcore.Simulation(scene, threads=1).run(t_end=1.0, output=str(tmp_path / "two.h5"), max_steps=0)
    res = sphcore.load(tmp_path / "two.h5")
    fr = res[-1]
    assert fr.x.shape == (2, 3) and np.allclose(fr.x[np.argsort(fr.id)], x)
    png = plot.plot_frame(res, field="id", out=tmp_path / "two.png", size=(600, 400), cmap="viridis")
    img = imread(png)[..., :3]
    bar_left = plot._frame_boxes((600, 400), 100)[1][0]
    main = img[:, : int(bar_left * img.shape[1]) - 2]     # the axes, not the colour bar (which shows both)
    ids = fr.id[np.argsort(fr.x[:, 1])]                    # near (small y) first
    cmap = colormaps["viridis"]
    colour = {int(i): np.array(cmap(float(i))[:3]) for i in fr.id}   # id 0 -> cmap(0), id 1 -> cmap(1.0)
    near = np.all(np.abs(main - colour[int(ids[0])]) < 0.03, axis=-1).sum()
    far = np.all(np.abs(main - colour[int(ids[1])]) < 0.03, axis=-1).sum()
    assert near > 300, near                                # a disc ~ 0.9 dx across: thousands of pixels
    assert far == 0, (near, far)


# -- P4: size, dpi and the output path, before drawing -----------------------------------------------------
def _no_drawing(monkeypatch):
    calls = []
    real = plot._figure
    monkeypatch.setattr(plot, "_figure", lambda *a, **k: calls.append(a) or real(*a, **k))
    return calls


def _draw(which, small_file, out, **kw):
    if which == "frame":
        return plot.plot_frame(small_file, out=out, **kw)
    if which == "series":
        return plot.plot_series(small_file, out=out, **kw)
    return plot.plot_gauges(["t", "p@(0.1)"], [[0.0, 1.0], [1.0, 2.0]], out, **kw)


WHICH = ["frame", "series", "gauges"]


@pytest.mark.parametrize("which", WHICH)
@pytest.mark.parametrize("dpi", [0, -100, 0.0, float("nan"), float("inf"), 9.99, 1000.5, 10**5, True, "100", None])
def test_a_bad_dpi_is_refused_by_name_before_drawing(small_file, tmp_path, monkeypatch, which, dpi):
    """dpi=0 was a ZeroDivisionError; dpi 1-3 FreeType's 'invalid ppem value', 1e5 a MemoryError."""
    calls = _no_drawing(monkeypatch)
    out = tmp_path / "x.png"
    with pytest.raises(ValueError) as e:
        _draw(which, small_file, out, dpi=dpi)
    msg = str(e.value)
    assert msg.startswith("dpi: ") and f"{plot.DPI_RANGE[0]}..{plot.DPI_RANGE[1]}" in msg and "\n" not in msg, msg
    assert calls == [] and not out.exists()


@pytest.mark.parametrize("which", WHICH)
@pytest.mark.parametrize("size", [(1, 1), (100000, 100), (49, 800), (800, 20001), (0, 0), (-50, 800)])
def test_a_size_outside_the_clis_limits_is_refused_before_drawing(small_file, tmp_path, monkeypatch, which, size):
    """The Python API drew 1x1 and 100000x100 pictures; `sphcore plot --size` takes 50..20000 a side: the
    same limits, and the same message as the CLI's (parse_size) for the same size."""
    calls = _no_drawing(monkeypatch)
    out = tmp_path / "x.png"
    with pytest.raises(ValueError) as e:
        _draw(which, small_file, out, size=size)
    with pytest.raises(ValueError) as cli:
        plot.parse_size(f"{size[0]}x{size[1]}")
    assert str(e.value) == str(cli.value) == f"size: {size[0]}x{size[1]} pixels is outside 50..20000"
    assert calls == [] and not out.exists()


@pytest.mark.parametrize("which", WHICH)
@pytest.mark.parametrize("size", [(1200.5, 800), (1200,), (1, 2, 3), "1200x800", None, (True, 800), (np.nan, 800)])
def test_a_size_that_is_not_two_whole_numbers_is_refused(small_file, tmp_path, monkeypatch, which, size):
    calls = _no_drawing(monkeypatch)
    with pytest.raises(ValueError, match=r"^size: ") as e:
        _draw(which, small_file, tmp_path / "x.png", size=size)
    assert "\n" not in str(e.value)
    assert calls == []


@pytest.mark.parametrize("which", WHICH)
def test_sizes_at_the_limits_are_drawn_at_that_size(small_file, tmp_path, which):
    """Every size the CLI takes the API takes, and the picture has it (whole floats and numpy ints too)."""
    for size in ((50, 50), (50, 300), (np.int64(120), 60.0)):
        assert plot.parse_size(f"{int(size[0])}x{int(size[1])}") == (int(size[0]), int(size[1]))
        png = _draw(which, small_file, tmp_path / "x.png", size=size)
        assert _png_size(png) == (int(size[0]), int(size[1]))
    assert _png_size(_draw(which, small_file, tmp_path / "d.png", size=(300, 200), dpi=plot.DPI_RANGE[0])) == (300, 200)
    assert _png_size(_draw(which, small_file, tmp_path / "d.png", size=(300, 200), dpi=plot.DPI_RANGE[1])) == (300, 200)


@pytest.mark.parametrize("which", WHICH)
def test_an_output_that_cannot_be_written_is_refused_before_drawing(small_file, tmp_path, monkeypatch, which):
    """out='/nonexist/x.png' was matplotlib's FileNotFoundError, raised after the drawing."""
    calls = _no_drawing(monkeypatch)
    missing = tmp_path / "nonexist" / "x.png"
    with pytest.raises(ValueError) as e:
        _draw(which, small_file, missing)
    assert str(e.value) == f"out {missing}: directory {missing.parent} does not exist or is not writeable"
    (tmp_path / "adir.png").mkdir()
    with pytest.raises(ValueError, match="is a directory"):
        _draw(which, small_file, tmp_path / "adir.png")
    assert calls == [] and not missing.parent.exists()


def test_gauge_panels_carry_their_units():
    """`sphcore probe --plot`: every quantity a gauge column can hold (sphcore.probe.column_names) is labelled
    with its unit (SI, as sphcore.probe gives them), the kernel sum as what it is."""
    from sphcore import probe

    for dim in (2, 3):
        cols = probe.column_names(dim, [[0.1] * dim], probe.PROBE_FIELDS, [[0.1] * (dim - 1)])
        qtys = {c.partition("@")[0] for c in cols}
        assert qtys == {"p", "rho", "support", "height"} | {f"v_{a}" for a in "xyz"[:dim]}
        for q in qtys:
            label = plot._gauge_label(q)
            assert label.startswith(q + " ") and ("[" in label or "kernel sum" in label), label
    assert plot._gauge_label("p") == "p [Pa]" and plot._gauge_label("height") == "height [m]"


@pytest.mark.parametrize("size,dpi", [((400, 300), 100), ((1200, 800), 100), ((300, 900), 100), ((600, 400), 200)])
def test_a_frames_text_fits_in_the_picture(small_file, tmp_path, monkeypatch, size, dpi):
    """Title, tick labels, axis labels and the colour bar's label lie inside the picture (fixed axes fractions
    clipped the x label, the y label, the bar's ticks and the title at 400 x 300; tolerance 1 px)."""
    from matplotlib.figure import Figure

    seen = []
    save = Figure.savefig

    def keep(self, *a, **k):
        seen.append(self)
        return save(self, *a, **k)

    monkeypatch.setattr(Figure, "savefig", keep)
    plot.plot_frame(small_file, out=tmp_path / "f.png", size=size, dpi=dpi)
    (fig,) = seen
    renderer = fig.canvas.get_renderer()
    fig.draw_without_rendering()
    inside = fig.bbox.padded(1.0)
    assert len(fig.texts) == 1 and fig.texts[0].get_text().startswith("dam_break")
    # each axes' tight box: what it draws (ticks in view, labels); and the title
    boxes = [(ax.get_label() or "axes", ax.get_tightbbox(renderer)) for ax in fig.axes]
    boxes.append(("title", fig.texts[0].get_window_extent(renderer)))
    for what, ext in boxes:
        assert (ext.x0 >= inside.x0 and ext.x1 <= inside.x1 and ext.y0 >= inside.y0 and ext.y1 <= inside.y1), \
            (what, ext, fig.bbox)


def _box3d_with_post(tmp_path):
    """A 3D block of fluid in front of (small y) and behind (large y) a wall post at y in [0.4, 0.6]."""
    dx = 0.1
    g = (np.arange(10) + 0.5) * dx
    X, Y, Z = np.meshgrid(g, g, g[:3], indexing="ij")
    x = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    post = (np.abs(x[:, 0] - 0.5) < 0.1) & (x[:, 1] > 0.4) & (x[:, 1] < 0.6)
    kind = post.astype(int)
    scene = sphcore.scenes.from_arrays(x, kind=kind, h=0.13, dx=dx, domain=([0, 0, 0], [1, 1, 1]), c0=20.0)
    sphcore.Simulation(scene, threads=1).run(t_end=1.0, output=str(tmp_path / "post.h5"), max_steps=0)
    return sphcore.load(tmp_path / "post.h5")


def _grey_pixels(png):
    from matplotlib.image import imread

    img = imread(png)[..., :3]
    return int(np.all(np.abs(img - 0.6) < 0.02, axis=-1).sum())      # the walls' colour, "0.6"


def test_a_3d_slab_shows_what_the_projection_hides_and_kinds_fluid_drops_walls(tmp_path):
    """The x-z view of the full block hides the post behind the fluid in front of it (walls are drawn
    under the fluid); a slab through the post's depth shows it; kinds="fluid" draws no wall at all."""
    res = _box3d_with_post(tmp_path)
    full = plot.plot_frame(res, out=tmp_path / "full.png", size=(600, 400))
    cut = plot.plot_frame(res, out=tmp_path / "cut.png", size=(600, 400), slab=(0.4, 0.6))
    fluid = plot.plot_frame(res, out=tmp_path / "fluid.png", size=(600, 400), slab=(0.4, 0.6), kinds="fluid")
    # (between the fluid's discs, 0.9 dx across, the full view shows slivers of the post: measured 872 px
    # against 4872 for the slab)
    assert 3 * _grey_pixels(full) < _grey_pixels(cut), (_grey_pixels(full), _grey_pixels(cut))
    assert _grey_pixels(fluid) < 0.1 * _grey_pixels(cut)     # (the text's anti-aliased edges: ~170 px)
    with pytest.raises(ValueError, match=r"no particles to draw with y in \[2, 3\]"):
        plot.plot_frame(res, out=tmp_path / "none.png", slab=(2, 3))
    for bad in ((1, 0), (0, float("nan")), "ab", (1,)):
        with pytest.raises(ValueError, match="slab"):
            plot.plot_frame(res, out=tmp_path / "bad.png", slab=bad)
    with pytest.raises(ValueError, match="kinds must be 'fluid' or 'all'"):
        plot.plot_frame(res, out=tmp_path / "bad.png", kinds="walls")
