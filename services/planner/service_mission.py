"""Mission definitions as the planner service receives them (MissionCommand args of load/start),
turned into plans for a set of vehicles. Pure: no bus, no clock. The contract is written out in
services/planner/README.md.

    args = {"area": GeoJSON,            # Polygon / Feature / FeatureCollection (areas.py rules)
            "crs_enu": bool,            # area coordinates are local ENU metres (default false)
            "home": [lat, lon(, alt)] | {"lat", "lon", "alt"},  # mission ENU origin
            "altitude_m", "overlap" | "side_overlap", "front_overlap", "speed_mps", "pattern",
            "grid_angle_deg", "inspect_altitude_m", "continue_after_find",
            "camera": {planner.camera fields}, "vehicles": [ids] | n, "name", "mission_id"}
A null value (or an empty vehicles list) means "the planner's own config value" (the ground
station's contract, ground_station/README.md).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d

from services.common import topics as tp
from services.planner.areas import GeoPoint, SearchArea
from services.planner.config import PlannerConfig
from services.planner.fleet import partition_area
from services.planner.plan import MissionPlan, build_plan

# args key -> (PlannerConfig path, python type)
_CFG_ARGS = {
    "altitude_m": (("altitude_m",), float),
    "overlap": (("side_overlap",), float),
    "side_overlap": (("side_overlap",), float),
    "front_overlap": (("front_overlap",), float),
    "speed_mps": (("limits", "search_speed_mps"), float),
    "pattern": (("pattern",), str),
    "grid_angle_deg": (("grid_angle_deg",), float),
    "inspect_altitude_m": (("inspect_altitude_m",), float),
    "continue_after_find": (("continue_after_find",), bool),
}
KNOWN_ARGS = sorted({"area", "crs_enu", "home", "vehicles", "name", "mission_id", "camera",
                     *_CFG_ARGS})


@dataclass
class MissionSpec:
    """A validated mission definition (no vehicles assigned yet)."""
    area: SearchArea
    cfg: PlannerConfig
    vehicles: list[str] | None = None   # asked for explicitly; None = the service decides
    args: dict = field(default_factory=dict)


def parse_home(value, what: str = "home") -> GeoPoint:
    if isinstance(value, dict) and {"lat", "lon"} <= set(value):
        value = [value["lat"], value["lon"], value.get("alt") or 0.0]
    if not isinstance(value, (list, tuple)) or len(value) not in (2, 3):
        raise ValueError(f"{what} must be [lat, lon], [lat, lon, alt] or "
                         f"{{lat, lon, alt}}, got {value!r}")
    try:
        lat, lon = float(value[0]), float(value[1])
        alt = float(value[2]) if len(value) == 3 else 0.0
    except (TypeError, ValueError):
        raise ValueError(f"{what} must hold numbers, got {value!r}") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)):
        raise ValueError(f"{what} must be finite, got {value!r}")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"{what} latitude/longitude out of range: {value!r}")
    return GeoPoint(lat, lon, alt)


def _has_home_point(data: dict) -> bool:
    feats = data.get("features") if data.get("type") == "FeatureCollection" else []
    return any(isinstance(f, dict) and (f.get("geometry") or {}).get("type") == "Point"
               and (f.get("properties") or {}).get("role") == "home" for f in feats or [])


def parse_vehicles(value) -> list[str]:
    if isinstance(value, bool):
        raise ValueError(f"vehicles must be a list of ids or a count, got {value!r}")
    if isinstance(value, int):
        if not 1 <= value <= 32:
            raise ValueError(f"vehicles count must be 1..32, got {value}")
        return tp.vehicle_ids(value)
    if not isinstance(value, list) or not value:
        raise ValueError(f"vehicles must be a non-empty list of ids or a count, got {value!r}")
    out = [tp.check_vehicle_id(v) if isinstance(v, str) else tp.check_vehicle_id(repr(v))
           for v in value]
    if len(set(out)) != len(out):
        raise ValueError(f"vehicles lists an id twice: {value!r}")
    return out


def parse_mission(args: dict, base: PlannerConfig, fallback_home: GeoPoint | None = None
                  ) -> MissionSpec:
    """Validate load/start args. Raises ValueError naming what is wrong. fallback_home: the
    ENU origin for a lat/lon area without an explicit home (e.g. the first vehicle's
    autopilot home); without one, the area's own home point or first vertex is used."""
    if not isinstance(args, dict):
        raise ValueError("mission args must be a map")
    args = {k: v for k, v in args.items() if v is not None}
    if args.get("vehicles") == []:
        del args["vehicles"]
    unknown = sorted(set(args) - set(KNOWN_ARGS))
    if unknown:
        raise ValueError(f"unknown mission argument(s) {', '.join(unknown)} "
                         f"(known: {', '.join(KNOWN_ARGS)})")
    if "area" not in args:
        raise ValueError("the mission needs an area (args.area: a GeoJSON polygon)")
    area_json = args["area"]
    if not isinstance(area_json, dict):
        raise ValueError("args.area must be a GeoJSON object (Polygon, Feature or "
                         "FeatureCollection)")
    crs_enu = args.get("crs_enu", False)
    if not isinstance(crs_enu, bool):
        raise ValueError(f"crs_enu must be true or false, got {crs_enu!r}")
    home = parse_home(args["home"]) if args.get("home") is not None else None
    data = copy.deepcopy(area_json)
    if crs_enu:
        data["frame"] = "enu"
    name = args.get("name")
    if name is not None and not isinstance(name, str):
        raise ValueError(f"name must be a string, got {name!r}")
    if data.get("frame", "wgs84") == "enu" or home is not None or _has_home_point(data):
        area = SearchArea.from_geojson(data, home=home, name=name or None)
    else:
        area = SearchArea.from_geojson(data, home=fallback_home, name=name or None)
    tree = base.model_dump()
    for key, (path, typ) in _CFG_ARGS.items():
        if key not in args:
            continue
        v = args[key]
        if typ is float and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ValueError(f"{key} must be a number, got {v!r}")
        if typ is bool and not isinstance(v, bool):
            raise ValueError(f"{key} must be true or false, got {v!r}")
        if typ is str and not isinstance(v, str):
            raise ValueError(f"{key} must be a string, got {v!r}")
        node = tree
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = typ(v)
    if "camera" in args:
        if not isinstance(args["camera"], dict):
            raise ValueError(f"camera must be a map of planner.camera fields, got "
                             f"{args['camera']!r}")
        tree["camera"] = {**tree["camera"], **args["camera"]}
    try:
        cfg = PlannerConfig.model_validate(tree)
    except Exception as exc:  # pydantic ValidationError: keep only its first lines
        lines = [ln for ln in str(exc).splitlines()[1:3]]
        raise ValueError("mission settings invalid: " + " ".join(s.strip() for s in lines)) \
            from None
    vehicles = parse_vehicles(args["vehicles"]) if "vehicles" in args else None
    return MissionSpec(area, cfg, vehicles, dict(args))


def geodetic_offset(of: GeoPoint | None, origin: GeoPoint | None) -> np.ndarray:
    """ENU (x, y) of `of` in the frame around `origin` ((0, 0) when either is unknown)."""
    if of is None or origin is None:
        return np.zeros(2)
    x, y, _ = pymap3d.geodetic2enu(of.lat, of.lon, origin.alt, origin.lat, origin.lon,
                                   origin.alt)
    return np.array([float(x), float(y)])


def plan_vehicles(spec: MissionSpec, vehicles: list[str],
                  starts: dict[str, np.ndarray] | None = None) -> dict[str, MissionPlan]:
    """One plan per vehicle: the whole area for one vehicle, else contiguous parts of equal
    workload (fleet.partition_area) with altitude separation. starts: each vehicle's ground
    position in the mission frame (its take-off point); unknown ones take the partition's
    default spots. Raises ValueError (EnergyBudgetError included) when a plan cannot be made
    or exceeds the battery budget."""
    if not vehicles:
        raise ValueError("no vehicle to fly the mission")
    starts = starts or {}
    cfg, area = spec.cfg, spec.area
    _quick_energy_check(spec, len(vehicles))
    first = starts.get(vehicles[0], np.zeros(2))
    if len(vehicles) == 1:
        plans = [build_plan(area, cfg, home_xy=first, check_energy=False)]
    else:
        fleet = partition_area(area, len(vehicles), cfg, home_xy=first, pattern=cfg.pattern)
        plans = []
        for v, p in zip(vehicles, fleet.plans):
            s = starts.get(v)
            if s is not None and np.linalg.norm(np.asarray(s) - p.home_xy) > 0.5:
                p = build_plan(p.area, cfg, pattern=cfg.pattern, altitude_m=p.altitude_m,
                               home_xy=s, check_energy=False)
            plans.append(p)
    for v, p in zip(vehicles, plans):
        p.energy.check_budget(p.energy_wh, f"{v}'s part of {area.name} "
                              f"({p.search.lane_count} lanes)")
    return dict(zip(vehicles, plans))


def _quick_energy_check(spec: MissionSpec, n: int) -> None:
    """Refuse at once an area whose search alone (its lower bound: area / spacing, flown at
    search speed, shared by n vehicles) exceeds the battery budget, before planning it (a
    huge area takes long to plan)."""
    from services.planner.camera import Camera
    from services.planner.energy import EnergyBudgetError, EnergyModel
    from services.planner.plan import check_altitude, lane_spacing
    cfg = spec.cfg
    alt = check_altitude(cfg.altitude_m, cfg)
    spacing = lane_spacing(cfg, Camera.from_settings(cfg.camera), alt)
    model = EnergyModel(cfg.airframe)
    speed = cfg.limits.search_speed_mps
    length = spec.area.region.area / spacing / n
    e_wh = model.cruise_power_w(speed) * length / speed / 3600.0
    if e_wh > model.budget_wh:
        raise EnergyBudgetError(
            f"{spec.area.name}: searching {spec.area.region.area:.0f} m2 at {spacing:.1f} m "
            f"spacing needs at least {e_wh:.0f} Wh per vehicle ({n} vehicle(s)) but the battery "
            f"allows {model.budget_wh:.1f} Wh; split it into sorties or use more vehicles")
