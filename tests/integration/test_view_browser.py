"""The session view in a real browser: headless Chromium (Debian's chromium + chromium-driver, driven
by selenium) watches a lockstep session of `lbdsil launch --view`.

What the map shows is read from the map canvas's own pixels (`toDataURL`, taken in the same script
as the slot the page says it shows, so the two always belong together; a screenshot of the window
can lag the page under load), and compared by what it shows, not pixel by pixel: the UAV discs and
the sensor squares are found by colour and shape (connected components), counted, and every disc
must lie where the world's recording puts that slot's UAVs, at two slots at least 8 apart between
which the fleet flew. Everything is on 127.0.0.1; the launcher, its children and the browser are
stopped by the test, also on failure. Without Chromium the test is skipped, unless
LBDSIL_REQUIRE_BROWSER is set (CI sets it: there a missing browser is a failure).
"""

import base64
import io
import json
import os
import re
import shutil
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from tests.conftest import ROOT
from tests.integration.procs import Procs
from wire.link import free_tcp_port

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
# no background traffic: this machine's network is closed, and a test talks to 127.0.0.1 only
FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--force-device-scale-factor=1",
    "--window-size=1120,1100",
)
UAV_RGB = np.array([31, 79, 255])  # #1f4fff, the page's UAV disc
SLOTS = 240  # ~12 s at the lockstep pace of a loaded machine: the page has time to catch it live


def _browser(tmp_path: Path):
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        why = f"no {CHROMIUM} / {CHROMEDRIVER} (apt install chromium chromium-driver)"
        if os.environ.get("LBDSIL_REQUIRE_BROWSER"):
            pytest.fail(why)
        pytest.skip(why)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (*FLAGS, f"--user-data-dir={tmp_path / 'chromium-profile'}"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER, log_output=str(tmp_path / "chromedriver.log")), options=opts)


def _components(mask: np.ndarray, min_px: int, max_px: int, box_px: tuple[int, int] = (0, 10_000)):
    """Centroids (row, col) of the connected components of `mask` whose size lies in [min_px, max_px]
    and whose bounding box is between box_px[0] and box_px[1] pixels on both sides, at least 60 %
    filled (a square, not a piece of a circle's outline cut off by a label or a track)."""
    labels, _ = ndimage.label(mask)
    found = []
    for k, box in enumerate(ndimage.find_objects(labels)):
        h, w = box[0].stop - box[0].start, box[1].stop - box[1].start
        size = int(np.sum(labels[box] == k + 1))
        if min_px <= size <= max_px and all(box_px[0] <= d <= box_px[1] for d in (h, w)) and size >= 0.6 * h * w:
            found.append(tuple(ndimage.center_of_mass(labels[box] == k + 1)) + np.array([box[0].start, box[1].start]))
    return [(float(r), float(c)) for r, c in found]


def what_the_map_shows(png: bytes) -> dict:
    """UAV discs (the UAV blue, about pi 7^2 px each) and sensor squares (green to red with no blue,
    8 x 8 px) on an image of the map canvas, as (row, col). A square under a disc, a label or a
    line is not counted, so the sensors found are at most the layout's."""
    from matplotlib import image

    rgb = image.imread(io.BytesIO(png), format="png")[..., :3] * 255.0
    uav = np.all(np.abs(rgb - UAV_RGB) < 40, axis=-1)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    sensor = (b < 70) & (np.maximum(r, g) > 150) & ~uav
    return {"uavs": _components(uav, 60, 400, (9, 17)), "sensors": _components(sensor, 30, 90, (6, 10))}


def to_map_px(layout: dict, x_m: float, y_m: float, width_px: int = 640) -> tuple[float, float]:
    """Where the page draws the point (x_m, y_m): (row, col) on the map canvas (view_page.html's toPx)."""
    (cx, cy), r = layout["area"]["center_m"], layout["area"]["radius_m"] * 1.06
    s = width_px / (2 * r)
    return (cy + r - y_m) * s, (x_m - cx + r) * s


# One script: the slot the page shows and the map canvas as it holds it now, in the same instant.
SNAPSHOT_JS = (
    "const d = document.body.dataset;"
    "return {slot: +d.slot, uavs: +d.uavs, updates: +d.updates, png: document.getElementById('map').toDataURL('image/png')};"
)


def _snapshot(browser) -> dict:
    snap = browser.execute_script(SNAPSHOT_JS)
    snap["png"] = base64.b64decode(snap["png"].split(",", 1)[1])
    return snap


def _get(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status
    except OSError:
        return 0


def _wait(what: str, probe, timeout_s: float, launch=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = probe()
        if got:
            return got
        if launch is not None and launch.poll() is not None:
            pytest.fail(f"the session ended before {what}")
        time.sleep(0.2)
    pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")


def test_the_live_view_shows_the_fleet_and_the_sensors_and_follows_a_lockstep_session(tmp_path):
    port = free_tcp_port()
    url = f"http://127.0.0.1:{port}/"
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        launch = procs.start(
            "launch",
            [
                "launch",
                "--scenario",
                str(ROOT / "scenarios" / "paper.toml"),
                "--policy",
                str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy"),
                "--clock",
                "lockstep",
                "--airborne",
                "--duration",
                str(SLOTS),
                "--view",
                f"127.0.0.1:{port}",
                "--out",
                str(run),
                "--status-every",
                "0",
            ],
        )
        browser = _browser(tmp_path)  # its start takes a while: meanwhile the session plans and starts
        try:
            _wait("the view to answer", lambda: _get(url) == 200, 180, launch)
            browser.get(url)
            data = lambda k: browser.execute_script(f"return document.body.dataset.{k};")  # noqa: E731
            # from slot 30 on the UAVs fly >= 100 m apart: four distinct discs (at the start they overlap)
            _wait("the page to show the fleet", lambda: data("uavs") == "4" and int(data("slot")) >= 30, 120, launch)
            first = _snapshot(browser)
            window = browser.get_screenshot_as_png()  # the whole page, kept for whoever reads a failure
            rows = browser.execute_script("return document.querySelectorAll('#fleet tbody tr.uav').length;")
            summary = browser.find_element("id", "summary").text
            _wait("the page to follow the session", lambda: int(data("slot")) >= first["slot"] + 8, 90, launch)
            second = _snapshot(browser)
            status = browser.find_element("id", "status").text
            # the page's history holds every slot from the first on (the plot and the tracks have no gap)
            gapless = browser.execute_script("return hist.length > 0 && hist.every((h, i) => h.slot === i);")
        finally:
            browser.quit()
        (tmp_path / "window.png").write_bytes(window)
        (tmp_path / "map-1.png").write_bytes(first["png"])
        (tmp_path / "map-2.png").write_bytes(second["png"])
        assert launch.wait(300) == 0, (tmp_path / "launch.log").read_text()[-2000:]
    shown = re.match(r"slot (\d+) ", summary)
    assert rows == 4 and "50/50 sensors up" in summary and shown and int(shown.group(1)) >= first["slot"]
    assert status == "live" and second["slot"] >= first["slot"] + 8 and second["updates"] > first["updates"] and gapless
    recorded = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert "layout" in recorded[0] and [d["slot"] for d in recorded[1:]] == list(range(SLOTS + 1))
    layout, by_slot = recorded[0]["layout"], {d["slot"]: d for d in recorded[1:]}
    fleet_xy = {}
    for snap in (first, second):
        seen = what_the_map_shows(snap["png"])
        assert len(seen["uavs"]) == 4 and 40 <= len(seen["sensors"]) <= 50, (snap["slot"], seen["uavs"], len(seen["sensors"]))
        # every disc where the world recorded a UAV at the slot the page showed (and each UAV drawn once)
        fleet_xy[snap["slot"]] = [u["pos_m"] for u in by_slot[snap["slot"]]["uavs"]]
        want = [to_map_px(layout, *xy) for xy in fleet_xy[snap["slot"]]]
        nearest = [int(np.argmin([np.hypot(d[0] - w[0], d[1] - w[1]) for w in want])) for d in seen["uavs"]]
        off = [np.hypot(d[0] - want[k][0], d[1] - want[k][1]) for d, k in zip(seen["uavs"], nearest, strict=True)]
        assert sorted(nearest) == [0, 1, 2, 3] and max(off) < 2.5, (snap["slot"], seen["uavs"], want)
    flown_m = [np.hypot(a[0] - b[0], a[1] - b[1]) for a, b in zip(*fleet_xy.values(), strict=True)]
    assert max(flown_m) > 10.0, flown_m  # the fleet flew between the two, so the page's discs moved with it
    summary_doc = json.loads((run / "summary.json").read_text())
    assert recorded[-1]["peak_aoi_s"] == summary_doc["peak_aoi_s"]
    shutil.rmtree(tmp_path / "chromium-profile", ignore_errors=True)
