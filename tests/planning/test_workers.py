"""planning.workers: a search shared by processes gives what one process gives, job for job."""

from __future__ import annotations

import os
import time

import pytest

from fleet_brain.plan_file import cycle_plan_to_dict
from planning import workers as workers_mod
from planning.cycle import plan_candidates, plan_fleet
from planning.workers import PlanWorkers, share
from tests.conftest import PAPER_TOML
from world_model import WorldModel
from world_model.scenario import load_scenario


def _wait_for_a_worker() -> None:
    """In the caller: wait (bounded) until a worker has taken a job from the front, so that both
    take jobs however the machine schedules them."""
    front = workers_mod._counters[1]
    deadline = time.monotonic() + 30.0
    while front.value == 0 and time.monotonic() < deadline:
        time.sleep(0.005)


def _job_and_pid(job: tuple[int, int]) -> tuple[int, int]:
    caller_pid, value = job
    if os.getpid() == caller_pid:
        _wait_for_a_worker()
    time.sleep(0.005)
    return value, os.getpid()


def _dies_in_a_worker(job: tuple[int, int]) -> int:
    caller_pid, value = job
    if os.getpid() != caller_pid:
        os._exit(3)  # a worker killed mid-job
    _wait_for_a_worker()
    return value


@pytest.fixture(scope="module")
def workers():
    with PlanWorkers(2) as w:
        w.everywhere(int, "0")  # started: a spawned worker takes a second to import
        yield w


def test_results_come_in_job_order_and_both_processes_take_jobs(workers):
    out = share(_job_and_pid, [(os.getpid(), i) for i in range(40)], workers)
    assert [j for j, _ in out] == list(range(40))
    pids = {p for _, p in out}
    assert os.getpid() in pids and len(pids) == 2
    # the caller takes from the back, the worker from the front: each holds one contiguous run
    mine = [j for j, p in out if p == os.getpid()]
    assert mine == list(range(40 - len(mine), 40))


def test_the_first_failing_job_in_order_raises_as_without_workers(workers):
    jobs = ["1", "x", "3", "4", "y"]  # the worker meets "x", the caller "y"
    with pytest.raises(ValueError, match="'x'"):
        share(int, jobs, workers)
    with pytest.raises(ValueError, match="'x'"):
        share(int, jobs)
    assert share(int, ["5", "6", "7"], workers) == [5, 6, 7]  # the workers still serve


def test_a_worker_that_dies_leaves_its_jobs_to_the_caller():
    with PlanWorkers(2) as w:
        w.everywhere(int, "0")
        jobs = [(os.getpid(), i) for i in range(6)]
        assert share(_dies_in_a_worker, jobs, w) == list(range(6))
        assert w.broken
        assert share(_dies_in_a_worker, jobs, w) == list(range(6))  # from then on the caller alone


@pytest.mark.parametrize("processes", [0, -1, 1.5, True, "2"])
def test_a_bad_process_count_is_refused(processes):
    with pytest.raises(ValueError, match="processes"):
        PlanWorkers(processes)


def test_one_process_runs_everything_in_the_caller():
    with PlanWorkers(1) as w:
        assert not w.active
        assert {p for _, p in share(_job_and_pid, [(-1, i) for i in range(4)], w)} == {os.getpid()}


@pytest.mark.parametrize(
    "overrides", [["uav.count=2", "sensors.count=24"], ["uav.count=3", "sensors.count=30", "uav.takeoff_slots=6"]]
)
def test_a_shared_plan_search_chooses_the_plan_of_one_process(workers, overrides):
    sc = load_scenario(PAPER_TOML, ["sensors.layout_seed=7", *overrides])
    m = WorldModel.from_scenario(sc)
    layout, start = m.sensor_layout(), m.start_pos_m
    alone = plan_candidates(sc, layout, start)
    shared = plan_candidates(sc, layout, start, workers=workers)
    assert len(alone) >= 2
    assert [cycle_plan_to_dict(p) for p in shared] == [cycle_plan_to_dict(p) for p in alone]
    assert cycle_plan_to_dict(plan_fleet(sc, layout, start, workers=workers)) == cycle_plan_to_dict(plan_fleet(sc, layout, start))


def test_tours_flown_in_batches_score_as_flown_in_one(workers):
    """The tour search flies its candidates in one batch per process: each env copy flies as
    it would alone, in the gusts of its place in the whole batch, so the scores (and the tour
    chosen) are those of one batch."""
    import numpy as np

    from fleet_brain.plan_file import tour_to_dict
    from fleet_brain.targets import TargetConfig
    from planning.cycle import pinned_scenario
    from planning.tours import _best_tour, _fly_tours, _plan_tours, _TourFlight, _tspn_tours

    sc = load_scenario(
        PAPER_TOML, ["sensors.layout_seed=7", "uav.count=3", "sensors.count=30", "wind.speed_mps=4", "wind.gust_std_mps=1"]
    )
    m = WorldModel.from_scenario(sc)
    layout, start = m.sensor_layout(), m.start_pos_m
    cfg = TargetConfig(tour="best")
    cands = _plan_tours(m, layout, start, cfg, top=cfg.tour_entries) + _tspn_tours(m, layout, start, cfg, top=2, both_ways=True)
    assert len(cands) >= 4
    pinned = pinned_scenario(sc, layout, start)
    whole = _fly_tours(_TourFlight(pinned, cands, cfg))
    split = np.array_split(np.arange(len(cands)), 3)
    parts = [_fly_tours(_TourFlight(pinned, [cands[i] for i in p], cfg, int(p[0]))) for p in split]
    assert [r for rows in parts for r in rows] == whole
    assert len({r[1] for r in whole}) > 1  # the candidates differ: the comparison means something
    assert tour_to_dict(_best_tour(m, layout, start, cfg, workers)) == tour_to_dict(_best_tour(m, layout, start, cfg))
