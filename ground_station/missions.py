"""Missions as the ground station keeps them: the definition is the one MissionSpec
(services/shared/planning/mission_spec.py), checked and previewed with the planning library
(SearchArea, build_plan); and the exports (QGroundControl .plan, GeoJSON, KML).

The definition travels to the planner service inside MissionCommandMsg.args for the "load" and
"start" commands (see ground_station/README.md, "Mission command contract"), so the planner can
build the same plan itself.
"""
from __future__ import annotations

import math
from xml.sax.saxutils import escape

from ground_station.json_safe import plain
from services.shared.planning.areas import SearchArea
from services.shared.planning.config import PlannerConfig
from services.shared.planning.mission_spec import NAME_PATTERN, HomeSpec, MissionSpec  # noqa: F401
from services.shared.planning.plan import MissionPlan, build_plan

def plan_mission(spec: MissionSpec, base: PlannerConfig) -> tuple[SearchArea, MissionPlan]:
    """Raises ValueError (pydantic's ValidationError is one) naming what is wrong."""
    area = spec.search_area()
    return area, build_plan(area, spec.planner_config(base))


def summary(area: SearchArea, plan: MissionPlan) -> dict:
    s = plain(plan.summary())
    if area.home is not None:
        s["home"] = {"lat": area.home.lat, "lon": area.home.lon, "alt": area.home.alt}
    return s


def preview(area: SearchArea, plan: MissionPlan) -> dict:
    """What the page draws, ENU metres around the area's home."""
    return plain({
        "frame": "enu",
        "area": [list(c) for c in area.polygon.exterior.coords],
        "holes": [[list(c) for c in h.coords] for h in area.polygon.interiors],
        "no_fly": [[list(c) for c in z.exterior.coords] for z in area.no_fly],
        "search": plan.search.waypoints.tolist(),
        "route": plan.points.tolist(),
        "lanes": plan.search.lane_count,
        "summary": summary(area, plan),
        "geojson": plan.to_geojson(),
    })


def mission_args(mission: dict) -> dict:
    """MissionCommandMsg.args for load/start: the stored definition (a MissionSpec) the
    planner rebuilds the plan from, with the ground station's mission id."""
    return {**mission["definition"], "mission_id": mission["id"]}


# ---------------------------------------------------------------------------- QGC .plan
MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_TAKEOFF = 16, 20, 22
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3


def _simple(seq: int, cmd: int, lat: float, lon: float, alt: float) -> dict:
    return {"type": "SimpleItem", "autoContinue": True, "command": cmd, "doJumpId": seq,
            "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT, "params": [0, 0, 0, None, lat, lon, alt],
            "Altitude": alt, "AltitudeMode": 1, "AMSLAltAboveTerrain": None}


def qgc_plan(area: SearchArea, plan: MissionPlan) -> dict:
    """A QGroundControl .plan of the plan: take-off, a survey complex item holding the area
    polygon and the lane waypoints, RTL; no-fly zones as exclusion geofences. Needs a
    geodetic home. Read back by SearchArea.from_plan."""
    if area.home is None:
        raise ValueError(f"{area.name}: no geodetic home, cannot write a .plan")
    ll = lambda x, y: area.enu_to_latlon(x, y)  # noqa: E731
    alt = plan.altitude_m
    hlat, hlon = area.home.lat, area.home.lon
    items, seq = [_simple(1, MAV_CMD_NAV_TAKEOFF, hlat, hlon, alt)], 2
    survey_items = []
    for x, y in plan.search.waypoints:
        lat, lon = ll(x, y)
        survey_items.append(_simple(seq, MAV_CMD_NAV_WAYPOINT, lat, lon, alt))
        seq += 1
    fp = plan.camera.footprint_m(alt)
    items.append({
        "type": "ComplexItem", "complexItemType": "survey", "version": 5,
        "angle": plan.search.grid_angle_deg or 0.0, "entryLocation": 0,
        "flyAlternateTransects": False, "splitConcavePolygons": True,
        "polygon": [list(ll(x, y)) for x, y in list(area.polygon.exterior.coords)[:-1]],
        "TransectStyleComplexItem": {
            "version": 1, "CameraTriggerInTurnAround": True, "FollowTerrain": False,
            "HoverAndCapture": False, "Refly90Degrees": False,
            "TurnAroundDistance": plan.config.turnaround_m,
            "Items": survey_items,
            "VisualTransectPoints": [list(ll(x, y)) for x, y in plan.search.waypoints],
            "CameraCalc": {"version": 1, "CameraName": "Custom Camera",
                           "DistanceToSurface": alt, "DistanceToSurfaceRelative": True,
                           "AdjustedFootprintSide": plan.spacing_m,
                           "AdjustedFootprintFrontal": fp[1] * (1 - plan.config.front_overlap),
                           "SideOverlap": plan.config.side_overlap * 100,
                           "FrontalOverlap": plan.config.front_overlap * 100,
                           "SensorWidth": plan.camera.sensor_width_mm,
                           "SensorHeight": plan.camera.sensor_height_mm,
                           "FocalLength": plan.camera.focal_length_mm,
                           "ImageWidth": plan.camera.image_width_px,
                           "ImageHeight": plan.camera.image_height_px,
                           "Landscape": plan.camera.landscape, "FixedOrientation": False,
                           "ValueSetIsDistance": False, "MinTriggerInterval": 0}}})
    items.append(_simple(seq, MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0))
    items[-1]["params"] = [0, 0, 0, 0, 0, 0, 0]
    fences = [{"version": 1, "inclusion": False,
               "polygon": [list(ll(x, y)) for x, y in list(z.exterior.coords)[:-1]]}
              for z in area.no_fly]
    speed = plan.config.limits.search_speed_mps
    return {"fileType": "Plan", "version": 1, "groundStation": "sar-stack",
            "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2,
                        "cruiseSpeed": speed, "hoverSpeed": speed,
                        "plannedHomePosition": [hlat, hlon, area.home.alt], "items": items},
            "geoFence": {"version": 2, "polygons": fences, "circles": []},
            "rallyPoints": {"version": 2, "points": []}}


# ---------------------------------------------------------------------------- exports
def person_status(p: dict) -> str:
    """PERSON (verified by inspection or confirmed by the operator, not rejected), CANDIDATE
    (neither yet) or REJECTED (by the operator): what a coordinator may act on."""
    if p.get("review") == "rejected":
        return "REJECTED"
    if p.get("review") == "confirmed" or p.get("verified"):
        return "PERSON"
    return "CANDIDATE"


def persons_geojson(persons: list[dict], api_prefix: str = "/api/v1") -> dict:
    feats = []
    for p in persons:
        if p.get("lat") is None or p.get("lon") is None:
            continue
        feats.append({"type": "Feature",
                      "geometry": {"type": "Point", "coordinates": [p["lon"], p["lat"]]},
                      "properties": {
                          "role": "person", "status": person_status(p),
                          "person_id": p["person_id"], "vehicle": p["vehicle"],
                          "score": p["score"], "enu": p["world_pos"][:2],
                          "n_detections": p["n_detections"], "n_frames": p.get("n_frames"),
                          "verified": bool(p.get("verified")),
                          "operator_verdict": p.get("review", "unreviewed"),
                          "reviewed_by": p.get("reviewed_by"), "note": p.get("note"),
                          "first_seen": p.get("first_seen"),
                          "crop": (f"{api_prefix}/persons/{p['vehicle']}/{p['person_id']}/crop.jpg"
                                   if p.get("has_crop") else None)}})
    return {"type": "FeatureCollection", "name": "persons", "features": feats}


def tracks_geojson(tracks: dict[str, list], to_latlon) -> dict:
    feats = []
    for v, pts in sorted(tracks.items()):
        if len(pts) < 2:
            continue
        coords = []
        for t, x, y, z in pts:
            lat, lon = to_latlon(x, y)
            coords.append([lon, lat, z])
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                      "properties": {"role": "track", "vehicle": v,
                                     "t_start": pts[0][0], "t_end": pts[-1][0]}})
    return {"type": "FeatureCollection", "name": "tracks", "features": feats}


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        raise ValueError("non-finite coordinate in KML export")
    return f"{v:.7f}"


def kml(persons_gj: dict, tracks_gj: dict | None = None, name: str = "sar") -> str:
    parts = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<kml xmlns="http://www.opengis.net/kml/2.2"><Document>',
             f"<name>{escape(name)}</name>"]
    for f in persons_gj["features"]:
        lon, lat = f["geometry"]["coordinates"][:2]
        p = f["properties"]
        verdict = p.get("operator_verdict", "unreviewed")
        seen = (f", first seen at sim t {p['first_seen']:.1f} s"
                if isinstance(p.get("first_seen"), (int, float)) else "")
        parts.append(f"<Placemark><name>{p.get('status', 'PERSON')} "
                     f"{escape(str(p['person_id']))}</name>"
                     f"<description>vehicle {escape(p['vehicle'])}, score {p['score']:.2f}, "
                     f"ENU ({p['enu'][0]:.1f}, {p['enu'][1]:.1f}) m, "
                     f"{'verified' if p.get('verified') else 'not verified'} by inspection, "
                     f"operator: {escape(verdict)}"
                     + (f" by {escape(str(p['reviewed_by']))}" if p.get("reviewed_by") else "")
                     + f"{seen}"
                     + (f", crop {escape(p['crop'])}" if p.get("crop") else "")
                     + "</description>"
                     f"<Point><coordinates>{_fmt(lon)},{_fmt(lat)},0</coordinates></Point>"
                     "</Placemark>")
    for f in (tracks_gj or {}).get("features", []):
        coords = " ".join(f"{_fmt(c[0])},{_fmt(c[1])},{c[2]:.1f}"
                          for c in f["geometry"]["coordinates"])
        parts.append(f"<Placemark><name>track {escape(f['properties']['vehicle'])}</name>"
                     "<LineString><altitudeMode>relativeToGround</altitudeMode>"
                     f"<coordinates>{coords}</coordinates></LineString></Placemark>")
    parts.append("</Document></kml>")
    return "\n".join(parts)
