"""Zenoh access control over mutual TLS: a real `lbdsil router --zenoh-config` process with the shipped
deploy/zenoh/router-acl.json5 and certificates from deploy/zenoh/make-certs.sh, clients in this test
with the shipped client configs. What a role may put arrives; what it may not put does not.

Every sample carries its sender's name, so a session's own samples (delivered locally, never through
the router) are told apart. All traffic is on localhost; the router is stopped and every session
closed, also on failure.
"""

import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from tests.conftest import ROOT
from tests.integration.procs import Procs, wait_for
from wire.link import FrameLink, Inbox, LinkConfig, free_tcp_port

ZENOH_DIR = ROOT / "deploy" / "zenoh"
SESSION = "acl"
CERT_DIR = "/etc/lbdsil/tls/"
ROUND_S = 0.05  # one round of puts
SETTLE_S = 0.5  # puts continue this long after the witnesses arrived, for a denied one to show up
TIMEOUT_S = 20.0  # a witness that has not arrived by then fails the test (a loaded 2-core CI machine
# once took over 5 s to carry the first allowed key through the ACL router)

K = LinkConfig(session=SESSION)
OUT1, OUT2, IN1, IN2 = K.vehicle_out(1), K.vehicle_out(2), K.vehicle_in(1), K.vehicle_in(2)
STATUS1, STATUS2 = K.key("runtime", 1, "status"), K.key("runtime", 2, "status")
CLOCK, METRICS = K.key("clock"), K.key("metrics")

# what each role subscribes to, as the world and runtime processes do; an observer takes everything
SUBSCRIPTIONS = {
    "world": (K.key("uav", "*", "mav", "in"), K.key("runtime", "*", "status")),
    "uav1": (K.key("uav", "*", "mav", "out"), CLOCK),
    "uav2": (K.key("uav", "*", "mav", "out"), CLOCK),
    "observer": (K.key("**"),),
    "intruder": (K.key("**"),),
    "plain": (K.key("**"),),
}


def shipped(name: str, dest: Path, *subs: tuple[str, str]) -> Path:
    """deploy/zenoh/`name` written to `dest` with the substitutions made (each must occur: the test
    follows the shipped file)."""
    text = (ZENOH_DIR / name).read_text()
    for old, new in subs:
        assert old in text, f"{name} no longer contains {old!r}"
        text = text.replace(old, new)
    dest.write_text(text)
    return dest


class Net:
    """The open client sessions by role, each with its link and one inbox."""

    def __init__(self) -> None:
        self.sessions: dict[str, zenoh.Session] = {}
        self.links: dict[str, FrameLink] = {}
        self.inboxes: dict[str, Inbox] = {}

    def add(self, role: str, cfg: LinkConfig) -> None:
        session = self.sessions[role] = zenoh.open(cfg.zenoh_config())
        self.links[role], self.inboxes[role] = FrameLink(session, cfg), Inbox()
        for key in SUBSCRIPTIONS[role]:
            self.links[role].subscribe(key, self.inboxes[role])

    def close(self) -> None:
        for role, session in self.sessions.items():
            self.links[role].close()
            session.close()

    def exchange(self, sends: list[tuple[str, str]], witnesses: list[tuple[str, str, str]]) -> Counter:
        """Put every (sender, key) of `sends` each round until every (receiver, key, sender) of
        `witnesses` has arrived, then SETTLE_S more; the count of each (receiver, key, sender) that
        crossed between two sessions."""
        for inbox in self.inboxes.values():
            inbox.drain()  # leftovers of an earlier test
        seen: Counter = Counter()
        start = time.monotonic()
        deadline, settled_at, seq, again = start + TIMEOUT_S, None, 0, True
        while time.monotonic() < (settled_at or deadline):
            if again and settled_at is None and time.monotonic() > start + TIMEOUT_S / 2:
                # a receiver still missing an allowed key declares its subscription once more, as a
                # client does on reconnecting (in one clean-clone run the observer got nothing of a key
                # it may read for 20 s of puts, while every other allowed key arrived)
                for receiver, key in {(w[0], w[1]) for w in witnesses if not seen[w]}:
                    self.links[receiver].subscribe(key, self.inboxes[receiver])
                again = False
            for sender, key in sends:
                self.links[sender].publish(key, f"{sender}:{seq}".encode())
            seq += 1
            time.sleep(ROUND_S)
            for receiver, inbox in self.inboxes.items():
                for key, payload in inbox.drain():
                    sender = payload.decode().split(":")[0]
                    if sender != receiver:
                        seen[(receiver, key, sender)] += 1
            if settled_at is None and all(seen[w] for w in witnesses):
                settled_at = time.monotonic() + SETTLE_S
        missing = [w for w in witnesses if not seen[w]]
        assert not missing, f"allowed samples did not arrive within {TIMEOUT_S} s: {missing}; got {dict(seen)}"
        return seen


@pytest.fixture(scope="module")
def acl(tmp_path_factory):
    """The router with mutual TLS and the shipped ACL (plus a plain tcp listener, which must not help
    anyone), and connected clients: world, uav1, uav2, observer, intruder (a certificate from the
    CA with a common name no subject lists) and plain (tcp, no certificate)."""
    tmp = tmp_path_factory.mktemp("zenoh_acl")
    certs = tmp / "certs"
    made = subprocess.run(
        ["bash", str(ZENOH_DIR / "make-certs.sh"), str(certs), "world", "uav1", "uav2", "observer", "intruder"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    tls_port, tcp_port = free_tcp_port(), free_tcp_port()
    tls, tcp = f"tls/localhost:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"
    paths = (CERT_DIR, f"{certs}/")
    ground = ("tls/ground.example:7448", tls)
    router_cfg = shipped("router-acl.json5", tmp / "router.json5", paths, ('"tls/0.0.0.0:7448"', f'"{tls}", "{tcp}"'))
    world_cfg = shipped("client-world.json5", tmp / "world.json5", paths, ("tls/localhost:7448", tls))
    uav_cfgs = {k: shipped("client-runtime.json5", tmp / f"uav{k}.json5", paths, ground, ("uav1", f"uav{k}")) for k in (1, 2)}
    observer_cfg = shipped("client-observer.json5", tmp / "observer.json5", paths, ground)
    intruder_cfg = shipped("client-observer.json5", tmp / "intruder.json5", paths, ground, ("observer", "intruder"))
    with Procs(tmp) as procs:
        router = procs.start("router", ["router", "--zenoh-config", str(router_cfg), "--status-every", "0"])
        log = tmp / "router.log"
        wait_for(lambda: router.poll() is not None or "listening on" in log.read_text(), 15, "the router to listen")
        assert router.poll() is None, log.read_text()
        net = Net()
        try:
            net.add("world", LinkConfig(zenoh_config_file=str(world_cfg), session=SESSION))
            for k, path in uav_cfgs.items():
                net.add(f"uav{k}", LinkConfig(zenoh_config_file=str(path), session=SESSION))
            net.add("observer", LinkConfig(zenoh_config_file=str(observer_cfg), session=SESSION))
            net.add("intruder", LinkConfig(zenoh_config_file=str(intruder_cfg), session=SESSION))
            net.add("plain", LinkConfig(mode="client", connect=(tcp,), session=SESSION))
            # the subscriptions cross the router asynchronously: start once the world's keys have a
            # match (bounded; a key that never matches fails in the tests, with what did arrive)
            probes = [net.sessions["world"].declare_publisher(k) for k in (OUT1, CLOCK, METRICS)]
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and not all(pr.matching_status.matching for pr in probes):
                time.sleep(0.05)
            for pr in probes:
                pr.undeclare()
            yield {"net": net, "tls": tls, "tcp": tcp, "certs": certs, "tmp": tmp}
        finally:
            net.close()
        assert router.poll() is None, "the router died during the tests:\n" + log.read_text()


def test_allowed_puts_arrive(acl):
    acl["net"].exchange(
        sends=[("world", OUT1), ("world", CLOCK), ("world", METRICS), ("uav1", IN1), ("uav2", IN2), ("uav2", STATUS2)],
        witnesses=[
            ("observer", OUT1, "world"),
            ("uav1", OUT1, "world"),
            ("uav2", OUT1, "world"),
            ("uav1", CLOCK, "world"),
            ("observer", METRICS, "world"),
            ("world", IN1, "uav1"),
            ("world", IN2, "uav2"),
            ("observer", IN2, "uav2"),
            ("world", STATUS2, "uav2"),
        ],
    )


def test_a_runtime_cannot_command_another_vehicle_nor_spoof_telemetry(acl):
    seen = acl["net"].exchange(
        sends=[("uav2", IN2), ("uav2", IN1), ("uav2", STATUS1), ("uav2", CLOCK), ("uav1", OUT1), ("uav1", OUT2)],
        witnesses=[("world", IN2, "uav2")],
    )
    denied = {k: n for k, n in seen.items() if k[1] in (IN1, STATUS1, CLOCK, OUT1, OUT2)}
    assert denied == {}, denied


def test_the_world_and_an_observer_cannot_command_a_vehicle(acl):
    seen = acl["net"].exchange(
        sends=[
            ("world", OUT1),
            ("uav1", IN1),
            ("world", IN1),
            ("world", STATUS1),
            ("observer", IN1),
            ("observer", OUT1),
            ("observer", CLOCK),
        ],
        witnesses=[("world", IN1, "uav1"), ("observer", OUT1, "world")],
    )
    denied = {k: n for k, n in seen.items() if k[2] == "observer" or (k[2] == "world" and k[1] != OUT1)}
    assert denied == {}, denied


def test_clients_without_a_known_certificate_deliver_and_receive_nothing(acl):
    sends = [("world", OUT1), ("uav1", IN1)] + [
        (who, key) for who in ("intruder", "plain") for key in (IN1, OUT1, STATUS1, CLOCK)
    ]
    seen = acl["net"].exchange(sends, witnesses=[("observer", OUT1, "world"), ("world", IN1, "uav1")])
    strangers = {k: n for k, n in seen.items() if {k[0], k[2]} & {"intruder", "plain"}}
    assert strangers == {}, strangers


def test_no_connection_without_a_client_certificate(acl):
    tls, certs = acl["tls"], acl["certs"]
    port = tls.rsplit(":", 1)[1]
    plain_on_tls = LinkConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)).zenoh_config()
    no_cert = LinkConfig(mode="client", connect=(tls,)).zenoh_config()
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", f'"{certs}/ca.pem"')
    for cfg in (plain_on_tls, no_cert):
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(cfg).close()
