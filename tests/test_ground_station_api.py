"""Ground station API against a real uvicorn server (its own process, own port) on a real bus
(a router process), with a fake vehicle process publishing state at 50 Hz, status at 2 Hz and a
detection (with a JPEG crop) every 0.5 s."""
from __future__ import annotations

import asyncio
import json
import time
import xml.etree.ElementTree as ET

import httpx
import pytest
import websockets

from conftest import REPO, RouterProcess, bus_config, wait_until
from sar_app.bench.gs_harness import GroundStationProcess, fake_vehicle, gs_config
from services.common.bus import Bus
from services.shared.planning.config import PlannerConfig

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

OP = {"Authorization": "Bearer dev-operator"}
VIEW = {"Authorization": "Bearer dev-viewer"}
MEADOW = json.loads((REPO / "sar_app/areas/meadow.geojson").read_text())
ENU_BOX = {"type": "FeatureCollection", "frame": "enu", "features": [
    {"type": "Feature", "properties": {"role": "search_area"}, "geometry": {
        "type": "Polygon", "coordinates": [[[0, 0], [120, 0], [120, 80], [0, 80], [0, 0]]]}}]}


class Observer:
    """A plain bus subscriber: what actually reached the bus."""

    def __init__(self, cfg):
        self.bus = Bus(cfg, "test_observer", liveliness=False, health=False)
        self.mission: list = []
        self.autopilot: list = []
        self.bus.subscribe_topic("mission/command", lambda k, m: self.mission.append(m))
        self.bus.subscribe_topic("autopilot/command", lambda k, m: self.autopilot.append((k, m)))


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gs")
    router = RouterProcess().start()
    cfg = gs_config(bus_config(router.endpoint), tmp / "gs.sqlite3", max_upload_bytes=200_000)
    gs = GroundStationProcess(cfg, log_path=tmp / "gs.log").start()
    obs = Observer(cfg)
    veh = fake_vehicle(cfg, "v0", rate=50, det_period=0.5, log_path=tmp / "v0.log")
    client = httpx.Client(base_url=gs.url, timeout=10)
    assert wait_until(lambda: len(client.get("/api/v1/detections", headers=VIEW).json()) >= 4,
                      timeout=20), "no detections reached the ground station"
    yield {"gs": gs, "client": client, "obs": obs, "cfg": cfg, "tmp": tmp}
    client.close()
    veh.stop()
    obs.bus.close()
    gs.stop()
    router.stop()


def test_vehicle_telemetry_moves_and_link_health(stack):
    c = stack["client"]
    v1 = c.get("/api/v1/vehicles/v0", headers=VIEW).json()
    time.sleep(0.5)
    v2 = c.get("/api/v1/vehicles/v0", headers=VIEW).json()
    p1, p2 = v1["telemetry"]["pos"], v2["telemetry"]["pos"]
    assert abs(p2[0] - p1[0]) + abs(p2[1] - p1[1]) > 1.0, "vehicle did not move in 0.5 s at 5 m/s"
    link = v2["link"]
    assert link["state_ok"] and link["autopilot_connected"] and link["mode"] == "OFFBOARD"
    assert link["services"]["fake_vehicle"]["alive"]
    assert len(v2["telemetry"]["footprint"]) == 4
    assert c.get("/api/v1/vehicles/v9", headers=VIEW).status_code == 404


def test_detections_filter_crop_and_review(stack):
    c = stack["client"]
    dets = c.get("/api/v1/detections", params={"vehicle": "v0", "min_score": 0.5},
                 headers=VIEW).json()
    assert dets and all(d["vehicle"] == "v0" and d["score"] >= 0.5 for d in dets)
    assert c.get("/api/v1/detections", params={"min_score": 0.99}, headers=VIEW).json() == []
    d = dets[0]
    crop = c.get(f"/api/v1/detections/{d['id']}/crop.jpg", headers=VIEW)
    assert crop.status_code == 200 and crop.headers["content-type"] == "image/jpeg"
    assert crop.content[:2] == b"\xff\xd8"
    # ?token= works for GETs (an <img> cannot send headers)
    assert c.get(f"/api/v1/detections/{d['id']}/crop.jpg?token=dev-viewer").status_code == 200
    assert c.post(f"/api/v1/detections/{d['id']}/review", json={"verdict": "confirmed"},
                  headers=VIEW).status_code == 403
    r = c.post(f"/api/v1/detections/{d['id']}/review",
               json={"verdict": "confirmed", "note": "clearly a person"}, headers=OP)
    assert r.status_code == 200 and r.json()["review"] == "confirmed"
    assert r.json()["reviewed_by"] == "dev-operator"
    reviewed = c.get("/api/v1/detections", params={"review": "confirmed"}, headers=VIEW).json()
    assert [x["id"] for x in reviewed] == [d["id"]]
    ev = c.get("/api/v1/events", params={"actor": "dev-operator"}, headers=VIEW).json()
    assert any(e["action"] == "detection.confirmed" and e["detail"]["detection_id"] == d["id"]
               for e in ev)
    bad = c.post(f"/api/v1/detections/{d['id']}/review", json={"verdict": "maybe"}, headers=OP)
    assert bad.status_code == 422 and "verdict" in bad.json()["message"]


def test_person_found_with_latlon_and_exports(stack):
    c = stack["client"]
    assert wait_until(lambda: c.get("/api/v1/persons", headers=VIEW).json(), timeout=10)
    p = c.get("/api/v1/persons", headers=VIEW).json()[0]
    assert p["person_id"] == "p1" and abs(p["lat"] - 47.0515) < 0.001
    gj = c.get("/api/v1/export/persons.geojson", headers=VIEW).json()
    assert gj["features"][0]["geometry"]["coordinates"] == [p["lon"], p["lat"]]
    tr = c.get("/api/v1/export/tracks.geojson", headers=VIEW).json()
    line = tr["features"][0]["geometry"]["coordinates"]
    assert len(line) >= 2 and all(abs(lat - 47.05) < 0.01 for _, lat, _ in line)
    kml = ET.fromstring(c.get("/api/v1/export/sar.kml", headers=VIEW).content)
    names = [e.text for e in kml.iter("{http://www.opengis.net/kml/2.2}name")]
    status = "PERSON" if p["verified"] else "CANDIDATE"
    assert f"{status} p1" in names and "track v0" in names
    assert gj["features"][0]["properties"]["status"] == status


def test_person_review_is_stored_audited_exported_and_sent_to_the_planner(stack):
    c, obs = stack["client"], stack["obs"]
    assert wait_until(lambda: c.get("/api/v1/persons", headers=VIEW).json(), timeout=10)
    p = c.get("/api/v1/persons", headers=VIEW).json()[0]
    url = f"/api/v1/persons/{p['vehicle']}/{p['person_id']}/review"
    assert c.post(url, json={"verdict": "rejected"}, headers=VIEW).status_code == 403
    assert c.post("/api/v1/persons/v0/nobody/review", json={"verdict": "rejected"},
                  headers=OP).status_code == 404
    n = len(obs.mission)
    r = c.post(url, json={"verdict": "rejected", "note": "a rock"}, headers=OP)
    assert r.status_code == 200, r.text
    assert r.json()["review"] == "rejected" and r.json()["reviewed_by"] == "dev-operator"
    assert wait_until(lambda: any(m.command == "review" for m in obs.mission[n:]), 5)
    cmd = next(m for m in obs.mission[n:] if m.command == "review")
    assert cmd.args["verdict"] == "rejected" and cmd.args["person_id"] == p["person_id"]
    assert cmd.args["world_pos"] == p["world_pos"] and cmd.issued_by == "dev-operator"
    ev = c.get("/api/v1/events", params={"actor": "dev-operator"}, headers=VIEW).json()
    assert any(e["action"] == "person.rejected" and e["command_id"] == cmd.command_id
               for e in ev)
    props = c.get("/api/v1/export/persons.geojson", headers=VIEW).json()["features"][0][
        "properties"]
    assert props["status"] == "REJECTED" and props["operator_verdict"] == "rejected"
    assert props["note"] == "a rock" and props["first_seen"] is not None
    assert c.get(props["crop"], headers=VIEW).status_code == 200
    c.post(url, json={"verdict": "confirmed"}, headers=OP)
    kml = ET.fromstring(c.get("/api/v1/export/sar.kml", headers=VIEW).content)
    ns = "{http://www.opengis.net/kml/2.2}"
    mark = next(pm for pm in kml.iter(f"{ns}Placemark")
                if pm.find(f"{ns}name").text == f"PERSON {p['person_id']}")
    assert "operator: confirmed by dev-operator" in mark.find(f"{ns}description").text
    assert c.get("/api/v1/persons", headers=VIEW).json()[0]["review"] == "confirmed"


def test_no_token_no_command_on_the_bus(stack):
    c, obs = stack["client"], stack["obs"]
    n_m, n_a = len(obs.mission), len(obs.autopilot)
    r = c.post("/api/v1/commands", json={"command": "rtl"})
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
    assert "missing bearer token" in r.json()["detail"]
    r = c.post("/api/v1/commands", json={"command": "rtl"},
               headers={"Authorization": "Bearer not-a-token"})
    assert r.status_code == 401 and "unknown" in r.json()["detail"]
    r = c.post("/api/v1/commands", json={"command": "rtl"}, headers=VIEW)
    assert r.status_code == 403 and "operator" in r.json()["detail"]
    # a query token is not accepted for commands
    assert c.post("/api/v1/commands?token=dev-operator", json={"command": "rtl"}).status_code == 401
    assert c.get("/api/v1/vehicles").status_code == 401
    time.sleep(1.0)
    assert len(obs.mission) == n_m and len(obs.autopilot) == n_a, "a refused command got out"
    # with the operator token it does reach the bus, per vehicle and on the fleet key
    r = c.post("/api/v1/commands", json={"command": "hold", "vehicle": "v0"}, headers=OP)
    assert r.status_code == 200
    cid = r.json()["command_id"]
    assert wait_until(lambda: any(m.command_id == cid for _, m in obs.autopilot), timeout=5)
    key, msg = next((k, m) for k, m in obs.autopilot if m.command_id == cid)
    assert key == "sar/v0/autopilot/command" and msg.command == "hold"
    assert msg.issued_by == "dev-operator"
    assert wait_until(lambda: any(m.command_id == cid and m.command == "hold"
                                  for m in obs.mission), timeout=5)
    # the fake vehicle's ack comes back into the audit log
    assert wait_until(lambda: any(e["action"] == "autopilot.ack" and e["command_id"] == cid
                                  for e in c.get("/api/v1/events", headers=VIEW).json()), 5)


def test_mission_create_validate_start_carries_definition(stack):
    c, obs = stack["client"], stack["obs"]
    spec = {"name": "meadow search", "area": MEADOW, "altitude_m": 20, "side_overlap": 0.4,
            "speed_mps": 4.0}
    v = c.post("/api/v1/missions/validate", json=spec, headers=VIEW)
    assert v.status_code == 200 and v.json()["preview"]["lanes"] > 3
    r = c.post("/api/v1/missions", json=spec, headers=OP)
    assert r.status_code == 201, r.text
    mis = r.json()
    assert mis["summary"]["altitude_m"] == 20 and mis["created_by"] == "dev-operator"
    assert c.post("/api/v1/missions", json=spec, headers=VIEW).status_code == 403
    pv = c.get(f"/api/v1/missions/{mis['id']}/preview", headers=VIEW).json()
    assert pv["frame"] == "enu" and len(pv["search"]) >= 2 * pv["lanes"]
    r = c.post(f"/api/v1/missions/{mis['id']}/start", json={"vehicle": ""}, headers=OP)
    assert r.status_code == 200
    cid = r.json()["command_id"]
    assert wait_until(lambda: any(m.command_id == cid for m in obs.mission), timeout=5)
    msg = next(m for m in obs.mission if m.command_id == cid)
    assert msg.command == "start" and msg.mission_id == mis["id"] and msg.vehicle == ""
    assert msg.args["area"] == MEADOW and msg.args["altitude_m"] == 20
    assert msg.args["side_overlap"] == 0.4 and msg.args["speed_mps"] == 4.0
    r = c.post(f"/api/v1/missions/{mis['id']}/pause", json={"vehicle": "v0"}, headers=OP)
    assert r.status_code == 200
    assert wait_until(lambda: any(m.command == "pause" and m.vehicle == "v0" and not m.args
                                  for m in obs.mission), timeout=5)
    assert c.get(f"/api/v1/missions/{mis['id']}", headers=VIEW).json()["state"] == "paused"
    assert c.post("/api/v1/missions/m-nope/start", headers=OP).status_code == 404
    r = c.post(f"/api/v1/missions/{mis['id']}/start", json={"vehicle": "fleet"}, headers=OP)
    assert r.status_code == 422 and "fleet" in r.json()["message"]


def test_mission_with_planner_settings_reaches_the_planner(stack):
    c, obs = stack["client"], stack["obs"]
    spec = {"name": "angled", "area": ENU_BOX, "grid_angle_deg": 30, "inspect_altitude_m": 10,
            "continue_after_find": False, "camera": {"focal_length_mm": 3.2}}
    r = c.post("/api/v1/missions", json=spec, headers=OP)
    assert r.status_code == 201, r.text
    mis = r.json()
    r = c.post(f"/api/v1/missions/{mis['id']}/load", json={"vehicle": ""}, headers=OP)
    assert r.status_code == 200, r.text
    cid = r.json()["command_id"]
    assert wait_until(lambda: any(m.command_id == cid for m in obs.mission), timeout=5)
    msg = next(m for m in obs.mission if m.command_id == cid)
    assert msg.args["grid_angle_deg"] == 30 and msg.args["continue_after_find"] is False
    assert msg.args["camera"]["focal_length_mm"] == 3.2 and msg.args["mission_id"] == mis["id"]
    # what the planner rebuilds from it
    from services.shared.planning.mission_plans import parse_mission
    parsed = parse_mission(msg.args, PlannerConfig())
    assert parsed.cfg.grid_angle_deg == 30 and parsed.cfg.inspect_altitude_m == 10
    assert parsed.cfg.camera.focal_length_mm == 3.2


def test_websocket_stream_rate_and_detection(stack):
    url = stack["gs"].url.replace("http", "ws") + "/api/v1/stream?token=dev-viewer"

    async def listen():
        got = {"state": 0, "detection": 0, "snapshot": 0, "track": 0}
        async with websockets.connect(url) as ws:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 3))
                got[msg["type"]] = got.get(msg["type"], 0) + 1
        return got

    got = asyncio.run(listen())
    assert got["snapshot"] == 1
    # 50 Hz in, throttled to stream_rate_hz = 10 per vehicle: ~30 in 3 s
    assert 20 <= got["state"] <= 35, got
    assert got["detection"] >= 4, got

    async def refused():
        async with websockets.connect(url.replace("dev-viewer", "wrong")) as ws:
            with pytest.raises(websockets.ConnectionClosed) as exc:
                await asyncio.wait_for(ws.recv(), 3)
            return exc.value.rcvd.code
    assert asyncio.run(refused()) == 4401


def test_sse_stream(stack):
    with httpx.stream("GET", stack["gs"].url + "/api/v1/stream/sse", headers=VIEW,
                      timeout=5) as r:
        assert r.status_code == 200
        types = []
        for line in r.iter_lines():
            if line.startswith("data: "):
                types.append(json.loads(line[6:])["type"])
            if types.count("state") >= 3:
                break
    assert types[0] == "snapshot" and types.count("state") >= 3


def test_page_is_served_offline(stack):
    c = stack["client"]
    html = c.get("/").text
    assert "PERSON FOUND" in html and "/static/app.js" in html
    for asset in ("/static/app.js", "/static/style.css"):
        body = c.get(asset).text
        assert "http://" not in body and "https://" not in body, f"{asset} loads from the net"
    assert "cdn" not in html.lower()
