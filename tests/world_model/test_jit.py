"""The numba shim: one implementation of every kernel, compiled or as plain Python, same results."""

import subprocess
import sys

import numpy as np
import pytest

from planning import kinematic, tspn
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
    _equal(*both_modes(lambda: kinematic.score_paths(paths, centers, 60.0, np.zeros(2), 100.0, 1e4, 2e4, 50.0, 80.0, 1.0)))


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
