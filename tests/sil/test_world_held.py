"""What a lockstep world does while a slot waits: it believes a runtime's re-planning claim only
while that runtime's status is fresh, and its vehicles beat without touching the impairments' draws."""

import time

from wire.link import LinkConfig


def test_only_a_fresh_status_of_a_runtime_still_running_claims_a_re_plan():
    """The world's answer to the clock (`WorldServer._replanning`): a runtime that said it re-plans
    and then died (its last status grows old) or stopped holds no slot up."""
    from types import SimpleNamespace

    from sil.world_process import REPLAN_CLAIM_FRESH_S, WorldServer
    from wire.messages import RuntimeReport

    now = time.monotonic()
    server = SimpleNamespace(
        _read_runtime_status=lambda: None,
        runtime_status={
            1: RuntimeReport("mission", 10, replanning=True),
            2: RuntimeReport("mission", 10, replanning=True),
            3: RuntimeReport("stopped", 10, replanning=True),
            4: RuntimeReport("mission", 10, replanning=False),
        },
        runtime_heard={1: now, 2: now - REPLAN_CLAIM_FRESH_S - 0.5, 3: now, 4: now},
    )
    assert WorldServer._replanning(server) == frozenset({0})  # vehicle indices: sysid 1 alone


def test_a_held_heartbeat_goes_out_unimpaired_and_leaves_the_impairments_draws_alone():
    """`Outbox.beat` (the heartbeats of a held lockstep slot): published at once, recorded, never
    dropped, and the loss draws of the slots' frames stay those of a run without it."""
    from types import SimpleNamespace

    from sil.outbox import Outbox
    from sil.recordings import TlogWriter
    from sil.world_counters import WorldCounters

    def outbox():
        sent = []
        link = SimpleNamespace(cfg=LinkConfig(), publish=lambda key, payload: sent.append((key, payload)))
        return Outbox(link, TlogWriter("", time.time()), None, WorldCounters(), drop_rate=0.5, seed=3), sent

    frames = [bytes([0xFD, i]) * 8 for i in range(40)]  # (opaque bytes: the outbox does not parse them)
    plain, plain_sent = outbox()
    held, held_sent = outbox()
    for i, f in enumerate(frames):
        if i % 7 == 0:
            for _ in range(3):
                held.beat(0, b"beat", 1.0)
        plain.queue(0, f, 1.0)
        held.queue(0, f, 1.0)
        plain.commit()
        held.commit()
    beats = [p for _, p in held_sent if p == b"beat"]
    assert len(beats) == 18 and held.counters.dropped == plain.counters.dropped > 0
    assert [p for _, p in held_sent if p != b"beat"] == [p for _, p in plain_sent]
    assert {k for k, _ in held_sent} == {LinkConfig().vehicle_out(1)}
