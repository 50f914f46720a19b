"""The mission microservice's state machine (sil.mission), without MAVLink: upload, download, partial
lists, clear, the error answers, retries and time-outs, types kept apart, the fence's geometry."""

import numpy as np
import pytest

from sil import mission as ms
from sil.mission import Ack, Count, Item, ItemOut, MissionStore, MissionType, Request, Result, Zones

GCS, OTHER = (255, 190), (254, 1)


def wp(
    seq: int,
    lat_deg: float = 47.4,
    lon_deg: float = 8.5,
    alt_m: float = 30.0,
    command: int = ms.NAV_WAYPOINT,
    frame: int = 6,
    mission_type: int = MissionType.MISSION,
    param1: float = 0.0,
) -> Item:
    return Item(
        seq, frame, command, 1, param1, 0.0, 0.0, 0.0, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), alt_m, mission_type
    )


def upload(store: MissionStore, items: list[Item], kind: int = MissionType.MISSION, now_s: float = 0.0) -> list:
    """Answer every request in turn; returns everything the store said."""
    said = store.count(kind, len(items), GCS, now_s)
    log = list(said)
    for _ in range(len(items) + 1):
        reqs = [o for o in said if isinstance(o, Request)]
        if not reqs:
            break
        said = store.item(items[reqs[0].seq], GCS, now_s)
        log += said
    return log


def test_upload_requests_every_item_in_order_then_acks_and_the_list_takes_effect():
    store = MissionStore()
    items = [wp(k) for k in range(4)]
    log = upload(store, items)
    assert [o.seq for o in log if isinstance(o, Request)] == [0, 1, 2, 3]
    assert log[-1] == Ack(MissionType.MISSION, Result.ACCEPTED, GCS)
    assert store.lists[MissionType.MISSION] == items and store.changed == {MissionType.MISSION}
    assert store.request_list(MissionType.MISSION, GCS) == [Count(MissionType.MISSION, 4, GCS)]
    assert store.request(MissionType.MISSION, 2, GCS) == [ItemOut(items[2], GCS)]
    assert store.request(MissionType.MISSION, 4, GCS)[0].result == Result.INVALID_SEQUENCE
    assert [o.item.seq for o in store.request_partial(MissionType.MISSION, 1, 2, GCS)] == [1, 2]
    assert [o.item.seq for o in store.request_partial(MissionType.MISSION, 2, -1, GCS)] == [2, 3]
    assert store.request_partial(MissionType.MISSION, 3, 1, GCS)[0].result == Result.INVALID_SEQUENCE


def test_types_are_kept_apart_and_cleared_apart():
    store = MissionStore()
    upload(store, [wp(k) for k in range(3)])
    fence = [wp(0, command=ms.FENCE_CIRCLE_EXCLUSION, mission_type=MissionType.FENCE, param1=20.0)]
    rally = [wp(k, command=ms.RALLY_POINT, mission_type=MissionType.RALLY) for k in range(2)]
    upload(store, fence, MissionType.FENCE)
    upload(store, rally, MissionType.RALLY)
    assert [len(store.lists[t]) for t in MissionType] == [3, 1, 2]
    assert store.clear(MissionType.FENCE, GCS) == [Ack(MissionType.FENCE, Result.ACCEPTED, GCS)]
    assert [len(store.lists[t]) for t in MissionType] == [3, 0, 2]
    assert store.count(MissionType.RALLY, 0, GCS, 0.0) == [Ack(MissionType.RALLY, Result.ACCEPTED, GCS)]  # empty = clear
    assert [len(store.lists[t]) for t in MissionType] == [3, 0, 0]
    store.clear(255, GCS)  # MAV_MISSION_TYPE_ALL
    assert all(not store.lists[t] for t in MissionType)
    assert store.count(7, 1, GCS, 0.0)[0].result == Result.UNSUPPORTED


@pytest.mark.parametrize(
    "bad, result",
    [
        (wp(1, frame=1), Result.UNSUPPORTED_FRAME),  # MAV_FRAME_LOCAL_NED
        (wp(1, command=31), Result.UNSUPPORTED),  # NAV_LOITER_TO_ALT: not emulated
        (wp(1, lat_deg=95.0), Result.INVALID_PARAM5_X),
        (wp(1, alt_m=float("nan")), Result.INVALID_PARAM7),
    ],
)
def test_a_bad_item_ends_the_upload_with_the_spec_error_and_the_old_list_stays(bad, result):
    store = MissionStore()
    upload(store, [wp(0), wp(1)])
    store.changed.clear()
    store.count(MissionType.MISSION, 3, GCS, 0.0)
    store.item(wp(0), GCS, 0.0)
    (ack,) = store.item(bad, GCS, 0.0)
    assert ack.result == result and ack.reason
    assert len(store.lists[MissionType.MISSION]) == 2 and not store.changed and not store.uploads
    assert store.item(wp(2), GCS, 0.0)[0].result == Result.ERROR  # no upload in progress any more


def test_no_space_sequence_errors_duplicates_and_another_station():
    store = MissionStore()
    (ack,) = store.count(MissionType.RALLY, ms.CAPACITY[MissionType.RALLY] + 1, GCS, 0.0)
    assert ack.result == Result.NO_SPACE
    store.count(MissionType.MISSION, 3, GCS, 0.0)
    assert store.item(wp(0), GCS, 0.0) == [Request(MissionType.MISSION, 1, GCS)]
    assert store.item(wp(0), GCS, 0.0) == []  # a copy of the last item: ignored
    wrong = store.item(wp(2), GCS, 0.0)
    assert wrong[0].result == Result.INVALID_SEQUENCE and wrong[1:] == [Request(MissionType.MISSION, 1, GCS)]
    assert store.count(MissionType.MISSION, 2, OTHER, 0.0)[0].result == Result.DENIED  # one station at a time
    assert store.item(wp(1), OTHER, 0.0)[0].result == Result.ERROR
    assert store.item(wp(1), GCS, 0.0) == [Request(MissionType.MISSION, 2, GCS)]  # the first one goes on
    assert store.count(MissionType.MISSION, 2, GCS, 0.0) == [Request(MissionType.MISSION, 0, GCS)]  # a new COUNT restarts


def test_the_vehicle_re_requests_then_cancels_and_a_gcs_ack_cancels():
    store = MissionStore()
    store.count(MissionType.MISSION, 2, GCS, 0.0)
    assert store.tick(ms.RETRY_S - 0.1) == []
    requests = [store.tick(ms.RETRY_S * k) for k in range(1, ms.MAX_RETRIES + 1)]
    assert requests == [[Request(MissionType.MISSION, 0, GCS)]] * ms.MAX_RETRIES
    (ack,) = store.tick(ms.RETRY_S * (ms.MAX_RETRIES + 1))
    assert ack.result == Result.OPERATION_CANCELLED and not store.uploads
    store.count(MissionType.FENCE, 1, GCS, 0.0)
    assert store.ack(MissionType.FENCE, Result.OPERATION_CANCELLED, GCS) == [] and not store.uploads


def test_partial_write_replaces_only_its_items():
    store = MissionStore()
    upload(store, [wp(k, alt_m=10.0 + k) for k in range(4)])
    assert store.write_partial(MissionType.MISSION, 1, 2, GCS, 0.0) == [Request(MissionType.MISSION, 1, GCS)]
    assert store.item(wp(1, alt_m=99.0), GCS, 0.0) == [Request(MissionType.MISSION, 2, GCS)]
    assert store.item(wp(2, alt_m=98.0), GCS, 0.0) == [Ack(MissionType.MISSION, Result.ACCEPTED, GCS)]
    assert [it.z for it in store.lists[MissionType.MISSION]] == [10.0, 99.0, 98.0, 13.0]
    assert store.write_partial(MissionType.MISSION, 2, 9, GCS, 0.0)[0].result == Result.INVALID_SEQUENCE


def test_fence_lists_are_checked_whole_and_fence_geometry_follows_ardupilot():
    store = MissionStore()
    tri = [wp(k, command=ms.FENCE_POLYGON_INCLUSION, mission_type=MissionType.FENCE, param1=3.0) for k in range(2)]
    log = upload(store, tri, MissionType.FENCE)
    assert log[-1].result == Result.INVALID and "incomplete" in log[-1].reason  # 2 of 3 vertices
    (ack,) = MissionStore().item(wp(0), GCS, 0.0)
    assert ack.result == Result.ERROR
    two = MissionStore()
    two.count(MissionType.FENCE, 1, GCS, 0.0)
    bad = wp(0, command=ms.FENCE_POLYGON_INCLUSION, mission_type=MissionType.FENCE, param1=2.0)
    assert two.item(bad, GCS, 0.0)[0].result == Result.INVALID_PARAM1

    square = np.array([[-100.0, -100.0], [100.0, -100.0], [100.0, 100.0], [-100.0, 100.0]])
    zones = Zones(include_polygons=(square,), exclude_circles=((50.0, 50.0, 20.0),))
    assert zones.violation(np.array([0.0, 0.0])) == ""
    assert "inclusion polygon" in zones.violation(np.array([150.0, 0.0]))
    assert "exclusion circle" in zones.violation(np.array([55.0, 45.0]))
    # from items: lat/lon through the caller's projection (here degrees x 1000 = metres)
    items = [
        wp(k, lat_deg=y / 1000, lon_deg=x / 1000, command=ms.FENCE_POLYGON_EXCLUSION, mission_type=MissionType.FENCE, param1=4.0)
        for k, (x, y) in enumerate(square)
    ]
    z = Zones.from_items(items, lambda lat, lon: (lon * 1000, lat * 1000))
    assert "exclusion polygon" in z.violation(np.array([0.0, 0.0])) and z.violation(np.array([200.0, 0.0])) == ""


def test_the_numbers_are_the_dialects():
    from wire import dialect

    m = dialect.load()
    assert all(getattr(m, f"MAV_MISSION_{r.name}") == r for r in Result)
    assert all(getattr(m, f"MAV_MISSION_TYPE_{t.name}") == t for t in MissionType)
    assert (m.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, m.MAV_CMD_NAV_RALLY_POINT, m.MAV_CMD_DO_CHANGE_SPEED) == (
        ms.FENCE_CIRCLE_EXCLUSION,
        ms.RALLY_POINT,
        ms.DO_CHANGE_SPEED,
    )
    assert {
        m.MAV_FRAME_GLOBAL,
        m.MAV_FRAME_GLOBAL_INT,
        m.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        m.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    } == set(ms.GLOBAL_FRAMES)
