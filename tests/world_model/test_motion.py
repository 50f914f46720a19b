"""The ArduCopter-like motion model (`world_model.motion`): its limits, and its track against what a
real ArduCopter SITL flew for the same waypoints (recorded by docs/results/arducopter_track.py)."""

import json
import math

import numpy as np
import pytest

from tests.conftest import ROOT
from world_model.motion import MotionConfig, ShapedMotion, braking_speed, guided_lead_m

TRACKS = ROOT / "docs" / "results" / "tracks"
SHAPED = MotionConfig(model="arducopter")


def test_the_braking_curve_is_linear_near_the_target_and_a_square_root_beyond_and_meets_smoothly():
    k, a = 1.0, 1.25
    linear_m = a / k**2
    assert braking_speed(np.array([0.0, 0.5 * linear_m]), k, a).tolist() == [0.0, 0.5 * linear_m * k]
    far = 10.0
    assert float(braking_speed(np.array(far), k, a)) == pytest.approx(math.sqrt(2 * a * (far - linear_m / 2)))
    eps = 1e-6  # value and slope agree where the pieces meet
    below, at, above = braking_speed(np.array([linear_m - eps, linear_m, linear_m + eps]), k, a)
    assert above - at == pytest.approx(at - below, rel=1e-3) and at == pytest.approx(k * linear_m)


def test_a_straight_leg_respects_speed_acceleration_and_jerk_and_stops_on_the_target():
    cfg = MotionConfig(model="arducopter", substep_s=0.01)
    m = ShapedMotion(cfg, np.zeros((1, 2)))
    target, v, h = np.array([[100.0, 0.0]]), 5.0, 0.01
    vel, acc = [], []
    for _ in range(4000):
        m.step(target, v, h)
        vel.append(m.vel_mps[0].copy())
        acc.append(m.acc_mps2[0].copy())
    speed, acc = np.hypot(*np.array(vel).T), np.array(acc)
    assert speed.max() <= v * 1.06  # the velocity loop overshoots the cruise a little, as ArduCopter's
    assert np.hypot(*acc.T).max() <= cfg.accel_mps2 + 1e-9
    assert np.hypot(*np.diff(acc, axis=0).T).max() <= cfg.jerk_mps3 * h + 1e-9
    assert abs(m.pos_m[0, 0] - 100.0) < 0.05 and speed[-1] < 0.01 and abs(m.pos_m[0, 1]) < 1e-9
    reached = int(np.argmax(np.hypot(*(np.cumsum(np.array(vel), axis=0) * h - target[0]).T) < 2.0))
    assert 100.0 / v + 1.0 < reached * h < 100.0 / v + 6.0  # slower than a kinematic point by its turns at the ends


def _replay(doc: dict, cfg: MotionConfig | None) -> tuple[float, int]:
    """RMS distance (m) between the recorded ArduCopter track and the model flying the same route with
    the same rule (next waypoint within accept_m), sampled at the same times; None: kinematic."""
    route, dt, v = np.array(doc["route_m"]), float(doc["dt_s"]), float(doc["wpnav_speed_mps"])
    motion = ShapedMotion(cfg, np.zeros(2)) if cfg is not None else None
    p, i, out = np.zeros(2), 0, []
    for _ in doc["t_s"]:
        target = route[min(i, len(route) - 1)]
        if motion is not None:
            p = motion.step(target, v, dt).copy()
        else:
            d = target - p
            dist = float(np.hypot(*d))
            p = target.copy() if dist <= v * dt else p + d / dist * v * dt
        out.append(p)
        if i < len(route) and np.hypot(*(p - route[i])) <= doc["accept_m"]:
            i += 1
    err = np.array(out) - np.array(doc["pos_m"])
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), i


@pytest.mark.parametrize("name", ["route", "short"])
def test_the_model_flies_a_recorded_arducopter_track_within_two_metres_rms(name):
    """docs/results/tracks/arducopter-<name>.json: ArduCopter 4.7.0-dev SITL, WPNAV_SPEED 5.3 m/s, the
    next waypoint sent within 2 m of the last (~600 m each; "short" has legs of 15-60 m). The
    kinematic model, the deliberate contrast, is tens of metres off: it never brakes."""
    doc = json.loads((TRACKS / f"arducopter-{name}.json").read_text())
    rms_m, reached = _replay(doc, SHAPED)
    assert rms_m < 2.0, rms_m
    assert reached >= len(doc["route_m"]) - 1
    kinematic_m, _ = _replay(doc, None)
    assert kinematic_m > 20.0


def test_bad_motion_settings_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="dynamics.model = 'jerky'"):
        MotionConfig(model="jerky").validate()
    with pytest.raises(ValueError, match=r"dynamics.accel_mps2 = -1.0"):
        MotionConfig(accel_mps2=-1.0).validate()
    with pytest.raises(ValueError, match=r"dynamics.brake_fraction = 1.5"):
        MotionConfig(brake_fraction=1.5).validate()
    m = ShapedMotion(SHAPED, np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"target_m has shape \(2,\), the vehicles \(2, 2\)"):
        m.step(np.zeros(2), 5.0, 0.1)
    with pytest.raises(ValueError, match="dt_s = nan"):
        m.step(np.zeros((2, 2)), 5.0, float("nan"))


def test_the_guided_lead_is_the_braking_distance_plus_a_slot():
    assert guided_lead_m(5.0, 1.0, 2.5) == pytest.approx(5.0 + 25.0 / 5.0)


def test_the_env_flies_its_moves_with_the_arducopter_model():
    """dynamics.model = "arducopter" in the batched env: a UAV accelerates out of the hover, cruises
    at v along its moves (each a guided target carried the braking lead further), slows in a turn and
    brakes to a stop on hold; eq. (4) is charged at the slot's mean airspeed."""
    from tests.conftest import make_scenario
    from world_model import BatchedEnv
    from world_model.physics import propulsion_power_w

    sc = make_scenario(
        "uav.count=1",
        "uav.start_positions_m=[[300.0, 0.0]]",
        "actions.allow_hold=true",
        "dynamics.model=arducopter",
        "uav.rx_energy_per_update_j=0.0",
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    track, energy = [env.world.uav_pos_m[0, 0].copy()], []
    for a in [2] * 30 + [0] * 30 + [8] * 15:  # east, then north, then hold
        e0 = env.world.uav_energy_j[0, 0]
        env.step(np.array([[a]]))
        track.append(env.world.uav_pos_m[0, 0].copy())
        energy.append((e0 - env.world.uav_energy_j[0, 0], env.shaped.mean_airspeed_mps[0, 0]))
    step = np.linalg.norm(np.diff(np.array(track), axis=0), axis=1)
    assert step[0] < 2.5  # from rest: ~1.2 m in the first second
    assert (step <= 5.0 * 1.02).all()  # never much above the cruise speed (a turn's correction)
    assert step[10:30] == pytest.approx(np.full(20, 5.0), abs=0.05)  # cruising east
    assert step[30:35].min() < 4.5  # the turn north costs speed
    assert step[45:60] == pytest.approx(np.full(15, 5.0), abs=0.05)  # cruising north
    assert step[-3:].max() < 0.05  # stopped on hold
    assert track[60][0] - track[30][0] < 20.0  # the turn's overshoot east is bounded
    for used_j, air in energy:
        assert used_j == pytest.approx(float(propulsion_power_w(air, sc.rotor)) * sc.time.slot_s)
    assert energy[20][1] == pytest.approx(5.0, abs=0.05) and energy[-1][1] < 0.05
