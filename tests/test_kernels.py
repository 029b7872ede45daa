"""Issue 2 acceptance: kernel, pair list, strategies, determinism, momentum, degenerate inputs."""
import math
import os

import numpy as np
import pytest
from scipy import integrate

import bruteforce as bf
import sphcore
from sphcore import interaction, pairs
from sphcore.scenes import from_arrays

KERNEL_NORM_TOL = 1e-6
GRAD_FD_TOL = 1e-6
STRATEGY_TOL = {"float64": 1e-12, "float32": 1e-5}
BRUTE_TOL = 1e-12
MOMENTUM_TOL = 1e-14
STRATEGIES = ["reftable", "atomic", "private", "gather", "stencil"]


# ----------------------------------------------------------------------------- kernel
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("h", [0.013, 1.0])
def test_kernel_integrates_to_one(dim, h):
    def w(r):
        return interaction.kernel_values(np.array([r]), h, dim)[0][0]

    shell = (lambda r: 4 * math.pi * r * r) if dim == 3 else (lambda r: 2 * math.pi * r)
    val, _ = integrate.quad(lambda r: w(r) * shell(r), 0, 2 * h, epsabs=1e-13, epsrel=1e-13, limit=200)
    print(f"dim={dim} h={h}: integral of W = {val:.15f}")
    assert abs(val - 1) < KERNEL_NORM_TOL


@pytest.mark.parametrize("dim", [2, 3])
def test_kernel_gradient_matches_finite_differences(dim):
    h = 0.7
    r = np.linspace(0.01, 2 * h - 0.01, 200)
    eps = 1e-6
    wp, _ = interaction.kernel_values(r + eps, h, dim)
    wm, _ = interaction.kernel_values(r - eps, h, dim)
    _, f = interaction.kernel_values(r, h, dim)
    dwdr_fd = (wp - wm) / (2 * eps)
    # grad_i W = f r_ij, so dW/dr = f r
    err = np.abs(f * r - dwdr_fd).max() / np.abs(dwdr_fd).max()
    print(f"dim={dim}: max relative FD error {err:.3e}")
    assert err < GRAD_FD_TOL
    w_out, f_out = interaction.kernel_values(np.array([2 * h, 2.5 * h]), h, dim)
    assert np.all(w_out == 0) and np.all(f_out == 0)


def test_kernel_matches_paper_formula_3d():
    h = 0.3
    r = np.linspace(0, 2 * h, 50)
    w, f = interaction.kernel_values(r, h, 3)
    w_paper = 21 / (16 * math.pi * h**3) * (1 - r / (2 * h)) ** 4 * (2 * r / h + 1)
    f_paper = 105 / (16 * math.pi * h**5) * (r / (2 * h) - 1) ** 3
    np.testing.assert_allclose(w, w_paper, rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(f, f_paper, rtol=1e-13)


# ----------------------------------------------------------------------------- particle sets
def _random_set(n, dim, seed, clustered=False, box=1.0):
    rng = np.random.default_rng(seed)
    if clustered:
        centres = rng.random((4, dim)) * box
        x = centres[rng.integers(0, 4, n)] + 0.05 * box * rng.standard_normal((n, dim))
        x = np.clip(x, 0, box)
    else:
        x = rng.random((n, dim)) * box
    return x


def _scene(x, h, box, periodic=(), kind=None, seed=0, viscous=True, gravity=None, delta=0.0, **run):
    n, dim = x.shape
    rng = np.random.default_rng(seed + 100)
    v = rng.uniform(-0.5, 0.5, (n, dim))
    rho = 1000 * (1 + 0.01 * rng.uniform(-1, 1, n))
    mass = 1000 * (h / 1.3) ** dim * rng.uniform(0.5, 1.5, n)
    mu = rng.uniform(1e-3, 5e-2, n) if viscous else 0.0
    return from_arrays(x, v=v, rho=rho, mass=mass, kind=kind, h=h, domain=([0.0] * dim, [box] * dim),
                       periodic=periodic, c0=10.0, viscosity=mu, gravity=gravity, delta=delta, **run)


def _pairs_by_id(sim):
    i, j = sim.pairs()
    return {(min(a, b), max(a, b)) for a, b in zip(i.tolist(), j.tolist())}


CASES = {
    "random3d": lambda: (_random_set(400, 3, 1), 0.06, 1.0, ()),
    "clustered3d": lambda: (_random_set(400, 3, 2, clustered=True), 0.03, 1.0, ()),
    "random2d": lambda: (_random_set(500, 2, 3), 0.04, 1.0, ()),
    "periodic3d": lambda: (_random_set(400, 3, 4), 0.07, 1.0, (0, 1, 2)),
    "periodic2d_x": lambda: (_random_set(400, 2, 5), 0.05, 1.0, (0,)),
}


SIMD = interaction.STENCIL_ISAS[: interaction.STENCIL_ISAS.index(interaction.stencil_isa()) + 1]


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("skin", [0.0, 0.2])
@pytest.mark.parametrize("simd", SIMD)
def test_pair_list_equals_brute_force(case, skin, simd, monkeypatch):
    x, h, box, periodic = CASES[case]()
    monkeypatch.setenv("SPHCORE_SIMD", simd)      # every instruction-set variant of the list build
    sim = sphcore.Simulation(_scene(x, h, box, periodic, skin=skin), threads=2)
    got = _pairs_by_id(sim)
    want = bf.pair_set(x, 2 * h * (1 + skin), np.full(x.shape[1], box), periodic)
    print(f"{case} skin={skin}: {len(got)} pairs, brute force {len(want)}")
    i, j = sim.pairs()
    assert len(i) == len(got), "a pair is listed twice"
    assert got == want


def test_pair_list_lattice_on_cell_faces_and_exactly_2h_apart():
    # spacing 1, h = 0.5: neighbours are exactly 2h apart (not pairs: r < 2h is strict); with a
    # domain of 8 and cutoff 1 the particles sit exactly on the cell faces.  All values are exact.
    g = np.arange(8.0)
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = np.concatenate([x, x[:50] + 0.5])          # some at half spacing, 0.866 away from 8 lattice points
    sim = sphcore.Simulation(_scene(x, 0.5, 8.0), threads=2)
    got = _pairs_by_id(sim)
    want = bf.pair_set(x, 1.0, np.full(3, 8.0), ())
    print(f"lattice: {len(got)} pairs")
    assert got == want and len(got) > 0
    for a, b in got:
        assert np.linalg.norm(x[a] - x[b]) < 1.0


def test_pair_list_refuses_cells_not_sorted_by_x():
    x, h, box, periodic = CASES["random3d"]()
    sim = sphcore.Simulation(_scene(x, h, box, periodic), threads=2)
    sim.pairs()
    L = sim._lists
    big = int(np.argmax(np.diff(L.ustart)))
    xs = sim.x.copy()
    lo, hi = L.ustart[big], L.ustart[big + 1]
    xs[lo:hi] = xs[lo:hi][::-1]                    # one cell in descending x order
    with pytest.raises(ValueError, match="sorted by x"):
        pairs.build_half_list(xs, sim.kind, L.ukeys, int(sim.ncell[0]), L.ustart, L.nbr, L.nnb, L.nshift, sim.box,
                              sim.periodic, sim.cutoff, 2)


#: a pair this close to the cutoff (|r^2 / cut^2 - 1|) may be in one instruction set's list and not in
#: another's: the vector filters compute r^2 with fused multiply-adds, the baseline build without
NEAR_CUTOFF = {"float64": 1e-13, "float32": 1e-5}


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("walls", [False, True])
def test_pair_list_is_the_same_on_every_instruction_set(precision, walls):
    # the vector filters (AVX2: eight candidates a pass, left-packed through a table; AVX-512: compress)
    # keep the generic filter's pairs in its order, windows of every length and tails included -- all
    # but pairs within a rounding of the cutoff (FMA), which are dropped from both sides before comparing
    x = _random_set(3000, 3, 11, clustered=True)
    kind = (x[:, 2] < 0.3).astype(int) if walls else None
    sim = sphcore.Simulation(_scene(x, 0.02, 1.0, (0, 1), kind=kind), precision=precision, threads=2)
    sim.pairs()
    L = sim._lists
    xs = sim.x.astype(np.float64)
    cut2 = sim.cutoff ** 2

    def rows(isa):
        off, pj = pairs.build_half_list(sim.x, sim.kind, L.ukeys, int(sim.ncell[0]), L.ustart, L.nbr, L.nnb,
                                        L.nshift, sim.box, sim.periodic, sim.cutoff, 2, isa)
        i = np.repeat(np.arange(sim.n), np.diff(off))
        d = xs[i] - xs[pj]
        d -= np.where(sim.periodic, sim.box, 0) * np.round(d / sim.box)     # the minimum image
        keep = np.abs((d ** 2).sum(1) / cut2 - 1) >= NEAR_CUTOFF[precision]
        return i[keep], pj[keep], len(pj)

    i0, j0, n0 = rows("generic")
    assert n0 > 10 * len(x)
    for isa in SIMD:
        i, j, n = rows(isa)
        assert np.array_equal(i, i0) and np.array_equal(j, j0), isa
        assert abs(n - n0) <= 1e-4 * n0, isa


@pytest.mark.parametrize("threads", [1, 2])
def test_pair_list_staging_changes_nothing(threads):
    # the chunks' rows written first into a caller's staging block (reftable: its dead pair buffer):
    # the same list whether the block is ample, so small that the chunks outgrow it (moved to malloc'd
    # buffers mid-chunk) or too small to use; its old contents never leak into the list
    sim = sphcore.Simulation(_scene(_random_set(20000, 3, 9), 0.04, 1.0, (0, 1)), threads=2)
    sim.pairs()
    L = sim._lists
    args = (sim.x, sim.kind, L.ukeys, int(sim.ncell[0]), L.ustart, L.nbr, L.nnb, L.nshift, sim.box, sim.periodic,
            sim.cutoff, threads)
    off0, pj0 = pairs.build_half_list(*args)
    nchunk = min(len(L.nnb), 32 * threads)
    for size, dtype in [(4 * len(pj0), np.float64), (1100 * nchunk, np.int32), (1500 * nchunk, np.float32),
                        (10, np.int32)]:
        stage = np.full(size, -7, dtype=dtype)
        off, pj = pairs.build_half_list(*args, staging=stage)
        assert np.array_equal(off, off0) and np.array_equal(pj, pj0), (size, dtype)
    assert len(pj0) > 1100 * nchunk // 2, "the small staging blocks were not outgrown"
    with pytest.raises(ValueError, match="staging"):
        pairs.build_half_list(*args, staging=np.zeros((100, 4))[:, :2])


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("simd", SIMD)
def test_reftable_rows_away_from_periodic_faces_skip_the_minimum_image_bitwise(precision, simd):
    # Simulation passes reach = list cutoff + skin: a row farther than that from every periodic face runs
    # without the minimum image, which must change no bit -- after steps with a reused list (positions off
    # the built ones by up to skin / 2, some wrapped across a face)
    x, h, box, periodic = CASES["periodic3d"]()
    sim = sphcore.Simulation(_scene(x, h, box, periodic, skin=0.3), strategy="reftable", precision=precision,
                             threads=2)
    sim.stencil_isa = simd
    sim.row_isa = simd                     # (the rows' own choice: AVX2 rather than AVX-512 on an AMD core)
    sim.step(40)
    sim.evaluate()
    L = sim._lists

    def rates(reach):
        return _reftable_rates(sim, simd, reach)

    reach = sim.cutoff + sim.skin
    a0, d0 = rates(-1.0)                                   # the minimum image on every row
    a1, d1 = rates(reach)
    assert np.array_equal(a0, a1) and np.array_equal(d0, d1)
    a2, _ = rates(0.0)                                     # too small a reach: rows at the faces go wrong
    assert not np.array_equal(a0, a2)
    assert L.builds < sim.evaluations, "the list was never reused"
    # the premise itself (the rates alone cannot show it: a pair beyond the support adds exact zeros
    # whichever image is used): no listed pair of a particle farther than reach from the periodic faces
    # crosses a face, so its plain difference is the minimum image
    xs = sim.x.astype(np.float64)
    per = np.asarray(sim.periodic, dtype=bool)
    inner = ((xs[:, per] > reach) & (xs[:, per] < sim.box[per] - reach)).all(1)
    i = np.repeat(np.arange(sim.n), np.diff(L.off))
    j = L.pj
    sel = inner[i] | inner[j]
    assert sel.sum() > 0.1 * len(j)                       # (about a fifth here)
    assert (np.abs(xs[i[sel]][:, per] - xs[j[sel]][:, per]) < 0.5 * sim.box[per]).all()


def test_reference_table_is_exact_transpose():
    x, h, box, periodic = CASES["random3d"]()
    sim = sphcore.Simulation(_scene(x, h, box, periodic), strategy="reftable", threads=2)
    sim.pairs()
    L = sim._lists
    n = sim.n
    # transpose of the CSR by i, built independently with numpy (stable sort keeps k ascending)
    k_sorted = np.argsort(L.pj, kind="stable")
    counts = np.bincount(L.pj, minlength=n)
    np.testing.assert_array_equal(L.roff, np.concatenate([[0], np.cumsum(counts)]))
    np.testing.assert_array_equal(L.rev, k_sorted)
    np.testing.assert_array_equal(L.own, np.repeat(np.arange(n), np.diff(L.off)))
    assert (L.pj[L.rev] == np.repeat(np.arange(n), counts)).all()


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_reference_table_threads_split_rows(threads):
    """Large enough (>= 65536 pairs a thread) that the table is built by several threads over row
    ranges cut at equal pair counts: still the stable transpose, and every pair's owner, against numpy."""
    rng = np.random.default_rng(7)
    n = 20000
    counts = rng.integers(0, 30, n)
    counts[rng.integers(0, n, 50)] = 0                    # empty rows, also at the cuts' neighbourhood
    off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    pj = rng.integers(0, n, off[-1]).astype(np.int32)
    roff, rev, own = pairs.build_reftable(off, pj, threads)
    np.testing.assert_array_equal(roff, np.concatenate([[0], np.cumsum(np.bincount(pj, minlength=n))]))
    np.testing.assert_array_equal(rev, np.argsort(pj, kind="stable"))
    np.testing.assert_array_equal(own, np.repeat(np.arange(n), counts))
    with pytest.raises(ValueError, match="off"):
        pairs.build_reftable(off, pj[:-1], threads)
    # a kept pool: its counters hold the last build's cursors, and a smaller then a larger list reuse
    # or grow them -- the same tables as numpy's each time
    pool = {}
    for m in (n, n // 3, n):
        o = off[: m + 1]
        p = pj[: o[-1]] % m
        roff, rev, own = pairs.build_reftable(o, p, threads, pool)
        np.testing.assert_array_equal(roff, np.concatenate([[0], np.cumsum(np.bincount(p, minlength=m))]))
        np.testing.assert_array_equal(rev, np.argsort(p, kind="stable"))
        np.testing.assert_array_equal(own, np.repeat(np.arange(m), counts[:m]))


def test_pool_buffer_reuses_only_a_buffer_of_the_asked_shape_and_dtype():
    # a kept buffer is handed out again while it is large enough and of the dtype and width asked for;
    # otherwise a new one takes its place (was: the width was not compared, so a (.., 2) buffer could
    # come back for a request of (.., 4))
    pool = {}
    a = pairs.pool_buffer(pool, "b", 100, np.float32, 2, slack=16)
    assert a.shape == (116, 2) and a.dtype == np.float32
    assert pairs.pool_buffer(pool, "b", 110, np.float32, 2) is a                     # fits: the same one
    b = pairs.pool_buffer(pool, "b", 100, np.float32, 4)
    assert b.shape[1:] == (4,) and b.shape[0] >= 100 and pool["b"] is b            # another width
    c = pairs.pool_buffer(pool, "b", 100, np.float64, 4)
    assert c.dtype == np.float64 and c.shape[1:] == (4,)                           # another dtype
    d = pairs.pool_buffer(pool, "b", 1000, np.float64, 4)
    assert d.shape[0] >= 1000 and d is not c                                       # larger
    e = pairs.pool_buffer(pool, "b", 50, np.float64)
    assert e.ndim == 1 and e.shape[0] >= 50                                        # no width: flat
    assert pairs.pool_buffer(None, "b", 0, np.int32).shape == (1,)                 # no pool: a fresh one


def test_wall_wall_pairs_are_not_listed():
    x = _random_set(300, 2, 7)
    kind = (x[:, 1] < 0.3).astype(int)
    sim = sphcore.Simulation(_scene(x, 0.05, 1.0, kind=kind), threads=2)
    got = _pairs_by_id(sim)
    assert got == bf.pair_set(x, 0.1, np.ones(2), (), kind=kind)
    assert all(kind[a] == 0 or kind[b] == 0 for a, b in got)


# ----------------------------------------------------------------------------- strategies
def _rates_by_id(scene, strategy, precision="float64", threads=2):
    sim = sphcore.Simulation(scene, strategy=strategy, precision=precision, threads=threads)
    a, d = sim.evaluate()
    order = np.argsort(sim.state.id)
    return a[order], d[order]


def _rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.fixture(scope="module", params=["3d", "3d_odd_n", "2d", "3d_walls_gravity_periodic", "2d_walls_delta_sph",
                                        "3d_adami_walls_gravity_periodic", "2d_adami_walls_delta_sph"])
def random_scene(request):
    """The scenes with walls come in both wall models, each named (whichever is the default)."""
    model = "adami" if "adami" in request.param else "dynamic"
    return _random_scene(request.param.replace("adami_", "")).replace({"physics.wall_model": model})


def _random_scene(name):
    if name == "3d":
        return _scene(_random_set(600, 3, 11), 0.07, 1.0)
    if name == "3d_odd_n":          # reftable runs rows in pairs (i, i + 1): the last one alone
        return _scene(_random_set(601, 3, 15), 0.07, 1.0)
    if name == "2d":
        return _scene(_random_set(600, 2, 12), 0.05, 1.0)
    if name == "2d_walls_delta_sph":
        x = _random_set(600, 2, 14)
        return _scene(x, 0.05, 1.0, periodic=(0,), kind=(x[:, 1] < 0.2).astype(int), delta=0.1)
    x = _random_set(600, 3, 13)
    kind = (x[:, 2] < 0.2).astype(int)
    return _scene(x, 0.07, 1.0, periodic=(0, 1), kind=kind, gravity=[0.0, 0.0, -9.81])


@pytest.mark.parametrize("simd", SIMD)
def test_reftable_matches_brute_force_equations(random_scene, simd, monkeypatch):
    monkeypatch.setenv("SPHCORE_SIMD", simd)      # the portable row kernels and the AVX-512 ones
    monkeypatch.setenv("SPHCORE_SIMD_ROWS", simd)  # (each of them, whichever the CPU's rule prefers)
    s = random_scene
    arr = s.make_particles()
    box = np.asarray(s.domain_hi) - np.asarray(s.domain_lo)
    want_a, want_d = bf.rates(arr["x"], arr["v"], arr["rho"], arr["mass"], arr["mu"], arr["kind"], h=s.h, dim=s.dim,
                              rho0=s.physics.rho0, c0=s.physics.c0, gamma=s.physics.gamma, xi=s.xi,
                              gravity=s.physics.gravity, box=box, periodic=s.periodic, delta=s.physics.delta,
                              wall_model=s.physics.wall_model)
    a, d = _rates_by_id(s, "reftable")
    print(f"{simd} vs brute force: dv/dt {_rel(a, want_a):.2e}, drho/dt {_rel(d, want_d):.2e}")
    assert _rel(a, want_a) < BRUTE_TOL and _rel(d, want_d) < BRUTE_TOL


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_all_strategies_agree(random_scene, precision):
    ref_a, ref_d = _rates_by_id(random_scene, "reftable", precision)
    for strategy in STRATEGIES[1:]:
        a, d = _rates_by_id(random_scene, strategy, precision)
        ea, ed = _rel(a, ref_a), _rel(d, ref_d)
        print(f"{precision} {strategy}: dv/dt {ea:.2e}, drho/dt {ed:.2e}")
        assert ea <= STRATEGY_TOL[precision] and ed <= STRATEGY_TOL[precision], strategy


@pytest.mark.parametrize("strategy", ["reftable", "gather"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_fixed_order_strategies_are_thread_independent(random_scene, strategy, precision):
    a1, d1 = _rates_by_id(random_scene, strategy, precision, threads=1)
    a2, d2 = _rates_by_id(random_scene, strategy, precision, threads=2)
    assert np.array_equal(a1, a2) and np.array_equal(d1, d2)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_pair_forces_conserve_momentum(strategy):
    s = _scene(_random_set(800, 3, 21), 0.07, 1.0, periodic=(0, 1, 2))
    sim = sphcore.Simulation(s, strategy=strategy, threads=2)
    a, _ = sim.evaluate()
    m = sim.state.mass[:, None]
    ratio = np.abs((m * a).sum(0)).max() / np.abs(m * a).sum(0).max()
    print(f"{strategy}: |sum m a| / sum |m a| = {ratio:.2e}")
    assert ratio <= MOMENTUM_TOL


def test_delta_sph_diffuses_density_and_conserves_total_mass_rate():
    # equal masses: sum_i m_i/rho_i ... the diffusion part of drho/dt is antisymmetric in (V_i, V_j)
    # weighting; with uniform density it vanishes, with a density bump it lowers the peak
    x = _random_set(500, 2, 51)
    base = _scene(x, 0.05, 1.0, periodic=(0, 1), viscous=False)
    arr = base.make_particles()
    rho = 1000.0 * (1 + 0.05 * np.exp(-((x - 0.5) ** 2).sum(1) / 0.01))
    def rates(delta):
        s = from_arrays(x, v=np.zeros_like(x), rho=rho, mass=arr["mass"], h=0.05, domain=([0.0] * 2, [1.0] * 2),
                        periodic=(0, 1), c0=10.0, delta=delta)
        return _rates_by_id(s, "reftable")[1]
    diff = rates(0.1) - rates(0.0)
    peak = np.argmax(rho)
    assert diff[peak] < 0                      # the bump is flattened
    vol = arr["mass"] / rho
    # sum_i V_i * (rho_i/m_i ...): the pair terms m_i m_j dd (rho_j - rho_i)/(rho_i rho_j) cancel in sum_i V_i D_i
    assert abs((vol * diff).sum()) <= 1e-12 * np.abs(vol * diff).sum()


def test_inviscid_scene_skips_viscous_work_and_matches_zero_viscosity():
    x = _random_set(400, 3, 31)
    s = _scene(x, 0.07, 1.0, viscous=False)
    sim = sphcore.Simulation(s)
    assert sim.info()["viscous"] is False and sim.info()["gravity"] is False and sim.info()["walls"] is False
    a, _ = sim.evaluate()
    arr = s.make_particles()
    want, _ = bf.rates(arr["x"], arr["v"], arr["rho"], arr["mass"], arr["mu"], arr["kind"], h=s.h, dim=3,
                       rho0=1000.0, c0=10.0, gamma=7.0, xi=s.xi)
    order = np.argsort(sim.state.id)
    assert _rel(a[order], want) < BRUTE_TOL


# ----------------------------------------------------------------------------- update-module checks
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("threads", [1, 2])
def test_max_displacement2_is_the_minimum_image_maximum(precision, threads):
    """The list-reuse test (update.max_displacement2) against numpy: largest squared minimum-image
    displacement, periodic on x and z only, with particles that crossed a periodic face (their raw
    difference is ~L) and the largest displacement put first, last, and inside one block."""
    from sphcore import update

    dt = np.dtype(precision)
    rng = np.random.default_rng(17)
    n = 5000
    box = np.array([1.0, 2.0, 0.5])
    per = np.array([1, 0, 1], dtype=np.int32)
    x_ref = rng.random((n, 3)) * box
    disp = rng.uniform(-0.01, 0.01, (n, 3))
    for where in (0, n - 1, n // 3):
        d = disp.copy()
        d[where] = [0.03, -0.02, 0.04]
        x = x_ref + d
        x[:, [0, 2]] %= box[[0, 2]]           # crossing particles now differ by ~L from x_ref
        xs, rs = np.ascontiguousarray(x, dt), np.ascontiguousarray(x_ref, dt)
        ref = (bf.min_image(xs.astype(np.float64) - rs.astype(np.float64), box, (0, 2)) ** 2).sum(1).max()
        got = update.max_displacement2(xs, rs, box, per, threads)
        tol = 1e-12 if precision == "float64" else 1e-5
        assert abs(got - ref) <= tol * ref, (where, got, ref)
        assert np.isclose(got, 0.03**2 + 0.02**2 + 0.04**2, rtol=1e-3 if precision == "float32" else 1e-9)
    # without the periodic axes the crossing particles' raw jumps (~L) dominate
    got = update.max_displacement2(xs, rs, box, np.zeros(3, np.int32), threads)
    assert got > 0.2


def test_wall_penetrations_match_brute_force():
    """Simulation.wall_penetrations (update.wall_contacts through the cell list) against the O(N^2)
    set of fluid particles within dx/2 of a wall particle, minimum image on the periodic x axis:
    walls cover x < 0.5 only, so fluid particles just below x = 1 touch a wall only across the face."""
    rng = np.random.default_rng(5)
    dx, h = 0.02, 0.026
    gx, gy = np.meshgrid(np.arange(0.25 * dx, 0.5, dx), [0.5 * dx, 1.5 * dx, 2.5 * dx], indexing="ij")
    walls = np.column_stack([gx.ravel(), gy.ravel()])
    fluid = rng.random((400, 2)) * [1.0, 0.3] + [0.0, 0.07]
    # 40 fluid particles near randomly chosen wall particles; 10 of them at x in (0.996, 1), whose nearest
    # wall particles (x = 0.005) are 0.005-0.009 away across the periodic face
    near = walls[rng.integers(0, len(walls), 40)] + rng.uniform(-0.6 * dx, 0.6 * dx, (40, 2))
    near[:10, 0] = 1.0 - rng.uniform(0.0, 0.004, 10)
    near[:10, 1] = 2.5 * dx + rng.uniform(-0.003, 0.003, 10)
    near[:, 0] %= 1.0
    near[:, 1] = np.clip(near[:, 1], 0.001, None)
    x = np.vstack([walls, fluid, near])
    kind = np.r_[np.ones(len(walls), np.int8), np.zeros(len(fluid) + len(near), np.int8)]
    s = from_arrays(x, kind=kind, h=h, dx=dx, domain=([0.0, 0.0], [1.0, 1.0]), periodic=(0,), c0=10.0)
    d = bf.min_image(x[kind == 0][:, None, :] - x[kind == 1][None, :, :], np.array([1.0, 1.0]), (0,))
    close = ((d**2).sum(-1) < (0.5 * dx) ** 2).any(1)
    expected = set(np.flatnonzero(kind == 0)[close].tolist())
    across = np.count_nonzero(close & (x[kind == 0, 0] > 0.99))
    assert len(expected) >= 20 and across >= 8     # the test exercises the flag and the periodic image
    for threads in (1, 2):
        sim = sphcore.Simulation(s, threads=threads)
        assert set(sim.wall_penetrations().tolist()) == expected


# ----------------------------------------------------------------------------- degenerate inputs
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_empty_and_single_particle(strategy):
    """One particle, and none: a scene must have one (Scene refuses an empty set), but a run can lose its
    last fluid particle out of the domain (run.max_out_fraction = 1), so the kernels run on none."""
    for n in (0, 1):
        x = np.full((1, 3), 0.5)
        s = _scene(x, 0.05, 1.0, max_out_fraction=1.0)
        sim = sphcore.Simulation(s, strategy=strategy)
        if n == 0:
            sim._exclude(np.ones(1, bool))      # (as the run removes fluid that left the domain)
            assert sim.n == 0
        a, d = sim.evaluate()
        assert a.shape == (n, 3) and d.shape == (n,)
        assert np.all(a == 0) and np.all(d == 0)
        sim.step(2)
        assert sim.steps == 2


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_all_particles_in_one_cell(strategy):
    x = 0.5 + 0.01 * _random_set(60, 3, 41)
    s = _scene(x, 0.5, 1.0)
    sim = sphcore.Simulation(s, strategy=strategy)
    a, d = _rates_by_id(s, strategy)
    ra, rd = _rates_by_id(s, "gather")
    assert _rel(a, ra) < STRATEGY_TOL["float64"]
    if strategy not in ("gather", "stencil"):
        assert len(sim.pairs()[0]) == 60 * 59 // 2


def test_sparse_box_with_a_billion_potential_cells():
    h = 0.0005
    x = np.array([[0.1, 0.1, 0.1], [0.1006, 0.1, 0.1], [0.9, 0.9, 0.9], [0.5, 0.5, 0.5]])
    s = _scene(x, h, 1.0)
    sim = sphcore.Simulation(s)
    assert sim.total_cells >= 10**9
    i, j = sim.pairs()
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1)] or sorted(zip(j.tolist(), i.tolist())) == [(0, 1)]
    a, d = _rates_by_id(s, "gather")
    ra, rd = _rates_by_id(s, "reftable")
    assert _rel(ra, a) < 1e-12
    sim.step(3)


def test_absurd_domain_is_refused_clearly():
    """Refused when the scene is made (a job service's submission), not when its run starts: per axis, and
    over the product of the axes."""
    x = np.array([[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"domain: its extent along axis 0, 1e\+12 m, is too large for h = 1e-09"):
        _scene(x, 1e-9, 1e12)
    with pytest.raises(ValueError, match=r"domain: .* potential cells reach the limit of 2\^62"):
        _scene(x, 1e-3, 1e13)


def test_bad_inputs_name_the_field():
    with pytest.raises(ValueError, match="particles.x"):
        sphcore.Simulation(_scene(np.array([[2.0, 0.5]]), 0.05, 1.0))
    with pytest.raises(ValueError, match="strategy"):
        sphcore.Simulation(_scene(np.array([[0.5, 0.5]]), 0.05, 1.0), strategy="fastest")
    with pytest.raises(ValueError, match="precision"):
        sphcore.Simulation(_scene(np.array([[0.5, 0.5]]), 0.05, 1.0), precision="float16")
    x = np.array([[0.5, 0.5], [np.nan, 0.5]])
    with pytest.raises(ValueError, match="finite"):
        sphcore.Simulation(_scene(x, 0.05, 1.0))
    with pytest.raises(ValueError, match="threads"):
        sphcore.Simulation(_scene(np.array([[0.5, 0.5]]), 0.05, 1.0), threads=0)


def test_openmp_is_reported():
    info = sphcore.build_info()
    assert isinstance(info["openmp"], bool) and info["max_threads"] >= 1
    assert "compile_args" in info


def test_small_runs_use_fewer_threads(monkeypatch):
    # the default rule (the conftest turns it off for the other tests): fewer than
    # min_particles_per_thread particles per thread -> fewer threads, and the same result as asking for them
    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 3000)
    # 3D at h = 1.3 dx: 73.6 / 21.2 times the neighbours of the 2D run the rule counts in, so 865 a thread
    s = _scene(_random_set(1500, 3, 9), 0.03, 1.0, periodic=(0, 1, 2))
    two = sphcore.Simulation(s, strategy="stencil", threads=2)
    one = sphcore.Simulation(s, strategy="stencil", threads=1)
    assert two.threads == sphcore.effective_threads(2)            # 1 in a build without OpenMP
    assert two.threads_used == 1 and two.info()["threads_used"] == 1
    a2, d2 = two.evaluate()
    a1, d1 = one.evaluate()
    # bitwise equal: stencil results differ in the last bits between 1 and 2 running threads (8.9e-16 here)
    assert np.array_equal(a2, a1) and np.array_equal(d2, d1)
    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 1000)
    assert two.threads_used == two.threads
    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 0)
    assert two.threads_used == two.threads


def test_the_small_run_rule_counts_work_not_particles(monkeypatch):
    # the same 3,000 particles: one thread in 2D at h = 1.3 dx (under 3,000 a thread), both in 3D (over
    # 865 a thread) and in 2D at h = 1.9 dx (45.4 neighbours: 1,404 a thread)
    from sphcore.simulation import expected_neighbours
    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 3000)
    if sphcore.effective_threads(2) < 2:
        pytest.skip("one thread here")
    def scene(dim, h_over_dx):
        return from_arrays(_random_set(3000, dim, 9), h=0.03, dx=0.03 / h_over_dx, domain=([0.0] * dim, [1.0] * dim),
                           periodic=tuple(range(dim)), c0=10.0)

    flat, deep, wide = scene(2, 1.3), scene(3, 1.3), scene(2, 1.9)
    assert sphcore.Simulation(flat, threads=2).threads_used == 1
    assert sphcore.Simulation(deep, threads=2).threads_used == 2
    assert sphcore.Simulation(wide, threads=2).threads_used == 2
    sims = [sphcore.Simulation(sc, threads=2) for sc in (flat, deep, wide)]
    assert [sim.particles_per_thread for sim in sims] == [3000, 865, 1404]
    # the count follows a change of the rule on a live Simulation (it is kept between calls)
    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 1000)
    assert [sim.particles_per_thread for sim in sims] == [1000, 288, 468] and sims[0].threads_used == 2
    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 0)
    assert sims[0].particles_per_thread == 0
    # the continuum count is an estimate: the lattice's own count is within 20 % of it from h = 1.3 dx
    for dim in (2, 3):
        for hd in (1.3, 1.5, 2.0):
            r = 2.0 * hd
            k = int(np.ceil(r))
            g = np.mgrid[tuple(slice(-k, k + 1) for _ in range(dim))].reshape(dim, -1).T
            lattice = int(np.count_nonzero(np.sum(g * g, axis=1) < r * r)) - 1
            assert abs(lattice / expected_neighbours(dim, hd) - 1.0) < 0.2, (dim, hd)


def _cpu_vendor():
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("vendor_id"):
                return line.split(":", 1)[1].strip()
    return ""


@pytest.mark.skipif(not os.path.exists("/proc/cpuinfo"), reason="needs /proc/cpuinfo for the vendor")
def test_reftable_rows_choose_avx2_on_amd_avx512_cores(monkeypatch):
    # the AVX-512 rows gather every partner value; AMD's cores run those gathers slowly enough that the
    # AVX2 rows are faster there (BENCHMARKS 0.11), so the rows have their own default
    best = interaction.stencil_isa()
    amd = _cpu_vendor() == "AuthenticAMD"
    want = "avx2" if (best == "avx512" and amd) else best
    assert interaction.row_isa() == want
    monkeypatch.delenv("SPHCORE_SIMD", raising=False)
    monkeypatch.delenv("SPHCORE_SIMD_ROWS", raising=False)
    scene = sphcore.scenes.periodic_box(dim=3, n_side=10)
    sim = sphcore.Simulation(scene, strategy="reftable")
    assert sim.info()["simd"] == best and sim.info()["simd_rows"] == want
    assert sphcore.build_info()["simd_rows"] == want
    assert sphcore.Simulation(scene, strategy="stencil").info()["simd_rows"] is None
    sim.stencil_isa = "generic"                        # the cap holds both
    assert sim.info()["simd_rows"] == "generic"
    sim.row_isa = "avx512"                             # the rows' own: capped at the CPU's, not by the cap
    assert sim.info()["simd_rows"] == best and sim.info()["simd"] == "generic"
    monkeypatch.setenv("SPHCORE_SIMD_ROWS", "avx512")
    assert sphcore.Simulation(scene, strategy="reftable").info()["simd_rows"] == best
    assert sphcore.build_info()["simd_rows"] == best
    monkeypatch.setenv("SPHCORE_SIMD_ROWS", "avx1024")
    with pytest.raises(ValueError, match="SPHCORE_SIMD_ROWS must be one of"):
        sphcore.Simulation(scene, strategy="reftable")


def _reftable_rates(sim, isa, reach=-1.0):
    """The low-level reftable kernel on `sim`'s current lists and state, on instruction set `isa`."""
    L = sim._lists
    sim.acc[:] = 0.0
    sim.drho[:] = 0.0
    interaction.reftable(sim.x, sim.v, sim.rho, sim.mass, sim.pr, sim.qm, sim.mu, sim.kind, L.off, L.pj, L.roff,
                         L.rev, L.own, sim._fbuf, sim._hbuf, sim.box, sim.periodic, sim.consts, sim.acc, sim.drho,
                         2, isa, reach=reach)
    return sim.acc.copy(), sim.drho.copy()


def test_reftable_runs_the_rows_it_reports():
    # a Simulation's rates are bitwise the low-level kernel's on the row ISA it reports, and the low-level
    # kernel's default (isa=None) is row_isa()
    x, h, box, periodic = CASES["periodic3d"]()
    for rows in SIMD:
        sim = sphcore.Simulation(_scene(x, h, box, periodic), strategy="reftable", threads=2)
        sim.row_isa = rows
        sim.evaluate()
        a_sim, d_sim = sim.acc.copy(), sim.drho.copy()
        assert sim.info()["simd_rows"] == rows
        a, d = _reftable_rates(sim, rows)
        assert np.array_equal(a, a_sim) and np.array_equal(d, d_sim), rows
    a_none, d_none = _reftable_rates(sim, None)
    a_pref, d_pref = _reftable_rates(sim, interaction.row_isa())
    assert np.array_equal(a_none, a_pref) and np.array_equal(d_none, d_pref)
    with pytest.raises(ValueError, match="reftable: isa must be None or one of"):   # names the call
        _reftable_rates(sim, "avx1024")


def test_build_info_reports_the_simd_cap_and_the_processors(monkeypatch):
    best = sphcore.build_info()["simd_cpu"]
    assert sphcore.build_info()["simd"] == best
    monkeypatch.setenv("SPHCORE_SIMD", "generic")
    info = sphcore.build_info()
    assert info["simd"] == "generic" and info["simd_cpu"] == best     # (was: the CPU's best, cap ignored)
    assert sphcore.Simulation(sphcore.scenes.periodic_box(dim=2, n_side=8)).info()["simd"] == "generic"
    assert info["num_procs"] == (os.cpu_count() if not info["openmp"] else info["num_procs"]) >= 1
    assert info["simd_env_error"] is None


@pytest.mark.parametrize("bad", ["SPHCORE_SIMD", "SPHCORE_SIMD_ROWS", "both"])
def test_build_info_reports_a_bad_simd_variable_a_simulation_refuses(monkeypatch, bad):
    """An unknown name in SPHCORE_SIMD / SPHCORE_SIMD_ROWS: build_info() says so in `simd_env_error`, with
    the message Simulation refuses to start with, and reports the instruction sets without that variable."""
    monkeypatch.delenv("SPHCORE_SIMD", raising=False)
    monkeypatch.delenv("SPHCORE_SIMD_ROWS", raising=False)
    clean = sphcore.build_info()
    names = ["SPHCORE_SIMD", "SPHCORE_SIMD_ROWS"] if bad == "both" else [bad]
    for name in names:
        monkeypatch.setenv(name, "avx1024")
    info = sphcore.build_info()
    assert (info["simd"], info["simd_rows"]) == (clean["simd"], clean["simd_rows"])
    for name in names:
        assert f"{name} must be one of" in info["simd_env_error"] and "'avx1024'" in info["simd_env_error"]
    assert info["simd_env_error"].count("must be one of") == len(names)
    with pytest.raises(ValueError) as refused:
        sphcore.Simulation(sphcore.scenes.periodic_box(dim=2, n_side=8))
    assert str(refused.value) in info["simd_env_error"]
