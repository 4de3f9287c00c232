"""A mission plan: camera-derived spacing, a search pattern over the area, the full route (take-off
at home, transit, search, return, landing) and its time-parameterised reference, with the energy
estimate checked against the battery budget."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely import LineString, Point

from services.shared.planning.areas import SearchArea
from services.shared.planning.camera import Camera
from services.shared.planning.config import PlannerConfig
from services.shared.planning.energy import EnergyBudgetError, EnergyModel
from services.shared.planning.no_fly import NoFlyRouter
from services.shared.planning.patterns import make_pattern
from services.shared.planning.search_path import SearchPath
from services.shared.planning.trajectory import Leg, Trajectory


def check_altitude(alt: float, cfg: PlannerConfig, what: str = "altitude") -> float:
    if not (isinstance(alt, (int, float)) and math.isfinite(alt)):
        raise ValueError(f"{what} must be a number of metres, got {alt!r}")
    if not cfg.min_altitude_m <= alt <= cfg.max_altitude_m:
        raise ValueError(f"{what} {alt:g} m outside the limits [{cfg.min_altitude_m:g}, "
                         f"{cfg.max_altitude_m:g}] m")
    return float(alt)


def lane_spacing(cfg: PlannerConfig, camera: Camera, altitude_m: float) -> float:
    if cfg.spacing_source == "sweep_width":
        return cfg.sweep_width_m * (1 - cfg.side_overlap)
    return camera.transect_spacing_m(altitude_m, cfg.side_overlap)


def camera_trigger_distance(camera: Camera, altitude_m: float, cfg: PlannerConfig) -> float:
    front = camera.footprint_m(altitude_m)[1]
    return min(camera.trigger_distance_m(altitude_m, cfg.front_overlap), front / cfg.min_views)


@dataclass
class MissionPlan:
    area: SearchArea
    config: PlannerConfig
    camera: Camera
    altitude_m: float
    spacing_m: float
    search: SearchPath
    home_xy: np.ndarray
    points: np.ndarray
    legs: list[Leg]
    trajectory: Trajectory
    energy: EnergyModel
    energy_wh: float
    router: NoFlyRouter
    meta: dict = field(default_factory=dict)

    @property
    def search_window(self) -> tuple[float, float]:
        kinds = self.trajectory.leg_kind_times()
        a = min(kinds[k][0] for k in ("search", "turn") if k in kinds)
        b = max(kinds[k][1] for k in ("search", "turn") if k in kinds)
        return a, b

    @property
    def gsd_cm(self) -> float:
        return self.camera.gsd_cm(self.altitude_m)

    @property
    def trigger_distance_m(self) -> float:
        """Camera trigger distance of the search: QGC's (front overlap), or shorter so that
        every ground point is in at least min_views frames along the track."""
        return camera_trigger_distance(self.camera, self.altitude_m, self.config)

    @property
    def lower_bound_m(self) -> float:
        return self.area.region.area / self.spacing_m

    def summary(self) -> dict:
        a, b = self.search_window
        fp = self.camera.footprint_m(self.altitude_m)
        return {
            "area": self.area.name, "pattern": self.search.pattern,
            "area_m2": round(self.area.region.area, 1),
            "altitude_m": self.altitude_m, "gsd_cm": round(self.gsd_cm, 3),
            "footprint_m": [round(fp[0], 2), round(fp[1], 2)],
            "spacing_m": round(self.spacing_m, 3),
            "trigger_distance_m": round(self.trigger_distance_m, 3),
            "grid_angle_deg": None if self.search.grid_angle_deg is None
            else round(self.search.grid_angle_deg, 2),
            "lanes": self.search.lane_count, "turns": self.search.turns,
            "search_length_m": round(self.search.length_m, 1),
            "lower_bound_m": round(self.lower_bound_m, 1),
            "length_ratio": round(self.search.length_m / self.lower_bound_m, 4),
            "search_time_s": round(b - a, 1), "search_done_s": round(b, 1),
            "flight_time_s": round(self.trajectory.duration, 1),
            "energy_wh": round(self.energy_wh, 2), "budget_wh": round(self.energy.budget_wh, 2),
            "no_fly_zones": len(self.area.no_fly_zones),
        }

    def to_geojson(self) -> dict:
        feats = [{"type": "Feature", "properties": {"role": "search_path",
                                                    "pattern": self.search.pattern},
                  "geometry": LineString(self.search.waypoints).__geo_interface__},
                 {"type": "Feature", "properties": {"role": "route"},
                  "geometry": LineString(self.points[:, :2]).__geo_interface__}]
        gj = self.area.to_geojson(extra_features=feats)
        gj["properties"] = self.summary()
        return gj


def route_legs(cfg: PlannerConfig, router: NoFlyRouter, start_xyz, search: SearchPath,
               altitude: float, home_xy, *, takeoff: bool = True, land: bool = True,
               yaw: float | None = None):
    """Points (N, 3) and legs: [take-off,] transit (routed around no-fly zones), the search
    polyline, return to home, [landing]."""
    lim = cfg.limits
    hs, vs = lim.transit_speed_mps, lim.climb_speed_mps
    pts: list[np.ndarray] = [np.asarray(start_xyz, float)]
    legs: list[Leg] = []

    def add(p, leg):
        pts.append(np.asarray(p, float))
        legs.append(leg)
    cur = pts[0]
    if takeoff:
        add([cur[0], cur[1], altitude], Leg("takeoff", -1, hs, vs, None))
    elif abs(cur[2] - altitude) > 1e-6:
        add([cur[0], cur[1], altitude], Leg("transit", -1, hs, vs, yaw))
    wp = search.waypoints
    for p in router.route(pts[-1][:2], wp[0])[1:]:
        # no zero-length leg (a resume from the search's own first point): Trajectory.through
        # would merge it away, and the callers index the search's legs in this list
        if np.linalg.norm(np.asarray(p, float) - pts[-1][:2]) > 1e-6:
            add([p[0], p[1], altitude], Leg("transit", -1, hs, vs, yaw))
    for i, lane in enumerate(search.lane_of_leg):
        add([wp[i + 1][0], wp[i + 1][1], altitude],
            Leg("search" if lane >= 0 else "turn", lane, lim.search_speed_mps, vs, yaw))
    for p in router.route(pts[-1][:2], np.asarray(home_xy, float))[1:]:
        add([p[0], p[1], altitude], Leg("return", -1, hs, vs, yaw))
    if land:
        add([home_xy[0], home_xy[1], 0.0], Leg("land", -1, hs, lim.descent_speed_mps, yaw))
    return np.array(pts), legs


def search_yaw(cfg: PlannerConfig, search: SearchPath) -> float | None:
    if cfg.limits.yaw_mode != "grid":
        return None
    if search.grid_angle_deg is not None:
        return math.radians(search.grid_angle_deg)
    d = search.waypoints[1] - search.waypoints[0]
    return math.atan2(d[1], d[0])


def build_plan(area: SearchArea, cfg: PlannerConfig | None = None, *, pattern: str | None = None,
               altitude_m: float | None = None, home_xy=(0.0, 0.0), check_energy: bool = True,
               search: SearchPath | None = None) -> MissionPlan:
    """Plan one vehicle's mission over `area`. Raises ValueError on bad inputs and
    EnergyBudgetError (a ValueError) when the estimate exceeds the battery budget."""
    cfg = cfg or PlannerConfig()
    alt = check_altitude(cfg.altitude_m if altitude_m is None else altitude_m, cfg)
    home_xy = np.asarray(home_xy, float)
    if home_xy.shape != (2,) or not np.all(np.isfinite(home_xy)):
        raise ValueError(f"home must be a finite (x, y) pair, got {home_xy!r}")
    camera = Camera.from_settings(cfg.camera)
    gsd = camera.gsd_cm(alt)
    if gsd > cfg.max_gsd_cm:
        raise ValueError(f"at {alt:g} m the GSD is {gsd:.2f} cm/px, coarser than the required "
                         f"{cfg.max_gsd_cm:g} cm/px; fly at most "
                         f"{camera.altitude_for_gsd(cfg.max_gsd_cm):.1f} m")
    spacing = lane_spacing(cfg, camera, alt)
    router = NoFlyRouter(area.no_fly_zones, cfg.no_fly_margin_m)
    if router.inside(home_xy):
        raise ValueError(f"home ({home_xy[0]:.1f}, {home_xy[1]:.1f}) lies in a no-fly zone")
    if search is None:
        search = make_pattern(pattern or cfg.pattern, area, spacing, start_xy=home_xy,
                              grid_angle_deg=cfg.grid_angle_deg, turnaround_m=cfg.turnaround_m,
                              no_fly_margin_m=cfg.no_fly_margin_m, turn_cost_m=cfg.turn_cost_m)
    yaw = search_yaw(cfg, search)
    pts, legs = route_legs(cfg, router, [home_xy[0], home_xy[1], 0.0], search, alt, home_xy,
                           yaw=yaw)
    traj = Trajectory.through(pts, legs, cfg.limits, initial_yaw=yaw)
    energy = EnergyModel(cfg.airframe)
    e_wh = energy.trajectory_energy_wh(traj)
    plan = MissionPlan(area, cfg, camera, alt, spacing, search, home_xy, pts, legs, traj, energy,
                       e_wh, router)
    if check_energy:
        energy.check_budget(e_wh, f"{area.name} ({search.pattern}, {search.lane_count} lanes)")
    return plan


def slice_lanes(search: SearchPath, lanes: list[int]) -> SearchPath:
    """The part of a search path that flies the given (consecutive) lane ids, with the
    connectors between them."""
    if not lanes:
        raise ValueError("no lanes to slice")
    lo, hi = min(lanes), max(lanes)
    idx = [i for i, ln in enumerate(search.lane_of_leg) if lo <= ln <= hi]
    a, b = idx[0], idx[-1]
    wp = search.waypoints[a:b + 2]
    return SearchPath(search.pattern, wp.copy(), list(search.lane_of_leg[a:b + 1]),
                      search.spacing_m, search.grid_angle_deg, dict(search.meta))


def plan_sorties(area: SearchArea, cfg: PlannerConfig | None = None, **kw) -> list[MissionPlan]:
    """Split a plan whose energy exceeds the budget into sorties of consecutive lanes, each
    flown from home and back within the budget."""
    cfg = cfg or PlannerConfig()
    full = build_plan(area, cfg, check_energy=False, **kw)
    if full.energy_wh <= full.energy.budget_wh:
        return [full]
    lane_ids = sorted({ln for ln in full.search.lane_of_leg if ln >= 0})
    sorties, start = [], 0
    kw = {k: v for k, v in kw.items() if k != "search"}
    while start < len(lane_ids):
        lo, hi, best = start + 1, len(lane_ids), None
        while lo <= hi:  # most lanes that still fit
            mid = (lo + hi) // 2
            p = build_plan(area, cfg, check_energy=False,
                           search=slice_lanes(full.search, lane_ids[start:mid]), **kw)
            if p.energy_wh <= p.energy.budget_wh:
                best, lo = (mid, p), mid + 1
            else:
                hi = mid - 1
        if best is None:
            raise EnergyBudgetError(f"{area.name}: even a single lane ({lane_ids[start]}) with "
                                    "its transit exceeds the battery budget")
        sorties.append(best[1])
        start = best[0]
    return sorties


def point_in_no_fly(area: SearchArea, xy) -> bool:
    return area.no_fly_union.contains(Point(xy))
