"""The ground station page in headless Chromium (Debian's chromium + chromium-driver, driven by
selenium): it loads, a vehicle moves, a detection appears with its thumbnail, the PERSON FOUND
alert shows, and clicking HOLD puts an AutopilotCommand on the bus (seen by a plain subscriber).
Saves a screenshot (path printed; kept under the test's tmp dir and copied to logs/)."""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import httpx
import pytest

from conftest import REPO, RouterProcess, bus_config, wait_until
from sar_app.bench.gs_harness import GroundStationProcess, fake_vehicle, gs_config
from services.common.bus import Bus

CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
pytestmark = [
    pytest.mark.processes,  # starts OS processes (tests/conftest.py checks)
    pytest.mark.skipif(
        not os.path.exists(CHROMIUM),
        reason="needs Debian's chromium + chromium-driver: apt-get install -y chromium chromium-driver"),
]


@pytest.fixture
def browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-dev-shm-usage", f"--user-data-dir={tmp_path / 'chrome-profile'}",
                 "--window-size=1400,900"):
        opts.add_argument(flag)
    drv = webdriver.Chrome(service=Service(DRIVER), options=opts)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


def test_page_shows_vehicle_detection_and_commands_reach_bus(browser, tmp_path):
    from selenium.webdriver.common.by import By
    router = RouterProcess().start()
    cfg = gs_config(bus_config(router.endpoint), tmp_path / "gs.sqlite3")
    gs = GroundStationProcess(cfg, log_path=tmp_path / "gs.log").start()
    seen: list = []
    obs = Bus(cfg, "test_observer", liveliness=False, health=False)
    obs.subscribe_topic("autopilot/command", lambda k, m: seen.append((k, m)))
    veh = fake_vehicle(cfg, "v0", rate=50, det_period=1.0, log_path=tmp_path / "v0.log")
    box = {"type": "FeatureCollection", "frame": "enu", "features": [{
        "type": "Feature", "properties": {"role": "search_area"}, "geometry": {
            "type": "Polygon", "coordinates": [[[-25, -15], [105, -15], [105, 65], [-25, 65],
                                                [-25, -15]]]}}]}
    try:
        r = httpx.post(gs.url + "/api/v1/missions", json={"name": "field", "area": box},
                       headers={"Authorization": "Bearer dev-operator"})
        assert r.status_code == 201, r.text
        browser.get(gs.url + "/#token=dev-operator")
        js = browser.execute_script
        assert wait_until(lambda: js("return window.gsState && window.gsState.wsOpen"), 15), \
            "stream did not connect"
        assert wait_until(lambda: js("return gsState.vehicles.v0 && gsState.vehicles.v0.state"
                                     " !== undefined"), 10)
        def page_pos():  # read in one script: the list is re-rendered under us
            xy = js("const e = document.getElementById('vehicle-v0');"
                    "return e && e.dataset.x ? [e.dataset.x, e.dataset.y] : null")
            return (float(xy[0]), float(xy[1])) if xy else None

        def element(id_, what):
            return js(f"const e = document.getElementById('{id_}'); return e ? e.{what} : ''")
        assert wait_until(page_pos, 5), "vehicle v0 not listed with a position"
        p1 = page_pos()
        time.sleep(1.0)
        p2 = page_pos()
        assert abs(p2[0] - p1[0]) + abs(p2[1] - p1[1]) > 2.0, \
            f"vehicle did not move on the page ({p1} -> {p2})"
        assert wait_until(lambda: browser.find_elements(By.CSS_SELECTOR, "#detections li"), 10), \
            "no detection appeared"
        img = browser.find_element(By.CSS_SELECTOR, "#detections li img")
        assert wait_until(lambda: js("return arguments[0].complete && "
                                     "arguments[0].naturalWidth > 0", img), 5), "thumbnail broken"
        assert wait_until(lambda: "hidden" not in browser.find_element(
            By.ID, "alert").get_attribute("class"), 10), "no PERSON FOUND alert"
        alert = browser.find_element(By.ID, "alert").text
        assert "PERSON FOUND" in alert and "lat 47.05" in alert and "local E 4" in alert
        assert "ok" in element("link-v0", "className")
        n = len(seen)
        browser.find_element(By.ID, "btn-hold").click()
        assert wait_until(lambda: len(seen) > n, 5), "clicking HOLD did not reach the bus"
        key, msg = seen[-1]
        assert key == "sar/v0/autopilot/command" and msg.command == "hold"
        assert msg.issued_by == "dev-operator"
        assert wait_until(lambda: "HOLD" in element("link-v0", "textContent"), 5)
        time.sleep(0.5)  # let the map draw the latest frame
        shot = tmp_path / "ground_station_page.png"
        browser.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
        keep = REPO / "logs" / "ground_station_page.png"
        keep.parent.mkdir(exist_ok=True)
        shutil.copy(shot, keep)
        print(f"screenshot: {keep}")
        severe = [e["message"] for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not severe, f"page errors: {severe}"
    finally:
        veh.stop()
        obs.close()
        gs.stop()
        router.stop()
