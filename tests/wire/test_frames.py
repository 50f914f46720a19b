"""Leaving unread frames out of a sample by their headers (`wire.frames.keep_frames`)."""

from wire import dialect
from wire.frames import keep_frames, new_parser, parse_sample
from wire.signing import Verifier, sign_outgoing

KEY = bytes(range(32))


def _frames(signed: bool) -> tuple[object, list[bytes]]:
    m = dialect.load()
    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    if signed:
        sign_outgoing(mav, KEY, link_id=1)
    msgs = [
        m.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3),
        m.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
        m.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0),
        m.MAVLink_vfr_hud_message(5.0, 5.0, 90, 50, 30.0, 0.0),
        m.MAVLink_statustext_message(6, b"battery failsafe"),
    ]
    return m, [msg.pack(mav) for msg in msgs]


def test_only_the_wanted_frames_are_kept_whole_and_in_order_signed_or_not():
    for signed in (False, True):
        m, frames = _frames(signed)
        wanted = frozenset({m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_STATUSTEXT})
        kept = keep_frames(b"".join(frames), wanted)
        assert kept == (frames[0] + frames[2] + frames[4], 2)
        # what is kept still parses and, signed, still verifies
        msgs, bad = parse_sample(new_parser(m), m, kept[0], Verifier(KEY) if signed else None)
        assert [x.get_type() for x in msgs] == ["HEARTBEAT", "LOCAL_POSITION_NED", "STATUSTEXT"] and bad == 0


def test_a_sample_that_is_no_clean_run_of_frames_is_left_to_the_full_parser():
    m, frames = _frames(True)
    wanted = frozenset({m.MAVLINK_MSG_ID_HEARTBEAT})
    sample = b"".join(frames)
    assert keep_frames(sample[:-1], wanted) is None  # truncated last frame
    assert keep_frames(b"\x00" + sample, wanted) is None  # garbage before a frame
    assert keep_frames(sample[:5], wanted) is None  # a header cut short
    assert keep_frames(frames[0] + bytes([0xFE]) + bytes(20), wanted) is None  # not MAVLink2
    assert keep_frames(b"", wanted) == (b"", 0)
