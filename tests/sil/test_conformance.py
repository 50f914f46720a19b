"""MAVLink conformance of the emulated autopilots, with a pymavlink ground station against `World`
in-process: sequence numbers, one COMMAND_ACK per command, the mission microservice (upload,
download, clear, partial lists, errors, vehicle-side retries), parameters, and AUTO flying an
uploaded mission with MISSION_CURRENT / MISSION_ITEM_REACHED, fenced by an uploaded fence."""

import itertools
import math

import numpy as np
import pytest

from sil.autopilot import Mode
from sil.world import World, WorldConfig
from tests.conftest import make_scenario
from wire import dialect

MISSION, FENCE, RALLY = 0, 1, 2


class Gcs:
    """A pymavlink ground station (system 255, component 190) wired straight to a `World`; every frame
    a vehicle sends, replies and telemetry, is kept in the order the vehicle sent it."""

    def __init__(self, world: World):
        self.world, self.m = world, dialect.load()
        self.tx = self.m.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = self.m.MAVLink(None)
        self.heard: dict[int, list] = {u: [] for u in range(world.model.n_uav)}

    def _parse(self, u: int, frames: list[bytes]) -> list:
        msgs = [msg for f in frames for msg in (self.rx.parse_buffer(f) or [])]
        assert all(msg.get_srcSystem() == u + 1 for msg in msgs)
        self.heard[u] += msgs
        return msgs

    def send(self, msg, u: int = 0) -> list:
        return [x for x in self._parse(u, self.world.receive(u, msg.pack(self.tx)))]

    def step(self, n: int = 1) -> dict[int, list]:
        got: dict[int, list] = {u: [] for u in self.heard}
        for _ in range(n):
            for u, frames in self.world.step().items():
                got[u] += self._parse(u, frames)
        return got

    def command(self, cmd: int, *params: float, u: int = 0) -> list:
        p = list(params) + [0.0] * (7 - len(params))
        return self.send(self.m.MAVLink_command_long_message(u + 1, 1, cmd, 0, *p), u)

    def item(
        self,
        seq: int,
        command: int,
        lat: float = 0.0,
        lon: float = 0.0,
        alt: float = 0.0,
        kind: int = MISSION,
        frame: int | None = None,
        param1: float = 0.0,
        u: int = 0,
    ) -> list:
        m = self.m
        frame = m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if frame is None else frame
        return self.send(
            m.MAVLink_mission_item_int_message(
                u + 1, 1, seq, frame, command, 0, 1, param1, 0, 0, 0, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, kind
            ),
            u,
        )

    def upload(self, items: list[tuple], kind: int = MISSION, u: int = 0):
        """MISSION_COUNT, then each item the vehicle asks for; returns the final MISSION_ACK."""
        said = self.send(self.m.MAVLink_mission_count_message(u + 1, 1, len(items), kind), u)
        for _ in range(len(items) + 1):
            req = [x for x in said if x.get_type() == "MISSION_REQUEST_INT"]
            if not req:
                break
            assert req[0].mission_type == kind and (req[0].target_system, req[0].target_component) == (255, 190)
            command, lat, lon, alt, *rest = items[req[0].seq]
            said = self.item(req[0].seq, command, lat, lon, alt, kind, param1=rest[0] if rest else 0.0, u=u)
        (ack,) = [x for x in said if x.get_type() == "MISSION_ACK"]
        return ack

    def download(self, kind: int = MISSION, u: int = 0) -> list:
        (count,) = self.send(self.m.MAVLink_mission_request_list_message(u + 1, 1, kind), u)
        assert count.get_type() == "MISSION_COUNT" and count.mission_type == kind
        items = [self.send(self.m.MAVLink_mission_request_int_message(u + 1, 1, k, kind), u)[0] for k in range(count.count)]
        assert self.send(self.m.MAVLink_mission_ack_message(u + 1, 1, 0, kind), u) == []
        return items


@pytest.fixture
def gcs():
    world = World(make_scenario(), WorldConfig(substeps=10))
    return Gcs(world)


def geodetic(gcs: Gcs, x_east_m: float, y_north_m: float) -> tuple[float, float]:
    return gcs.world.mav.home.to_geodetic(x_east_m, y_north_m)


def test_sequence_numbers_increment_per_vehicle_and_every_command_gets_exactly_one_ack(gcs):
    m = gcs.m
    commands = [
        (m.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED),
        (m.MAV_CMD_COMPONENT_ARM_DISARM, 1),
        (m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20),
        (m.MAV_CMD_MISSION_START,),
        (m.MAV_CMD_DO_SET_MISSION_CURRENT, 3),
        (m.MAV_CMD_DO_FENCE_ENABLE, 7),
        (m.MAV_CMD_DO_SET_MODE, 1, 99),
        (m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
        (31337,),
        (m.MAV_CMD_DO_SET_HOME,),
        (m.MAV_CMD_DO_CHANGE_SPEED, 1, math.nan),
        (m.MAV_CMD_CONDITION_YAW, math.inf),
        (m.MAV_CMD_DO_SET_MODE, 1, Mode.AUTO),
    ]
    for u in (0, 1):
        for c in commands:
            replies = gcs.command(*c, u=u)
            acks = [x for x in replies if x.get_type() == "COMMAND_ACK"]
            assert len(acks) == 1 and acks[0].command == c[0] and acks[0].target_system == 255, (c, replies)
        cmd_int = m.MAVLink_command_int_message(u + 1, 1, 0, m.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, math.nan, 0, 0, math.nan)
        assert [x.get_type() for x in gcs.send(cmd_int, u)].count("COMMAND_ACK") == 1
        gcs.upload([(16, 0, 0, 0), (16, *geodetic(gcs, 10, 10), 20)], u=u)
        gcs.download(u=u)
    gcs.step(25)
    for u in (0, 1, 2):
        seqs = [x.get_seq() for x in gcs.heard[u]]
        assert len(seqs) > 50 and all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs)), seqs[:20]


def test_upload_download_clear_partial_lists_and_types_apart(gcs):
    m = gcs.m
    lat, lon = geodetic(gcs, 40.0, 30.0)
    mission = [(16, 0.0, 0.0, 0.0), (22, 0.0, 0.0, 25.0), (16, lat, lon, 30.0), (20, 0.0, 0.0, 0.0)]
    assert gcs.upload(mission).type == m.MAV_MISSION_ACCEPTED
    got = gcs.download()
    assert [(x.seq, x.command, x.mission_type) for x in got] == [(k, c[0], MISSION) for k, c in enumerate(mission)]
    assert got[2].x == int(round(lat * 1e7)) and got[2].z == 30.0 and got[2].get_type() == "MISSION_ITEM_INT"
    legacy = gcs.send(m.MAVLink_mission_request_message(1, 1, 2, MISSION))[0]  # MISSION_REQUEST: float lat/lon
    assert legacy.get_type() == "MISSION_ITEM" and legacy.x == pytest.approx(lat, abs=1e-5)  # float32
    assert gcs.download(FENCE) == [] and gcs.download(RALLY) == []  # other lists: their own
    part = gcs.send(m.MAVLink_mission_request_partial_list_message(1, 1, 1, 2, MISSION))
    assert [(x.get_type(), x.seq) for x in part] == [("MISSION_ITEM_INT", 1), ("MISSION_ITEM_INT", 2)]
    (req,) = gcs.send(m.MAVLink_mission_write_partial_list_message(1, 1, 2, 2, MISSION))
    assert req.get_type() == "MISSION_REQUEST_INT" and req.seq == 2
    (ack,) = gcs.item(2, 16, lat, lon, 45.0)
    assert ack.type == m.MAV_MISSION_ACCEPTED and [x.z for x in gcs.download()] == [0.0, 25.0, 45.0, 0.0]
    fence = [(5003, *geodetic(gcs, 0, 0), 0.0, 300.0)]
    assert gcs.upload(fence, FENCE).type == m.MAV_MISSION_ACCEPTED
    rally = [(5100, *geodetic(gcs, 5, 5), 80.0)]
    assert gcs.upload(rally, RALLY).type == m.MAV_MISSION_ACCEPTED
    assert [len(gcs.download(k)) for k in (MISSION, FENCE, RALLY)] == [4, 1, 1]
    (ack,) = gcs.send(m.MAVLink_mission_clear_all_message(1, 1, FENCE))
    assert ack.get_type() == "MISSION_ACK" and ack.type == 0 and ack.mission_type == FENCE
    assert [len(gcs.download(k)) for k in (MISSION, FENCE, RALLY)] == [4, 0, 1]
    gcs.send(m.MAVLink_mission_clear_all_message(1, 1, MISSION))
    assert gcs.download() == [] and len(gcs.download(RALLY)) == 1
    v = gcs.world.fleet.vehicles[0]
    assert v.tuning.zones.empty and len(v.tuning.rally_xy) == 1 and not v.mission


def test_mission_errors_are_answered_with_the_spec_results(gcs):
    m = gcs.m
    (ack, txt) = gcs.send(m.MAVLink_mission_count_message(1, 1, 10_000, MISSION))
    assert ack.type == m.MAV_MISSION_NO_SPACE and txt.get_type() == "STATUSTEXT"
    gcs.send(m.MAVLink_mission_count_message(1, 1, 3, MISSION))
    gcs.item(0, 16)
    (ack, _, again) = gcs.item(2, 16, *geodetic(gcs, 1, 1), 10)
    assert ack.type == m.MAV_MISSION_INVALID_SEQUENCE and (again.get_type(), again.seq) == ("MISSION_REQUEST_INT", 1)
    (ack, _) = gcs.item(1, 16, *geodetic(gcs, 1, 1), 10, frame=m.MAV_FRAME_LOCAL_NED)
    assert ack.type == m.MAV_MISSION_UNSUPPORTED_FRAME
    gcs.send(m.MAVLink_mission_count_message(1, 1, 2, MISSION))
    gcs.item(0, 16)
    (ack, _) = gcs.item(1, m.MAV_CMD_DO_SET_SERVO)
    assert ack.type == m.MAV_MISSION_UNSUPPORTED
    gcs.send(m.MAVLink_mission_count_message(1, 1, 2, MISSION))
    gcs.item(0, 16)
    (ack, _) = gcs.item(1, 16, *geodetic(gcs, 1, 1), 400.0, frame=m.MAV_FRAME_GLOBAL_INT)  # 400 m AMSL: underground
    assert ack.type == m.MAV_MISSION_INVALID_PARAM7
    (ack, _) = gcs.send(m.MAVLink_mission_request_int_message(1, 1, 5, MISSION))
    assert ack.type == m.MAV_MISSION_INVALID_SEQUENCE
    (ack, _) = gcs.send(m.MAVLink_mission_count_message(1, 1, 1, 9))
    assert ack.type == m.MAV_MISSION_UNSUPPORTED
    # the vehicle asks again for an item that does not come, then gives up (simulated time)
    (_req,) = gcs.send(m.MAVLink_mission_count_message(1, 1, 2, RALLY))
    asked, acks = [], []
    for _ in range(150):
        got = gcs.step()[0]
        asked += [x.seq for x in got if x.get_type() == "MISSION_REQUEST_INT"]
        acks += [x for x in got if x.get_type() == "MISSION_ACK"]
        if acks:
            break
    assert asked == [0] * 5 and acks[0].type == m.MAV_MISSION_OPERATION_CANCELLED and acks[0].mission_type == RALLY
    assert gcs.download() == [] and gcs.download(RALLY) == []  # nothing half-uploaded


def test_params_set_take_effect_echo_and_read_only_ones_are_refused(gcs):
    m = gcs.m

    def set_(name: str, value: float, u: int = 0):
        return gcs.send(m.MAVLink_param_set_message(u + 1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32), u)

    (p,) = set_("WPNAV_SPEED", 600.0)
    assert (p.param_id, p.param_value, p.param_count, p.param_type) == ("WPNAV_SPEED", 600.0, 10, m.MAV_PARAM_TYPE_REAL32)
    (p,) = gcs.send(m.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1))
    assert p.param_value == 600.0  # kept for the session
    (p,) = gcs.send(m.MAVLink_param_request_read_message(2, 1, b"WPNAV_SPEED", -1), 1)
    assert p.param_value == 500.0  # each autopilot has its own
    p, txt = set_("LBD_RADIUS", 10.0)
    assert p.param_value == 250.0 and "read-only" in txt.text
    p, txt = set_("BATT_CAPACITY_J", 1.0)
    assert p.param_value == gcs.world.scenario.uav.capacity_j and "read-only" in txt.text
    p, txt = set_("FENCE_ALT_MAX", 10.0)  # below H
    assert p.param_value == 120.0 and "FENCE_ALT_MAX" in txt.text
    (txt,) = set_("NO_SUCH", 1.0)
    assert "unknown parameter" in txt.text
    # ArduCopter's integer parameters are typed as it types them; MAV_SYSID is the vehicle's place in the fleet
    (p,) = gcs.send(m.MAVLink_param_request_read_message(2, 1, b"MAV_SYSID", -1), 1)
    assert (p.param_value, p.param_type) == (2.0, m.MAV_PARAM_TYPE_INT16)
    (p,) = gcs.send(m.MAVLink_param_request_read_message(1, 1, b"RTL_ALT", -1))
    assert p.param_type == m.MAV_PARAM_TYPE_INT32
    p, txt = set_("MAV_SYSID", 7.0)
    assert p.param_value == 1.0 and "read-only" in txt.text
    v, t = gcs.world.fleet.vehicles[0], gcs.world.fleet.vehicles[0].tuning
    for name, value in (
        ("RTL_ALT", 9000.0),
        ("BATT_LOW_PCT", 30.0),
        ("FENCE_RADIUS", 300.0),
        ("FENCE_ALT_MAX", 150.0),
        ("FS_COMP_TIMEOUT", 2.0),
        ("FENCE_ENABLE", 0.0),
    ):
        (p,) = set_(name, value)
        assert p.param_value == value
    assert (t.rtl_alt_m, t.failsafe_fraction, t.fence_radius_m, t.alt_max_m, t.companion_timeout_s, t.fence_enable) == (
        90.0,
        0.3,
        300.0,
        150.0,
        2.0,
        False,
    )
    params = gcs.send(m.MAVLink_param_request_list_message(1, 1))
    assert [x.param_index for x in params] == list(range(10)) and params[1].param_value == 9000.0
    # they take effect: FENCE_RADIUS 300 m refuses a target 400 m out, BATT_LOW_PCT the failsafe, RTL_ALT its height
    gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED)
    gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    gcs.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20)
    gcs.step(90)
    assert v.alt_m == 20.0
    lat, lon = geodetic(gcs, 0.0, 400.0)
    ack, txt = gcs.command(m.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, lat, lon, 0.0)
    assert ack.result == m.MAV_RESULT_FAILED and "outside the flight area" in txt.text
    set_("BATT_LOW_PCT", 70.0)  # above the 60 % the vehicles start with: the failsafe's RTL
    got = gcs.step(10)[0]
    assert v.mode == Mode.RTL and any("battery failsafe" in getattr(x, "text", "") for x in got)
    gcs.step(290)  # 70 m at 2.5 m/s
    assert v.alt_m == 90.0  # RTL_ALT


def test_auto_flies_an_uploaded_mission_at_wpnav_speed_and_reports_its_progress(gcs):
    m, world = gcs.m, gcs.world
    v = world.fleet.vehicles[0]
    start = world.pos[0].copy()
    legs = [start + d for d in ([0.0, 60.0], [60.0, 60.0], [60.0, 0.0])]
    mission = (
        [(16, 0.0, 0.0, 0.0), (22, 0.0, 0.0, 30.0)]
        + [(16, *geodetic(gcs, *xy), 30.0) for xy in legs[:2]]
        + [(21, *geodetic(gcs, *legs[2]), 0.0)]
    )
    assert gcs.upload(mission).type == m.MAV_MISSION_ACCEPTED
    (ack,) = [x for x in gcs.command(m.MAV_CMD_MISSION_START) if x.get_type() == "COMMAND_ACK"]
    assert ack.result == m.MAV_RESULT_ACCEPTED and v.mode == Mode.AUTO and not v.armed  # disarmed: AUTO, waiting
    assert gcs.send(m.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 600.0, 9))[0].param_value == 600.0
    gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED)
    gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    (ack,) = gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.AUTO)
    assert ack.result == m.MAV_RESULT_ACCEPTED and v.mode == Mode.AUTO
    reached, current, speeds, texts = [], [], [], []
    for _ in range(1200):
        for x in gcs.step()[0]:
            t = x.get_type()
            if t == "MISSION_ITEM_REACHED":
                reached.append(x.seq)
            elif t == "MISSION_CURRENT":
                current.append((x.seq, x.total, x.mission_state))
            elif t == "STATUSTEXT":
                texts.append(x.text)
        speeds.append(v.speed_mps)
        if not v.armed:
            break
    assert reached == [1, 2, 3, 4] and not v.armed and v.alt_m == 0.0
    assert world.pos[0] == pytest.approx(legs[2], abs=0.02)  # degE7: about a centimetre
    assert max(speeds) == pytest.approx(6.0)  # WPNAV_SPEED 600 cm/s
    assert [c[0] for c in current][:1] == [1] and {c[1] for c in current} == {5}
    assert current[-1][2] == m.MISSION_STATE_COMPLETE and "mission complete" in texts
    assert v.mode == Mode.AUTO
    # MISSION_SET_CURRENT and the command form, answered with MISSION_CURRENT / an ACK
    (cur,) = gcs.send(m.MAVLink_mission_set_current_message(1, 1, 2))
    assert cur.get_type() == "MISSION_CURRENT" and cur.seq == 2
    ack, txt = gcs.command(m.MAV_CMD_DO_SET_MISSION_CURRENT, 9)
    assert ack.result == m.MAV_RESULT_DENIED and "no item 9" in txt.text  # a bad parameter, as ArduCopter says


def test_auto_on_the_ground_needs_a_takeoff_and_an_uploaded_fence_fences(gcs):
    m, world = gcs.m, gcs.world
    v = world.fleet.vehicles[0]
    gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED)
    gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack, txt = gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.AUTO)
    assert ack.result == m.MAV_RESULT_FAILED and "no mission" in txt.text  # armed: AUTO needs a mission
    gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    start = world.pos[0].copy()
    inside, blocked = start + [0.0, 50.0], start + [0.0, 150.0]
    gcs.upload([(16, 0.0, 0.0, 0.0), (16, *geodetic(gcs, *inside), 30.0)])
    gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED)
    gcs.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack, txt = gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.AUTO)
    assert ack.result == m.MAV_RESULT_FAILED and "missing takeoff" in txt.text
    # an exclusion circle of 30 m around `blocked` and an inclusion polygon around the start
    square = [start + d for d in ([-120.0, -120.0], [120.0, -120.0], [120.0, 250.0], [-120.0, 250.0])]
    fence = [(5004, *geodetic(gcs, *blocked), 0.0, 30.0)] + [(5001, *geodetic(gcs, *xy), 0.0, 4.0) for xy in square]
    assert gcs.upload(fence, FENCE).type == m.MAV_MISSION_ACCEPTED
    gcs.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 30)
    gcs.step(130)
    for xy, why in ((blocked, "exclusion circle"), (start + [200.0, 0.0], "inclusion polygon")):
        lat, lon = geodetic(gcs, *xy)
        ack, txt = gcs.command(m.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, lat, lon, 0.0)
        assert ack.result == m.MAV_RESULT_FAILED and why in txt.text and "geofence" in txt.text
    # an AUTO leg through the exclusion circle stops where it would enter it, and holds in LOITER
    gcs.upload([(16, 0.0, 0.0, 0.0), (16, *geodetic(gcs, *(start + [0.0, 200.0])), 30.0)])
    (ack,) = gcs.command(m.MAV_CMD_DO_SET_MODE, 1, Mode.AUTO)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    texts = []
    for _ in range(400):
        texts += [x.text for x in gcs.step()[0] if x.get_type() == "STATUSTEXT"]
        if v.mode != Mode.AUTO:
            break
    assert v.mode == Mode.LOITER and any("leg stopped at the fence" in t for t in texts)
    assert np.hypot(*(world.pos[0] - blocked)) >= 30.0 - 1e-6 and world.pos[0][1] > start[1] + 100
    # FENCE_ENABLE 0: the uploaded fence is off, the flight area is not
    gcs.send(m.MAVLink_param_set_message(1, 1, b"FENCE_ENABLE", 0.0, 9))
    lat, lon = geodetic(gcs, *blocked)
    (ack,) = gcs.command(m.MAV_CMD_DO_REPOSITION, 1, 1, 0, math.nan, lat, lon, 0.0)
    assert ack.result == m.MAV_RESULT_ACCEPTED and v.mode == Mode.GUIDED


def test_rtl_goes_to_a_rally_point_the_beam_reaches_and_companion_targets_keep_the_scenario_speed(gcs):
    m, world = gcs.m, gcs.world
    f = world.fleet
    site = f.model.site_pos_m[0, :2]
    good, far = site + [30.0, 0.0], f.model.center_m + [0.0, 480.0]
    assert gcs.upload([(5100, *geodetic(gcs, *far), 80.0), (5100, *geodetic(gcs, *good), 80.0)], RALLY).type == 0
    assert f.rtl_point(world.pos[0] + [5.0, 5.0], 0).tolist() == pytest.approx(good.tolist(), abs=0.02)
    assert f.rtl_point(world.pos[1], 1).tolist() == pytest.approx(f.rtl_point(world.pos[1]).tolist())  # vehicle 2: none
    # WPNAV_SPEED set by a ground station: its targets fly at it, the companion's at v (the env's moves)
    gcs.send(m.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 900.0, 9))
    f.start_airborne(world.pos)
    companion = m.MAVLink(None, srcSystem=191, srcComponent=m.MAV_COMP_ID_ONBOARD_COMPUTER)
    north, east = world.pos[0][1] + 40.0, world.pos[0][0]
    target = m.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, north, east, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    world.receive(0, target.pack(companion))
    gcs.step(2)
    assert f.vehicles[0].speed_mps == pytest.approx(world.scenario.uav.speed_mps)
    gcs.send(target)
    gcs.step(2)
    assert f.vehicles[0].speed_mps == pytest.approx(9.0)


def test_ftp_requests_are_answered_so_that_a_client_falls_back_at_once(gcs):
    m = gcs.m

    def ftp(opcode: int, seq: int = 7) -> bytes:
        payload = bytes([seq, 0, 0, opcode, 0, 0, 0, 0, 0, 0, 0, 0]) + b"@PARAM/param.pck"
        (reply,) = gcs.send(m.MAVLink_file_transfer_protocol_message(0, 1, 1, list(payload.ljust(251, b"\0"))))
        assert reply.get_type() == "FILE_TRANSFER_PROTOCOL" and reply.target_system == 255
        return bytes(reply.payload)

    nak = ftp(4)  # OpenFileRO
    assert (nak[0], nak[3], nak[4], nak[5], nak[12]) == (8, 129, 1, 4, 10)  # seq + 1, NAK FileNotFound
    assert ftp(5)[12] == 4  # ReadFile: InvalidSession
    assert ftp(2)[3] == 128  # ResetSessions: ACK
