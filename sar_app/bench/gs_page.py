"""`sar bench gs-page`: how fast the ground station's page loads and draws a long mission.

Seeds a ground-station database with what a 20-minute mission leaves (two vehicles' tracks at
the stored 1 Hz, >= 1000 detections with crops, persons, the live mosaic of the sim camera's
frames along the lanes), serves it with a real ground-station process, and loads the page in
headless Chromium `--loads` times. Per load: `drawn_ms`, navigation start to the first map
frame with the whole history drawn (window.gsState.drawnAt), and `mosaic_ms`, to the mosaic
layer's first complete tile load. Prints medians (the machine is shared: medians, not means).

Then planning on the map (issue 35), as a coordinator does it: from a blank page (an operator,
the run's home known, no drawing), the 200 x 150 m search area's corners clicked, the preview
read, started through the confirmation dialog; `plan_actions` counts the clicks and key
presses (target <= 12). A corner is then dragged `--drags` times: `preview_after_drag_ms`,
from the end of the drag to the first new preview drawn (the page's own timing,
gsPlan.timings: provisional, the lanes at the angle the planner chose last), and
`exact_after_drag_ms` to the plan as it will be flown (the planner's search for the best lane
angle included), against `planning_ms`, the planner's code alone in those answers (target:
a preview <= 200 ms). `ok`: the page drawn in < 1 s (median) and, with planning, the plan
started in <= 12 actions and the median preview after a drag within its 200 ms.
"""
from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from sar_app.bench.harness import register

HOME = (47.397742, 8.545594, 488.0)
AREA = [[0, 0], [120, 0], [120, 80], [0, 80], [0, 0]]
MISSION_ID = "m-bench"


def seed(db_path: Path, n_detections: int, minutes: float) -> dict:
    import cv2
    import numpy as np

    from ground_station.mosaic import Mosaic
    from ground_station.store import Store
    from services.common.frames import rotmat_to_quat
    from services.shared.camera import BodyCamera, level_pose
    from services.shared.camera_config import CameraConfig, WorldConfig
    from services.shared.planning.areas import GeoPoint
    from services.shared.world import generate_world
    rng = np.random.default_rng(0)
    store = Store(str(db_path))
    # the mission first: what follows is filed under it (the page shows the selected mission's)
    store.add_mission(MISSION_ID, "bench", "bench", {"name": "bench", "area": {
        "type": "FeatureCollection", "frame": "enu", "features": [{
            "type": "Feature", "properties": {"role": "search_area"},
            "geometry": {"type": "Polygon", "coordinates": [AREA]}}]}},
        {"home": dict(zip(("lat", "lon", "alt"), HOME))})
    store.set_mission_state(MISSION_ID, "started")
    crop = cv2.imencode(".jpg", rng.integers(0, 255, (48, 48, 3), dtype=np.uint8))[1].tobytes()
    rows = []
    for i in range(n_detections):
        x, y = rng.uniform(0, 120), rng.uniform(0, 80)
        rows.append((f"v{i % 2}", i, i * 0.5, time.time(), "person", float(rng.uniform(0.3, 0.9)),
                     json.dumps([0, 0, 10, 10]), x, y, 0.0, json.dumps([0.1, 0, 0, 0.1]), crop))
    store.add_detections(rows)
    pts = []
    n = int(minutes * 60)
    for v, off in (("v0", 0.0), ("v1", 40.0)):
        for k in range(n):   # lawnmower lanes, 6 m apart
            lane, s = divmod(k * 5.0, 120.0)
            x = s if int(lane) % 2 == 0 else 120 - s
            pts.append((v, float(k), x, (off + lane * 6.0) % 80, 15.0))
    store.add_track_points(pts)
    world = generate_world(WorldConfig(seed=1, origin_m=(-10.0, -10.0), size_m=(140.0, 100.0),
                                       n_persons=3, n_distractors=6))
    cam = BodyCamera(CameraConfig(), world)
    mos = Mosaic(store, MISSION_ID, GeoPoint(*HOME), max_zoom=23)
    frames = 0
    for lane_y in range(5, 80, 10):
        for x in range(5, 120, 5):
            pos, q = level_pose(float(x), float(lane_y), 15.0)
            f = cam.capture(frames * 0.1, pos, q)
            img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
            mos.add_frame(img, f.pose.k, f.pose.t_world_cam, rotmat_to_quat(f.pose.r_world_cam))
            frames += 1
        mos.flush()
    counts = {"detections": store.count("detections"), "track_points": store.count("tracks"),
              "mosaic_tiles": store.count("mosaic_tiles"), "mosaic_frames": frames}
    store.close()
    return counts


PLAN_CORNERS = [(-90.0, -60.0), (110.0, -60.0), (110.0, 90.0), (-90.0, 90.0)]   # 200 x 150 m


def plan_on_the_map(drv, url: str, drags: int) -> dict:
    """Draw, preview and start a 200 x 150 m search in the page, counting clicks and keys; then
    drag a corner `drags` times and read the preview's latency after each."""
    import httpx
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    js = drv.execute_script
    drv.get("about:blank")
    drv.get(url + "/#token=dev-operator")

    def wait(cond: str, timeout: float = 60.0, *args):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = js("return " + cond, *args)
            if got:
                return got
            time.sleep(0.02)
        raise RuntimeError(f"the page never had {cond}: " + json.dumps(js(
            "return window.gsPlan ? [gsPlan.error, gsPlan.seq, gsPlan.shownSeq, !!gsPlan.area, "
            "document.getElementById('status').textContent] : null")))
    wait("window.gsState && gsState.role === 'operator' && gsState.home !== null && "
         "gsState.historyLoaded")
    el = drv.find_element(By.ID, "map")
    w, h = js("const r = arguments[0].getBoundingClientRect(); return [r.width, r.height]", el)
    actions = 0

    def at(px):
        return ActionChains(drv).move_to_element_with_offset(el, px[0] - w / 2, px[1] - h / 2)
    drv.find_element(By.ID, "btn-draw-area").click()
    actions += 1
    pts = [js("const p = gsMap.latLngToContainerPoint(gsEnuToLatLon(arguments[0], arguments[1]));"
              " return [Math.round(p.x), Math.round(p.y)]", e, n) for e, n in PLAN_CORNERS]
    for px in pts + [pts[0]]:
        at(px).click().perform()
        actions += 1
    wait("gsPlan.last !== null && !gsPlan.busy")
    summary = js("return gsPlan.last.summary")
    before = js("return gsState.mission")
    drv.find_element(By.ID, "btn-plan-start").click()
    actions += 1
    wait("document.getElementById('confirm').open", 10)
    drv.find_element(By.ID, "confirm-yes").click()
    actions += 1
    wait("gsState.mission !== arguments[0] && gsPlan.area === null", 30, before)
    missions = httpx.get(url + "/api/v1/missions",
                         headers={"Authorization": "Bearer dev-viewer"}).json()
    started = bool(missions) and missions[-1]["state"] == "started"
    # the drags: a new drawing from the stored mission's shape, a corner moved back and forth
    js("gsPlanLoad(arguments[0])", missions[-1]["definition"]["area"])
    wait("gsPlan.last !== null && !gsPlan.busy && !gsPlan.pending")
    for i in range(drags):
        corner = js("const p = gsMap.latLngToContainerPoint(gsPlan.area.getLatLngs()[0][2]);"
                    " return [Math.round(p.x), Math.round(p.y)]")
        n = js("return gsPlan.timings.length")
        d = 24 if i % 2 == 0 else -24
        ch = at(corner).click_and_hold()
        for _ in range(4):
            ch.move_by_offset(d // 4, -d // 4)
        ch.release().perform()
        wait("gsPlan.timings.length > arguments[0] && !gsPlan.busy && !gsPlan.pending", 60, n)
    # per drag: the first preview shown (provisional: the lanes at the last angle, while the
    # planner searches the best one) and the plan as flown
    t = [x for x in js("return gsPlan.timings") if x["why"] == "drag"]
    final = [x for x in t if not x.get("provisional")]
    lat = [x["ms"] for x in t if x.get("provisional")] or [x["ms"] for x in final]
    exact = [x["ms"] for x in final]
    plan_ms = [x["planning_ms"] for x in final]
    return {"plan_actions": actions, "plan_actions_target": 12, "plan_started": started,
            "plan_vehicles": summary["vehicles"], "plan_lanes": summary["lanes"],
            "preview_after_drag_ms": lat,
            "preview_after_drag_ms_median": statistics.median(lat) if lat else None,
            "exact_after_drag_ms": exact,
            "exact_after_drag_ms_median": statistics.median(exact) if exact else None,
            "planning_ms_median": statistics.median(plan_ms) if plan_ms else None,
            "preview_target_ms": 200.0}


def run_gs_page(args, cfg) -> dict:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from sar_app.bench.gs_harness import GroundStationProcess, gs_config
    from sar_app.config import load_config
    for exe in (args.chromium, args.chromedriver):
        if not Path(exe).exists():
            raise RuntimeError(f"no {exe} (Debian: apt-get install -y chromium chromium-driver)")
    tmp = Path(tempfile.mkdtemp(prefix="sar-gs-page-"))
    counts = seed(tmp / "gs.sqlite3", args.detections, args.minutes)
    base = load_config(env={}, overrides=[
        'run.clock="wall"', 'bus.mode="peer"', "bus.connect=[]", "bus.listen=[]",
        f"ground_station.home_lat={HOME[0]}", f"ground_station.home_lon={HOME[1]}",
        f"ground_station.home_alt={HOME[2]}", f"run.vehicles={args.plan_vehicles}"])
    cfg = gs_config(base, tmp / "gs.sqlite3")
    gs = GroundStationProcess(cfg, log_path=tmp / "gs.log").start()
    opts = webdriver.ChromeOptions()
    opts.binary_location = args.chromium
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--window-size=1400,900", "--disable-background-networking",
                 f"--user-data-dir={tmp / 'chrome-profile'}"):
        opts.add_argument(flag)
    drv = webdriver.Chrome(service=Service(args.chromedriver), options=opts)
    loads = []
    try:
        for _ in range(args.loads):
            drv.get("about:blank")
            drv.get(gs.url + "/#token=dev-viewer")
            deadline = time.monotonic() + 60
            got = None
            while time.monotonic() < deadline:
                got = drv.execute_script(
                    "const s = window.gsState; return s && s.drawnAt ? [s.drawnAt, "
                    "s.mosaicLoadedAt || null, s.detections.length, s.marks] : null")
                if got and got[1] is not None:
                    break
                time.sleep(0.05)
            if not got:
                raise RuntimeError("the page never drew its history")
            loads.append({"drawn_ms": round(got[0], 1),
                          "mosaic_ms": round(got[1], 1) if got[1] else None,
                          "detections_drawn": got[2], "stages_ms": got[3]})
        plan = plan_on_the_map(drv, gs.url, args.drags) if args.drags >= 0 else {}
    finally:
        drv.quit()
        gs.stop()
    drawn = [x["drawn_ms"] for x in loads]
    mosaic = [x["mosaic_ms"] for x in loads if x["mosaic_ms"] is not None]
    ok = statistics.median(drawn) < 1000.0
    if plan:
        ok = ok and plan["plan_started"] and plan["plan_actions"] <= 12
        if plan.get("preview_after_drag_ms_median") is not None:
            ok = ok and plan["preview_after_drag_ms_median"] <= plan["preview_target_ms"]
    return {"data": counts, "loads": loads,
            "drawn_ms_median": statistics.median(drawn),
            "mosaic_ms_median": statistics.median(mosaic) if mosaic else None,
            "target_ms": 1000.0, **plan, "ok": ok}


def format_gs_page(res: dict) -> str:
    lines = [f"data: {res['data']}",
             f"page drawn (median of {len(res['loads'])}): {res['drawn_ms_median']:.0f} ms; "
             f"mosaic tiles loaded: {res['mosaic_ms_median']} ms; target < 1000 ms"]
    if "plan_actions" in res:
        lines.append(
            f"plan on the map: 200 x 150 m drawn, previewed and started in "
            f"{res['plan_actions']} clicks and key presses (target <= 12; started: "
            f"{res['plan_started']}, {res['plan_lanes']} lanes for "
            f"{', '.join(res['plan_vehicles'])}); after a corner drag (median of "
            f"{len(res['exact_after_drag_ms'])}): a preview in "
            f"{res['preview_after_drag_ms_median']} ms (target <= 200 ms), the plan as "
            f"flown in {res['exact_after_drag_ms_median']} ms (the planner's code: "
            f"{res['planning_ms_median']} ms of it)")
    lines.append(f"targets met: {'yes' if res['ok'] else 'no'}")
    return "\n".join(lines)


def add_commands(sub, bench) -> None:
    p = register(bench, "gs-page", run_gs_page, text=format_gs_page, run_args=False,
                 help="page load and draw time with a 20-minute mission's data (headless "
                 "Chromium)",
                 headline={"ground station page, 20-minute mission drawn, median [ms]":
                           "drawn_ms_median",
                           "plan on the map, clicks and key presses to start":
                           "plan_actions",
                           "plan preview after a corner drag, median [ms]":
                           "preview_after_drag_ms_median"})
    p.add_argument("--detections", type=int, default=1200)
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--loads", type=int, default=5)
    p.add_argument("--drags", type=int, default=7, help="corner drags timed in the planning "
                   "part (-1: skip planning on the map)")
    p.add_argument("--plan-vehicles", type=int, default=1, help="vehicles of the run the "
                   "preview plans for (none is connected: the run's)")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--chromedriver", default="/usr/bin/chromedriver")
