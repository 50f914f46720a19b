"""A session's recording as MCAP, for robotics viewers (Foxglove) and the `mcap` tools.

`lbdsil export mcap SESSION_DIR -o session.mcap` reads the session's .tlog (every frame the world
sent and took in) and writes JSON messages with JSON schemas, stamped with the session's own
clock (`time_boot_ms`, simulated time: a lockstep session's wall stamps say nothing):

| topic | schema | from | shows in Foxglove |
|---|---|---|---|
| /uav{sysid}/fix | foxglove.LocationFix | GLOBAL_POSITION_INT | Map panel (the track) |
| /uav{sysid}/pose | foxglove.PoseInFrame (frame "map": x east, y north, z up, m) | LOCAL_POSITION_NED | 3D panel |
| /uav{sysid}/battery | lbdsil.Battery | LBDSIL_ENERGY_STATUS | Plot panel (`.fraction`) |
| /uav{sysid}/target | lbdsil.Target | POSITION_TARGET_LOCAL_NED | Plot / Raw Messages |
| /sensors/ages | lbdsil.SensorAges (one per slot) | LBDSIL_SENSOR_BEACON | Plot (`.peak_age_s`), Raw Messages |
| /mavlink | lbdsil.MavlinkFrame (every frame: type, source, fields) | all | Raw Messages |

The session's summary.json rides along as the metadata record "lbdsil.summary".
"""

from __future__ import annotations

import json
from pathlib import Path

from .recordings import finite, tlog_records

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_XYZ = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
SCHEMAS: dict[str, dict] = {
    "foxglove.LocationFix": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "latitude": {"type": "number"},
            "longitude": {"type": "number"},
            "altitude": {"type": "number"},
            "position_covariance": {"type": "array", "items": {"type": "number"}},
            "position_covariance_type": {"type": "integer"},
        },
    },
    "foxglove.PoseInFrame": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {
                "type": "object",
                "properties": {
                    "position": _XYZ,
                    "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}},
                },
            },
        },
    },
    "lbdsil.Battery": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "energy_j": {"type": "number"},
            "capacity_j": {"type": "number"},
            "fraction": {"type": "number"},
            "alive": {"type": "boolean"},
        },
    },
    "lbdsil.Target": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "x_m": {"type": "number", "description": "east"},
            "y_m": {"type": "number", "description": "north"},
            "alt_m": {"type": "number"},
        },
    },
    "lbdsil.SensorAges": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "slot": {"type": "integer"},
            "peak_age_s": {"type": "number"},
            "sensor_id": {"type": "array", "items": {"type": "integer"}},
            "age_s": {"type": "array", "items": {"type": "number"}},
            "x_m": {"type": "array", "items": {"type": "number"}},
            "y_m": {"type": "array", "items": {"type": "number"}},
            "ok": {"type": "array", "items": {"type": "boolean"}},
        },
    },
    "lbdsil.MavlinkFrame": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "type": {"type": "string"},
            "sysid": {"type": "integer"},
            "compid": {"type": "integer"},
            "fields": {"type": "object"},
        },
    },
}


def _stamp(ms: int) -> dict:
    return {"sec": ms // 1000, "nsec": (ms % 1000) * 1_000_000}


def _plain(v):
    """A MAVLink field as JSON: bytes as text, then NaN and infinities as null (`finite`)."""
    if isinstance(v, (bytes, bytearray)):
        return v.decode(errors="replace").rstrip("\x00")
    return finite(v)


def _vehicle_topic(msg) -> tuple[str, str, dict] | None:
    """(topic, schema, document) of a vehicle's fix, pose, battery or target frame; None for the rest."""
    t, sysid = msg.get_type(), msg.get_srcSystem()
    if t == "GLOBAL_POSITION_INT":
        return (
            f"/uav{sysid}/fix",
            "foxglove.LocationFix",
            {
                "frame_id": f"uav{sysid}",
                "latitude": msg.lat / 1e7,
                "longitude": msg.lon / 1e7,
                "altitude": msg.alt / 1000.0,
                "position_covariance": [0.0] * 9,
                "position_covariance_type": 0,
            },
        )
    if t == "LOCAL_POSITION_NED":
        return (
            f"/uav{sysid}/pose",
            "foxglove.PoseInFrame",
            {
                "frame_id": "map",
                "pose": {
                    "position": {"x": msg.y, "y": msg.x, "z": -msg.z},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            },
        )
    if t == "LBDSIL_ENERGY_STATUS":
        return (
            f"/uav{sysid}/battery",
            "lbdsil.Battery",
            {
                "energy_j": msg.energy,
                "capacity_j": msg.capacity,
                "fraction": msg.energy / msg.capacity if msg.capacity > 0 else None,
                "alive": bool(msg.alive),
            },
        )
    if t == "POSITION_TARGET_LOCAL_NED":
        return f"/uav{sysid}/target", "lbdsil.Target", {"x_m": msg.y, "y_m": msg.x, "alt_m": -msg.z}
    return None


def export_mcap(session_dir: str | Path, output: str | Path) -> dict:
    """Write `output` from the session in `session_dir`; returns counts per topic."""
    from mcap.writer import Writer

    from wire.dialect import load
    from wire.frames import new_parser

    session = Path(session_dir)
    tlog = session / "session.tlog"
    if not tlog.is_file():
        raise ValueError(f"{session}: no session.tlog (is it a session directory of lbdsil launch?)")
    data = tlog.read_bytes()
    records, end = 0, 0
    m = load()
    parser = new_parser(m)
    counts: dict[str, int] = {}
    with open(output, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="lbdsil")
        schema_ids = {name: w.register_schema(name, "jsonschema", json.dumps(s).encode()) for name, s in SCHEMAS.items()}
        channels: dict[str, int] = {}

        def put(topic: str, schema: str, ms: int, doc: dict) -> None:
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "json", schema_ids[schema])
            doc = {"timestamp": _stamp(ms), **doc}
            t_ns = ms * 1_000_000
            w.add_message(channels[topic], t_ns, json.dumps(doc).encode(), t_ns, counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1

        now_ms, ages, ages_ms = 0, {}, None

        def flush_ages() -> None:
            if ages_ms is None or not ages:
                return
            ids = sorted(ages)
            put(
                "/sensors/ages",
                "lbdsil.SensorAges",
                ages_ms,
                {
                    "slot": int(round(ages_ms / 1000.0)),
                    "sensor_id": ids,
                    "age_s": [ages[i][0] for i in ids],
                    "x_m": [ages[i][1] for i in ids],
                    "y_m": [ages[i][2] for i in ids],
                    "ok": [ages[i][3] for i in ids],
                    "peak_age_s": max(ages[i][0] for i in ids if ages[i][3]) if any(ages[i][3] for i in ids) else 0.0,
                },
            )

        for pos, _, frame in tlog_records(data):
            records, end = records + 1, pos + 8 + len(frame)
            for msg in parser.parse_buffer(frame) or []:
                t = msg.get_type()
                if t == "BAD_DATA":
                    continue
                ms = getattr(msg, "time_boot_ms", None)
                now_ms = max(now_ms, int(ms)) if ms is not None else now_ms
                fields = {k: _plain(v) for k, v in msg.to_dict().items() if k != "mavpackettype"}
                put(
                    "/mavlink",
                    "lbdsil.MavlinkFrame",
                    now_ms,
                    {"type": t, "sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(), "fields": fields},
                )
                if t == "LBDSIL_SENSOR_BEACON":
                    if ages_ms is not None and now_ms != ages_ms:  # a new slot's beacons
                        flush_ages()
                        ages = {}
                    ages_ms = now_ms
                    ages[int(msg.sensor_id)] = (_plain(float(msg.age)), msg.y, msg.x, msg.status == m.LBDSIL_SENSOR_STATUS_OK)
                elif (topic := _vehicle_topic(msg)) is not None:
                    put(*topic[:2], now_ms, topic[2])
        flush_ages()
        summary = session / "summary.json"
        if summary.is_file():
            w.add_metadata("lbdsil.summary", {"json": summary.read_text()})
        w.finish()
    return {"records": records, "tlog_whole": end == len(data), "messages": counts}
