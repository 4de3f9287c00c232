"""The ground station's API in-process: FastAPI's TestClient on the real app, a real station and
store, and an in-process zenoh session (peer mode, no endpoints: no router, no other process).
Dependency overrides stand in for the caller where a test is about a route, not about auth.
The process-level tests (a real uvicorn, real vehicles on a router) are
tests/test_ground_station_api.py and its neighbours."""
from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from ground_station.api import create_app
from ground_station.api.deps import get_station, principal
from ground_station.auth import Principal
from ground_station.station import GroundStation
from sar_app.config import load_config
from sar_app.launcher import REPO
from services.common.bus import Bus, open_session

VIEW = {"Authorization": "Bearer dev-viewer"}
OP = {"Authorization": "Bearer dev-operator"}
BOX = {"type": "FeatureCollection", "frame": "enu", "features": [
    {"type": "Feature", "properties": {"role": "search_area"}, "geometry": {
        "type": "Polygon", "coordinates": [[[0, 0], [90, 0], [90, 60], [0, 60], [0, 0]]]}}]}
MEADOW = json.loads((REPO / "sar_app/areas/meadow.geojson").read_text())
MAX_UPLOAD = 200_000


def make_station(db_path) -> GroundStation:
    cfg = load_config(env={}, overrides=['run.clock="wall"', f'ground_station.db_path="{db_path}"',
                                         "ground_station.db_retry_s=0.2",
                                         f"ground_station.max_upload_bytes={MAX_UPLOAD}"])
    session = open_session(cfg.bus, mode="peer", listen=[], connect=[])
    bus = Bus(cfg, "ground_station", "fleet", session=session)
    return GroundStation(cfg, bus)


@pytest.fixture
def station(tmp_path):
    st = make_station(tmp_path / "gs.sqlite3")
    yield st
    st.close()
    st.bus.close()
    st.bus.session.close()


@pytest.fixture
def client(station):
    with TestClient(create_app(station)) as c:
        yield c


def test_auth_401_403_and_whoami(client):
    assert client.get("/api/v1/health").json()["ok"] is True       # no token needed
    r = client.get("/api/v1/whoami")
    assert r.status_code == 401 and "missing bearer token" in r.json()["detail"]
    r = client.get("/api/v1/whoami", headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401 and "unknown" in r.json()["detail"]
    assert client.get("/api/v1/whoami", headers=VIEW).json() == {"subject": "dev-viewer",
                                                                "role": "viewer"}
    assert client.get("/api/v1/whoami?token=dev-viewer").status_code == 200   # GET: ?token=
    r = client.post("/api/v1/missions", json={"area": BOX}, headers=VIEW)
    assert r.status_code == 403 and "needs operator" in r.json()["detail"]


def test_mission_lifecycle_and_audit(client):
    spec = {"name": "box", "area": BOX, "altitude_m": 15, "grid_angle_deg": 0,
            "continue_after_find": False}
    v = client.post("/api/v1/missions/validate", json=spec, headers=VIEW)
    assert v.status_code == 200 and v.json()["preview"]["lanes"] >= 3
    r = client.post("/api/v1/missions", json=spec, headers=OP)
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    assert [m["id"] for m in client.get("/api/v1/missions", headers=VIEW).json()] == [mid]
    assert client.get(f"/api/v1/missions/{mid}/preview", headers=VIEW).json()["frame"] == "enu"
    r = client.post(f"/api/v1/missions/{mid}/start", json={"vehicle": "v0"}, headers=OP)
    assert r.status_code == 200, r.text
    cid = r.json()["command_id"]
    events = client.get("/api/v1/events", headers=VIEW).json()
    assert any(e["command_id"] == cid and e["actor"] == "dev-operator" for e in events)
    assert client.get(f"/api/v1/missions/{mid}", headers=VIEW).json()["state"] == "started"
    assert client.get("/api/v1/missions/m-nope", headers=VIEW).status_code == 404
    r = client.post(f"/api/v1/missions/{mid}/start", json={"vehicle": "fleet"}, headers=OP)
    assert r.status_code == 422 and "fleet" in r.json()["message"]


@pytest.mark.parametrize("change, words", [
    ({"altitude_m": -5}, ["altitude_m", "greater than 0"]),
    ({"colour": "red"}, ["colour", "Extra inputs"]),
    ({"vehicles": ["v0", "v0"]}, ["twice"]),
    ({"crs_enu": "yes"}, ["crs_enu", "valid boolean"]),
    ({"camera": {"lens": 3}}, ["camera", "lens"]),
    ({"altitude_m": 90}, ["GSD"]),
    ({"side_overlap": 1.5}, ["side_overlap"]),
    ({"area": {"type": "Polygon", "coordinates": [[[8.30, 47.05], [8.31, 47.06],
                                                   [8.31, 47.05], [8.30, 47.06], [8.30, 47.05]]]}},
     ["self-intersecting"]),
    ({"area": {"type": "Point"}}, ["not a GeoJSON Polygon"]),
    ({"vehicles": ["Bad Id"]}, ["vehicle id"]),
])
def test_mission_errors_name_the_field(client, change, words):
    r = client.post("/api/v1/missions", json={"name": "x", "area": BOX, **change}, headers=OP)
    assert r.status_code == 422, r.text
    for w in words:
        assert w in r.text, f"{w!r} not in {r.text}"


def test_overridden_caller_commands_without_a_token(client):
    """A route test that is not about auth: the caller comes from a dependency override."""
    client.app.dependency_overrides[principal] = lambda: Principal("test-operator", "operator")
    try:
        r = client.post("/api/v1/commands", json={"command": "hold", "vehicle": "v0"})
        assert r.status_code == 200, r.text
        events = client.get("/api/v1/events").json()
        assert any(e["actor"] == "test-operator" and e["command_id"] == r.json()["command_id"]
                   for e in events)
        r = client.post("/api/v1/commands", json={"command": "flip", "vehicle": "v0"})
        assert r.status_code == 422 and "command" in r.json()["message"]
    finally:
        client.app.dependency_overrides.clear()


def test_unusable_store_answers_503_and_the_station_stays_up(tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the database directory should be")
    st = make_station(blocker / "gs.sqlite3")
    try:
        with TestClient(create_app(st)) as c:
            h = c.get("/api/v1/health").json()
            assert h["db"]["available"] is False and "cannot be created" in h["db"]["error"]
            r = c.get("/api/v1/missions", headers=VIEW)
            assert r.status_code == 503 and str(blocker) in r.json()["detail"]
            # a route can be pointed at another station (dependency override)
            other = make_station(tmp_path / "other.sqlite3")
            c.app.dependency_overrides[get_station] = lambda: other
            try:
                assert c.get("/api/v1/missions", headers=VIEW).json() == []
            finally:
                c.app.dependency_overrides.clear()
                other.close()
                other.bus.close()
                other.bus.session.close()
    finally:
        st.close()
        st.bus.close()
        st.bus.session.close()


def test_openapi_has_routers_schemas_and_responses(client):
    spec = client.get("/api/v1/openapi.json").json()
    tags = {t for path in spec["paths"].values() for op in path.values()
            for t in op.get("tags", [])}
    assert {"system", "vehicles", "missions", "commands", "detections", "events",
            "exports"} <= tags
    assert "MissionSpec" in spec["components"]["schemas"]
    assert "/api/v1/missions/{mission_id}/{action}" in spec["paths"]
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    # the one mission model (services/shared/planning/mission_spec.py), planner-only fields too
    props = spec["components"]["schemas"]["MissionSpec"]["properties"]
    assert {"grid_angle_deg", "inspect_altitude_m", "continue_after_find", "crs_enu",
            "camera", "vehicles"} <= set(props)

    def answers(path, method, code="200"):
        return spec["paths"][path][method]["responses"][code]["content"]["application/json"][
            "schema"]
    assert answers("/api/v1/missions", "post", "201")["$ref"].endswith("/MissionRecord")
    assert answers("/api/v1/missions", "get")["items"]["$ref"].endswith("/MissionRecord")
    assert answers("/api/v1/events", "get")["items"]["$ref"].endswith("/EventRecord")
    assert answers("/api/v1/detections", "get")["items"]["$ref"].endswith("/DetectionRecord")
    assert answers("/api/v1/commands", "post")["$ref"].endswith("/AutopilotCommandAnswer")
    health = spec["paths"]["/api/v1/health"]["get"]["responses"]["200"]
    assert health["content"]["application/json"]["schema"]["$ref"].endswith("/Health")


def test_plan_export_reimports_and_upload_limits(client):
    mis = client.post("/api/v1/missions", json={"name": "box", "area": MEADOW}, headers=OP).json()
    plan = client.get(f"/api/v1/missions/{mis['id']}/export.plan", headers=VIEW)
    assert plan.status_code == 200 and plan.json()["fileType"] == "Plan"
    up = client.post("/api/v1/missions/upload", params={"name": "reimported"},
                     content=plan.content, headers={**OP, "Content-Type": "application/json"})
    assert up.status_code == 201, up.text
    a, b = mis["summary"], up.json()["summary"]
    assert abs(a["area_m2"] - b["area_m2"]) / a["area_m2"] < 0.01 and b["altitude_m"] == 15
    big = b"{" + b" " * (MAX_UPLOAD + 100_000) + b"}"
    r = client.post("/api/v1/missions/upload", content=big,
                    headers={**OP, "Content-Type": "application/json"})
    assert r.status_code == 413 and "max_upload_bytes" in r.json()["detail"]
    r = client.post("/api/v1/missions/upload", content=b"not json", headers=OP)
    assert r.status_code == 422 and "not a JSON file" in r.text
    r = client.post("/api/v1/missions/upload", content=json.dumps({"fileType": "Plan"}),
                    headers=OP)
    assert r.status_code == 422 and "survey" in r.text


def test_cors_allows_the_configured_origins_only(client):
    pre = client.options("/api/v1/commands", headers={
        "Origin": "http://127.0.0.1:8000", "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "authorization,content-type"})
    assert pre.headers.get("access-control-allow-origin") == "http://127.0.0.1:8000"
    evil = client.options("/api/v1/commands", headers={"Origin": "http://evil.example",
                                                       "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in evil.headers


def test_answers_carry_every_stored_field(client, station):
    """The response models drop nothing the store keeps (a field missing from a model would
    vanish from the answer)."""
    from ground_station.store import DETECTION_COLS, EVENT_COLS
    mid = client.post("/api/v1/missions", json={"name": "box", "area": BOX}, headers=OP).json()
    assert set(mid) == {"id", "created", "created_by", "name", "definition", "summary", "state",
                        "started"}
    station.store.add_detections([("v0", 7, 1.5, 2.5, "person", 0.8, "[1, 2, 3, 4]", 1.0, 2.0,
                                   0.0, "[0.1, 0, 0, 0.1]", None)])
    det, = client.get("/api/v1/detections", headers=VIEW).json()
    renamed = {"box": "box_xyxy_px", "cov": "cov_xy", "x": "world_pos", "y": "world_pos",
               "z": "world_pos"}
    assert set(det) == {renamed.get(c, c) for c in DETECTION_COLS} | {"has_crop"}
    ev = client.get("/api/v1/events", headers=VIEW).json()[0]
    assert set(ev) == set(EVENT_COLS)


def test_mission_is_complete_once_its_vehicles_are_down(client, station):
    """The planner's mission/status says every vehicle of the mission is DONE (or LOST): the
    stored mission reads `complete`; flying again (a restart) makes it complete once more only
    after that run ends."""
    from conftest import wait_until
    from services.common.messages import MissionStatusMsg
    mid = client.post("/api/v1/missions", json={"name": "box", "area": BOX},
                      headers=OP).json()["id"]
    assert client.post(f"/api/v1/missions/{mid}/start", json={"vehicle": ""},
                       headers=OP).status_code == 200

    def status(v, state):
        station.bus.publish("mission/status", MissionStatusMsg(mission_id=mid, state=state),
                            vehicle=v)

    def state():
        return client.get(f"/api/v1/missions/{mid}", headers=VIEW).json()["state"]
    status("v0", "SEARCH")
    status("v1", "SEARCH")
    status("v0", "DONE")
    status("v1", "LAND")
    assert wait_until(lambda: station._mission_vehicles.get(mid, {}).get("v1") == "LAND", 5)
    assert state() == "started"
    status("v1", "LOST")
    assert wait_until(lambda: state() == "complete", 5), state()
    # flown again: complete only once this run has ended (not on the last run's DONE)
    assert client.post(f"/api/v1/missions/{mid}/start", json={"vehicle": ""},
                       headers=OP).status_code == 200
    status("v0", "DONE")
    status("v0", "PREFLIGHT")
    assert wait_until(lambda: station._mission_vehicles[mid]["v0"] == "PREFLIGHT", 5)
    assert state() == "started"
    status("v0", "DONE")
    status("v1", "DONE")
    assert wait_until(lambda: state() == "complete", 5), state()
