"""The `stencil` strategy (half-stencil cell pairs, no pair list) and reftable's phase-1 row kernels:
every instruction-set variant against the brute-force equations, the x-windows under cell-list reuse and
periodic wraps, its helpers (x order inside cells, the fused reorder), and the kernel's own input checks."""
import numpy as np
import pytest

import bruteforce as bf
import sphcore
from sphcore import cells, interaction
from sphcore.scenes import from_arrays
from test_kernels import _random_set, _rel, _scene

BRUTE_TOL = {"float64": 1e-12, "float32": 1e-4}   # float32: reftable itself is 2e-5 off here (pressure cancellation)
ISAS = interaction.STENCIL_ISAS[: interaction.STENCIL_ISAS.index(interaction.stencil_isa()) + 1]

SCENES = {
    "3d": lambda: _scene(_random_set(700, 3, 61), 0.07, 1.0),
    "2d": lambda: _scene(_random_set(700, 2, 62), 0.05, 1.0),
    "3d_walls_gravity_periodic": lambda: _walls3d("dynamic"),
    "2d_walls_delta_periodic": lambda: _walls2d("dynamic"),
    "3d_adami_walls_gravity_periodic": lambda: _walls3d("adami"),
    "2d_adami_walls_delta_periodic": lambda: _walls2d("adami"),
    "3d_clustered": lambda: _scene(_random_set(700, 3, 63, clustered=True), 0.03, 1.0),
    "3d_inviscid_periodic_small_box": lambda: _scene(_random_set(300, 3, 64), 0.12, 0.5, periodic=(0, 1, 2),
                                                     viscous=False),
    "3d_one_mass_one_mu_periodic": lambda: _uniform3d(),    # reftable's SPH_ROW_SAME_MASS / _MU paths
}


def _uniform3d():
    x = _random_set(700, 3, 67)
    rng = np.random.default_rng(167)
    return from_arrays(x, v=rng.uniform(-0.5, 0.5, (700, 3)), rho=1000 * (1 + 0.01 * rng.uniform(-1, 1, 700)),
                       mass=np.full(700, 1000 * (0.07 / 1.3) ** 3), h=0.07, domain=([0.0] * 3, [1.0] * 3),
                       periodic=(0, 1, 2), c0=10.0, viscosity=2e-2)


def _walls3d(model):
    x = _random_set(700, 3, 65)
    return _scene(x, 0.07, 1.0, periodic=(0, 1), kind=(x[:, 2] < 0.25).astype(int),
                  gravity=[0.0, 0.0, -9.81]).replace({"physics.wall_model": model})


def _walls2d(model):
    x = _random_set(700, 2, 66)
    return _scene(x, 0.05, 1.0, periodic=(0,), kind=(x[:, 1] < 0.25).astype(int),
                  delta=0.1).replace({"physics.wall_model": model})


def _brute(s):
    arr = s.make_particles()
    box = np.asarray(s.domain_hi) - np.asarray(s.domain_lo)
    return bf.rates(arr["x"], arr["v"], arr["rho"], arr["mass"], arr["mu"], arr["kind"], h=s.h, dim=s.dim,
                    rho0=s.physics.rho0, c0=s.physics.c0, gamma=s.physics.gamma, xi=s.xi,
                    gravity=s.physics.gravity, box=box, periodic=s.periodic, delta=s.physics.delta,
                    wall_model=s.physics.wall_model)


def _stencil_rates(s, isa, precision="float64", threads=2, strategy="stencil"):
    sim = sphcore.Simulation(s, strategy=strategy, precision=precision, threads=threads)
    sim.stencil_isa = isa
    a, d = sim.evaluate()
    order = np.argsort(sim.state.id)
    return a[order], d[order], sim


@pytest.fixture(scope="module", params=sorted(SCENES))
def scene_and_reference(request):
    s = SCENES[request.param]()
    return request.param, s, _brute(s)


@pytest.mark.parametrize("isa", ISAS)
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("strategy", ["stencil", "reftable"])   # reftable: its phase-1 row kernel per ISA
def test_every_isa_matches_the_brute_force_equations(scene_and_reference, isa, precision, threads, strategy):
    name, s, (want_a, want_d) = scene_and_reference
    a, d, sim = _stencil_rates(s, isa, precision, threads, strategy)
    ea = _rel(a, want_a)
    ed = _rel(d, want_d) if np.abs(want_d).max() > 0 else np.abs(d).max()
    print(f"{name} {strategy} {isa} {precision} T={threads} (runs {sim.info()['simd']}): "
          f"dv/dt {ea:.2e}, drho/dt {ed:.2e}")
    assert ea < BRUTE_TOL[precision] and ed < BRUTE_TOL[precision]


def test_isa_scenes_cover_every_row_tail():
    # the premise of the ISA test above for reftable's vector kernels: a row of k pairs ends in a partial
    # vector of k mod lanes (AVX2: 4 / 8 lanes, AVX-512: 8 / 16) with its own index padding, lane mask and
    # record stores, and the kernels run rows 2h and 2h + 1 side by side; the scenes must hold every
    # remainder up to 16, empty rows, rows of more than two 8-lane vectors, and non-empty row pairs
    # (2h, 2h + 1) of unequal lengths
    lengths, unequal = [], 0
    for f in SCENES.values():
        sim = sphcore.Simulation(f(), strategy="reftable")
        sim.evaluate()
        rows = np.diff(sim._lists.off)
        lengths.append(rows)
        a, b = rows[0:len(rows) - 1:2], rows[1::2]
        unequal += int(((a > 0) & (b > 0) & (a != b)).sum())
    lengths = np.concatenate(lengths)
    assert set(range(16)) <= set(lengths % 16)
    assert (lengths == 0).any() and (lengths > 16).any() and unequal > 0


def test_isa_request_is_capped_and_reported():
    s = SCENES["3d"]()
    sim = sphcore.Simulation(s, strategy="stencil")
    assert sim.info()["simd"] == interaction.stencil_isa()
    sim.stencil_isa = "generic"
    assert sim.info()["simd"] == "generic"
    assert sphcore.Simulation(s, strategy="gather").info()["simd"] is None


def test_simd_environment_switch(monkeypatch):
    s = SCENES["2d"]()
    monkeypatch.setenv("SPHCORE_SIMD", "generic")
    assert sphcore.Simulation(s, strategy="stencil").info()["simd"] == "generic"
    monkeypatch.setenv("SPHCORE_SIMD", "sse9")
    with pytest.raises(ValueError, match="SPHCORE_SIMD"):
        sphcore.Simulation(s, strategy="stencil")


def test_lattice_exactly_2h_apart_and_on_cell_faces():
    # spacing 1, h = 0.5: lattice neighbours sit exactly at r = 2h (no pair: the kernel is zero there)
    # and on cell faces; the extra half-spacing particles have real neighbours
    g = np.arange(8.0)
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = np.concatenate([x, x[:50] + 0.5])
    s = _scene(x, 0.5, 8.0)
    want_a, want_d = _brute(s)
    for isa in ISAS:
        a, d, _ = _stencil_rates(s, isa)
        assert _rel(a, want_a) < BRUTE_TOL["float64"] and _rel(d, want_d) < BRUTE_TOL["float64"], isa


def test_more_threads_than_cells():
    x = 0.5 + 0.01 * _random_set(60, 3, 67)       # every particle in one cell
    s = _scene(x, 0.5, 1.0)
    want_a, want_d = _brute(s)
    sim = sphcore.Simulation(s, strategy="stencil", threads=1)
    sim._neighbour()
    sim._eos()
    L = sim._lists
    for threads in (1, 3, 7):
        acc = np.zeros((sim.n, 3))
        drho = np.zeros(sim.n)
        work = np.empty((threads, sim.n, 4))
        interaction.stencil(sim.x, sim.v, sim.rho, sim.mass, sim.pr, sim.qm, sim.mu, sim.kind, L.ukeys,
                            int(sim.ncell[0]), L.ustart, L.nbr, L.nnb, L.nshift, sim.box, sim.periodic, sim.support, sim.cutoff, sim.consts, work,
                            acc, drho, threads)
        order = np.argsort(sim.id)
        assert _rel(acc[order], want_a) < BRUTE_TOL["float64"], threads


@pytest.mark.parametrize("isa", ISAS)
@pytest.mark.parametrize("dim", [2, 3])
def test_accumulators_are_zeroed_wherever_written(dim, isa):
    """Each thread zeroes its accumulator only on the intervals its cells reach (across the periodic
    faces too: the first rows reach the last ones): a work buffer full of NaN gives the brute-force
    rates, fully periodic, for 1-3 threads."""
    s = (_scene(_random_set(700, 2, 68), 0.05, 1.0, periodic=(0, 1)) if dim == 2 else
         _scene(_random_set(700, 3, 69), 0.09, 1.0, periodic=(0, 1, 2)))
    want_a, want_d = _brute(s)
    sim = sphcore.Simulation(s, strategy="stencil", threads=1)
    sim._neighbour()
    sim._eos()
    L = sim._lists
    order = np.argsort(sim.id)
    for threads in (1, 2, 3):
        acc = np.zeros((sim.n, 3))
        drho = np.zeros(sim.n)
        work = np.full((threads, sim.n, 4), np.nan)
        interaction.stencil(sim.x, sim.v, sim.rho, sim.mass, sim.pr, sim.qm, sim.mu, sim.kind, L.ukeys,
                            int(sim.ncell[0]), L.ustart, L.nbr, L.nnb, L.nshift, sim.box, sim.periodic, sim.support,
                            sim.cutoff, sim.consts, work, acc, drho, threads, isa)
        assert np.isfinite(acc).all() and np.isfinite(drho).all(), threads
        assert _rel(acc[order][:, :dim], want_a) < BRUTE_TOL["float64"], threads
        assert _rel(drho[order], want_d) < BRUTE_TOL["float64"], threads


def test_kernel_input_checks():
    s = SCENES["2d"]()
    sim = sphcore.Simulation(s, strategy="stencil", threads=2)
    sim._neighbour()
    L = sim._lists
    args = (sim.x, sim.v, sim.rho, sim.mass, sim.pr, sim.qm, sim.mu, sim.kind, L.ukeys, int(sim.ncell[0]), L.ustart,
            L.nbr, L.nnb, L.nshift,
            sim.box, sim.periodic)
    acc, drho = np.zeros((sim.n, 3)), np.zeros(sim.n)
    with pytest.raises(ValueError, match="work must have shape"):
        interaction.stencil(*args, sim.support, sim.cutoff, sim.consts, np.empty((1, sim.n, 4)), acc, drho, 2)
    with pytest.raises(ValueError, match="window"):
        interaction.stencil(*args, sim.support, 0.5 * sim.support, sim.consts, np.empty((2, sim.n, 4)), acc, drho, 2)
    with pytest.raises(ValueError, match="isa"):
        interaction.stencil(*args, sim.support, sim.cutoff, sim.consts, np.empty((2, sim.n, 4)), acc, drho, 2,
                            isa="mmx")
    with pytest.raises(ValueError, match="no pair list"):
        sim.pairs()


@pytest.mark.parametrize("dim", [2, 3])
def test_reused_cell_list_with_skin_stays_exact_through_periodic_wraps(dim):
    # a periodic box with fast particles and a wide skin: the cell list is kept for several steps
    # (x order inside cells no longer exact, windows widened to the cutoff) and particles wrap across
    # the faces (which must force a rebuild); at the end the forces must equal the brute force
    s = sphcore.scenes.periodic_box(dim=dim, n_side=12 if dim == 3 else 20, v_scale=1.0, skin=0.4)
    sim = sphcore.Simulation(s, strategy="stencil", threads=2)
    x0 = sim.state.by_id().x
    sim.step(150)
    for _ in range(50):      # end on a reused list whose particles have moved since it was built
        if sim._lists_valid() and np.abs(sim.x - sim._lists.x_built).max() > 0.05 * sim.skin:
            break
        sim.step(1)
    st = sim.state.by_id()
    builds = sim._lists.builds
    evals = sim.evaluations
    box = np.asarray(s.domain_hi) - np.asarray(s.domain_lo)
    raw = np.abs(st.x - x0)
    wrapped = int((raw > 0.5 * box).any(axis=1).sum())
    print(f"dim {dim}: {builds} cell-list builds for {evals} evaluations, {wrapped} particles wrapped")
    assert 1 < builds < evals            # reused, and rebuilt
    assert wrapped > 0
    assert sim._lists_valid()            # the check below really runs on a reused list
    a, d = sim.evaluate()
    assert sim._lists.builds == builds
    order = np.argsort(sim.state.id)
    want_a, want_d = bf.rates(st.x, st.v, st.rho, st.mass, st.mu, st.kind, h=s.h, dim=dim, rho0=s.physics.rho0,
                              c0=s.physics.c0, gamma=s.physics.gamma, xi=s.xi, gravity=s.physics.gravity, box=box,
                              periodic=s.periodic, delta=s.physics.delta)
    assert _rel(a[order], want_a) < BRUTE_TOL["float64"] and _rel(d[order], want_d) < BRUTE_TOL["float64"]


@pytest.mark.parametrize("dim", [2, 3])
def test_every_strategy_with_a_skin_follows_reftable_through_periodic_wraps(dim):
    # the same run with a reused list (skin 0.3) and fast particles wrapping across the faces: the cell
    # walks (gather, stencil) must rebuild on a wrap, the pair lists need not (minimum image); 60 steps
    # later every strategy's velocities equal reftable's to rounding (1e-10 of the velocity scale 1; a
    # gather that reused its cell list across a wrap was off by 0.5)
    s = sphcore.scenes.periodic_box(dim=dim, n_side=12 if dim == 3 else 20, v_scale=1.0, skin=0.3)
    x0 = sphcore.Simulation(s).state.by_id().x
    box = np.asarray(s.domain_hi) - np.asarray(s.domain_lo)
    runs = {}
    for strategy in ("reftable", "gather", "stencil", "private", "atomic"):
        sim = sphcore.Simulation(s, strategy=strategy, threads=2)
        sim.step(60)
        runs[strategy] = sim.state.by_id()
    ref = runs.pop("reftable")
    assert ((np.abs(ref.x - x0) > 0.5 * box).any(axis=1)).sum() > 0     # some particles wrapped
    for strategy, st in runs.items():
        assert np.abs(st.v - ref.v).max() < 1e-10, strategy


def test_particles_are_x_sorted_inside_cells():
    s = sphcore.scenes.periodic_box(dim=3, n_side=12, jitter=0.5)
    sim = sphcore.Simulation(s, strategy="stencil", threads=2)
    sim._neighbour()
    L = sim._lists
    keys = cells.cell_keys(sim.x, sim.inv_cs, sim.ncell, 1)
    assert (np.diff(keys) >= 0).all()                      # still sorted by cell
    for lo, hi in zip(L.ustart[:-1], L.ustart[1:]):
        assert (np.diff(sim.x[lo:hi, 0]) >= 0).all()
    # the other strategies keep the plain stable cell order
    ref = sphcore.Simulation(s, strategy="reftable", threads=2)
    ref._neighbour()
    assert sorted(ref.id.tolist()) == sorted(sim.id.tolist())


def test_reorder_rows_equals_fancy_indexing():
    rng = np.random.default_rng(5)
    n = 1000
    arrays = [rng.random((n, 3)), rng.random(n).astype(np.float32), rng.integers(0, 3, n).astype(np.int8),
              rng.integers(0, 10**9, n), rng.random((n, 3)).astype(np.float32), rng.random((n, 2, 4))]
    order = rng.permutation(n).astype(np.int64)
    for got, arr in zip(cells.reorder_rows(arrays, order, 2), arrays):
        assert got.dtype == arr.dtype and np.array_equal(got, arr[order])
    with pytest.raises(ValueError, match="C-contiguous"):
        cells.reorder_rows([rng.random((n, 3))[:, :2]], order, 2)
    with pytest.raises(ValueError, match="rows"):
        cells.reorder_rows([rng.random((n, 9))], order, 2)
    # in place, only the moved rows (the usual rebuild): the same result as the full reorder
    perm = np.arange(n)
    sub = rng.choice(n, 120, replace=False)
    perm[np.sort(sub)] = sub                                      # a permutation moving <= 120 rows
    moved = cells.moved_rows(perm)
    assert np.array_equal(moved, np.flatnonzero(perm != np.arange(n)))
    big = np.arange(200_000)                                      # several blocks, two threads
    sub2 = rng.choice(len(big), 5000, replace=False)
    big[np.sort(sub2)] = sub2
    for t in (1, 2):
        assert np.array_equal(cells.moved_rows(big, t), np.flatnonzero(big != np.arange(len(big))))
    assert len(cells.moved_rows(np.arange(0))) == 0
    # the rebuild's test for reusing the neighbour-cell table: np.array_equal's answer
    keys = np.sort(rng.choice(10**6, 500, replace=False)).astype(np.int64)
    other = keys.copy()
    other[rng.integers(500)] += 1
    for a, b in ((keys, keys.copy()), (keys, other), (keys, keys[:-1]), (keys[:0], keys[:0]), (keys[:0], keys)):
        assert cells.same_keys(a, b) == np.array_equal(a, b)
    inplace = [a.copy() for a in arrays]
    cells.reorder_rows_inplace(inplace, perm, moved, 2)
    for got, arr in zip(inplace, arrays):
        assert np.array_equal(got, arr[perm])
    # the gathered rows in a kept scratch block (any dtype; contents overwritten): the same result
    row = sum(a.nbytes // n for a in arrays)
    for scratch in (np.full(len(moved) * row, 255, np.uint8), np.zeros(len(moved) * row // 8 + 1)):
        again = [a.copy() for a in arrays]
        cells.reorder_rows_inplace(again, perm, moved, 2, scratch)
        for got, arr in zip(again, arrays):
            assert np.array_equal(got, arr[perm])
    with pytest.raises(ValueError, match="scratch"):
        cells.reorder_rows_inplace([a.copy() for a in arrays], perm, moved, 2, np.zeros(len(moved) * row - 1, np.uint8))
    with pytest.raises(ValueError, match="share memory"):
        cells.reorder_rows_inplace([inplace[0], inplace[0][::1]], perm, moved, 2)
    base = np.arange(2 * n, dtype=np.float64)                      # two views of one block: overlapping
    with pytest.raises(ValueError, match="share memory"):         # by one row is refused, adjacent is not
        cells.reorder_rows_inplace([base[:n], base[n - 1: 2 * n - 1]], perm, moved, 2)
    halves = [base[:n], base[n:]]
    want = [h[perm] for h in halves]
    cells.reorder_rows_inplace(halves, perm, moved, 2)
    for got, w in zip(halves, want):
        assert np.array_equal(got, w)
    for bad in (n, -1):
        with pytest.raises(ValueError, match="moved rows"):
            cells.reorder_rows_inplace(inplace, perm, np.array([0, bad], dtype=np.int64), 2)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_inplace_reorder_of_rebuild_like_permutations(threads):
    """The in-place reorder's pipelined pass (each thread writes a row back once no later row of its
    share can read it; far sources and rows near the shares' seams gathered first): permutations made
    like a rebuild's -- movers taken out and put back elsewhere, near (the shifted runs between) and far
    (beyond the 512-row window, and at its edge) -- give fancy indexing's result for every row size."""
    rng = np.random.default_rng(11)
    n = 300_000
    key = np.arange(n, dtype=np.float64)
    movers = rng.choice(n, 3000, replace=False)
    dist = np.concatenate([rng.integers(-500, 500, 1500), rng.integers(-60000, 60000, 1200),
                           np.repeat([-513, -512, -511, 511, 512, 513], 50)])
    key[movers] = np.clip(movers + dist, 0, n - 1) + 0.5
    order = np.argsort(key, kind="stable").astype(np.int64)
    moved = cells.moved_rows(order, threads)
    arrays = [rng.random((n, 3)), rng.random(n), rng.integers(0, 100, n).astype(np.int8),
              rng.random(n).astype(np.float32), rng.random((n, 3)).astype(np.float32)]
    want = [a[order] for a in arrays]
    got = [a.copy() for a in arrays]
    cells.reorder_rows_inplace(got, order, moved, threads)
    for g, w in zip(got, want):
        assert np.array_equal(g, w)


@pytest.mark.parametrize("strategy", ["reftable", "stencil"])
def test_rebuilds_in_place_and_into_pooled_lists_change_nothing(strategy):
    # the same run with the rebuilds' in-place partial reorder and the pooled pair-list buffers (the
    # defaults) and with a full reorder into new arrays and a fresh list at every rebuild: bitwise
    # the same state after steps that rebuild every evaluation and reorder often
    s = _scene(_random_set(800, 3, 71), 0.06, 1.0, periodic=(0, 1, 2))
    a = sphcore.Simulation(s, strategy=strategy, threads=2)
    b = sphcore.Simulation(s, strategy=strategy, threads=2)
    b._partial_reorder_max = -1.0                                 # always the full reorder
    a.evaluate()                                                  # the first build (a full reorder)
    b.evaluate()
    xa = a.x
    partial = 0
    for _ in range(30):
        ida = a.id.copy()
        a.step()
        partial += a.x is xa and not np.array_equal(a.id, ida)    # reordered, same arrays: in place
        b._list_pool = {}                                         # a fresh pair list
        b.step()
    assert partial > 0, "no rebuild reordered in place"
    if strategy == "reftable":                                    # the list lives in the pooled buffers
        assert np.shares_memory(a._lists.pj, a._list_pool["pj"]) and np.shares_memory(a._lists.rev,
                                                                                       a._list_pool["rev"])
    for name in ("x", "v", "rho", "id"):
        assert np.array_equal(getattr(a.state, name), getattr(b.state, name)), name


@pytest.mark.parametrize("strategy", ["reftable", "stencil"])
def test_rebuilds_skip_only_arrays_of_one_value(strategy):
    # mass, mu and kind are permuted with the particles unless they hold one value (a permutation of a
    # constant array is itself): each particle keeps its own mass and viscosity whichever is skipped
    x = _random_set(800, 3, 72)
    n = len(x)
    rng = np.random.default_rng(3)
    v = rng.uniform(-0.5, 0.5, (n, 3))
    for varied in (True, False):
        mass = 1000 * 0.046**3 * (1 + 0.05 * rng.random(n)) if varied else np.full(n, 1000 * 0.046**3)
        mu = rng.uniform(1e-3, 5e-2, n) if varied else 1e-3
        s = from_arrays(x, v=v, mass=mass, h=0.06, domain=([0.0] * 3, [1.0] * 3), periodic=(0, 1, 2), c0=10.0,
                        viscosity=mu)
        sim = sphcore.Simulation(s, strategy=strategy, threads=2)
        assert sim._uniform == ({"kind"} if varied else {"mass", "mu", "kind"}), sim._uniform
        ids = []
        for _ in range(12):
            sim.step()
            ids.append(sim.id.copy())
        assert any(not np.array_equal(a, b) for a, b in zip(ids, ids[1:])), "no rebuild reordered"
        assert np.array_equal(sim.mass, np.asarray(mass * np.ones(n), dtype=sim.mass.dtype)[sim.id])
        assert np.array_equal(sim.mu, np.asarray(mu * np.ones(n), dtype=sim.mu.dtype)[sim.id])


def test_nan_position_does_not_corrupt_the_cell_sort():
    x = np.array([[0.5, 0.5, 0.5], [np.nan, 0.2, 0.2], [-5.0, 2.0, 0.1]])
    keys = cells.cell_keys(x, np.full(3, 4.0), np.full(3, 4, dtype=np.int64), 1)
    assert ((keys >= 0) & (keys < 64)).all()


@pytest.mark.parametrize("scene", ["periodic", "walls_gravity"])
def test_fused_update_passes_change_nothing(scene):
    # pec's corrector reduces the next step's stats in its own pass, predict/correct wrap the periodic
    # axes in theirs and the predictor writes the cell keys for the rebuild: the stats equal a separate
    # stats() pass of the state left (exactly), the keys cells.cell_keys of the predicted positions,
    # and a run with the fused passes equals one with separate passes (to rounding)
    if scene == "periodic":
        s = _scene(_random_set(800, 3, 73), 0.06, 1.0, periodic=(0, 1, 2), integrator="pec")
    else:
        x = _random_set(800, 2, 74) * [1.0, 0.8]                  # room above the fluid
        s = _scene(x, 0.05, 1.0, periodic=(0,), kind=(x[:, 1] < 0.2).astype(int), gravity=[0.0, -9.81],
                   integrator="pec")
    a = sphcore.Simulation(s, strategy="stencil", threads=2)
    b = sphcore.Simulation(s, strategy="stencil", threads=2)
    b.fuse_stats = False
    b.fuse_keys = False
    for _ in range(25):
        a.step()
        b.step()
        assert a._pending_stats is not None and b._pending_stats is None
        assert a._pending_stats[1] == a._stats()
    # the predictor's keys, on a copy of the state
    x, v, rho, v_n, rho_n = a.x.copy(), a.v.copy(), a.rho.copy(), a.v_n.copy(), a.rho_n.copy()
    keys = np.full(a.n, -1, np.int64)
    sphcore.update.symplectic_predict(x, v, rho, a.acc, a.drho, v_n, rho_n, a.kind, 1e-3, 1000.0, True, 2, a.box,
                                      a.periodic, keys, a.inv_cs, a.ncell)
    assert np.array_equal(keys, sphcore.cells.cell_keys(x, a.inv_cs, a.ncell, 2))
    with pytest.raises(ValueError, match="keys"):
        sphcore.update.symplectic_predict(x, v, rho, a.acc, a.drho, v_n, rho_n, a.kind, 1e-3, 1000.0, True, 2,
                                          a.box, a.periodic, keys[:-1], a.inv_cs, a.ncell)
    for name in ("x", "v", "rho"):
        np.testing.assert_allclose(getattr(a.state, name), getattr(b.state, name), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a.diagnostics.arrays()["dt"], b.diagnostics.arrays()["dt"], rtol=1e-12)
    L = np.asarray(s.domain_hi) - np.asarray(s.domain_lo)
    for ax in (s.periodic or []):
        assert ((a.x[:, ax] >= 0) & (a.x[:, ax] < L[ax])).all()
    # an evaluation between steps (new rates) makes the next step reduce afresh
    a.evaluate()
    a.step()
    b.evaluate()
    b.step()
    np.testing.assert_allclose(a.diagnostics.arrays()["dt"], b.diagnostics.arrays()["dt"], rtol=1e-12)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("scene", ["2d", "2d_walls_delta_periodic"])
def test_planar_stencil_equals_the_full_3d_arithmetic(scene, precision):
    # 2D scenes skip the z terms in the AVX-512 pair loop (exact zeros there): the rates are exactly
    # those of the same particles run through the full 3-component arithmetic
    s = SCENES[scene]()
    a = sphcore.Simulation(s, strategy="stencil", precision=precision, threads=2)
    b = sphcore.Simulation(s, strategy="stencil", precision=precision, threads=2)
    assert a.consts["dim"] == 2
    b.consts["dim"] = 3                                      # not planar: every z term computed
    (acc_a, dr_a), (acc_b, dr_b) = a.evaluate(), b.evaluate()
    assert np.array_equal(acc_a, acc_b) and np.array_equal(dr_a, dr_b)
    assert np.abs(acc_a).max() > 0 and (a.acc[:, 2] == 0).all()


def _captured_reftable_call(monkeypatch, scene, precision, isa):
    """The arguments Simulation passes to interaction.reftable for one evaluation."""
    sim = sphcore.Simulation(scene, strategy="reftable", precision=precision, threads=2)
    sim.stencil_isa = isa
    real, calls = interaction.reftable, []
    monkeypatch.setattr(sphcore.simulation._inter, "reftable", lambda *a, **k: calls.append((a, k)) or real(*a, **k))
    sim.evaluate()
    monkeypatch.setattr(sphcore.simulation._inter, "reftable", real)
    return calls[0]


@pytest.mark.parametrize("isa", ISAS)
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_reftable_one_mass_one_mu_flags_change_no_bit(monkeypatch, isa, precision):
    # with one mass and one viscosity phase 1 uses i's values for j's instead of loading them: the same
    # records and sums, bitwise; where the values differ, the check (None) must see it, and claiming
    # them equal would change the rates (so the flags are live)
    (a, k) = _captured_reftable_call(monkeypatch, _uniform3d(), precision, isa)
    sim_ = sphcore.Simulation(_uniform3d(), strategy="reftable", threads=2)
    assert k.pop("reach") == sim_.cutoff + sim_.skin          # list cutoff + skin (test_kernels: why)
    assert k == {"same_mass": True, "same_mu": True}          # what Simulation knows from _uniform

    def rates(args, **flags):
        args = list(args)
        args[18], args[19] = np.zeros_like(args[18]), np.zeros_like(args[19])
        interaction.reftable(*args, **flags)
        return args[18], args[19]

    base = rates(a, same_mass=False, same_mu=False)
    for flags in ({"same_mass": True, "same_mu": True}, {}, {"same_mass": True, "same_mu": False}):
        got = rates(a, **flags)
        assert np.array_equal(got[0], base[0]) and np.array_equal(got[1], base[1]), flags
    (a, k) = _captured_reftable_call(monkeypatch, SCENES["3d"](), precision, isa)    # masses and mu vary
    assert k.pop("reach") > 0
    assert k == {"same_mass": False, "same_mu": False}
    base = rates(a, same_mass=False, same_mu=False)
    got = rates(a)                                                                   # checked in the call
    assert np.array_equal(got[0], base[0]) and np.array_equal(got[1], base[1])
    for flags in ({"same_mass": True}, {"same_mu": True}):
        assert not np.array_equal(rates(a, **flags)[0], base[0]), flags
