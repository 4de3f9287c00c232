"""Mission definitions as the planner service receives them (MissionCommand args of load/start,
the one model services/shared/planning/mission_spec.py), turned into plans for a set of vehicles.
Pure: no bus, no clock. The contract is written out in services/planner/README.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

from services.shared.planning.fleet import partition_area
from services.shared.planning.areas import GeoPoint, SearchArea
from services.shared.planning.config import PlannerConfig
from services.shared.planning.mission_spec import MissionSpec, parse_mission_spec
from services.shared.planning.plan import MissionPlan, build_plan


@dataclass
class ParsedMission:
    """A validated mission (no vehicles assigned yet): its area in the mission frame and the
    planner config with the mission's settings."""
    area: SearchArea
    cfg: PlannerConfig
    spec: MissionSpec

    @property
    def vehicles(self) -> list[str] | None:
        """Asked for explicitly; None = the service decides."""
        return self.spec.vehicle_ids()


def parse_mission(args: dict, base: PlannerConfig, fallback_home: GeoPoint | None = None
                  ) -> ParsedMission:
    """Validate load/start args. Raises ValueError naming what is wrong. fallback_home: the
    ENU origin for a lat/lon area without a home of its own (e.g. the world origin)."""
    spec = parse_mission_spec(args)
    return ParsedMission(spec.search_area(fallback_home), spec.planner_config(base), spec)


def geodetic_offset(of: GeoPoint | None, origin: GeoPoint | None) -> np.ndarray:
    """ENU (x, y) of `of` in the frame around `origin` ((0, 0) when either is unknown)."""
    if of is None or origin is None:
        return np.zeros(2)
    x, y, _ = pymap3d.geodetic2enu(of.lat, of.lon, origin.alt, origin.lat, origin.lon,
                                   origin.alt)
    return np.array([float(x), float(y)])


def plan_vehicles(spec: ParsedMission, vehicles: list[str],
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


def _quick_energy_check(spec: ParsedMission, n: int) -> None:
    """Refuse at once an area whose search alone (its lower bound: area / spacing, flown at
    search speed, shared by n vehicles) exceeds the battery budget, before planning it (a
    huge area takes long to plan)."""
    from services.shared.planning.camera import Camera
    from services.shared.planning.energy import EnergyBudgetError, EnergyModel
    from services.shared.planning.plan import check_altitude, lane_spacing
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
