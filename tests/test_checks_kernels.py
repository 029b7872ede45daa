"""The compiled kernels' argument checks (sphcore/_checks.pxd): every public function of cells, pairs,
interaction and update refuses a bad thread count, None for an array, a per-particle array of the wrong
length and x / v / acc / work with 2 columns instead of 3 -- with a ValueError or TypeError that names the
argument (and, but for Cython's own None messages, the function) -- instead of reading or writing out of
bounds.  A fuzzer found each of these crashing the interpreter (segfaults, heap corruption, libgomp asking
for 900 GB), so every case runs in a child process: a regression is a failing test, not a dead pytest.

The valid calls are built from a real Simulation's arrays, the way Simulation makes them (simulation.py);
each case changes one argument of one call.  One child runs all the cases in order, printing a line per
case; when it dies (or hangs past the timeout) the case it was in is recorded as a crash and a new child
resumes after it.  The index arrays' contents (partners in pj, slots in nbr, the interior of off / ustart)
are not part of this file: the per-step kernels do not re-check them (see the modules' docstrings); only
the functions off the per-step path that scan them (wall_contacts, count_pairs, candidate_bound,
fluid_per_cell) have such cases here."""
import json
import os
import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest

HERE = os.path.abspath(__file__)
CHILD_TIMEOUT = 60      # seconds for one child run (a hang counts as a crash of the case it was in)

PART = "x v rho mass pr qm mu kind"

#: function -> its positional parameters, keyword parameters, and the cases it gets:
#:   none    arrays that must not be None
#:   short   arrays one row short (the outputs first) that must be refused
#:   cols2   arrays read as rows of three that must be refused with two columns
#:   threads whether the function takes a thread count
SPECS = {
    # ---- update
    "update.eos": dict(args="rho mu p pr qm rho0 c0 gamma viscous threads",
                       none="rho mu p pr qm", short="p pr qm mu", cols2=""),
    "update.stats": dict(args="v acc rho mass x kind lo_bound hi_bound periodic threads",
                         none="v acc rho mass x kind lo_bound hi_bound periodic", short="mass kind lo_bound",
                         cols2="v acc x"),
    "update.correct_stats": dict(args="x v rho acc drho v_n rho_n kind mass lo_bound hi_bound box periodic dt rho0 "
                                      "wall_floor threads",
                                 none="x v rho acc drho v_n rho_n kind mass lo_bound hi_bound box periodic",
                                 short="x v drho rho_n mass box", cols2="x v acc v_n"),
    "update.symplectic_predict": dict(args="x v rho acc drho v_n rho_n kind dt rho0 wall_floor threads",
                                      kw="box periodic keys inv_cs ncell",
                                      none="x v rho acc drho v_n rho_n kind", short="v_n rho_n x v drho",
                                      cols2="x v acc v_n"),
    "update.symplectic_correct": dict(args="x v rho acc drho v_n rho_n kind dt rho0 wall_floor threads",
                                      kw="box periodic", none="x v rho acc drho v_n rho_n kind",
                                      short="x v drho rho_n", cols2="x v acc v_n"),
    "update.wrap": dict(args="x box periodic threads", none="x box periodic", short="box periodic", cols2="x"),
    "update.wall_contacts": dict(args="x kind ustart nbr nnb box periodic r_min threads",
                                 none="x kind ustart nbr nnb box periodic", short="kind ustart nbr box",
                                 cols2="x nbr"),
    "update.wall_pressure": dict(args="x rho p pr qm mu kind ustart nbr nnb box periodic h rho0 c0 gamma floor_on "
                                      "viscous g gw threads",
                                 none="x rho p pr qm mu kind ustart nbr nnb box periodic g",
                                 short="rho p pr qm mu kind ustart nnb box periodic g", cols2="x nbr"),
    "update.wall_pressure_table": dict(args="x rho p pr qm mu kind off pj roff rev own box periodic h rho0 c0 gamma "
                                            "floor_on viscous g gw threads",
                                       none="x rho p pr qm mu kind off pj roff rev own box periodic g",
                                       short="rho p pr qm mu kind off roff rev own box periodic g", cols2="x"),
    "update.max_displacement2": dict(args="x x_ref box periodic threads", none="x x_ref box periodic",
                                     short="x_ref box periodic", cols2="x x_ref"),
    # ---- cells
    "cells.cell_keys": dict(args="x inv_cs ncell threads", none="x inv_cs ncell", short="inv_cs ncell", cols2="x"),
    "cells.counting_sort": dict(args="keys total threads", none="keys", short="", cols2=""),
    "cells.cell_neighbours": dict(args="ukeys ncell periodic use_dense threads", none="ukeys ncell periodic",
                                  short="ncell periodic", cols2=""),
    "cells.sort_cells_by_x": dict(args="x ustart order threads", none="x ustart order", short="order ustart",
                                  cols2="x"),
    "cells.reorder_rows": dict(args="arrays order threads", none="arrays order", short="", cols2=""),
    "cells.same_keys": dict(args="a b", none="a b", short="", cols2="", threads=False),
    "cells.moved_rows": dict(args="order threads", none="order", short="", cols2=""),
    "cells.reorder_rows_inplace": dict(args="arrays order moved threads", kw="scratch", none="arrays order moved",
                                       short="", cols2=""),
    # ---- pairs
    "pairs.fluid_per_cell": dict(args="kind ustart threads", none="kind ustart", short="kind", cols2=""),
    "pairs.count_pairs": dict(args="x kind ustart nbr nnb nshift box periodic cutoff threads",
                              none="x kind ustart nbr nnb nshift box periodic", short="kind ustart nbr nshift box",
                              cols2="x nbr nshift"),
    "pairs.candidate_bound": dict(args="ustart nbr nnb", none="ustart nbr nnb", short="ustart nbr", cols2="nbr",
                                  threads=False),
    "pairs.build_half_list": dict(args="x kind ukeys ncx ustart nbr nnb nshift box periodic cutoff threads",
                                  kw="isa scratch pool staging",
                                  none="x kind ukeys ustart nbr nnb nshift box periodic",
                                  short="kind ukeys ustart nbr nshift periodic", cols2="x nbr nshift"),
    "pairs.build_reftable": dict(args="off pj threads", kw="pool", none="off pj", short="", cols2=""),
    "pairs.pool_buffer": dict(args="pool name size dtype width slack", none="", short="", cols2="", threads=False),
    # ---- interaction
    "interaction.reftable": dict(args=PART + " off pj roff rev own fbuf hbuf box periodic consts acc drho threads",
                                 kw="isa same_mass same_mu reach",
                                 none=PART + " off pj roff rev own fbuf hbuf box periodic consts acc drho",
                                 short="acc drho mass pr kind off roff rev own box", cols2="x v acc"),
    "interaction.atomic": dict(args=PART + " off pj box periodic consts acc drho threads",
                               none=PART + " off pj box periodic consts acc drho", short="acc drho mu qm off",
                               cols2="x v acc"),
    "interaction.private": dict(args=PART + " off pj box periodic consts work acc drho threads",
                                none=PART + " off pj box periodic consts work acc drho", short="acc drho rho off work",
                                cols2="x v acc work"),
    "interaction.gather": dict(args=PART + " ustart nbr nnb nshift box periodic support consts acc drho threads",
                               none=PART + " ustart nbr nnb nshift box periodic consts acc drho",
                               short="acc drho kind ustart nbr nshift", cols2="x v acc nbr nshift"),
    "interaction.stencil": dict(args=PART + " ukeys ncx ustart nbr nnb nshift box periodic support window consts work "
                                            "acc drho threads", kw="isa scratch",
                                none=PART + " ukeys ustart nbr nnb nshift box periodic consts work acc drho",
                                short="acc drho mass ukeys ustart nbr nshift work", cols2="x v acc nbr nshift work"),
    "interaction.kernel_values": dict(args="r h dim", none="r", short="", cols2="", threads=False),
}


def _set(**kv):
    """A custom case's change: the given arguments replaced (callables get the call's parameters)."""
    def apply(P):
        for k, v in kv.items():
            P[k] = v(P) if callable(v) else v
    return apply


def _with(name, fn):
    """P[name] replaced by fn(copy of P[name])."""
    def apply(P):
        P[name] = fn(np.array(P[name], copy=True))
    return apply


def _at(index, value):
    def f(a):
        a[index] = value
        return a
    return f


def _mid(value):
    def f(a):
        a.flat[a.size // 2] = value
        return a
    return f


#: (function, label, change, substrings the message must hold)
CUSTOM = [
    ("update.symplectic_predict", "keys_short", _with("keys", lambda a: a[:-1].copy()), ["predict: keys"]),
    ("update.symplectic_predict", "inv_cs_none", _set(inv_cs=None), ["inv_cs"]),
    ("update.symplectic_predict", "box_none_with_periodic", _set(box=None), ["symplectic_predict", "box"]),
    ("update.wall_pressure", "gw_2_columns", _set(gw=lambda P: np.zeros((len(P["x"]), 2))), ["wall_pressure", "gw"]),
    ("update.wall_pressure", "gw_short", _set(gw=lambda P: np.zeros((len(P["x"]) - 1, 3))), ["wall_pressure", "gw"]),
    ("update.wall_pressure", "h_negative", _set(h=-1.0), ["wall_pressure", "h"]),
    ("update.wall_pressure", "c0_nan", _set(c0=float("nan")), ["wall_pressure", "c0"]),
    ("update.wall_pressure_table", "gw_2_columns", _set(gw=lambda P: np.zeros((len(P["x"]), 2))),
     ["wall_pressure_table", "gw"]),
    ("update.wall_pressure_table", "h_negative", _set(h=-1.0), ["wall_pressure_table", "h"]),
    ("update.symplectic_correct", "periodic_short", _set(periodic=np.zeros(2, np.int32)),
     ["symplectic_correct", "periodic"]),
    ("update.wall_contacts", "nbr_slot_out_of_range", _with("nbr", _at((0, 0), 10**6)), ["wall_contacts", "nbr[0, 0]"]),
    ("update.wall_contacts", "nnb_too_large", _with("nnb", _mid(100)), ["wall_contacts", "nnb["]),
    ("update.wall_contacts", "ustart_interior_out_of_range", _with("ustart", _mid(10**6)), ["wall_contacts", "ustart"]),
    ("cells.cell_keys", "ncell_zero", _set(ncell=np.array([0, 4, 1], np.int64)), ["cell_keys", "ncell"]),
    ("cells.counting_sort", "total_zero", _set(total=0), ["counting_sort", "total"]),
    ("cells.counting_sort", "total_negative", _set(total=-3), ["counting_sort", "total"]),
    ("cells.cell_neighbours", "ncell_zero", _set(ncell=np.array([4, 0, 1], np.int64)), ["cell_neighbours", "ncell"]),
    ("cells.cell_neighbours", "ukeys_beyond_grid", _with("ukeys", _at(-1, 10**9)), ["cell_neighbours", "ukeys"]),
    ("cells.sort_cells_by_x", "order_empty", _with("order", lambda a: a[:0].copy()), ["sort_cells_by_x", "order"]),
    ("cells.sort_cells_by_x", "ustart_empty", _with("ustart", lambda a: a[:0].copy()), ["sort_cells_by_x", "ustart"]),
    ("cells.reorder_rows", "array_short", _set(arrays=lambda P: [a[:-1].copy() for a in P["arrays"]]),
     ["reorder: array 0"]),
    ("cells.reorder_rows", "array_0d", _set(arrays=[np.array(1.0)]), ["reorder_rows", "arrays[0]"]),
    ("cells.reorder_rows", "arrays_not_a_list", _set(arrays=np.zeros((5, 3))), ["reorder_rows", "arrays"]),
    ("cells.reorder_rows_inplace", "moved_longer_than_order", _set(moved=np.zeros(10**4, np.int64)),
     ["reorder_rows_inplace", "moved"]),
    ("pairs.fluid_per_cell", "ustart_decreasing", _with("ustart", _mid(10**6)), ["fluid_per_cell", "ustart"]),
    ("pairs.count_pairs", "nbr_slot_out_of_range", _with("nbr", _at((0, 0), 10**6)), ["count_pairs", "nbr[0, 0]"]),
    ("pairs.count_pairs", "nnb_too_large", _with("nnb", _mid(100)), ["count_pairs", "nnb["]),
    ("pairs.count_pairs", "ustart_interior_out_of_range", _with("ustart", _mid(10**6)), ["count_pairs", "ustart"]),
    ("pairs.candidate_bound", "nbr_slot_out_of_range", _with("nbr", _at((0, 0), 10**6)),
     ["candidate_bound", "nbr[0, 0]"]),
    ("pairs.candidate_bound", "nnb_too_large", _with("nnb", _mid(100)), ["candidate_bound", "nnb["]),
    ("pairs.build_half_list", "ncx_zero", _set(ncx=0), ["build_half_list", "ncx"]),
    ("pairs.build_half_list", "ustart_first_not_zero", _with("ustart", _at(0, 1)), ["build_half_list", "ustart[0]"]),
    ("pairs.build_reftable", "off_first_not_zero", _with("off", _at(0, 1)), ["build_reftable", "off[0]"]),
    ("pairs.build_reftable", "pj_short", _with("pj", lambda a: a[:-1].copy()), ["reference table", "pj"]),
    ("pairs.build_reftable", "off_empty", _with("off", lambda a: a[:0].copy()), ["reference table", "off"]),
    ("pairs.pool_buffer", "width_negative", _set(width=-3), ["pool_buffer", "width"]),
    ("pairs.pool_buffer", "slack_negative", _set(slack=-7), ["pool_buffer", "slack"]),
    ("interaction.reftable", "pj_short", _with("pj", lambda a: a[:-1].copy()), ["reftable", "off", "pj"]),
    ("interaction.reftable", "roff_last_differs", _with("roff", _at(-1, 0)), ["reftable", "roff"]),
    ("interaction.reftable", "fbuf_shorter_than_the_pairs",       # (a pooled fbuf may be longer: slack rows)
     _set(fbuf=lambda P: P["fbuf"][: P["off"][-1] - 1].copy()), ["reftable", "fbuf"]),
    ("interaction.reftable", "consts_empty", _set(consts={}), ["reftable", "consts"]),
    ("interaction.atomic", "off_first_not_zero", _with("off", _at(0, 1)), ["atomic", "off[0]"]),
    ("interaction.atomic", "off_last_beyond_pj", _with("off", _at(-1, 10**7)), ["atomic", "off", "pj"]),
    ("interaction.private", "work_fewer_planes_than_threads", _set(threads=2), ["private", "work"]),
    ("interaction.private", "work_one_particle_short", _with("work", lambda a: a[:, :-1].copy()), ["private", "work"]),
    ("interaction.gather", "ustart_last_differs", _with("ustart", _at(-1, 5)), ["gather", "ustart"]),
    ("interaction.stencil", "work_fewer_planes_than_threads", _set(threads=2), ["stencil", "work"]),
    ("interaction.stencil", "ncx_zero", _set(ncx=0), ["stencil", "ncx"]),
    ("interaction.kernel_values", "h_zero", _set(h=0.0), ["kernel_values", "h"]),
    ("interaction.kernel_values", "dim_4", _set(dim=4), ["kernel_values", "dim"]),
]

THREADS = {"threads_0": 0, "threads_-1": -1, "threads_1e6": 10**6}


@dataclass
class Case:
    func: str
    label: str
    kind: str                      # valid | none | short | cols2 | threads | custom
    arg: str = ""
    expect: list = field(default_factory=list)
    value: object = None

    @property
    def id(self):
        return f"{self.func}-{self.label}"


def _cases():
    out = []
    custom = {}
    for func, label, change, expect in CUSTOM:
        custom.setdefault(func, []).append((label, change, expect))
    for func, spec in SPECS.items():
        name = func.split(".")[1]
        out.append(Case(func, "valid", "valid"))
        for a in spec["none"].split():
            out.append(Case(func, f"{a}_none", "none", a, [a]))
        for a in spec["short"].split():
            out.append(Case(func, f"{a}_short", "short", a, [name, a]))
        for a in spec["cols2"].split():
            out.append(Case(func, f"{a}_2_columns", "cols2", a, [name, a]))
        if spec.get("threads", True):
            for label, t in THREADS.items():
                out.append(Case(func, label, "threads", "threads", [name, "threads"], t))
        for label, change, expect in custom.get(func, []):
            out.append(Case(func, label, "custom", "", expect, change))
    return out


CASES = _cases()


# ----------------------------------------------------------------------------- the child
def _values():
    """Every argument of a valid call, by parameter name, from a stepped 2D dam break -- as Simulation calls
    the kernels (reftable strategy: its lists and table)."""
    import sphcore
    from sphcore import cells

    sim = sphcore.Simulation(sphcore.scenes.dam_break(dim=2, dx=0.05), strategy="reftable", threads=1)
    sim.step(1)
    sim._lists = None                 # a fresh cell list and pair list of the current positions
    sim._pending_keys = None
    sim._neighbour()
    sim._eos()
    L = sim._lists
    n = sim.n
    keys = cells.cell_keys(sim.x, sim.inv_cs, sim.ncell, 1)
    order, ukeys, ustart = cells.counting_sort(keys, sim.total_cells, 1)
    perm = np.random.default_rng(0).permutation(n).astype(np.int64)
    assert (sim.kind != 0).any() and (sim.kind == 0).any() and L.n_pairs > 0
    V = dict(
        x=sim.x, v=sim.v, rho=sim.rho, mass=sim.mass, pr=sim.pr, qm=sim.qm, mu=sim.mu, kind=sim.kind, p=sim.p,
        acc=sim.acc, drho=sim.drho, v_n=sim.v_n, rho_n=sim.rho_n, x_ref=sim.x.copy(),
        off=L.off, pj=L.pj, roff=L.roff, rev=L.rev, own=L.own, fbuf=sim._fbuf, hbuf=sim._hbuf,
        ukeys=L.ukeys, ustart=L.ustart, nbr=L.nbr, nnb=L.nnb, nshift=L.nshift, ncx=int(sim.ncell[0]),
        box=sim.box, periodic=sim.periodic, consts=dict(sim.consts), lo_bound=sim._lo_bound, hi_bound=sim._hi_bound,
        inv_cs=sim.inv_cs, ncell=sim.ncell, keys=np.zeros(n, np.int64), total=int(sim.total_cells),
        support=sim.support, window=sim.cutoff, cutoff=sim.cutoff, work=np.zeros((1, n, 4)),
        scratch=np.empty(6 * n), threads=1, dt=1e-4, rho0=sim.scene.physics.rho0, c0=sim.scene.physics.c0,
        gamma=sim.scene.physics.gamma, viscous=True, wall_floor=True, r_min=0.5 * sim.scene.dx, use_dense=True,
        isa=None, same_mass=None, same_mu=None, reach=-1.0, pool=None, staging=None, r=np.linspace(0.0, 0.2, 11),
        h=sim.scene.h, dim=2, floor_on=True, g=np.array([0.0, -9.81, 0.0]), gw=None, name="b", size=10, dtype=np.int32, width=0, slack=0, moved=cells.moved_rows(perm),
    )
    # per function, parameters that differ from (or are not in) the table above
    V["per_function"] = {
        "cells.counting_sort": dict(keys=keys),
        "cells.cell_neighbours": dict(ukeys=ukeys),
        "cells.sort_cells_by_x": dict(ustart=ustart, order=order),
        "cells.reorder_rows": dict(arrays=[sim.x, sim.rho, sim.kind], order=order),
        "cells.same_keys": dict(a=ukeys, b=ukeys.copy()),
        "cells.moved_rows": dict(order=perm),
        "cells.reorder_rows_inplace": dict(arrays=[sim.x, sim.rho, sim.kind], order=perm, scratch=None),
        "pairs.build_half_list": dict(scratch=np.empty(3 * n)),
        "pairs.pool_buffer": dict(pool={}),
    }
    return V


def _params(V, func):
    """The parameters of a valid call of func (fresh copies: a case may write into them)."""
    spec = SPECS[func]
    names = spec["args"].split() + spec.get("kw", "").split()
    own = V["per_function"].get(func, {})
    P = {}
    for k in names:
        val = own[k] if k in own else V[k]
        if isinstance(val, np.ndarray):
            val = val.copy()
        elif isinstance(val, list):
            val = [a.copy() for a in val]
        elif isinstance(val, dict):
            val = dict(val)
        P[k] = val
    return P


def _run(V, case):
    import importlib

    mod, name = case.func.split(".")
    fn = getattr(importlib.import_module(f"sphcore.{mod}"), name)
    spec = SPECS[case.func]
    P = _params(V, case.func)
    if case.kind == "none":
        P[case.arg] = None
    elif case.kind == "short":
        P[case.arg] = P[case.arg][:-1].copy()
    elif case.kind == "cols2":
        P[case.arg] = P[case.arg][..., :2].copy()
    elif case.kind == "threads":
        P["threads"] = case.value
    elif case.kind == "custom":
        case.value(P)
    args = [P[k] for k in spec["args"].split()]
    kwargs = {k: P[k] for k in spec.get("kw", "").split()}
    try:
        fn(*args, **kwargs)
    except Exception as e:  # noqa: BLE001 - the test judges the type
        return ["EXC", type(e).__name__, str(e)]
    return ["OK"]


def _child(start):
    V = _values()
    for i in range(start, len(CASES)):
        print(f"START {i}", flush=True)
        print(f"RES {i} {json.dumps(_run(V, CASES[i]))}", flush=True)


# ----------------------------------------------------------------------------- the parent
_RESULTS = {}


def _results():
    """{case id: result}: one child for all the cases, restarted after the case it died (or hung) in."""
    if _RESULTS:
        return _RESULTS
    import sphcore

    root = os.path.dirname(os.path.dirname(os.path.abspath(sphcore.__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    start = 0
    while start < len(CASES):
        try:
            p = subprocess.run([sys.executable, HERE, "--child", str(start)], capture_output=True, text=True,
                               timeout=CHILD_TIMEOUT, cwd=root, env=env)
            out, rc, err = p.stdout, p.returncode, p.stderr
        except subprocess.TimeoutExpired as e:
            out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
            rc, err = "timeout", "hang"
        last = None
        for line in out.splitlines():
            if line.startswith("START "):
                last = int(line.split()[1])
            elif line.startswith("RES "):
                i, r = line[4:].split(" ", 1)
                _RESULTS[CASES[int(i)].id] = json.loads(r)
        if last is None:
            raise RuntimeError(f"the check child failed before its first case (rc {rc}):\n{err[-3000:]}")
        if CASES[last].id not in _RESULTS:           # died or hung inside this case
            tail = err.strip().splitlines()[-1][:200] if err.strip() else ""
            _RESULTS[CASES[last].id] = ["CRASH", str(rc), tail]
        start = last + 1
    return _RESULTS


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_kernel_refuses_bad_argument_without_crashing(case):
    got = _results()[case.id]
    if case.kind == "valid":
        assert got == ["OK"], f"the valid call failed: {got}"
        return
    assert got[0] != "CRASH", f"{case.id}: the interpreter died (rc {got[1]}: {got[2]})"
    assert got[0] == "EXC", f"{case.id}: accepted without an error"
    assert got[1] in ("ValueError", "TypeError"), f"{case.id}: {got[1]}: {got[2]}"
    for s in case.expect:
        assert s in got[2], f"{case.id}: the message does not name {s!r}: {got[2]}"


def test_every_public_kernel_function_is_covered():
    # a new def function in the four modules gets a row in SPECS (or is listed here as taking no arrays)
    import inspect

    import sphcore

    no_arrays = {"pairs.isa_index", "interaction.stencil_isa", "interaction.row_isa"}
    for mod in ("cells", "pairs", "interaction", "update"):
        m = getattr(sphcore, mod)
        for name in dir(m):
            obj = getattr(m, name)
            if name.startswith("_") or not callable(obj) or inspect.isclass(obj):
                continue
            if getattr(obj, "__module__", None) not in (f"sphcore.{mod}", None):
                continue
            full = f"{mod}.{name}"
            if full in no_arrays or (mod == "interaction" and name == "isa_index"):
                continue
            assert full in SPECS, f"{full} has no argument-check cases"


if __name__ == "__main__" and sys.argv[1:2] == ["--child"]:
    _child(int(sys.argv[2]))
