"""The session view's data and server (sil/view.py): frames checked field by field, history paging,
GET only, 4xx for bad requests, loopback Host names, bound where asked; the metrics recording."""

import copy
import http.client
import json
import math
import socket
import threading
import time

import numpy as np
import pytest

from sil.recordings import MetricsLog, RecordingError
from sil.view import (
    MAX_BATCH,
    MAX_CLIENTS,
    ViewConfig,
    ViewServer,
    ViewState,
    parse_address,
    read_recording,
    replay,
    view_frame,
    view_layout,
)
from sil.world import World, WorldConfig
from tests.conftest import make_scenario


@pytest.fixture(scope="module")
def world_docs():
    """Metrics documents of a real emulated world: the start and three slots."""
    sc = make_scenario()
    world = World(sc, WorldConfig(seed=1), airborne=True)
    docs = [world.metrics().encode()]
    for slot in (1, 2, 3):
        while world.slot < slot:  # sub-steps up to the next slot boundary
            world.step()
        docs.append(world.metrics().encode())
    return sc, world, docs


def test_a_world_metrics_document_becomes_the_frame_the_page_draws(world_docs):
    sc, world, docs = world_docs
    frame = view_frame(json.loads(json.dumps(docs[-1])))  # as it crosses the wire
    st = world.state
    assert frame["slot"] == 3 and len(frame["uavs"]) == 4 and len(frame["sensors"]["x_m"]) == 50
    np.testing.assert_allclose(frame["sensors"]["age_s"], st.sensor_age_s[0], atol=1e-3)
    np.testing.assert_allclose(np.c_[frame["sensors"]["x_m"], frame["sensors"]["y_m"]], st.sensor_pos_m[0], atol=0.01)
    ok = world.model.sensor_operational(st)[0]
    assert frame["mean_age_s"] == pytest.approx(float(st.sensor_age_s[0][ok].mean()))
    assert frame["max_age_s"] == pytest.approx(float(st.sensor_age_s[0][ok].max()))
    for u, v in enumerate(frame["uavs"]):
        assert v["sysid"] == u + 1 and v["pos_m"] == pytest.approx(world.pos[u], abs=0.01)
        assert v["battery_fraction"] == pytest.approx(st.uav_energy_j[0, u] / sc.uav.capacity_j)
        assert v["mode"] == "GUIDED" and v["alive"]
    layout = view_layout(sc)
    assert layout["n_uav"] == 4 and layout["n_sensor"] == 50 and layout["charging_radius_m"] == sc.laser.charging_radius_m
    assert len(layout["lbds_m"]) == sc.laser.count and layout["area"]["radius_m"] == sc.area.radius_m


@pytest.mark.parametrize(
    "path, value, names",
    [
        (("slot",), -1, "metrics.slot"),
        (("slot",), True, "metrics.slot"),
        (("peak_aoi_s",), "high", "metrics.peak_aoi_s"),
        (("uavs", 0, "pos_m"), [1.0], "metrics.uavs[0].pos_m"),
        (("uavs", 1, "battery_fraction"), None, "metrics.uavs[1].battery_fraction"),
        (("uavs", 2, "sysid"), "2", "metrics.uavs[2].sysid"),
        (("sensors", "age_s"), [1.0, 2.0], "metrics.sensors.age_s"),
        (("sensors", "x_m", 3), "x", "metrics.sensors.x_m[3]"),
        (("sensors", "age_s", 0), math.nan, "metrics.sensors.age_s[0]"),
        (("v",), 2, "metrics: version 2"),
    ],
)
def test_a_bad_metrics_document_is_refused_naming_the_field(world_docs, path, value, names):
    doc = copy.deepcopy(world_docs[2][-1])
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with pytest.raises(ValueError, match=r"^" + names.replace("[", r"\[").replace("]", r"\]")):
        view_frame(doc)
    state = ViewState({})
    assert not state.push(doc) and state.rejected == 1 and state.snapshot(0)["latest"] is None
    assert state.last_refusal.startswith(names)


def test_history_pages_from_since(world_docs):
    docs = world_docs[2]
    state = ViewState({}, max_history=3)
    for d in [docs[0], docs[1], docs[1], docs[2], docs[3]]:  # slot 1 twice: replaced, not appended
        assert state.push(d)
    snap = state.snapshot(0)
    assert [h["slot"] for h in snap["history"]] == [1, 2, 3] and snap["from"] == 1 and snap["next"] == 4
    assert state.snapshot(3)["history"][0]["slot"] == 3 and state.snapshot(4)["history"] == []
    assert snap["latest"]["slot"] == 3 and snap["frames"] == 5


def test_a_recording_older_than_the_version_field_is_shown(world_docs):
    """metrics.jsonl of a world before the metrics carried "v": version 1's fields, read as such."""
    doc = world_docs[2][2]
    old = {k: v for k, v in doc.items() if k != "v"}
    assert "v" in doc and view_frame(old) == view_frame(doc)
    state = ViewState({})
    assert state.push(old) and state.snapshot(0)["latest"]["slot"] == 2 and state.rejected == 0


@pytest.mark.parametrize(
    "text, want",
    [
        ("127.0.0.1:8765", ("127.0.0.1", 8765)),
        ("localhost:0", ("localhost", 0)),
        ("[::1]:9000", ("::1", 9000)),
        ("0.0.0.0:80", ("0.0.0.0", 80)),
    ],
)
def test_view_addresses(text, want):
    assert parse_address(text) == want


@pytest.mark.parametrize("text", ["8765", "127.0.0.1", "127.0.0.1:http", "127.0.0.1:70000", "example.com:80", ":80"])
def test_bad_view_addresses_are_refused(text):
    with pytest.raises(ValueError, match="view address"):
        parse_address(text)


def _request(port: int, method: str = "GET", path: str = "/", host: str | None = None, host_ip: str = "127.0.0.1"):
    conn = http.client.HTTPConnection(host_ip, port, timeout=5)
    try:
        conn.putrequest(method, path, skip_host=host is not None)
        if host is not None:
            conn.putheader("Host", host)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


def _raw(port: int, data: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(data)
        chunks = []
        while chunk := s.recv(65536):
            chunks.append(chunk)
        return b"".join(chunks)


@pytest.fixture
def server(world_docs):
    sc, _, docs = world_docs
    state = ViewState(view_layout(sc))
    for d in docs:
        state.push(d)
    with ViewServer(state, "127.0.0.1:0") as view:
        yield view


def test_the_server_serves_the_page_and_the_state_and_only_that(server):
    port = server.httpd.server_address[1]
    status, headers, body = _request(port)
    page = body.decode()
    assert status == 200 and headers["Content-Type"].startswith("text/html") and "<canvas" in page
    assert "http://" not in page and "https://" not in page and " src=" not in page and "href=" not in page  # self-contained
    assert "connect-src 'self'" in headers["Content-Security-Policy"]
    status, headers, body = _request(port, path="/state.json?since=2")
    doc = json.loads(body)
    assert status == 200 and headers["Content-Type"] == "application/json"
    assert doc["latest"]["slot"] == 3 and [h["slot"] for h in doc["history"]] == [2, 3] and doc["next"] == 4
    assert json.loads(_request(port, path="/layout.json")[2])["n_sensor"] == 50
    for path in ("/nothing", "/state.json/x", "/../etc/passwd", "/view_page.html"):
        assert _request(port, path=path)[0] == 404, path
    for path in (
        "/state.json?since=abc",
        "/state.json?since=-1",
        "/state.json?since=1&x=2",
        "/state.json?since=1&since=2",
        "/state.json?since",
        "/?x=1",
        "/state.json?since=" + "9" * 13,
    ):
        assert _request(port, path=path)[0] == 400, path
    for method in ("POST", "PUT", "DELETE", "HEAD", "OPTIONS", "PATCH", "TRACE", "BREW"):
        status, headers, _ = _request(port, method=method)
        assert status == 405 and headers.get("Allow") == "GET", method
    assert _request(port, host="attacker.example:80")[0] == 403  # DNS rebinding onto a loopback view
    assert _request(port, host=f"localhost:{port}")[0] == 200 and _request(port, host=f"127.0.0.1:{port}")[0] == 200
    assert _raw(port, b"GARBAGE\r\n\r\n").split(b" ")[1] == b"400"
    assert _raw(port, b"GET / HTTP/9.9\r\n\r\n").split(b" ")[1] == b"400"
    assert _raw(port, b"GET /" + b"a" * 70000 + b" HTTP/1.0\r\n\r\n").split(b" ")[1] == b"414"
    c = server.counters
    assert c["served"] >= 5 and c["client_errors"] >= 20


def test_the_server_binds_only_where_it_is_told(server):
    port = server.httpd.server_address[1]
    assert server.httpd.server_address == ("127.0.0.1", port) and server.url == f"http://127.0.0.1:{port}/"
    with pytest.raises(ConnectionRefusedError):  # another loopback address of this host: nobody there
        socket.create_connection(("127.0.0.2", port), timeout=2).close()
    with pytest.raises(OSError, match="cannot listen on"):
        ViewServer(ViewState({}), f"127.0.0.1:{port}")  # taken


def test_more_clients_than_it_serves_at_once_are_closed_and_counted(server):
    port = server.httpd.server_address[1]
    idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(MAX_CLIENTS)]
    try:
        deadline = time.monotonic() + 5
        while server.httpd.slots._value > 0 and time.monotonic() < deadline:  # each idle one holds a slot
            time.sleep(0.02)
        with socket.create_connection(("127.0.0.1", port), timeout=5) as extra:
            extra.sendall(b"GET / HTTP/1.0\r\n\r\n")
            assert extra.recv(100) == b""  # closed unanswered
        assert server.counters["busy"] == 1
    finally:
        for s in idle:
            s.close()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:  # the slots come back
        try:
            if _request(port)[0] == 200:
                break
        except OSError:
            time.sleep(0.05)
    else:
        pytest.fail("the server did not serve again after the idle clients left")


def test_the_metrics_recording_is_strict_json_lines_and_replays(tmp_path, world_docs):
    sc, _, docs = world_docs
    run = tmp_path / "run"
    run.mkdir()
    log = MetricsLog(str(run / "metrics.jsonl"), {"layout": view_layout(sc)})
    bad = copy.deepcopy(docs[1])
    bad["peak_aoi_s"] = math.inf
    for d in (docs[0], bad, docs[2], docs[3]):
        log.write(d)
    log.close()
    with open(run / "metrics.jsonl", "ab") as f:
        f.write(b'{"slot": 4, "cut')  # a session cut off mid-line
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 6 and "Infinity" not in lines[2] and json.loads(lines[2])["peak_aoi_s"] is None
    layout, got, skipped = read_recording(run)
    assert layout["n_sensor"] == 50 and [d["slot"] for d in got] == [0, 1, 2, 3] and skipped == 1
    stop, urls = threading.Event(), []
    result: dict = {}
    t = threading.Thread(
        target=lambda: result.update(
            replay(ViewConfig(session_dir=str(run), address="127.0.0.1:0", rate_hz=0.0), stop, on_serving=urls.append)
        )
    )
    t.start()
    try:
        deadline = time.monotonic() + 10
        while not urls and time.monotonic() < deadline:
            time.sleep(0.02)
        port = int(urls[0].rsplit(":", 1)[1].strip("/"))
        while time.monotonic() < deadline:
            doc = json.loads(_request(port, path="/state.json?since=0")[2])
            if doc["done"]:
                break
            time.sleep(0.05)
        assert doc["done"] and [h["slot"] for h in doc["history"]] == [0, 2, 3] and doc["latest"]["slot"] == 3
        assert doc["rejected"] == 1  # the infinite peak: refused by the view, counted
    finally:
        stop.set()
        t.join(10)
    assert result["slots"] == 4 and result["shown"] == 3 and result["skipped_lines"] == 1
    assert result["last_refusal"] == "metrics.peak_aoi_s: None is not a finite number"  # inf, written as null
    with pytest.raises(ValueError, match="no metrics.jsonl"):
        read_recording(tmp_path)
    with pytest.raises(RecordingError, match="cannot write"):
        MetricsLog(str(tmp_path / "missing" / "metrics.jsonl"), {})
    assert MAX_BATCH >= 1000


def test_launch_takes_view_alone_or_with_an_address():
    from lbdsil.args import config_from_args
    from lbdsil.cli import build_parser
    from sil.launch import LaunchConfig

    def parsed(*argv):
        return config_from_args(LaunchConfig, build_parser("launch").parse_args(["launch", *argv]))

    assert parsed().view == "" and parsed("--view").view == "127.0.0.1:8765"
    assert parsed("--view", "127.0.0.1:9001").view == "127.0.0.1:9001"
    with pytest.raises(ValueError, match="view address"):
        parsed("--view", "anywhere:1")
