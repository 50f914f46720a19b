"""The session view in a real browser: headless Chromium (Debian's chromium + chromium-driver, driven
by selenium) watches a lockstep session of `lbdsil launch --view`.

The screenshots are compared by what they show, not pixel by pixel: the UAV discs and the sensor
squares are found by colour (connected components), counted, and the discs must move between two
screenshots while the slot on the page advances. Everything is on 127.0.0.1; the launcher, its
children and the browser are stopped by the test, also on failure. Without Chromium the test is
skipped, unless LBDSIL_REQUIRE_BROWSER is set (CI sets it: there a missing browser is a failure).
"""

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
SLOTS = 120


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


def _components(mask: np.ndarray, min_px: int, max_px: int) -> list[tuple[float, float]]:
    """Centroids (row, col) of the connected components of `mask` whose size lies in [min_px, max_px]."""
    labels, n = ndimage.label(mask)
    if n == 0:
        return []
    sizes = ndimage.sum(mask, labels, range(1, n + 1))
    keep = [k + 1 for k in range(n) if min_px <= sizes[k] <= max_px]
    return [tuple(c) for c in ndimage.center_of_mass(mask, labels, keep)] if keep else []


def what_the_map_shows(png: bytes, rect: dict) -> dict:
    """UAV discs (the UAV blue, about pi 7^2 px each) and sensor squares (green to red with no blue,
    8 x 8 px) on the map canvas of a screenshot. A square under a disc or on a circle's outline is
    not counted, so the sensors found are at most the layout's."""
    from matplotlib import image

    rgb = image.imread(io.BytesIO(png), format="png")[..., :3] * 255.0
    x0, y0 = int(rect["x"]), int(rect["y"])
    crop = rgb[y0 + 2 : y0 + int(rect["height"]) - 2, x0 + 2 : x0 + int(rect["width"]) - 2]
    uav = np.all(np.abs(crop - UAV_RGB) < 40, axis=-1)
    r, g, b = crop[..., 0], crop[..., 1], crop[..., 2]
    sensor = (b < 70) & (np.maximum(r, g) > 150) & ~uav
    return {"uavs": _components(uav, 60, 400), "sensors": _components(sensor, 30, 90)}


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
            canvas = browser.find_element("id", "map").rect
            slot1, updates1 = int(data("slot")), int(data("updates"))
            shot1 = browser.get_screenshot_as_png()
            rows = browser.execute_script("return document.querySelectorAll('#fleet tbody tr.uav').length;")
            summary = browser.find_element("id", "summary").text
            _wait("the page to follow the session", lambda: int(data("slot")) >= slot1 + 8, 90, launch)
            slot2, updates2 = int(data("slot")), int(data("updates"))
            shot2 = browser.get_screenshot_as_png()
            status = browser.find_element("id", "status").text
            # the page's history holds every slot from the first on (the plot and the tracks have no gap)
            gapless = browser.execute_script("return hist.length > 0 && hist.every((h, i) => h.slot === i);")
        finally:
            browser.quit()
        (tmp_path / "view-1.png").write_bytes(shot1)  # kept for whoever reads a failure
        (tmp_path / "view-2.png").write_bytes(shot2)
        assert launch.wait(300) == 0, (tmp_path / "launch.log").read_text()[-2000:]
    shown = re.match(r"slot (\d+) ", summary)
    assert rows == 4 and "50/50 sensors up" in summary and shown and int(shown.group(1)) >= slot1 and status == "live"
    first, second = what_the_map_shows(shot1, canvas), what_the_map_shows(shot2, canvas)
    assert len(first["uavs"]) == 4 and len(second["uavs"]) == 4, (first["uavs"], second["uavs"])
    assert 40 <= len(first["sensors"]) <= 50 and 40 <= len(second["sensors"]) <= 50, (
        len(first["sensors"]),
        len(second["sensors"]),
    )
    assert slot2 >= slot1 + 8 and updates2 > updates1 and gapless
    moved = [min(np.hypot(a[0] - b[0], a[1] - b[1]) for b in second["uavs"]) for a in first["uavs"]]
    assert max(moved) > 3.0, moved  # the fleet flew on the page, not only in the counter
    recorded = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert "layout" in recorded[0] and [d["slot"] for d in recorded[1:]] == list(range(SLOTS + 1))
    summary_doc = json.loads((run / "summary.json").read_text())
    assert recorded[-1]["peak_aoi_s"] == summary_doc["peak_aoi_s"]
    shutil.rmtree(tmp_path / "chromium-profile", ignore_errors=True)
