"""World-process throughput: real-time factor with all telemetry published, and command round trips.

The world runs as fast as it can (clock x1e6) on a loopback Zenoh session with a subscriber for
every vehicle's traffic; then, in lockstep-free real time, a client measures COMMAND_LONG ->
COMMAND_ACK round trips. Run with `lbdsil bench world --uavs 4,16,64`.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import zenoh

from sil.world import WorldConfig
from sil.world_process import WorldProcessConfig, run
from wire import dialect
from wire.link import FrameLink, Inbox, LinkConfig, free_tcp_port
from world_model.scenario import ScenarioRef


def grid_start_positions(n: int) -> str:
    """The scenario override placing n UAVs on a 20 m grid around the LBD site."""
    side = math.ceil(math.sqrt(n))
    pts = [[-20.0 * side / 2 + 20.0 * (i % side) + 3.0, -20.0 * side / 2 + 20.0 * (i // side) + 3.0] for i in range(n)]
    return "uav.start_positions_m=" + str(pts).replace(" ", "")


def _run_world(cfg: WorldProcessConfig):
    stop, result = threading.Event(), {}
    th = threading.Thread(target=lambda: result.update(run(cfg, stop)), daemon=True)
    th.start()
    return stop, th, result


def bench_world(scenario: ScenarioRef, uavs: list[int], sim_seconds: float = 60.0, rtt_samples: int = 200) -> dict:
    """`scenario`'s fleet is replaced by n UAVs for each n in `uavs`."""
    results = []
    for n in uavs:
        fleet = ScenarioRef(
            scenario.path, scenario.overrides + (f"uav.count={n}", grid_start_positions(n), "uav.min_separation_m=1.0")
        )
        port = free_tcp_port()
        # the client listens and the world connects, so the client's subscription is known to the
        # world from its first sample on (the other way round, frames sent before the client's
        # connect retry would count as lost)
        clink = LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session=f"bench{n}")
        wlink = LinkConfig(connect=(f"tcp/127.0.0.1:{port}",), session=f"bench{n}")
        with zenoh.open(clink.zenoh_config()) as session:
            link = FrameLink(session, clink)
            res, received = _accelerated(link, clink, wlink, fleet, sim_seconds)
            rtts = _command_rtts(link, clink, wlink, fleet, rtt_samples)
            link.close()
        results.append(
            {
                "uavs": n,
                "real_time_factor": round(res["real_time_factor"], 1),
                "frames_published": res["frames_out"],
                "samples_published": res["samples_out"],
                "frames_received_by_client": received,
                "command_rtt_p50_us": round(float(np.percentile(rtts, 50))) if rtts else None,
                "command_rtt_p99_us": round(float(np.percentile(rtts, 99))) if rtts else None,
                "rtt_samples": len(rtts),
            }
        )
    return {"benchmark": "world", "sim_seconds": sim_seconds, "results": results}


def _accelerated(link: FrameLink, clink: LinkConfig, wlink: LinkConfig, fleet: ScenarioRef, sim_seconds: float):
    """The world as fast as possible, every frame published and received: its run summary and the
    frames the client parsed."""
    m = dialect.load()
    sink = Inbox(maxlen=1_000_000)
    link.subscribe(clink.vehicle_out(), sink)
    time.sleep(0.3)
    cfg = WorldProcessConfig(
        scenario=fleet,
        clock="x1000000",
        airborne=True,
        duration_s=sim_seconds,
        link=wlink,
        world=WorldConfig(substeps=10, fleet_beacons=False),
    )
    stop, th, res = _run_world(cfg)
    th.join(timeout=600)
    stop.set()
    counter = m.MAVLink(None)
    received, quiet_since = 0, time.monotonic()
    while time.monotonic() - quiet_since < 1.0:  # let samples still in flight arrive
        batch = sink.drain()
        if batch:
            quiet_since = time.monotonic()
        received += sum(len(counter.parse_buffer(data) or []) for _, data in batch)
        time.sleep(0.01)
    return res, received


def _command_rtts(link: FrameLink, clink: LinkConfig, wlink: LinkConfig, fleet: ScenarioRef, rtt_samples: int) -> list[float]:
    """The world in real time: COMMAND_LONG -> COMMAND_ACK round trips to vehicle 1, in microseconds."""
    m = dialect.load()
    cfg_rt = WorldProcessConfig(
        scenario=fleet,
        clock="realtime",
        airborne=True,
        duration_s=3600.0,
        link=wlink,
        world=WorldConfig(substeps=10, fleet_beacons=False),
    )
    stop, th, _ = _run_world(cfg_rt)
    inbox = Inbox()
    link.subscribe(clink.vehicle_out(1), inbox)
    tx = m.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = m.MAVLink(None)
    rtts = []
    deadline = time.monotonic() + 60.0
    time.sleep(0.5)
    while len(rtts) < rtt_samples and time.monotonic() < deadline:
        inbox.drain()
        frame = m.MAVLink_command_long_message(
            1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, m.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0
        ).pack(tx)
        t0 = time.perf_counter()
        link.publish(clink.vehicle_in(1), frame)
        got = False
        while not got and time.perf_counter() - t0 < 1.0:
            for _, data in inbox.drain():
                if any(x.get_type() == "COMMAND_ACK" for x in rx.parse_buffer(data) or []):
                    got = True
            if not got:
                time.sleep(0.0001)
        if got:
            rtts.append((time.perf_counter() - t0) * 1e6)
    stop.set()
    th.join(timeout=30)
    return rtts
