"""The ground station page in headless Chromium (Debian's chromium + chromium-driver, driven by
selenium): it loads, a vehicle moves, a detection appears with its thumbnail, the PERSON FOUND
alert shows, and clicking HOLD puts an AutopilotCommand on the bus (seen by a plain subscriber);
and the map is checked by its pixels (where the area, the vehicle, the person and the mosaic
are drawn), with the RTL confirmation, a person's review and the sign-in without a token.
Screenshots go to logs/ (paths printed)."""
from __future__ import annotations

import os
import time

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


def keep_screenshot(browser, name: str) -> None:
    keep = REPO / "logs" / name
    keep.parent.mkdir(exist_ok=True)
    browser.save_screenshot(str(keep))
    print(f"screenshot: {keep}")


def page_errors(browser, ignore: str | None = None) -> list[str]:
    return [e["message"] for e in browser.get_log("browser") if e["level"] == "SEVERE"
            and not (ignore and ignore in e["message"])]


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
        keep_screenshot(browser, "ground_station_page.png")
        assert not page_errors(browser)
    finally:
        veh.stop()
        obs.close()
        gs.stop()
        router.stop()


def screenshot(browser):
    import cv2
    import numpy as np
    return cv2.imdecode(np.frombuffer(browser.get_screenshot_as_png(), np.uint8),
                        cv2.IMREAD_COLOR)


def page_xy(browser, lat, lon):
    """Where the page's map draws (lat, lon), in screenshot pixels."""
    return browser.execute_script(
        "const p = gsMap.latLngToContainerPoint([arguments[0], arguments[1]]);"
        "const r = gsMap.getContainer().getBoundingClientRect();"
        "return [p.x + r.left, p.y + r.top];", lat, lon)


def near_colour(img, xy, bgr, radius=4, tol=40) -> bool:
    import numpy as np
    x, y = int(round(xy[0])), int(round(xy[1]))
    patch = img[max(y - radius, 0):y + radius + 1, max(x - radius, 0):x + radius + 1]
    d = np.abs(patch.astype(int) - np.array(bgr)).max(axis=2)
    return bool((d <= tol).any())


def publish_frames(cfg, vehicle: str, centre_enu, n: int = 3):
    """Camera frames of the sim's renderer over centre_enu, as the sim publishes them."""
    import math
    from services.common.frames import rotmat_to_quat
    from services.common.messages import CameraFrameMsg
    from services.shared.camera import BodyCamera, level_pose
    from services.shared.camera_config import CameraConfig, WorldConfig
    from services.shared.world import generate_world
    world = generate_world(WorldConfig(seed=5, origin_m=(centre_enu[0] - 40, centre_enu[1] - 40),
                                       size_m=(80.0, 80.0), n_persons=1, n_distractors=2))
    cam = BodyCamera(CameraConfig(), world)
    bus = Bus(cfg, "sim", vehicle, liveliness=False, health=False)
    try:
        for i in range(n):
            pos, q = level_pose(centre_enu[0] + 6.0 * (i - 1), centre_enu[1], 15.0)
            f = cam.capture(0.1 * i, pos, q)
            bus.publish("camera/frame", CameraFrameMsg(
                frame_id=i, jpeg=f.jpeg, width=f.pose.width_px, height=f.pose.height_px,
                K=[float(v) for v in f.pose.k.ravel()],
                cam_pos=[float(v) for v in f.pose.t_world_cam],
                cam_q=[float(v) for v in rotmat_to_quat(f.pose.r_world_cam)]), vehicle=vehicle)
            time.sleep(0.3)   # the mosaic keeps the newest frames of a burst
        _ = math
    finally:
        bus.close()


def test_map_draws_where_it_should_review_and_confirmations_round_trip(browser, tmp_path):
    """Pixel checks of the geographic map (search area edge and fill, the vehicle, the person,
    the mosaic), first contact without a token, the RTL confirmation naming its target, and a
    person's review from the page to the store and the planner's command key."""
    from selenium.webdriver.common.by import By
    import pymap3d
    router = RouterProcess().start()
    cfg = gs_config(bus_config(router.endpoint), tmp_path / "gs.sqlite3")
    cfg.ground_station.mosaic.flush_interval_s = 0.5
    cfg.ground_station.mosaic.min_frame_spacing_m = 0.0
    gs = GroundStationProcess(cfg, log_path=tmp_path / "gs.log").start()
    seen: dict[str, list] = {"autopilot": [], "mission": []}
    obs = Bus(cfg, "test_observer", liveliness=False, health=False)
    obs.subscribe_topic("autopilot/command", lambda k, m: seen["autopilot"].append((k, m)))
    obs.subscribe_topic("mission/command", lambda k, m: seen["mission"].append(m))
    veh = fake_vehicle(cfg, "v0", rate=50, det_period=1.0, log_path=tmp_path / "v0.log")
    area = [[-25, -15], [105, -15], [105, 65], [-25, 65], [-25, -15]]
    box = {"type": "FeatureCollection", "frame": "enu", "features": [{
        "type": "Feature", "properties": {"role": "search_area"},
        "geometry": {"type": "Polygon", "coordinates": [area]}}]}
    js = browser.execute_script
    try:
        r = httpx.post(gs.url + "/api/v1/missions", json={"name": "field", "area": box},
                       headers={"Authorization": "Bearer dev-operator"})
        assert r.status_code == 201, r.text
        # first contact: no token anywhere, a loopback ground station with dev tokens
        browser.get(gs.url + "/")
        assert wait_until(lambda: "dev-viewer (viewer)" in browser.find_element(
            By.ID, "who").text, 15), browser.find_element(By.ID, "who").text
        assert "dev-operator" in browser.find_element(By.ID, "signin-hint").text
        browser.get(gs.url + "/#token=dev-operator")
        browser.refresh()
        assert wait_until(lambda: js("return window.gsState && gsState.wsOpen && "
                                     "gsState.home !== null && !!gsState.vehicles.v0 && "
                                     "!!gsState.vehicles.v0.state"), 20)
        assert wait_until(lambda: js("return Object.keys(gsState.persons).length > 0"), 15)
        home = js("return gsState.home")
        to_ll = lambda e, n: pymap3d.enu2geodetic(e, n, 0.0, home["lat"], home["lon"],  # noqa
                                                  home["alt"])[:2]
        # the mosaic: frames over the area's west part, drawn under everything
        publish_frames(cfg, "v0", (0.0, 20.0))
        assert wait_until(lambda: httpx.get(gs.url + "/api/v1/basemaps", headers={
            "Authorization": "Bearer dev-viewer"}).json()["mosaic"] is not None, 20)
        info = httpx.get(gs.url + "/api/v1/basemaps",
                         headers={"Authorization": "Bearer dev-viewer"}).json()["mosaic"]
        assert info["max_zoom"] == 23 and info["tiles"] > 20
        assert wait_until(lambda: js("return !!gsState.mosaicLayer && "
                                     "document.querySelectorAll('.mosaic img.leaflet-tile-loaded')"
                                     ".length > 0"), 20), "no mosaic tile drawn"
        time.sleep(1.0)
        img = screenshot(browser)
        # the area's west edge: its outline colour #7fa8ff, where the map says
        assert near_colour(img, page_xy(browser, *to_ll(-25.0, 50.0)), (255, 168, 127)), \
            "search area edge not drawn where expected"
        # inside the area (no mosaic there) the fill is bluer than just outside it
        inside = img[tuple(int(v) for v in page_xy(browser, *to_ll(95.0, -10.0))[::-1])]
        outside = img[tuple(int(v) for v in page_xy(browser, *to_ll(95.0, -25.0))[::-1])]
        assert int(inside[0]) - int(outside[0]) >= 8, (inside, outside)
        # the vehicle: a dot of its colour (#4fc3f7) at its reported position
        pos = js("return gsState.vehicles.v0.state.pos")
        img = screenshot(browser)
        assert near_colour(img, page_xy(browser, *to_ll(pos[0], pos[1])), (247, 195, 79), 6), \
            f"vehicle not drawn at {pos}"
        # the person: a red (#ff1744) marker at its lat/lon
        person = httpx.get(gs.url + "/api/v1/persons",
                           headers={"Authorization": "Bearer dev-viewer"}).json()[0]
        # (its ring of radius 14 px: detections may be drawn over its centre)
        assert near_colour(img, page_xy(browser, person["lat"], person["lon"]), (68, 23, 255),
                           16)
        # the mosaic pixels are the camera's ground, not the page's background
        xy = page_xy(browser, *to_ll(0.0, 20.0))
        patch = img[int(xy[1]) - 20:int(xy[1]) + 20, int(xy[0]) - 20:int(xy[0]) + 20]
        assert patch.std() > 8 and abs(patch.mean(axis=(0, 1)) - (43, 38, 32)).max() > 15

        # RTL names its target and waits for the operator's confirmation
        browser.find_element(By.CSS_SELECTOR, "#target option[value='v0']").click()
        n = len(seen["autopilot"])
        browser.find_element(By.ID, "btn-rtl").click()
        assert wait_until(lambda: js("return document.getElementById('confirm').open"), 5)
        assert browser.find_element(By.ID, "confirm-text").text == "RTL v0?"
        browser.find_element(By.ID, "confirm-no").click()
        time.sleep(0.5)
        assert len(seen["autopilot"]) == n, "RTL went out without confirmation"
        browser.find_element(By.ID, "btn-rtl").click()
        assert wait_until(lambda: js("return document.getElementById('confirm').open"), 5)
        browser.find_element(By.ID, "confirm-yes").click()
        assert wait_until(lambda: len(seen["autopilot"]) > n, 5)
        assert seen["autopilot"][-1][1].command == "rtl"
        assert seen["autopilot"][-1][0] == "sar/v0/autopilot/command"

        # a person's review from the page: stored, shown, sent to the planner
        key = f"{person['vehicle']}-{person['person_id']}"
        browser.find_element(By.CSS_SELECTOR, f"#person-{key} button[data-v='rejected']").click()
        assert wait_until(lambda: any(m.command == "review" for m in seen["mission"]), 5)
        cmd = next(m for m in seen["mission"] if m.command == "review")
        assert cmd.args["verdict"] == "rejected" and cmd.issued_by == "dev-operator"
        stored = httpx.get(gs.url + "/api/v1/persons",
                           headers={"Authorization": "Bearer dev-viewer"}).json()[0]
        assert stored["review"] == "rejected"
        assert wait_until(lambda: browser.find_element(By.ID, f"person-{key}").get_attribute(
            "data-status") == "REJECTED", 5)
        xy = page_xy(browser, person["lat"], person["lon"])
        # the map redraws at 4 Hz: wait for the frame that shows the verdict
        assert wait_until(lambda: near_colour(screenshot(browser), xy, (136, 136, 136), 16,
                                              tol=20), 5, 0.2), "rejected person not greyed"
        assert not near_colour(screenshot(browser), xy, (68, 23, 255), 16, tol=30), \
            "still drawn as a find"
        keep_screenshot(browser, "ground_station_map.png")
        assert not page_errors(browser, ignore="/mosaic/")   # tiles beyond the mosaic: 404
    finally:
        veh.stop()
        obs.close()
        gs.stop()
        router.stop()
