"""The numba shim: one implementation of every kernel, compiled or as plain Python, same results."""

import os
import subprocess
import sys

import numpy as np
import pytest

from planning import bound, kinematic, tspn
from tests.conftest import ROOT, make_scenario
from world_model import BatchedEnv, ObservationLayout, encode_observations, jit, physics
from world_model.geometry import nearest_uav_in_range


@pytest.fixture
def both_modes():
    """Run `f()` once compiled and once as plain Python; the process's mode is restored."""

    def run(f):
        previous = jit.current_mode()
        try:
            out = {}
            for mode in ("numba", "python"):
                jit.use(mode)
                out[mode] = f()
            return out["numba"], out["python"]
        finally:
            jit.use(previous)

    return run


def _equal(a, b):
    a, b = (a, b) if isinstance(a, tuple) else ((a,), (b,))
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)  # bit for bit (NaN == NaN here)


def test_the_observation_encoder_is_the_same_in_both_modes(both_modes):
    """The env's and the runtime's observation (the latter encoded in plain Python) agree exactly,
    with the fleet's state of a real episode: stale sensors, leads, the hint, teammates."""
    sc = make_scenario()
    env = BatchedEnv(sc, 3)
    env.reset(5)
    rng = np.random.default_rng(1)
    for _ in range(40):
        env.step(rng.integers(0, 8, size=(3, sc.uav.count)))
    w = env.world
    lay = ObservationLayout.from_scenario(sc)
    ok = env.model.sensor_operational(w)
    known = rng.random((3, sc.uav.count, sc.sensors.count)) < 0.7

    def encode():
        return encode_observations(
            lay, w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok, sensor_known=known
        )

    compiled, python = both_modes(encode)
    assert compiled.dtype == np.float32 and np.count_nonzero(compiled) > compiled.size // 4
    _equal(compiled, python)


def test_world_kernels_are_the_same_in_both_modes(both_modes):
    rng = np.random.default_rng(7)
    pos = rng.uniform(-300, 300, (4, 5, 2))
    alive = rng.random((4, 5)) < 0.8
    sensors = rng.uniform(-300, 300, (4, 30, 2))
    sites = np.array([[0.0, 0.0, 0.0], [120.0, -40.0, 0.0]])
    lbds = np.array([[0, 1], [2, -1]])
    up = rng.random((4, 3)) < 0.7
    _equal(*both_modes(lambda: nearest_uav_in_range(pos, alive, sensors, 150.0)))
    _equal(*both_modes(lambda: physics.assign_beams(pos, alive, sites, 250.0, lbds, up)))
    _equal(*both_modes(lambda: physics.separation_violations(pos, alive, 80.0)))


def test_planning_kernels_are_the_same_in_both_modes(both_modes):
    """Kernels calling kernels (the touch-point sweeps call `_best_in_disc`, which calls `_oct`)."""
    rng = np.random.default_rng(3)
    centers = rng.uniform(-300, 300, (12, 2))
    radii = np.full(12, 40.0)
    order = rng.permutation(12).astype(np.int64)
    _equal(*both_modes(lambda: tspn._optimise_touch_points(order, centers, radii, 450.0, 2)))
    paths = rng.uniform(-200, 200, (3, 50, 2))
    paths[1, :5] = np.nan  # a UAV still on the ground
    rules = kinematic.ScoringRules(60.0, 0.0, 0.0, 100.0, 2e4, 50.0, 80.0, 1.0)
    ages, energy = rng.uniform(0.0, 90.0, 12), np.array([1e4, 1.5e4, 8e3])
    _equal(*both_modes(lambda: kinematic.score_paths(paths, centers, rules, ages, energy)))
    hits = np.stack([kinematic.route_hits(p, centers, 60.0) for p in paths])
    _equal(*both_modes(lambda: np.stack([kinematic.route_hits(p, centers, 60.0) for p in paths])))
    _equal(*both_modes(lambda: kinematic.score_hits(hits, np.array([[0, 1], [2, 0]]), ages, 1.0, np.inf)))


def test_bound_kernels_are_the_same_in_both_modes(both_modes):
    """The bound's kernels take named tuples (`_Pool`, `_TripleSlots`, `_LegTerms`, `_StartTerms`,
    the octagon's `Disc`s): the triples (`triple_lb` through `_fill_triples`) and a first-cover DP
    table come out the same compiled and in plain Python."""
    rng = np.random.default_rng(4)
    n, U, r_m, step_m = 5, 2, 40.0, 20.0
    sensors, starts = rng.uniform(-300, 300, (n, 2)), rng.uniform(-50, 50, (U, 2))

    def tables():
        cache = bound._TripleSlots(np.full((n, n, n), -1, np.int32), np.full((U, n, n), -1, np.int32))
        done = bound._fill_triples(bound._Pool(sensors, starts, r_m, step_m), np.arange(n), cache)
        leg, reach = bound._leg_reach(sensors, starts, r_m, step_m)
        y, y0, lt, lt0 = bound._chain_terms(sensors, starts, r_m)
        legs = bound._LegTerms(leg, cache.between, y, lt)
        start = bound._StartTerms(reach[0].copy(), cache.from_start[0].copy(), y0[0].copy(), lt0[0].copy())
        f, work = bound._first_cover_table(legs, start, r_m, step_m, np.int32(600))
        return np.int64(done), cache.between, cache.from_start, reach, f, np.int64(work)

    compiled, python = both_modes(tables)
    done, between, from_start, reach, f, _ = compiled
    assert done == n * (n - 1) * (n - 2) // 2 + U * n * (n - 1)  # every triple once (and its reverse)
    distinct = np.array([[[len({i, j, k}) == 3 for k in range(n)] for j in range(n)] for i in range(n)])
    assert np.all(between[distinct] >= 1) and np.all(between[~distinct] == -1)
    assert np.all(from_start[:, ~np.eye(n, dtype=bool)] >= 1) and np.all(from_start[:, np.eye(n, dtype=bool)] == -1)
    # f[S]: a UAV has first-collected S no earlier than it can reach each disc of S
    assert f[0] == 0 and np.all(f[1:] >= 1) and f[-1] >= reach[0].max()
    _equal(compiled, python)


def test_modes_are_checked_and_restored():
    with pytest.raises(ValueError, match="jit mode 'fast'"):
        jit.use("fast")
    previous = jit.use("python")
    try:
        assert jit.current_mode() == "python"
        assert "python" in repr(nearest_uav_in_range)
    finally:
        jit.use(previous)
    assert jit.current_mode() == previous


def test_importing_and_running_kernels_as_python_loads_no_numba():
    code = (
        "import sys, numpy as np\n"
        "import world_model, fleet_brain.driver, planning.tours, planning.bound\n"
        "from world_model import jit\n"
        "assert 'numba' not in sys.modules, 'importing the kernels loaded numba'\n"
        "jit.use('python')\n"
        "from world_model.geometry import nearest_uav_in_range\n"
        "nearest_uav_in_range(np.zeros((1, 2, 2)), np.ones((1, 2), bool), np.ones((1, 3, 2)), 5.0)\n"
        "print('numba' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_parallel_kernels_from_several_threads_run_one_at_a_time():
    """numba's fallback threading layer (workqueue) aborts a process whose threads run parallel
    kernels at once; Kernel calls of a parallel=True kernel take a lock: three threads planning
    join walks under workqueue finish, with the single thread's results."""
    code = (
        "import itertools, threading, numpy as np, numba\n"
        "from fleet_brain.cycle_flight import arc_table\n"
        "from planning.cycle import _fixed_point_entries\n"
        "from world_model.geometry import octagonal_length\n"
        "ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)\n"
        "arc, pts, _, L = arc_table(np.stack([300 * np.cos(ang), 260 * np.sin(ang)], 1))\n"
        "starts = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])\n"
        "t = octagonal_length(pts[None] - starts[:, None]) / 5.0\n"
        "orders, first = np.array(list(itertools.permutations(range(3)))), np.arange(0, len(arc), 3)\n"
        "alone = _fixed_point_entries(arc, t, L, 5.0, orders, first)\n"
        "assert numba.threading_layer() == 'workqueue'\n"
        "out = []\n"
        "def plan():\n"
        "    for _ in range(5):\n"
        "        out.append(_fixed_point_entries(arc, t, L, 5.0, orders, first))\n"
        "threads = [threading.Thread(target=plan) for _ in range(3)]\n"
        "[th.start() for th in threads]\n"
        "[th.join() for th in threads]\n"
        "assert len(out) == 15 and all(np.array_equal(o[0], alone[0]) and np.array_equal(o[1], alone[1]) for o in out)\n"
        "print('ok')"
    )
    env = {**os.environ, "NUMBA_THREADING_LAYER": "workqueue"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "ok"
