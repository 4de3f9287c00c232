"""Planner geometry: areas (GeoJSON, .plan), camera (QGC CameraCalc), patterns, no-fly safety,
trajectory limits, energy budget, bad inputs."""
from __future__ import annotations

import json
import math

import numpy as np
import pymap3d
import pytest
from shapely import LineString, Point

from services.shared.planning.areas import GeoPoint, SearchArea
from services.shared.planning.camera import Camera
from services.shared.planning.config import PlannerConfig
from services.shared.planning.energy import EnergyBudgetError, EnergyModel
from services.shared.planning.plan import build_plan, plan_sorties

CFG = PlannerConfig()
HOME = GeoPoint(47.0512, 8.3076, 430.0)


def rect(w=200, h=150, name="rect"):
    return SearchArea.from_enu([(0, 0), (w, 0), (w, h), (0, h)], name=name)


def hole_area():
    return SearchArea.from_enu([(0, 0), (180, 0), (180, 120), (0, 120)],
                               holes=[[(70, 40), (110, 40), (110, 80), (70, 80)]],
                               no_fly=[[(150, 95), (200, 95), (200, 140), (150, 140)]],
                               name="holes")


# --- camera ---------------------------------------------------------------------------------------
def qgc_spacing(alt, sw, iw, f, ih, side, front):
    """QGroundControl CameraCalc, landscape, written out independently of camera.py."""
    gsd = alt * sw * 100 / (iw * f)
    return iw * gsd / 100 * (1 - side), ih * gsd / 100 * (1 - front), gsd


@pytest.mark.parametrize("alt,side,front", [(15, 0.3, 0.5), (10, 0.7, 0.7), (25, 0.0, 0.2)])
def test_spacing_matches_qgc_camera_calc(alt, side, front):
    cam = Camera()
    sp, trig, gsd = qgc_spacing(alt, 3.68, 1280, 3.04, 720, side, front)
    assert cam.transect_spacing_m(alt, side) == pytest.approx(sp, rel=0.01)
    assert cam.trigger_distance_m(alt, front) == pytest.approx(trig, rel=0.01)
    assert cam.gsd_cm(alt) == pytest.approx(gsd, rel=1e-9)
    # The planner's lanes use that spacing (never wider).
    plan = build_plan(rect(), CFG.model_copy(update={"side_overlap": side}), altitude_m=alt,
                      check_energy=False)
    assert plan.spacing_m == pytest.approx(sp, rel=0.01)
    ys = sorted({round(float(a[1]), 6) for a, b in _lanes_rotated(plan)})
    assert max(np.diff(ys)) <= sp * 1.0001


def _lanes_rotated(plan):
    ang = math.radians(plan.search.grid_angle_deg)
    rot = np.array([[math.cos(ang), math.sin(ang)], [-math.sin(ang), math.cos(ang)]])
    return [(rot @ a, rot @ b) for a, b in plan.search.lanes().values()]


def test_pi_camera_fov_and_footprint_projection():
    cam = Camera()
    h, v = cam.fov_deg
    assert h == pytest.approx(62.2, abs=0.3)  # the sensor's documented horizontal FOV
    assert v == pytest.approx(37.6, abs=0.3)  # 16:9 crop of the 48.8 deg sensor height
    w, f = cam.footprint_m(15)
    corners = cam.footprint_polygon([0, 0, 15], [1, 0, 0, 0])  # level, facing east
    span = corners.max(axis=0) - corners.min(axis=0)
    # Image width across track (north-south when facing east), height along track.
    assert span[1] == pytest.approx(w, rel=1e-6) and span[0] == pytest.approx(f, rel=1e-6)
    g = cam.ground_gsd_cm([0, 0, 15], [1, 0, 0, 0], np.array([[0.0, 0.0], [2.0, 4.0], [50, 0]]))
    assert g[0] == pytest.approx(cam.gsd_cm(15)) and g[1] == pytest.approx(cam.gsd_cm(15))
    assert math.isinf(g[2])


# --- areas ----------------------------------------------------------------------------------------
def _lonlat(x, y):
    lat, lon, _ = pymap3d.enu2geodetic(x, y, 0, HOME.lat, HOME.lon, HOME.alt)
    return [float(lon), float(lat)]


def test_geojson_round_trip(tmp_path):
    ring = [_lonlat(x, y) for x, y in [(0, 0), (120, 10), (140, 90), (60, 60), (10, 100), (0, 0)]]
    zone = [_lonlat(x, y) for x, y in [(40, 20), (70, 20), (70, 40), (40, 40), (40, 20)]]
    gj = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"role": "search_area"},
         "geometry": {"type": "Polygon", "coordinates": [ring]}},
        {"type": "Feature", "properties": {"role": "no_fly"},
         "geometry": {"type": "Polygon", "coordinates": [zone]}},
        {"type": "Feature", "properties": {"role": "home"},
         "geometry": {"type": "Point", "coordinates": [HOME.lon, HOME.lat, HOME.alt]}}]}
    a = SearchArea.from_geojson(gj, name="t")
    assert a.polygon.area == pytest.approx(Polygon_area([(0, 0), (120, 10), (140, 90), (60, 60),
                                                          (10, 100)]), rel=1e-4)
    p = tmp_path / "a.geojson"
    p.write_text(json.dumps(a.to_geojson()))
    b = SearchArea.load(p)
    assert b.home == a.home
    assert b.polygon.symmetric_difference(a.polygon).area < 1e-3
    assert len(b.no_fly) == 1 and b.no_fly[0].symmetric_difference(a.no_fly[0]).area < 1e-3
    # ENU frame round trip too.
    c = SearchArea.from_geojson(hole_area().to_geojson())
    assert c.region.symmetric_difference(hole_area().region).area < 1e-6


def Polygon_area(pts):
    x, y = np.array(pts).T
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


def qgc_plan_document():
    """A .plan laid out as QGroundControl's documented Plan file format."""
    survey = [[pymap3d.enu2geodetic(x, y, 0, HOME.lat, HOME.lon, HOME.alt)[i] for i in (0, 1)]
              for x, y in [(20, 20), (180, 20), (180, 140), (20, 140)]]
    fence_ex = [[pymap3d.enu2geodetic(x, y, 0, HOME.lat, HOME.lon, HOME.alt)[i] for i in (0, 1)]
                for x, y in [(90, 70), (120, 70), (120, 100), (90, 100)]]
    c_lat, c_lon, _ = pymap3d.enu2geodetic(50, 110, 0, HOME.lat, HOME.lon, HOME.alt)
    return {
        "fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
        "geoFence": {"circles": [{"circle": {"center": [c_lat, c_lon], "radius": 8.0},
                                  "inclusion": False, "version": 1}],
                     "polygons": [{"inclusion": False, "polygon": fence_ex, "version": 1}],
                     "version": 2},
        "mission": {
            "cruiseSpeed": 15, "firmwareType": 12, "globalPlanAltitudeMode": 1, "hoverSpeed": 5,
            "items": [
                {"AMSLAltAboveTerrain": None, "Altitude": 15, "AltitudeMode": 1,
                 "autoContinue": True, "command": 22, "doJumpId": 1, "frame": 3,
                 "params": [15, 0, 0, None, HOME.lat, HOME.lon, 15], "type": "SimpleItem"},
                {"TransectStyleComplexItem": {
                    "CameraCalc": {"AdjustedFootprintFrontal": 5.1, "AdjustedFootprintSide": 12.7,
                                   "CameraName": "Manual (no camera specs)",
                                   "DistanceToSurface": 15, "DistanceToSurfaceRelative": True,
                                   "version": 1},
                    "CameraTriggerInTurnAround": True, "FollowTerrain": False, "HoverAndCapture":
                        False, "Items": [], "Refly90Degrees": False, "TurnAroundDistance": 2,
                    "VisualTransectPoints": [], "version": 1},
                 "angle": 0, "complexItemType": "survey", "entryLocation": 0,
                 "flyAlternateTransects": False, "polygon": survey, "splitConcavePolygons": False,
                 "type": "ComplexItem", "version": 5}],
            "plannedHomePosition": [HOME.lat, HOME.lon, HOME.alt], "vehicleType": 2,
            "version": 2},
        "rallyPoints": {"points": [], "version": 2},
    }


def test_qgc_plan_imports(tmp_path):
    p = tmp_path / "mission.plan"
    p.write_text(json.dumps(qgc_plan_document()))
    a = SearchArea.load(p)
    assert a.home.lat == pytest.approx(HOME.lat) and a.altitude_hint_m == 15
    assert a.polygon.area == pytest.approx(160 * 120, rel=1e-3)
    assert len(a.no_fly) == 2  # fence polygon + fence circle (inclusion false)
    assert a.region.area == pytest.approx(160 * 120 - 900 - math.pi * 64, rel=2e-3)
    plan = build_plan(a, CFG, check_energy=False)
    assert not plan.search.as_linestring().intersects(a.no_fly_union)


@pytest.mark.parametrize("doc,msg", [
    ({"fileType": "Mission"}, "fileType"),
    ({"fileType": "Plan", "mission": {"items": []}}, "survey"),
])
def test_bad_plan_files(doc, msg):
    with pytest.raises(ValueError, match=msg):
        SearchArea.from_plan(doc)


@pytest.mark.parametrize("shell,msg", [
    ([(0, 0), (10, 10), (10, 0), (0, 10)], "self-intersect"),      # bow-tie
    ([(0, 0), (1, 1)], "empty"),
    ([], "empty"),
    ([(0, 0), (5, 0), (10, 0)], "empty"),                          # collinear: zero area
    ([(0, 0), (float("nan"), 0), (10, 10)], "finite"),
    ([(0, 0), (1e6, 0), (0, 10)], "from home"),
])
def test_bad_enu_polygons(shell, msg):
    with pytest.raises(ValueError, match=msg):
        SearchArea.from_enu(shell)


@pytest.mark.parametrize("ring,msg", [
    ([(47.0, 8.0), (95.0, 8.0), (47.1, 8.1)], "latitude"),
    ([(47.0, 8.0), (47.0, 200.0), (47.1, 8.1)], "longitude"),
    ([(47.0, 8.0), (float("inf"), 8.0), (47.1, 8.1)], "finite"),
])
def test_bad_latlon(ring, msg):
    with pytest.raises(ValueError, match=msg):
        SearchArea.from_latlon(ring)


def test_no_fly_covering_everything_and_bad_geojson():
    with pytest.raises(ValueError, match="whole search area"):
        SearchArea.from_enu([(0, 0), (10, 0), (10, 10), (0, 10)],
                            no_fly=[[(-1, -1), (11, -1), (11, 11), (-1, 11)]])
    with pytest.raises(ValueError, match="JSON"):
        SearchArea.from_geojson("{not json")
    with pytest.raises(ValueError, match="no search area"):
        SearchArea.from_geojson({"type": "FeatureCollection", "features": []})


@pytest.mark.parametrize("alt", [0.5, -3, 500, float("nan")])
def test_altitude_outside_limits(alt):
    with pytest.raises(ValueError, match="altitude"):
        build_plan(rect(), CFG, altitude_m=alt)


def test_gsd_too_coarse_and_bad_pattern():
    with pytest.raises(ValueError, match="GSD"):
        build_plan(rect(), CFG.model_copy(update={"max_gsd_cm": 1.0}))
    with pytest.raises(ValueError, match="unknown pattern"):
        build_plan(rect(), CFG, pattern="zigzag")


# --- patterns and no-fly safety ------------------------------------------------------------------
def test_rectangle_parallel_length_close_to_lower_bound_and_lanes_straight():
    plan = build_plan(rect(), CFG, home_xy=(-10, -10))
    s = plan.search
    assert s.grid_angle_deg == pytest.approx(0.0)  # lanes along the long side: fewest turns
    assert s.length_m <= 1.10 * rect().polygon.area / plan.spacing_m
    assert s.turns == 2 * (s.lane_count - 1)
    # First lane half a spacing in; lanes run past the edges (turns outside the area).
    ys = sorted(a[1] for a, b in s.lanes().values())
    assert ys[0] == pytest.approx(plan.spacing_m / 2)
    for a, b in s.lanes().values():
        assert min(a[0], b[0]) < 0 and max(a[0], b[0]) > 200


def _assert_clear(area, plan, margin_fraction=0.3):
    zones = area.no_fly_union
    path = LineString(plan.points[:, :2])
    assert not path.intersects(zones), "a leg of the route enters a no-fly zone"
    for seg in zip(plan.points[:-1, :2], plan.points[1:, :2]):
        assert LineString(seg).distance(zones) >= CFG.no_fly_margin_m * 0.9
    s = plan.trajectory.sample_many(plan.trajectory.times(0.1))
    d = [zones.distance(Point(p)) for p in s["pos"][::3, :2]]
    assert min(d) >= CFG.no_fly_margin_m - CFG.limits.max_corner_cut_m - 1e-6


@pytest.mark.parametrize("pattern", ["parallel", "spiral", "expanding_square"])
def test_no_segment_enters_a_no_fly_zone(pattern):
    area = hole_area()
    plan = build_plan(area, CFG, pattern=pattern, home_xy=(-10, -10), check_energy=False)
    _assert_clear(area, plan)


def test_transit_is_routed_around_a_no_fly_zone_between_home_and_area():
    area = SearchArea.from_enu([(100, 0), (160, 0), (160, 60), (100, 60)],
                               no_fly=[[(40, -40), (70, -40), (70, 80), (40, 80)]], name="wall")
    plan = build_plan(area, CFG, home_xy=(0, 20))
    _assert_clear(area, plan)
    assert any(lg.kind == "transit" for lg in plan.legs)


# --- trajectory ------------------------------------------------------------------------------------
def test_trajectory_respects_limits_and_is_consistent():
    plan = build_plan(hole_area(), CFG, home_xy=(-10, -10))
    tr = plan.trajectory
    dt = 0.02
    s = tr.sample_many(tr.times(dt))
    lim = CFG.limits
    speed = np.linalg.norm(s["vel"][:, :2], axis=1)
    assert speed.max() <= max(lim.search_speed_mps, lim.transit_speed_mps) + 1e-6
    assert np.linalg.norm(s["acc"], axis=1).max() <= lim.max_accel_mps2 * (1 + 1e-6)
    jerk = np.linalg.norm(np.diff(s["acc"], axis=0), axis=1) / dt
    assert jerk.max() <= lim.max_jerk_mps3 * 1.05
    # Velocity is the derivative of position, acceleration that of velocity.
    dp = np.diff(s["pos"], axis=0) / dt
    assert np.abs(dp - 0.5 * (s["vel"][1:] + s["vel"][:-1])).max() < 0.02
    dv = np.diff(s["vel"], axis=0) / dt
    assert np.abs(dv - 0.5 * (s["acc"][1:] + s["acc"][:-1])).max() < 0.05
    # Starts on the ground at home, ends landed at home, at rest.
    r0, r1 = tr.sample(0.0), tr.sample(tr.duration + 1)
    assert np.allclose(r0.pos, [-10, -10, 0]) and np.allclose(r1.pos, [-10, -10, 0])
    assert np.allclose(r1.vel, 0) and np.allclose(r0.vel, 0)
    kinds = tr.leg_kind_times()
    assert list(kinds)[:3] == ["takeoff", "transit", "search"] and "land" in kinds
    assert kinds["takeoff"][1] <= kinds["transit"][0] + 1e-9


# --- energy ----------------------------------------------------------------------------------------
def test_energy_model_momentum_theory():
    m = EnergyModel()
    a = m.a
    thrust = a.mass_kg * 9.80665
    area = 4 * math.pi * (a.rotor_diameter_m / 2) ** 2
    ideal = thrust ** 1.5 / math.sqrt(2 * a.air_density * area)
    assert m.hover_power_w == pytest.approx(ideal / a.figure_of_merit / a.drive_efficiency
                                            + a.avionics_power_w)
    assert 100 < m.hover_power_w < 300  # plausible for a 1.5 kg 450-mm quad
    assert m.cruise_power_w(5.0) < m.hover_power_w < m.cruise_power_w(25.0)
    assert m.battery_wh == pytest.approx(74.0)


def test_plan_beyond_budget_refused_or_split():
    big = rect(700, 500, "big")
    with pytest.raises(EnergyBudgetError, match="Wh"):
        build_plan(big, CFG)
    sorties = plan_sorties(big, CFG)
    assert len(sorties) >= 2
    assert all(p.energy_wh <= p.energy.budget_wh for p in sorties)
    lanes = [ln for p in sorties for ln in dict.fromkeys(p.search.lane_of_leg) if ln >= 0]
    full = build_plan(big, CFG, check_energy=False)
    assert sorted(lanes) == sorted({ln for ln in full.search.lane_of_leg if ln >= 0})
