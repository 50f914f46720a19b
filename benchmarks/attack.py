"""A keyless flood against a signed `lbdsil launch`: does any genuine sample get lost?

The launch (signed, as always: its own session key) flies the shipped fleet policy airborne at
`clock` for `slots` slots, its processes meeting at a Zenoh router (`lbdsil router`, as in a
multi-host deployment; a peer on the world's own listener would reach the world only). A client of
that router, without the key, puts junk as fast as it can
(bounded by `puts` and `flood_s`) on every vehicle's `mav/in` (what the world reads), `mav/out`
(what the runtimes read) and the clock. Reported from the session's summary: every inbox's drops,
split into junk (`dropped_unscreened`) and genuine (the rest), the runtimes' commands sent against
the commands the world's vehicles received, the clock's tick error and the flight's figures next
to the same launch without the flood. Run with `lbdsil bench attack`.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import zenoh

from benchmarks.processes import ROOT, start_cli, stop
from wire.link import LinkConfig, free_tcp_port

POLICY = str(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy")


def _launch(out: Path, endpoint: str, clock: str, slots: int, router: bool) -> subprocess.Popen:
    where = ["--router", endpoint] if router else ["--port", endpoint.rsplit(":", 1)[1]]
    return start_cli(
        [
            "launch",
            "--scenario",
            str(ROOT / "scenarios" / "paper.toml"),
            "--policy",
            POLICY,
            "--clock",
            clock,
            "--airborne",
            "--set",
            f"time.episode_slots={slots}",
            *where,
            "--status-every",
            "0",
            "--out",
            str(out),
        ],
        out.with_suffix(".log"),
    )


def _figures(out: Path) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    world = json.loads((out / "world.json").read_text())
    mav_in = world["inbox"]["mav_in"]
    runtime_inboxes = [r.get("inbox", {}) for r in summary["runtimes"].values()]
    received = sum(v["received"] for v in world["link"].values())
    sent = sum(r["commands_sent"] + r["targets_sent"] + r["heartbeats_sent"] for r in summary["runtimes"].values())
    return {
        "peak_aoi_s": summary["peak_aoi_s"],
        "dead_uavs": summary["dead_uavs"],
        "slots": summary["slots"],
        "world_inbox": {
            "received": mav_in["received"],
            "dropped_junk": mav_in.get("dropped_unscreened", 0),
            "dropped_genuine": mav_in["dropped_full"] - mav_in.get("dropped_unscreened", 0),
        },
        "runtime_inboxes": {
            "dropped_junk": sum(i.get("dropped_unscreened", 0) for i in runtime_inboxes),
            "dropped_genuine": sum(i.get("dropped_full", 0) - i.get("dropped_unscreened", 0) for i in runtime_inboxes),
        },
        "runtime_frames_sent": sent,
        "vehicle_frames_received": received,
        "rejected_unsigned": summary["security"]["rejected_unsigned"],
        "clock_late_ms_p99": world["clock"]["late_ms"]["p99"],
        "clock_interval_error_ms_p99": world["clock"]["interval_error_ms"]["p99"],
    }


def bench_attack(
    clock: str = "x5",
    slots: int = 200,
    puts: int = 1_000_000,
    flood_s: float = 30.0,
    topology: str = "router",
    rate_hz: float = 0.0,
) -> dict:
    """`topology`: "router" (every process, the attacker too, a client of an `lbdsil router`: the junk
    reaches the world and the runtimes) or "world" (the launch's own layout: the attacker a peer on
    the world's listener, which does not forward, so the junk reaches the world only). `rate_hz`: puts
    per second at most (0: as fast as one loop can)."""
    if topology not in ("router", "world"):
        raise ValueError(f"topology = {topology!r}: router or world")
    routed = topology == "router"
    results = []
    with tempfile.TemporaryDirectory(prefix="lbdsil-attack-") as tmp:
        for flood in (False, True):
            out, port = Path(tmp) / ("flood" if flood else "quiet"), free_tcp_port()
            endpoint = f"tcp/127.0.0.1:{port}"
            router = (
                start_cli(["router", "--listen", endpoint, "--status-every", "0"], Path(tmp) / f"router-{flood}.log")
                if routed
                else None
            )
            p = None
            sent, flood_wall_s = 0, 0.0
            try:
                if routed:
                    time.sleep(2.0)  # the router listens
                p = _launch(out, endpoint, clock, slots, routed)
                deadline = time.monotonic() + 120.0
                while not (out / "pids.json").is_file() and time.monotonic() < deadline and p.poll() is None:
                    time.sleep(0.1)
                time.sleep(10.0)  # the runtimes load their policy and pass the start gate
                if flood:
                    peer = LinkConfig(mode="client" if routed else "peer", connect=(endpoint,), session="sil")
                    with zenoh.open(peer.zenoh_config()) as session:
                        keys = [peer.vehicle_in(k) for k in range(1, 5)] + [peer.vehicle_out(k) for k in range(1, 5)]
                        keys.append(peer.clock_key())
                        pubs = [session.declare_publisher(k) for k in keys]
                        junk = [os.urandom(40 + 7 * i) for i in range(16)]
                        start = time.monotonic()
                        while sent < puts and time.monotonic() - start < flood_s and p.poll() is None:
                            for pub in pubs:
                                pub.put(junk[sent % len(junk)])
                                sent += 1
                            if rate_hz and sent > rate_hz * (time.monotonic() - start):
                                time.sleep(len(pubs) / rate_hz)
                        flood_wall_s = time.monotonic() - start
                        for pub in pubs:
                            pub.undeclare()
                p.wait(600)
            finally:
                if p is not None:
                    stop(p)
                if router is not None:
                    stop(router)
            row = {"case": "keyless flood" if flood else "no flood", **_figures(out)}
            if flood:
                row |= {"junk_puts": sent, "flood_wall_s": round(flood_wall_s, 2)}
            results.append(row)
    return {"benchmark": "attack", "clock": clock, "slots": slots, "topology": topology, "rate_hz": rate_hz, "results": results}


if __name__ == "__main__":
    print(json.dumps(bench_attack(), indent=2))
