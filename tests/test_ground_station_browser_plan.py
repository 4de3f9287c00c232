"""Planning on the page's map in headless Chromium (Debian's chromium + chromium-driver, driven
by selenium), against a real ground station process, a router and a fake vehicle: the test
clicks a 200 x 150 m search area's corners, drags one, changes the altitude, reads the live
preview, starts it through the confirmation dialog and checks that the planner's command
carries the page's polygon (every vertex within 0.1 m; the page's vertices within a pixel of
where they were clicked or dropped) and that the planner's own code flies lanes inside it. A
drawing crossing a no-fly zone shows the warning; vertices are added, removed and undone; a
KML file fills the same shapes; a viewer sees the drawing and its preview but its start is
refused. And the page's picture is per mission: the map, lists and PERSON FOUND banner follow
the selected mission, and a vehicle's ground link shows lost since / back.

Every click and key press of the coordinator is counted (the drawn-previewed-started flow's
count and the preview's time after a vertex drag are also reported by `sar bench gs-page`)."""
from __future__ import annotations

import os
import time

import httpx
import numpy as np
import pymap3d
import pytest

from conftest import RouterProcess, bus_config, wait_until
from sar_app.bench.gs_harness import GroundStationProcess, fake_vehicle, gs_config
from services.common.bus import Bus
from test_ground_station_browser import browser, keep_screenshot, page_errors  # noqa: F401

CHROMIUM = "/usr/bin/chromium"
pytestmark = [
    pytest.mark.processes,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium + "
                       "chromium-driver: apt-get install -y chromium chromium-driver"),
]
OP = {"Authorization": "Bearer dev-operator"}
VIEW = {"Authorization": "Bearer dev-viewer"}
# the area's corners, ENU metres around the vehicles' home: 200 x 150 m
CORNERS = [(-90.0, -60.0), (110.0, -60.0), (110.0, 90.0), (-90.0, 90.0)]
SIZE = "const r = arguments[0].getBoundingClientRect(); return [r.width, r.height]"


class Stack:
    def __init__(self, tmp_path):
        self.router = RouterProcess().start()
        self.cfg = gs_config(bus_config(self.router.endpoint, **{"run.vehicles": 1}),
                             tmp_path / "gs.sqlite3")
        self.gs = GroundStationProcess(self.cfg, log_path=tmp_path / "gs.log").start()
        self.commands: list = []
        self.obs = Bus(self.cfg, "test_observer", liveliness=False, health=False)
        self.obs.subscribe_topic("mission/command", lambda k, m: self.commands.append(m))
        self.veh = fake_vehicle(self.cfg, "v0", rate=20, det_period=1.0,
                                log_path=tmp_path / "v0.log")

    def close(self):
        self.veh.stop()
        self.obs.close()
        self.gs.stop()
        self.router.stop()


class Coordinator:
    """The page, driven as a person would, counting every click and key press."""

    def __init__(self, browser):
        from selenium.webdriver.common.by import By
        self.b, self.By, self.actions = browser, By, 0
        self.js = browser.execute_script

    def click(self, id_):
        self.b.find_element(self.By.ID, id_).click()
        self.actions += 1

    def map_click(self, px):
        from selenium.webdriver.common.action_chains import ActionChains
        el = self.b.find_element(self.By.ID, "map")
        w, h = self.js(SIZE, el)
        ActionChains(self.b).move_to_element_with_offset(el, px[0] - w / 2, px[1] - h / 2) \
            .click().perform()
        self.actions += 1

    def map_drag(self, px, dx, dy):
        from selenium.webdriver.common.action_chains import ActionChains
        el = self.b.find_element(self.By.ID, "map")
        w, h = self.js(SIZE, el)
        ch = ActionChains(self.b).move_to_element_with_offset(el, px[0] - w / 2, px[1] - h / 2)
        ch.click_and_hold()
        for _ in range(4):
            ch.move_by_offset(dx // 4, dy // 4)
        ch.release().perform()
        self.actions += 1       # one press-move-release
        return [px[0] + 4 * (dx // 4), px[1] + 4 * (dy // 4)]

    def type_into(self, id_, text):
        from selenium.webdriver.common.keys import Keys
        el = self.b.find_element(self.By.ID, id_)
        el.click()
        el.send_keys(Keys.CONTROL, "a")
        el.send_keys(text)
        self.actions += 2 + len(text)   # the click, Ctrl+A, the characters

    def pixel(self, e, n):
        return self.js("const p = gsMap.latLngToContainerPoint(gsEnuToLatLon(arguments[0], "
                       "arguments[1])); return [Math.round(p.x), Math.round(p.y)]", e, n)

    def preview_after(self, seq):
        """Wait for a preview newer than request seq; its answer."""
        if not wait_until(lambda: self.js("return gsPlan.shownSeq > arguments[0] && "
                                          "!gsPlan.busy && !gsPlan.pending", seq), 30, 0.05):
            keep_screenshot(self.b, "ground_station_plan_failed.png")
            raise AssertionError(self.js("return [gsPlan.error, gsPlan.seq, gsPlan.shownSeq, "
                                         "!!gsPlan.area, gsPlan.drawing]"))
        return self.js("return gsPlan.last")

    def seq(self):
        return self.js("return gsPlan.seq")


def open_page(browser, gs_url, token, vehicle=True):
    browser.get(gs_url + f"/#token={token}")
    browser.refresh()          # a new fragment alone does not reload the page
    js = browser.execute_script
    assert wait_until(lambda: js("return window.gsState && gsState.wsOpen && gsState.home "
                                 "!== null" + (" && !!gsState.vehicles.v0" if vehicle else "")),
                      20), "page did not connect"


def draw_area(c: Coordinator, corners):
    c.click("btn-draw-area")
    pts = [c.pixel(*p) for p in corners]
    for px in pts + [pts[0]]:        # the first corner again closes the polygon
        c.map_click(px)
    return pts


def test_draw_drag_preview_start_and_the_planner_gets_the_polygon(browser, tmp_path):  # noqa: F811
    from services.shared.planning.mission_plans import parse_mission, plan_vehicles
    from services.shared.planning.areas import GeoPoint
    from shapely import LineString, Point
    st = Stack(tmp_path)
    c = Coordinator(browser)
    try:
        open_page(browser, st.gs.url, "dev-operator")
        home = c.js("return gsState.home")
        seq0 = c.seq()
        pts = draw_area(c, CORNERS)
        first = c.preview_after(seq0)
        assert first["summary"]["altitude_m"] == 15 and first["vehicles"][0]["vehicle"] == "v0"
        # the corners are where they were clicked (to the pixel: the click lands on the
        # element's fractional-pixel grid)
        def drawn_px():
            return c.js("return gsPlan.area.getLatLngs()[0].map((p) => { "
                        "const q = gsMap.latLngToContainerPoint(p); return [q.x, q.y]; })")
        assert np.abs(np.array(drawn_px()) - np.array(pts)).max() <= 1.0, (drawn_px(), pts)
        # drag the north-east corner 40 px east, 32 px north
        seq1 = c.seq()
        dropped_px = c.map_drag(pts[2], 40, -32)
        dragged = c.preview_after(seq1)
        t = c.js("return gsPlan.timings.filter((x) => x.why === 'drag')")
        assert t and not t[-1].get("provisional"), c.js("return gsPlan.timings")
        first_shown = t[0]
        print(f"after the drag: a preview in {first_shown['ms']} ms"
              f"{' (provisional, the last lane angle)' if first_shown.get('provisional') else ''},"
              f" the plan as flown in {t[-1]['ms']} ms (its planning {t[-1]['planning_ms']} ms)")
        assert dragged["summary"]["area_m2"] > first["summary"]["area_m2"]
        want_px = pts[:2] + [dropped_px] + pts[3:]
        assert np.abs(np.array(drawn_px()) - np.array(want_px)).max() <= 1.0, drawn_px()
        want = c.js("return gsPlan.area.getLatLngs()[0].map((p) => [p.lat, p.lng])")
        # the altitude: the preview follows (GSD and a person's pixels with it)
        seq2 = c.seq()
        c.type_into("m-alt", "20")
        higher = c.preview_after(seq2)
        while higher["summary"]["altitude_m"] != 20:      # a preview of a half-typed value
            higher = c.preview_after(c.js("return gsPlan.shownSeq"))
        assert higher["summary"]["gsd_cm"] > dragged["summary"]["gsd_cm"]
        assert higher["summary"]["person_px"][0] < dragged["summary"]["person_px"][0]
        text = browser.find_element(c.By.ID, "plan-summary").text
        assert "lanes" in text and "GSD" in text and "min" in text and "Wh" in text, text
        assert "v0" in browser.find_element(c.By.ID, "plan-out").text
        assert higher["warnings"] == [], higher["warnings"]
        lanes_drawn = c.js("return planLayer.getLayers().filter((l) => "
                           "l.options.className === 'plan-lanes').length")
        assert lanes_drawn == len(higher["vehicles"]) == 1
        # start: the confirmation names the vehicle
        n = len(st.commands)
        c.click("btn-plan-start")
        assert wait_until(lambda: c.js("return document.getElementById('confirm').open"), 5)
        assert "v0" in browser.find_element(c.By.ID, "confirm-text").text
        c.click("confirm-yes")
        assert wait_until(lambda: any(m.command == "start" for m in st.commands[n:]), 15)
        cmd = next(m for m in st.commands[n:] if m.command == "start")
        print(f"drawn, dragged, altitude changed, previewed and started in {c.actions} "
              "clicks and key presses")
        # the planner's view of the command: the polygon as the page drew it
        origin = GeoPoint(home["lat"], home["lon"], home["alt"])
        parsed = parse_mission(cmd.args, st.cfg.planner, fallback_home=origin)
        area = parsed.area
        assert parsed.cfg.altitude_m == 20
        got = np.array(area.polygon.exterior.coords)[:-1]
        h = area.home
        for lat, lon in want:
            e, nn, _ = pymap3d.geodetic2enu(lat, lon, h.alt, h.lat, h.lon, h.alt)
            err = np.hypot(got[:, 0] - e, got[:, 1] - nn).min()
            assert err < 0.1, f"vertex ({lat}, {lon}) is {err:.3f} m from the planner's polygon"
        assert len(got) == 4
        # and the lanes it flies lie inside it: each lane's middle in the polygon, its ends
        # within turnaround_m plus half a lane spacing of it (a lane runs past the edge and
        # images half a spacing either side)
        plans = plan_vehicles(parsed, ["v0"])
        p = plans["v0"]
        grown = area.polygon.buffer(parsed.cfg.turnaround_m + p.spacing_m / 2)
        lanes = list(p.search.lanes().values())
        assert len(lanes) >= 5
        for a, b in lanes:
            assert grown.contains(LineString([a, b]))
            assert area.polygon.contains(Point((a + b) / 2))
        # the status line follows the command: pending until the coordinator's answer (every
        # vehicle's executor acknowledged), then done
        line = lambda: browser.find_element(c.By.ID, "status").text  # noqa: E731
        assert wait_until(lambda: "start pending" in line(), 10), line()
        from services.common.messages import EventMsg
        st.obs.publish("events", EventMsg(level="info", source="coordinator",
                                          text="start: v0: preflight checks",
                                          command_id=cmd.command_id, accepted=True))
        assert wait_until(lambda: "start done: start: v0: preflight checks" in line(), 10), \
            line()
        # the record keeps the drawing and the settings
        mid = cmd.mission_id or cmd.args["mission_id"]
        rec = httpx.get(st.gs.url + f"/api/v1/missions/{mid}", headers=VIEW).json()
        assert rec["definition"]["altitude_m"] == 20 and rec["definition"]["vehicles"] == ["v0"]
        ring = rec["definition"]["area"]["features"][0]["geometry"]["coordinates"][0]
        assert np.abs(np.array(ring[:-1])[:, ::-1] - np.array(want)).max() < 1e-9
        assert rec["summary"]["geofence_m"] == 500 and rec["state"] == "started"
        assert wait_until(lambda: c.js("return gsState.mission") == mid, 10)
        assert c.js("return gsPlan.area") is None        # the drawing became the mission
        # the stored mission copied back into the drawing: the same corners and settings
        assert wait_until(lambda: c.js("return !!gsState.preview && gsState.preview.summary"
                                       ".altitude_m === 20"), 10)
        seq = c.seq()
        c.click("btn-edit-copy")
        copy = c.preview_after(seq)
        back = c.js("return gsPlan.area.getLatLngs()[0].map((p) => [p.lat, p.lng])")
        for (la, lo), (lb, lob) in zip(back, want):
            e, nn, _ = pymap3d.geodetic2enu(la, lo, 0, lb, lob, 0)
            assert np.hypot(e, nn) < 0.1
        assert copy["summary"]["altitude_m"] == 20 and copy["summary"]["lanes"] == \
            higher["summary"]["lanes"]
        keep_screenshot(browser, "ground_station_plan.png")
        assert not page_errors(browser, ignore="/mosaic/")
    finally:
        st.close()


def test_no_fly_warning_import_and_a_viewers_start_refused(browser, tmp_path):  # noqa: F811
    st = Stack(tmp_path)
    c = Coordinator(browser)
    try:
        open_page(browser, st.gs.url, "dev-operator")
        seq = c.seq()
        draw_area(c, CORNERS)
        c.preview_after(seq)
        # a no-fly zone across the area's east edge
        seq = c.seq()
        c.click("btn-draw-nofly")
        zone = [c.pixel(*p) for p in [(80, 0), (160, 0), (160, 40), (80, 40)]]
        for px in zone + [zone[0]]:
            c.map_click(px)
        got = c.preview_after(seq)
        assert [w["code"] for w in got["warnings"]] == ["no_fly"], got["warnings"]
        assert wait_until(lambda: "crosses no-fly zone 1" in browser.find_element(
            c.By.CSS_SELECTOR, "#plan-warnings li[data-code='no_fly']").text, 5)
        # undo: the zone goes, and its warning with it
        seq = c.seq()
        c.click("btn-undo")
        assert c.preview_after(seq)["warnings"] == []
        assert c.js("return gsPlan.noFly.length") == 0
        # a KML file fills the same editable shapes (area, no-fly zone, home)
        home = c.js("return gsState.home")
        ll = lambda e, n: pymap3d.enu2geodetic(  # noqa: E731
            e, n, 0, home["lat"], home["lon"], home["alt"])
        ring = lambda pts: " ".join(f"{ll(*p)[1]:.8f},{ll(*p)[0]:.8f}" for p in pts)  # noqa
        kml = tmp_path / "slope.kml"
        kml.write_text(
            '<?xml version="1.0"?><kml xmlns="http://www.opengis.net/kml/2.2"><Document>'
            f"<Placemark><name>slope</name><Polygon><outerBoundaryIs><LinearRing><coordinates>"
            f"{ring([(0, 0), (120, 0), (120, 80), (0, 80), (0, 0)])}</coordinates></LinearRing>"
            "</outerBoundaryIs></Polygon></Placemark><Placemark><name>no-fly hut</name><Polygon>"
            "<outerBoundaryIs><LinearRing><coordinates>"
            f"{ring([(50, 30), (70, 30), (70, 50), (50, 50), (50, 30)])}"
            "</coordinates></LinearRing></outerBoundaryIs></Polygon></Placemark></Document></kml>")
        seq = c.seq()
        browser.find_element(c.By.ID, "m-file").send_keys(str(kml))
        got = c.preview_after(seq)
        assert c.js("return gsPlan.noFly.length") == 1
        assert got["summary"]["area_m2"] == pytest.approx(120 * 80, rel=0.01)
        assert [w["code"] for w in got["warnings"]] == ["no_fly"]
        # vertices added (a click on an edge's mid-point), removed (right-click), undone
        corners = lambda: c.js("return gsPlan.area.getLatLngs()[0].map((p) => { "  # noqa: E731
                               "const q = gsMap.latLngToContainerPoint(p); return [q.x, q.y]; })")
        four = corners()
        assert len(four) == 4
        seq = c.seq()
        c.map_click([round((four[0][0] + four[1][0]) / 2), round((four[0][1] + four[1][1]) / 2)])
        assert wait_until(lambda: len(corners()) == 5, 5), corners()
        five = c.preview_after(seq)
        seq = c.seq()
        from selenium.webdriver.common.action_chains import ActionChains
        el = browser.find_element(c.By.ID, "map")
        w, h = c.js(SIZE, el)
        ActionChains(browser).move_to_element_with_offset(
            el, round(four[2][0]) - w / 2, round(four[2][1]) - h / 2).context_click().perform()
        c.actions += 1
        assert wait_until(lambda: len(corners()) == 4, 5), corners()
        cut = c.preview_after(seq)
        assert cut["summary"]["area_m2"] < five["summary"]["area_m2"] * 0.75   # a corner gone
        seq = c.seq()
        c.click("btn-undo")
        assert wait_until(lambda: len(corners()) == 5, 5)
        assert c.preview_after(seq)["summary"]["area_m2"] == pytest.approx(
            five["summary"]["area_m2"], rel=1e-6)

        # a viewer: sees the drawing and its preview, cannot start it
        n_missions = len(httpx.get(st.gs.url + "/api/v1/missions", headers=VIEW).json())
        n_cmds = len(st.commands)
        open_page(browser, st.gs.url, "dev-viewer")
        assert wait_until(lambda: "viewer" in browser.find_element(c.By.ID, "who").text, 10)
        seq = c.seq()
        draw_area(c, CORNERS)
        assert c.preview_after(seq)["summary"]["lanes"] > 0
        assert not browser.find_element(c.By.ID, "btn-plan-start").is_enabled()
        c.js("startPlan()")                  # the button forced: the ground station says no
        assert wait_until(lambda: c.js("return document.getElementById('confirm').open"), 5)
        c.click("confirm-yes")
        assert wait_until(lambda: "start failed: 403" in browser.find_element(
            c.By.ID, "status").text, 10), browser.find_element(c.By.ID, "status").text
        time.sleep(0.5)
        assert len(httpx.get(st.gs.url + "/api/v1/missions", headers=VIEW).json()) == n_missions
        assert not any(m.command == "start" for m in st.commands[n_cmds:])
        keep_screenshot(browser, "ground_station_plan_viewer.png")
        assert not page_errors(browser, ignore="403")
    finally:
        st.close()


def test_the_picture_follows_the_selected_mission(browser, tmp_path):  # noqa: F811
    """Mission A's find stays A's: with B (running) on the page, A's persons, detections and
    tracks are hidden and labelled, A's person re-sent never raises the banner, B's new find
    does; choosing A shows A's."""
    from services.common.messages import ConfirmedPersonMsg
    st = Stack(tmp_path)
    c = Coordinator(browser)
    api = st.gs.url + "/api/v1"
    box = {"type": "FeatureCollection", "frame": "enu", "features": [{
        "type": "Feature", "properties": {"role": "search_area"}, "geometry": {
            "type": "Polygon", "coordinates": [[[-25, -15], [105, -15], [105, 65], [-25, 65],
                                                [-25, -15]]]}}]}
    det = Bus(st.cfg, "detector", "v0", liveliness=False, health=False)
    try:
        a = httpx.post(api + "/missions", json={"name": "first", "area": box}, headers=OP).json()
        r = httpx.post(api + f"/missions/{a['id']}/start", json={}, headers=OP)
        assert r.status_code == 200
        # the fake vehicle's find (p1, its third detection) is the first mission's
        assert wait_until(lambda: httpx.get(api + f"/persons?mission={a['id']}",
                                            headers=VIEW).json(), 20)
        b = httpx.post(api + "/missions", json={"name": "second", "area": box}, headers=OP).json()
        r = httpx.post(api + f"/missions/{b['id']}/start", json={}, headers=OP)
        assert r.status_code == 200
        p1 = httpx.get(api + f"/persons?mission={a['id']}", headers=VIEW).json()[0]
        open_page(browser, st.gs.url, "dev-operator")
        assert wait_until(lambda: c.js("return gsState.mission") == b["id"], 10)
        scope = browser.find_element(c.By.ID, "mission-scope")
        assert wait_until(lambda: "1 person(s) found outside this mission hidden"
                          in scope.text, 10), \
            scope.text
        assert c.js("return Object.keys(gsState.persons).length") == 0
        assert "hidden" in browser.find_element(c.By.ID, "alert").get_attribute("class")
        # mission A's person re-sent (a detector re-sends every confirmed person): no banner
        resend = ConfirmedPersonMsg(person_id=p1["person_id"], world_pos=p1["world_pos"],
                                    lat=p1["lat"], lon=p1["lon"], n_detections=3, n_frames=3,
                                    score=0.8, verified=True)
        for _ in range(3):
            det.publish("persons", resend, vehicle="v0")
            time.sleep(0.4)
        assert wait_until(lambda: c.js("return gsState.foreign.size") == 1, 10)
        assert "hidden" in browser.find_element(c.By.ID, "alert").get_attribute("class")
        assert c.js("return Object.keys(gsState.persons).length") == 0
        # the running mission's detections show live; the first mission's are not listed
        a_dets = {d["id"] for d in httpx.get(api + f"/detections?mission={a['id']}&limit=1000",
                                               headers=VIEW).json()}
        assert wait_until(lambda: c.js("return gsState.detections.length") > 0, 10)
        shown = set(c.js("return gsState.detections.map((d) => d.id)"))
        assert a_dets and not (shown & a_dets)
        # a find of the running mission raises the banner
        det.publish("persons", ConfirmedPersonMsg(
            person_id="p9", world_pos=[80.0, 50.0, 0.0], n_detections=4, n_frames=3, score=0.9,
            verified=True), vehicle="v0")
        assert wait_until(lambda: "hidden" not in browser.find_element(
            c.By.ID, "alert").get_attribute("class"), 10), \
            "no banner for the running mission's find"
        assert "p9" in browser.find_element(c.By.ID, "alert").text
        assert c.js("return Object.keys(gsState.persons)") == ["v0/p9"]
        # choose the first mission: its person and detections, not the second's
        browser.find_element(c.By.CSS_SELECTOR, f"#mission option[value='{a['id']}']").click()
        assert wait_until(lambda: c.js("return Object.keys(gsState.persons)") ==
                          [f"v0/{p1['person_id']}"], 10)
        assert wait_until(lambda: set(c.js("return gsState.detections.map((d) => d.id)"))
                          == a_dets, 10)
        assert "not the running one" in scope.text
        assert browser.find_element(c.By.ID, f"person-v0-{p1['person_id']}")
        keep_screenshot(browser, "ground_station_per_mission.png")
        # the coordinator's ground link of a vehicle: lost since, then back
        from services.common.messages import FleetStatusMsg
        coord = Bus(st.cfg, "coordinator", liveliness=False, health=False)
        try:
            lost_at = time.time() - 4.0
            ground = lambda: c.js("const e = document.getElementById('vehicle-v0-ground');"  # noqa
                                  " return e ? e.textContent : ''")
            assert wait_until(lambda: coord.publish("mission/fleet", FleetStatusMsg(vehicles={
                "v0": {"state": "SEARCH", "link": "lost", "silent_s": 4.0, "since": lost_at}}))
                or "ground link lost since" in ground(), 10, 0.5), ground()
            assert wait_until(lambda: coord.publish("mission/fleet", FleetStatusMsg(vehicles={
                "v0": {"state": "SEARCH", "link": "up", "silent_s": 0.1, "since": 0.0}}))
                or "ground link up (back" in ground(), 10, 0.5), ground()
        finally:
            coord.close()
        assert not page_errors(browser, ignore="/mosaic/")
    finally:
        det.close()
        st.close()


@pytest.mark.slow   # seeds a mission's mosaic (184 sim frames) and drives the page
def test_bench_gs_page_record(tmp_path, capsys):
    """`sar bench gs-page`, small: one load, the plan drawn and started, one corner drag."""
    from sar_app.bench.gs_page import format_gs_page
    from support.bench_record import bench_record
    rec = bench_record(capsys, tmp_path, "gs-page", "--detections", "50", "--minutes", "1",
                       "--loads", "1", "--drags", "1")
    assert rec["config"] is None and rec["seeds"] == []      # it builds its own config
    assert rec["args"]["loads"] == 1 and rec["args"]["drags"] == 1
    out = rec["figures"]
    assert out["data"]["detections"] == 50 and out["data"]["track_points"] == 120
    assert len(out["loads"]) == 1 and out["drawn_ms_median"] == out["loads"][0]["drawn_ms"] > 0
    assert out["plan_started"] is True and out["plan_actions"] <= out["plan_actions_target"]
    assert len(out["exact_after_drag_ms"]) == 1 and out["exact_after_drag_ms_median"] > 0
    assert out["ok"] is (out["drawn_ms_median"] < 1000.0 and out["preview_after_drag_ms_median"]
                         <= out["preview_target_ms"])
    assert rec["headline"] == {
        "ground station page, 20-minute mission drawn, median [ms]": out["drawn_ms_median"],
        "plan on the map, clicks and key presses to start": out["plan_actions"],
        "plan preview after a corner drag, median [ms]": out["preview_after_drag_ms_median"]}
    assert "plan on the map: 200 x 150 m drawn" in format_gs_page(out)
