"""Mutated MAVLink through the world's and the runtime's parsers: nothing escapes, every piece is counted.

The seeded generator (`benchmarks.fuzz.Fuzzer`, reproducible; 10^5 cases in a few seconds) mutates
real, signed frames. The 10^6-sample runs are benchmarks (`lbdsil bench fuzz`, `lbdsil bench flood
--pool fuzz`; docs/performance.md), not tests.
"""

from __future__ import annotations

from benchmarks.fuzz import KEY, Fuzzer, companion_tx
from policy_runtime.process import Pilot, RuntimeProcessConfig
from sil.world import World, WorldConfig
from tests.conftest import ROOT, make_scenario
from wire.frames import Intake
from wire.signing import keep_time

POLICY = str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy")
SAMPLES_PER_PARSER = 55_000  # > 10^5 samples in all, many of them holding several frames


def test_fuzzed_frames_into_the_world_raise_nothing_and_every_piece_is_counted():
    world = World(make_scenario(), WorldConfig(seed=3), airborne=True)
    world.mav.enable_signing(KEY)
    fuzz = Fuzzer(4, seed=20261215)
    accepted = rejected = 0
    for k in range(SAMPLES_PER_PARSER):
        sysid, data = next(fuzz)
        intake = Intake()
        world.receive(sysid - 1, data, intake=intake)  # must not raise, whatever the bytes
        assert data == b"" or intake.accepted or intake.rejected, data.hex()
        accepted += len(intake.accepted)
        rejected += len(intake.rejected)
        if k % 500 == 0:
            world.step()  # time passes: replay windows, failsafes, telemetry
    links = world.mav.links
    assert sum(lk.stats.received for lk in links) == accepted > 1000
    assert sum(lk.stats.bad_frames for lk in links) + world.mav.rejections().total() == rejected > 10_000
    assert world.mav.rejections().replay > 0 and world.mav.rejections().bad_signature > 0
    # still a working vehicle: a clean, fresh command is obeyed
    m = world.mav.m
    tx = companion_tx(m, 1)
    keep_time(tx)  # later than every fuzzed frame: not a replay
    world.receive(0, m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx))
    assert world.fleet.vehicles[0].mode.name == "LAND"


class _Sink:
    def send(self, frame: bytes) -> None:
        pass


def test_fuzzed_telemetry_into_a_runtime_raises_nothing_and_every_sample_is_counted(tmp_path):
    key = tmp_path / "session.key"
    key.write_bytes(KEY)
    key.chmod(0o600)
    pilot = Pilot(RuntimeProcessConfig(policy=POLICY, sysid=1, mavlink_key=str(key)), _Sink(), clock="world")
    world = World(make_scenario(), WorldConfig(seed=4), airborne=True)
    world.mav.enable_signing(KEY)
    # the world's next telemetry (freshly signed), mutated
    fuzz = Fuzzer(1, seed=7, corpus=lambda _: [f for frames in world.step().values() for f in frames])
    names = ("frames_in", "frames_skipped", "bad_frames", "rejected_unsigned", "rejected_bad_signature", "rejected_replay")
    before = sum(pilot.counters[k] for k in names)
    for _ in range(SAMPLES_PER_PARSER):
        _, data = next(fuzz)
        pilot.handle_sample(data)  # must not raise
        pilot.step()
        pilot.poll()
        after = sum(pilot.counters[k] for k in names)
        assert after > before or data == b"", data.hex()  # every sample leaves a trace in the counters
        before = after
    c = pilot.counters
    assert c["frames_in"] > 1000 and c["bad_frames"] > 10_000 and c["rejected_replay"] > 0
    assert c["rejected_bad_signature"] > 0
