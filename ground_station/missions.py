"""Missions as the ground station keeps them: the definition is the one MissionSpec
(services/shared/planning/mission_spec.py), checked and previewed with the planning library
(SearchArea, build_plan); and the exports (QGroundControl .plan, GeoJSON, KML).

The definition travels to the planner service inside MissionCommandMsg.args for the "load" and
"start" commands (see ground_station/README.md, "Mission command contract"), so the planner can
build the same plan itself.
"""
from __future__ import annotations

import json
import math
import time
from xml.sax.saxutils import escape

import numpy as np

from ground_station.json_safe import plain
from services.shared.planning.mission_plans import geodetic_offset, parse_mission, plan_vehicles
from services.shared.planning.areas import GeoPoint, SearchArea
from services.shared.planning.camera import Camera
from services.shared.planning.config import PlannerConfig
from services.shared.planning.energy import EnergyBudgetError, EnergyModel
from services.shared.planning.mission_spec import NAME_PATTERN, HomeSpec, MissionSpec  # noqa: F401
from services.shared.planning.plan import MissionPlan, build_plan, lane_spacing, plan_sorties

# A person seen from straight above: shoulders of one standing, length of one lying [m]
PERSON_STANDING_M, PERSON_LYING_M = 0.5, 1.7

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


# ---------------------------------------------------------------------------- plan preview
def plan_preview(spec: MissionSpec, base: PlannerConfig, vehicles: list[str],
                 world_home: GeoPoint | None = None,
                 positions: dict[str, tuple[float, float]] | None = None,
                 geofence_m: float | None = None) -> dict:
    """What the planner would fly, without flying it: the planner's own parse_mission and
    plan_vehicles (services/shared/planning/mission_plans.py) on the mission as it would be
    sent, for
    `vehicles` standing at `positions` (world ENU around `world_home`, the planner's frame).
    Answers the plan per vehicle, its cost against the battery and the warnings a coordinator
    must see: the area crossing a no-fly zone, lanes beyond the geofence (horizontal distance
    from each vehicle's take-off point, PX4's GF_MAX_HOR_DIST), not enough battery (how many
    vehicles, how much area would fit). Raises ValueError naming a problem of the input."""
    t0 = time.perf_counter()
    if not vehicles:
        raise ValueError("no vehicle to plan for: name the vehicles or connect one")
    parsed = parse_mission(spec.model_dump(mode="json"), base, fallback_home=world_home)
    area, cfg = parsed.area, parsed.cfg
    if area.home is None:
        raise ValueError("the area has no geodetic home: draw a home point or give one")
    offset = geodetic_offset(world_home, area.home)
    starts = {v: np.asarray(positions[v], float) + offset for v in vehicles
              if positions and v in positions}
    warnings: list[dict] = []
    for i, z in enumerate(area.no_fly):
        cut = area.polygon.intersection(z).area
        if cut > 0:
            warnings.append({"code": "no_fly", "zone": i, "area_m2": round(cut, 1), "text": (
                f"the search area crosses no-fly zone {i + 1}: {cut:.0f} m2 of it are not "
                f"searched, the lanes go round it ({cfg.no_fly_margin_m:g} m clear)")})
    plans: dict[str, MissionPlan] = {}
    left: list[MissionPlan] = []
    model = EnergyModel(cfg.airframe)
    try:
        plans = plan_vehicles(parsed, vehicles, starts)
    except EnergyBudgetError as exc:
        warnings.append(_battery_warning(area, cfg, vehicles, starts, model, str(exc), plans,
                                         left))
    out_vehicles = []
    for v, p in plans.items():
        out_vehicles.append(_vehicle_plan(v, p))
    for v, p in plans.items():
        if geofence_m is not None:
            d = np.hypot(*(p.points[:, :2] - p.home_xy).T)
            if float(d.max()) > geofence_m:
                beyond = sum(1 for a, b in p.search.lanes().values()
                             if max(np.hypot(*(a - p.home_xy)), np.hypot(*(b - p.home_xy)))
                             > geofence_m)
                warnings.append({"code": "geofence", "vehicle": v, "max_distance_m":
                                 round(float(d.max()), 1), "lanes_beyond": beyond, "text": (
                    f"{v}: {beyond} lane(s) reach {float(d.max()):.0f} m from its take-off "
                    f"point, beyond the {geofence_m:g} m geofence")})
    cam = Camera.from_settings(cfg.camera)
    alt = cfg.altitude_m
    gsd = cam.gsd_cm(alt)
    flown = list(plans.values())
    summary = {
        "area_m2": round(area.polygon.area, 1), "searched_m2": round(area.region.area, 1),
        "pattern": cfg.pattern, "altitude_m": alt, "gsd_cm": round(gsd, 3),
        "person_px": [round(PERSON_STANDING_M * 100 / gsd, 1),
                      round(PERSON_LYING_M * 100 / gsd, 1)],
        "spacing_m": round(lane_spacing(cfg, cam, alt), 2),
        "grid_angle_deg": cfg.grid_angle_deg,
        "lanes": sum(p.search.lane_count for p in flown),
        "flight_time_s": round(max((p.trajectory.duration for p in flown), default=0.0), 1),
        "energy_wh": round(max((p.energy_wh for p in flown), default=0.0), 2),
        "budget_wh": round(model.budget_wh, 2), "reserve_wh": round(model.reserve_wh, 2),
        "usable_wh": round(model.usable_wh, 2), "vehicles": list(plans) or list(vehicles),
        "geofence_m": geofence_m, "fits": not any(w["code"] == "battery" for w in warnings),
    }
    return plain({
        "frame": "enu", "home": {"lat": area.home.lat, "lon": area.home.lon,
                                 "alt": area.home.alt},
        "area": [list(c) for c in area.polygon.exterior.coords],
        "holes": [[list(c) for c in h.coords] for h in area.polygon.interiors],
        "no_fly": [[list(c) for c in z.exterior.coords] for z in area.no_fly],
        "vehicles": out_vehicles,
        "left_over": [p.search.waypoints.tolist() for p in left],
        "summary": summary, "warnings": warnings,
        "planning_ms": round((time.perf_counter() - t0) * 1000.0, 1)})


def _vehicle_plan(v: str, p: MissionPlan) -> dict:
    m = p.energy
    return {"vehicle": v, "altitude_m": p.altitude_m, "lanes": p.search.lane_count,
            "spacing_m": round(p.spacing_m, 2), "gsd_cm": round(p.gsd_cm, 3),
            "grid_angle_deg": p.search.grid_angle_deg,
            "search": p.search.waypoints.tolist(), "route": p.points.tolist(),
            "home_xy": p.home_xy.tolist(),
            "flight_time_s": round(p.trajectory.duration, 1),
            "search_time_s": round(p.search_window[1] - p.search_window[0], 1),
            "energy_wh": round(p.energy_wh, 2), "budget_wh": round(m.budget_wh, 2),
            "reserve_wh": round(m.reserve_wh, 2),
            "margin_wh": round(m.budget_wh - p.energy_wh, 2),
            "fits": bool(p.energy_wh <= m.budget_wh)}


def _battery_warning(area: SearchArea, cfg: PlannerConfig, vehicles: list[str], starts: dict,
                     model: EnergyModel, why: str, plans: dict, left: list) -> dict:
    """Not enough battery for the vehicles: the single-vehicle plan cut into sorties of
    consecutive lanes that each fit the budget (planning.plan_sorties). The first sorties go to
    the vehicles (filled into `plans`), the rest into `left`: how many vehicles would fit the
    area, how much of it these vehicles cover."""
    n = len(vehicles)
    cam = Camera.from_settings(cfg.camera)
    spacing = lane_spacing(cfg, cam, cfg.altitude_m)
    speed = cfg.limits.search_speed_mps
    lower_wh = model.cruise_power_w(speed) * area.region.area / spacing / speed / 3600.0
    if lower_wh > 4 * n * model.budget_wh:
        # far too big to plan now: the search's lower bound alone (area / spacing)
        need = int(np.ceil(lower_wh / model.budget_wh))
        fit_m2 = area.region.area * n / need
    else:
        first = starts.get(vehicles[0], np.zeros(2))
        sorties = plan_sorties(area, cfg, home_xy=first)
        need = len(sorties)
        for v, p in zip(vehicles, sorties):
            plans[v] = p
        left.extend(sorties[n:])
        covered = sum(_lanes_m2(p) for p in sorties[:n])
        total = sum(_lanes_m2(p) for p in sorties) or 1.0
        fit_m2 = area.region.area * min(covered / total, 1.0)
    return {"code": "battery", "vehicles_needed": need, "area_fits_m2": round(fit_m2, 0),
            "text": (f"not enough battery: {why.split(';')[0]}; this area needs {need} "
                     f"vehicle(s) (one battery each) at these settings; {n} vehicle(s) cover "
                     f"about {fit_m2:.0f} of {area.region.area:.0f} m2")}


def _lanes_m2(p: MissionPlan) -> float:
    return sum(float(np.hypot(*(b - a))) for a, b in p.search.lanes().values()) * p.spacing_m


# ---------------------------------------------------------------------------- import
KML_NS = "{http://www.opengis.net/kml/2.2}"


def read_kml(text: str, name: str = "kml") -> dict:
    """A KML document's polygons and points as the area GeoJSON (lon/lat): the first polygon
    whose Placemark name does not say no-fly / exclusion is the search area, every other
    polygon a no-fly zone, the first point the home. DOCTYPEs (entities) are refused."""
    import xml.etree.ElementTree as ET
    if "<!ENTITY" in text or "<!DOCTYPE" in text:
        raise ValueError(f"{name}: KML with a DOCTYPE or entities is not accepted")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"{name}: not a KML (XML) file ({exc})") from None

    def tag(e) -> str:
        return e.tag.rsplit("}", 1)[-1]

    def coords(e) -> list[list[float]]:
        out = []
        for tok in (e.text or "").split():
            parts = tok.split(",")
            try:
                out.append([float(parts[0]), float(parts[1])])
            except (ValueError, IndexError):
                raise ValueError(f"{name}: bad KML coordinate {tok!r} (lon,lat[,alt])") from None
        return out

    feats, area_i = [], None
    for pm in root.iter():
        if tag(pm) != "Placemark":
            continue
        label = next((c.text or "" for c in pm if tag(c) == "name"), "").strip().lower()
        for g in pm.iter():
            if tag(g) == "Polygon":
                outer = next((c for c in g.iter() if tag(c) == "outerBoundaryIs"), None)
                ring = next((coords(c) for c in (outer if outer is not None else g).iter()
                             if tag(c) == "coordinates"), [])
                if len(ring) < 3:
                    raise ValueError(f"{name}: a KML polygon needs at least 3 coordinates")
                if ring[0] != ring[-1]:
                    ring.append(ring[0])
                nofly = any(w in label.replace("-", "").replace(" ", "")
                            for w in ("nofly", "exclusion", "forbidden"))
                role = "search_area" if area_i is None and not nofly else "no_fly"
                if role == "search_area":
                    area_i = len(feats)
                feats.append({"type": "Feature", "properties": {"role": role},
                              "geometry": {"type": "Polygon", "coordinates": [ring]}})
            elif tag(g) == "Point":
                c = next((coords(x) for x in g.iter() if tag(x) == "coordinates"), [])
                if c and not any(f["properties"]["role"] == "home" for f in feats):
                    feats.append({"type": "Feature", "properties": {"role": "home"},
                                  "geometry": {"type": "Point", "coordinates": c[0]}})
    if area_i is None:
        raise ValueError(f"{name}: the KML has no polygon (Placemark with a Polygon)")
    return {"type": "FeatureCollection", "name": name, "features": feats}


def import_area(raw: bytes, filename: str = "", fallback_home: GeoPoint | None = None
                ) -> tuple[dict, float | None]:
    """A GeoJSON, QGroundControl .plan or KML file as the page's editable drawing: a lon/lat
    FeatureCollection with role search_area, no_fly and home, read by the planning library
    (SearchArea). Returns (it, the file's survey altitude or None). Raises ValueError."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError("the file is not UTF-8 text") from None
    stripped = text.lstrip()
    label = filename.rsplit(".", 1)[0] or "import"
    if stripped.startswith("<"):
        area = SearchArea.from_geojson(read_kml(text, label), name=label)
    else:
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise ValueError(f"{label}: neither JSON (GeoJSON, .plan) nor KML ({exc})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{label}: top level must be a JSON object")
        if data.get("fileType") == "Plan":
            area = SearchArea.from_plan(data, name=label)
        else:
            has_home = any(((f or {}).get("properties") or {}).get("role") == "home"
                           for f in data.get("features") or [] if isinstance(f, dict))
            home = None if has_home else fallback_home
            if data.get("frame") == "enu" and home is None:
                raise ValueError(f"{label}: an ENU area needs a home (none is known yet)")
            area = SearchArea.from_geojson(data, home=home, name=label)
    gj = area.to_geojson(frame="wgs84")
    return gj, area.altitude_hint_m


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
