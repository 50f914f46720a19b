"""The Python Zenoh router: config checks, and two loopback clients talking through it."""

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from wire.link import FrameLink, Inbox, LinkConfig, free_tcp_port
from wire.router import RouterConfig, run_router, zenoh_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"listen": ()}, r"listen = \(\)"),
        ({"listen": ("127.0.0.1:7447",)}, "listen endpoint '127.0.0.1:7447'"),
        ({"connect": ("tcp",)}, "connect endpoint 'tcp'"),
        ({"status_every_s": -1.0}, "status_every_s = -1.0"),
        ({"status_every_s": float("nan")}, "status_every_s = nan"),
        ({"config_file": "/nonexistent/router.json5"}, "config_file = '/nonexistent/router.json5'"),
    ],
)
def test_bad_router_config_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RouterConfig(**kwargs).validate()


def test_unparsable_config_file_is_a_value_error(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="config_file = "):
        zenoh_config(RouterConfig(config_file=str(bad)))


def test_explicit_fields_go_on_top_of_the_shipped_config_file():
    c = zenoh_config(RouterConfig(listen=("tcp/127.0.0.1:7999",), config_file=str(DEPLOY / "router.json5")))
    assert c.get_json("mode") == '"router"'
    assert c.get_json("listen/endpoints") == '["tcp/127.0.0.1:7999"]'
    assert c.get_json("scouting/multicast/enabled") == "false"
    # the client example parses too
    assert zenoh.Config.from_file(str(DEPLOY / "client.json5")).get_json("mode") == '"client"'


def test_the_shipped_acl_config_keeps_its_tls_listener_and_denies_by_default():
    c = zenoh_config(RouterConfig(listen=(), config_file=str(DEPLOY / "router-acl.json5")))
    assert json.loads(c.get_json("listen/endpoints")) == ["tls/0.0.0.0:7448"]
    acl = json.loads(c.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        "world": ["world"],
        "uav1": ["uav1"],
        "uav2": ["uav2"],
        "uav3": ["uav3"],
        "uav4": ["uav4"],
        "observer": ["observer"],
    }
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"] for s in acl["subjects"]}
    for p in acl["policies"]:  # every policy names rules and subjects that exist
        assert set(p["rules"]) <= set(rules) and set(p["subjects"]) <= subjects
    for k in range(1, 5):  # runtime k puts its own two keys, nothing else
        assert rules[f"uav{k} sends"]["key_exprs"] == [f"lbdsil/*/uav/{k}/mav/in", f"lbdsil/*/runtime/{k}/status"]
        assert rules[f"uav{k} sends"]["flows"] == ["ingress"] and rules[f"uav{k} sends"]["messages"] == ["put"]
    tls = json.loads(c.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "/etc/lbdsil/tls/ca.pem"


def test_a_config_file_without_listen_endpoints_needs_listen(tmp_path):
    f = tmp_path / "r.json5"
    f.write_text("{ mode: 'router' }")
    with pytest.raises(ValueError, match="names no listen endpoints"):
        zenoh_config(RouterConfig(listen=(), config_file=str(f)))
    c = zenoh_config(RouterConfig(listen=("tcp/127.0.0.1:7999",), config_file=str(f)))
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]


@pytest.fixture
def router():
    """A router on a free loopback port in a background thread; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop, ready, result = threading.Event(), threading.Event(), {}

    def target() -> None:
        try:
            result["summary"] = run_router(
                RouterConfig(listen=(endpoint,), status_every_s=0.3), stop, on_ready=lambda info: ready.set()
            )
        except BaseException as exc:  # surface in the test instead of dying silently
            result["error"] = exc
            ready.set()

    thread = threading.Thread(target=target, name="test-router", daemon=True)
    thread.start()
    try:
        assert ready.wait(5.0), "router did not come up within 5 s"
        assert "error" not in result, result.get("error")
        yield endpoint
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive(), "router thread did not stop"
    assert "error" not in result and result["summary"]["listen"] == [endpoint]


def test_two_clients_exchange_a_sample_through_the_router(router):
    endpoint = router
    cfg = LinkConfig(mode="client", connect=(endpoint,), session="test")
    key = cfg.vehicle_out(1)
    assert key == "lbdsil/test/uav/1/mav/out"
    got = []
    with zenoh.open(cfg.zenoh_config()) as sub_session, zenoh.open(cfg.zenoh_config()) as pub_session:
        sub_link, pub_link = FrameLink(sub_session, cfg), FrameLink(pub_session, cfg)
        try:
            inbox = Inbox()
            sub_link.subscribe(key, inbox)
            # keep publishing until the subscription has propagated through the router
            deadline = time.monotonic() + 5.0
            while not got and time.monotonic() < deadline:
                pub_link.publish(key, b"\xfd\x01hello")
                time.sleep(0.05)
                got = inbox.drain()
        finally:
            sub_link.close()
            pub_link.close()
    assert got and got[0] == (key, b"\xfd\x01hello")
    assert all(payload == b"\xfd\x01hello" for _, payload in got)


def test_router_summary_after_stop():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop = threading.Event()
    seen = {}
    thread = threading.Thread(
        target=lambda: seen.update(run_router(RouterConfig(listen=(endpoint,), status_every_s=0.2), stop, on_ready=seen.update)),
        daemon=True,
    )
    thread.start()
    try:
        deadline = time.monotonic() + 5.0
        while "zid" not in seen and time.monotonic() < deadline:
            time.sleep(0.02)
        assert seen.get("listen") == [endpoint]
        with zenoh.open(LinkConfig(mode="client", connect=(endpoint,)).zenoh_config()):
            time.sleep(0.6)  # a few status polls with one client connected
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive()
    assert seen["max_clients"] == 1 and seen["uptime_s"] > 0 and len(seen["zid"]) >= 16
