"""Planning on the map, in-process (TestClient on the real app, store and an in-process zenoh
peer session): the plan-without-starting endpoint answers what the planner's own code
(services/shared/planning/mission_plans.py) plans, per vehicle, with its warnings; bad input
is a 422
naming the problem; a drawing imports from GeoJSON, .plan and KML and exports as .plan; the
mission record keeps the drawing; and the page's picture is per mission (the API's mission
filter on persons, detections and tracks)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from ground_station.store import Store
from services.common.messages import ConfirmedPersonMsg
from services.shared.planning.mission_plans import parse_mission, plan_vehicles
from test_ground_station_routes import OP, VIEW, client, station  # noqa: F401 (fixtures)

HOME = (47.397742, 8.545594, 488.0)


def enu_box(x0, y0, x1, y1, role="search_area"):
    return {"type": "Feature", "properties": {"role": role}, "geometry": {
        "type": "Polygon", "coordinates": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]}}


def drawing(*features):
    return {"type": "FeatureCollection", "frame": "enu", "features": list(features)}


def spec(*features, **kw):
    return {"name": "drawn", "area": drawing(*features), "home": list(HOME), **kw}


def test_plan_without_starting_is_the_planners_plan(client, station):
    body = spec(enu_box(0, 0, 200, 150), vehicles=["v0", "v1"], altitude_m=20,
                side_overlap=0.2, grid_angle_deg=0)
    r = client.post("/api/v1/missions/plan", json=body, headers=VIEW)   # a viewer may look
    assert r.status_code == 200, r.text
    got = r.json()
    assert [v["vehicle"] for v in got["vehicles"]] == ["v0", "v1"]
    # the planner's own code on the same definition gives the same lanes
    parsed = parse_mission(body, station.cfg.planner)
    ref = plan_vehicles(parsed, ["v0", "v1"])
    for v in got["vehicles"]:
        p = ref[v["vehicle"]]
        assert np.allclose(v["search"], p.search.waypoints)
        assert v["lanes"] == p.search.lane_count
        assert v["energy_wh"] == pytest.approx(p.energy_wh, abs=0.01)
        assert v["budget_wh"] == pytest.approx(p.energy.budget_wh, abs=0.01)
        assert v["fits"] and v["margin_wh"] > 0
    s = got["summary"]
    assert s["altitude_m"] == 20 and s["lanes"] == sum(p.search.lane_count for p in ref.values())
    assert s["flight_time_s"] == pytest.approx(max(p.trajectory.duration for p in ref.values()),
                                               abs=0.1)
    # a person 0.5 m across is 0.5 / GSD pixels
    assert s["person_px"][0] == pytest.approx(50 / s["gsd_cm"], abs=0.1)
    assert got["warnings"] == [] and s["fits"]
    assert client.get("/api/v1/missions", headers=VIEW).json() == []   # nothing stored
    # higher: coarser GSD, fewer pixels on a person, fewer lanes
    one = {**body, "vehicles": ["v0"]}
    lo = client.post("/api/v1/missions/plan", json=one, headers=VIEW).json()["summary"]
    hi = client.post("/api/v1/missions/plan", json={**one, "altitude_m": 25},
                     headers=VIEW).json()["summary"]
    assert hi["gsd_cm"] > lo["gsd_cm"] and hi["person_px"][0] < lo["person_px"][0]
    assert hi["lanes"] < lo["lanes"]


def test_plan_warnings_no_fly_geofence_battery(client):
    body = spec(enu_box(0, 0, 200, 150), enu_box(150, 100, 260, 200, "no_fly"),
                vehicles=["v0"], grid_angle_deg=0)
    got = client.post("/api/v1/missions/plan?geofence_m=150", json=body, headers=VIEW).json()
    codes = {w["code"]: w for w in got["warnings"]}
    assert codes["no_fly"]["area_m2"] == pytest.approx(50 * 50, rel=1e-3)
    assert "no-fly zone 1" in codes["no_fly"]["text"]
    assert codes["geofence"]["vehicle"] == "v0" and codes["geofence"]["lanes_beyond"] > 0
    assert codes["geofence"]["max_distance_m"] > 150
    # the lanes keep out of the zone (the planner routes round it)
    from shapely import LineString, box
    zone = box(150, 100, 260, 200)
    lanes = got["vehicles"][0]["search"]
    assert not any(LineString([a, b]).crosses(zone.buffer(-0.5)) for a, b in zip(lanes, lanes[1:]))
    # no geofence given: not checked; a wide one: no warning
    got = client.post("/api/v1/missions/plan?geofence_m=1000", json=body, headers=VIEW).json()
    assert "geofence" not in {w["code"] for w in got["warnings"]}
    # 800 x 600 m for two vehicles: not enough battery, how many would fit, how much area
    big = spec(enu_box(0, 0, 800, 600), vehicles=["v0", "v1"])
    got = client.post("/api/v1/missions/plan", json=big, headers=VIEW).json()
    w = next(w for w in got["warnings"] if w["code"] == "battery")
    assert w["vehicles_needed"] > 2 and 0 < w["area_fits_m2"] < 480000
    assert "not enough battery" in w["text"] and not got["summary"]["fits"]
    # a smaller one that needs a few sorties: each vehicle's share fits its battery, the rest
    # is listed as left over
    mid = spec(enu_box(0, 0, 400, 300), vehicles=["v0"])
    got = client.post("/api/v1/missions/plan", json=mid, headers=VIEW).json()
    w = next(w for w in got["warnings"] if w["code"] == "battery")
    assert w["vehicles_needed"] == 1 + len(got["left_over"]) >= 2
    assert got["vehicles"][0]["fits"]


@pytest.mark.parametrize("change,words", [
    ({"altitude_m": -5}, "altitude_m"),
    ({"area": {"type": "Polygon", "coordinates": [[[0, 0], [10, 10], [10, 0], [0, 10],
                                                    [0, 0]]]}, "crs_enu": True},
     "self-intersect"),
    ({"pattern": "zigzag"}, "pattern"),
    ({"altitude_m": 110}, "GSD"),
    ({"vehicles": ["V 0"]}, "vehicle"),
])
def test_plan_bad_input_is_422_naming_the_problem(client, change, words):
    body = {**spec(enu_box(0, 0, 100, 80)), **change}
    r = client.post("/api/v1/missions/plan", json=body, headers=VIEW)
    assert r.status_code == 422, r.text
    assert words.lower() in json.dumps(r.json()).lower(), r.json()
    r = client.post("/api/v1/missions/plan?geofence_m=-3", json=spec(enu_box(0, 0, 100, 80)),
                    headers=VIEW)
    assert r.status_code == 422 and "geofence_m" in r.json()["message"]


def test_plan_is_in_the_openapi(client):
    doc = client.get("/api/v1/openapi.json").json()
    op = doc["paths"]["/api/v1/missions/plan"]["post"]
    assert "without storing or starting" in op["description"]
    assert {p["name"] for p in op["parameters"]} == {"geofence_m"}
    assert "PlanPreview" in doc["components"]["schemas"]
    assert "PlanWarning" in doc["components"]["schemas"]
    assert "/api/v1/missions/import" in doc["paths"]


KML = """<?xml version="1.0" encoding="UTF-8"?>
<kml xmlns="http://www.opengis.net/kml/2.2"><Document>
<Placemark><name>search slope</name><Polygon><outerBoundaryIs><LinearRing><coordinates>
8.545594,47.397742,0 8.546900,47.397742,0 8.546900,47.398500,0 8.545594,47.398500,0
8.545594,47.397742,0</coordinates></LinearRing></outerBoundaryIs></Polygon></Placemark>
<Placemark><name>no-fly hut</name><Polygon><outerBoundaryIs><LinearRing><coordinates>
8.546000,47.398000 8.546200,47.398000 8.546200,47.398150 8.546000,47.398150
</coordinates></LinearRing></outerBoundaryIs></Polygon></Placemark>
<Placemark><name>launch</name><Point><coordinates>8.545500,47.397700,488</coordinates></Point>
</Placemark></Document></kml>"""


def test_import_geojson_plan_kml_into_one_drawing_and_export_plan(client):
    imp = client.post("/api/v1/missions/import?filename=slope.kml", content=KML.encode(),
                      headers=VIEW)
    assert imp.status_code == 200, imp.text
    feats = imp.json()["area"]["features"]
    roles = [f["properties"]["role"] for f in feats]
    assert roles == ["search_area", "no_fly", "home"]
    assert feats[2]["geometry"]["coordinates"][:2] == pytest.approx([8.5455, 47.3977])
    ring = feats[0]["geometry"]["coordinates"][0]
    assert [8.5469, 47.3985] in [[round(c[0], 6), round(c[1], 6)] for c in ring]
    # the drawing exports as a .plan, which imports back into the same shapes
    body = {"name": "slope", "area": imp.json()["area"], "altitude_m": 18}
    plan = client.post("/api/v1/missions/export.plan", json=body, headers=VIEW)
    assert plan.status_code == 200 and plan.json()["fileType"] == "Plan"
    back = client.post("/api/v1/missions/import?filename=x.plan", content=plan.content,
                       headers=VIEW).json()
    assert back["altitude_m"] == 18
    r1 = np.array(feats[0]["geometry"]["coordinates"][0])
    r2 = np.array(back["area"]["features"][0]["geometry"]["coordinates"][0])
    assert len(r1) == len(r2) and np.abs(np.sort(r1, 0) - np.sort(r2, 0)).max() < 1e-7
    assert [f["properties"]["role"] for f in back["area"]["features"]] == roles
    # an ENU GeoJSON without a home of its own, and no home known yet: refused, saying so
    gj = client.post("/api/v1/missions/import", content=json.dumps(
        drawing(enu_box(0, 0, 50, 40))).encode(), headers=VIEW)
    assert gj.status_code == 422 and "needs a home" in gj.text
    for bad, words in ((b"<kml><Document/></kml>", "no polygon"),
                       (b"{not json", "neither JSON"),
                       (b'<!DOCTYPE x [<!ENTITY a "b">]><kml/>', "DOCTYPE"),
                       (json.dumps({"fileType": "Plan", "mission": {}}).encode(), "survey")):
        r = client.post("/api/v1/missions/import", content=bad, headers=VIEW)
        assert r.status_code == 422 and words in r.text, r.text


def test_record_keeps_the_drawing_and_a_viewer_cannot_start(client):
    body = spec(enu_box(0, 0, 120, 90), enu_box(40, 30, 60, 50, "no_fly"), altitude_m=17,
                side_overlap=0.25, pattern="parallel", grid_angle_deg=30)
    assert client.post("/api/v1/missions?geofence_m=400", json=body,
                       headers=VIEW).status_code == 403
    r = client.post("/api/v1/missions?geofence_m=400", json=body, headers=OP)
    assert r.status_code == 201, r.text
    rec = client.get(f"/api/v1/missions/{r.json()['id']}", headers=VIEW).json()
    d = rec["definition"]
    assert d["area"] == body["area"] and d["altitude_m"] == 17 and d["grid_angle_deg"] == 30
    assert d["side_overlap"] == 0.25 and d["home"] == dict(zip(("lat", "lon", "alt"), HOME))
    assert rec["summary"]["geofence_m"] == 400
    r = client.post(f"/api/v1/missions/{rec['id']}/start", json={}, headers=VIEW)
    assert r.status_code == 403


def _person(pid, x, y):
    return ConfirmedPersonMsg(person_id=pid, world_pos=[x, y, 0.0], n_detections=3, n_frames=2,
                              score=0.8, first_seen=1.0)


def _det(v, x, y):
    return (v, 1, 0.0, 0.0, "person", 0.7, "[0, 0, 1, 1]", x, y, 0.0, "[0, 0, 0, 0]", None)


def test_store_files_what_arrives_under_the_current_mission(tmp_path):
    st = Store(str(tmp_path / "gs.sqlite3"))
    st.upsert_person("v0", _person("early", 1.0, 1.0))         # before any mission
    st.add_mission("m-a", "op", "first", {}, {})
    assert st.current_mission() == "m-a"                      # created last, none started
    st.set_mission_state("m-a", "started")
    st.upsert_person("v0", _person("p1", 10.0, 10.0))
    st.add_detections([_det("v0", 10.0, 10.0)])
    st.add_track_points([("v0", 1.0, 10.0, 10.0, 15.0)])
    st.add_mission("m-b", "op", "second", {}, {})
    assert st.current_mission() == "m-a"                      # created, not started yet
    st.set_mission_state("m-b", "started")
    assert st.current_mission() == "m-b"
    # the same spot in the second mission: its own person, not merged into the first's
    assert st.upsert_person("v0", _person("p2", 10.5, 10.0)) == "v0/p2"
    # the detector re-sending the first mission's person: stays the first mission's, once
    assert st.upsert_person("v0", _person("p1", 10.0, 10.0)) == "v0/p1"
    st.add_detections([_det("v1", 30.0, 5.0)])
    st.add_track_points([("v1", 2.0, 30.0, 5.0, 15.0)])
    by = lambda m: [q["person_id"] for q in st.list_persons(m)]  # noqa: E731
    assert by("m-a") == ["p1"] and by("m-b") == ["p2"]
    assert [q["person_id"] for q in st.list_persons()] == ["early", "p1", "p2"]
    assert st.count("persons") == 3
    assert [d["vehicle"] for d in st.list_detections(mission_id="m-b")] == ["v1"]
    assert [d["mission_id"] for d in st.list_detections()] == ["m-b", "m-a"]
    assert list(st.tracks(mission_id="m-a")) == ["v0"]
    assert list(st.tracks(mission_id="m-b")) == ["v1"]
    assert set(st.tracks()) == {"v0", "v1"}
    st.close()
    # reopened: the same current mission (it is in the database, not in memory)
    st = Store(str(tmp_path / "gs.sqlite3"))
    assert st.current_mission() == "m-b"
    st.close()


def test_api_mission_filter(client, station):
    a = client.post("/api/v1/missions", json=spec(enu_box(0, 0, 80, 60)), headers=OP).json()
    client.post(f"/api/v1/missions/{a['id']}/start", json={}, headers=OP)
    station.store.upsert_person("v0", _person("pa", 10.0, 10.0))
    station.store.add_detections([_det("v0", 10.0, 10.0)])
    station.store.add_track_points([("v0", 1.0, 10.0, 10.0, 15.0)])
    b = client.post("/api/v1/missions", json=spec(enu_box(0, 0, 80, 60)), headers=OP).json()
    client.post(f"/api/v1/missions/{b['id']}/start", json={}, headers=OP)
    station.store.upsert_person("v0", _person("pb", 40.0, 10.0))
    station.store.add_detections([_det("v0", 40.0, 10.0), _det("v0", 41.0, 10.0)])
    get = lambda path: client.get("/api/v1" + path, headers=VIEW)  # noqa: E731
    assert [q["person_id"] for q in get(f"/persons?mission={a['id']}").json()] == ["pa"]
    pb = get(f"/persons?mission={b['id']}").json()
    assert [q["person_id"] for q in pb] == ["pb"] and pb[0]["mission_id"] == b["id"]
    assert len(get("/persons").json()) == 2                      # unfiltered: all of them
    assert len(get(f"/detections?mission={b['id']}").json()) == 2
    assert len(get(f"/detections?mission={a['id']}").json()) == 1
    assert list(get(f"/tracks?mission={a['id']}").json()) == ["v0"]
    assert get(f"/tracks?mission={b['id']}").json() == {}
    gj = json.loads(get(f"/export/persons.geojson?mission={b['id']}").text)
    assert [f["properties"]["person_id"] for f in gj["features"]] == ["pb"]
    r = get("/persons?mission=m-nope")
    assert r.status_code == 404 and "no mission 'm-nope'" in r.text
    r = get("/detections?mission=a%20b")
    assert r.status_code == 422 and "mission" in r.json()["message"]


def test_database_from_before_missions_files_its_rows_by_time(tmp_path):
    import sqlite3
    path = str(tmp_path / "old.sqlite3")
    db = sqlite3.connect(path)
    db.executescript(
        "CREATE TABLE missions (id TEXT PRIMARY KEY, created REAL NOT NULL, created_by TEXT NOT "
        "NULL, name TEXT NOT NULL, definition TEXT NOT NULL, summary TEXT NOT NULL, state TEXT "
        "NOT NULL DEFAULT 'created');"
        "CREATE TABLE detections (id INTEGER PRIMARY KEY AUTOINCREMENT, vehicle TEXT NOT NULL, "
        "frame_id INTEGER NOT NULL, stamp REAL NOT NULL, received REAL NOT NULL, label TEXT NOT "
        "NULL, score REAL NOT NULL, box TEXT NOT NULL, x REAL NOT NULL, y REAL NOT NULL, z REAL "
        "NOT NULL, cov TEXT NOT NULL, crop BLOB, review TEXT NOT NULL DEFAULT 'unreviewed', "
        "reviewed_by TEXT, reviewed_at REAL, note TEXT);"
        "INSERT INTO missions VALUES ('m-1', 100.0, 'op', 'one', '{}', '{}', 'complete');"
        "INSERT INTO missions VALUES ('m-2', 200.0, 'op', 'two', '{}', '{}', 'started');")
    for received in (50.0, 150.0, 250.0):
        db.execute("INSERT INTO detections (vehicle, frame_id, stamp, received, label, score, box,"
                   " x, y, z, cov) VALUES ('v0', 1, 0, ?, 'person', 0.5, '[]', 0, 0, 0, '[]')",
                   (received,))
    db.commit()
    db.close()
    st = Store(path)
    assert [d["mission_id"] for d in st.list_detections()] == ["m-2", "m-1", None]
    assert st.list_missions()[1]["started"] is None
    st.close()
