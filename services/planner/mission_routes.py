"""The references a mission flies, built from where the vehicle is (pure functions):
to_search: to the rest of a search, along it and home; return_home: climb back to the search
altitude if below it, fly home around the no-fly zones and land; land_here: descend in place;
inspection: to a confirmed person, down, around it and over it. lane_yaws: the lanes of a search
not along the vehicle's own grid axis. MissionManager (mission.py) flies them."""
from __future__ import annotations

import math

import numpy as np

from services.shared.planning.config import TrajectoryLimits
from services.shared.planning.plan import MissionPlan, route_legs
from services.shared.planning.search_path import SearchPath
from services.shared.planning.trajectory import Leg, Trajectory


def to_search(plan: MissionPlan, here: np.ndarray, search: SearchPath, alt: float,
              yaw: float | None, lane_yaw: dict[int, float], first_kind: str,
              velocity: np.ndarray, initial_yaw: float) -> tuple[Trajectory, int]:
    """From `here` (ENU) along `search` and home, the legs before the search of kind
    `first_kind`, the lanes in `lane_yaw` at their own yaw. Returns the trajectory and the index
    of its first search leg."""
    cfg = plan.config
    pts, legs = route_legs(cfg, plan.router, here, search, alt, plan.home_xy, takeoff=False,
                           yaw=yaw)
    k0 = next(i for i, lg in enumerate(legs) if lg.kind in ("search", "turn"))
    for lg in legs[:k0]:
        lg.kind = first_kind
    if lane_yaw:
        # Lanes taken over from another vehicle keep their own grid axis (the landscape
        # image stays across track); a turn takes the yaw of the lane after it.
        nxt = None
        for i in range(len(search.lane_of_leg) - 1, -1, -1):
            ln = search.lane_of_leg[i]
            if ln >= 0:
                nxt = ln
            y = lane_yaw.get(nxt) if nxt is not None else None
            if y is not None and k0 + i < len(legs):
                legs[k0 + i].yaw = y
    return Trajectory.through(pts, legs, cfg.limits, initial_velocity=velocity,
                              initial_yaw=initial_yaw), k0


def return_home(plan: MissionPlan, here: np.ndarray, alt: float, yaw: float | None,
                velocity: np.ndarray, initial_yaw: float) -> Trajectory:
    """From `here` (ENU): up to `alt` if more than 0.5 m below it, home around the no-fly
    zones, down to the ground."""
    home = plan.home_xy
    lim = plan.config.limits
    pts = [here]
    legs = []
    if here[2] < alt - 0.5:
        pts.append(np.array([here[0], here[1], alt]))
        legs.append(Leg("return", -1, lim.transit_speed_mps, lim.climb_speed_mps, yaw))
    z = max(here[2], alt) if len(pts) > 1 else here[2]
    for p in plan.router.route(pts[-1][:2], home)[1:]:
        pts.append(np.array([p[0], p[1], z]))
        legs.append(Leg("return", -1, lim.transit_speed_mps, lim.climb_speed_mps, yaw))
    pts.append(np.array([home[0], home[1], 0.0]))
    legs.append(Leg("land", -1, lim.transit_speed_mps, lim.descent_speed_mps, yaw))
    return Trajectory.through(np.array(pts), legs, lim, initial_velocity=velocity,
                              initial_yaw=initial_yaw)


def land_here(here: np.ndarray, lim: TrajectoryLimits, velocity: np.ndarray,
              initial_yaw: float) -> Trajectory:
    """Straight down from `here` (ENU) to the ground."""
    return Trajectory.through(
        np.array([here, [here[0], here[1], 0.0]]),
        [Leg("land", -1, lim.transit_speed_mps, lim.descent_speed_mps, None)], lim,
        initial_velocity=velocity, initial_yaw=initial_yaw)


def inspection(plan: MissionPlan, here: np.ndarray, p: np.ndarray, yaw: float,
               velocity: np.ndarray) -> Trajectory:
    """Fly to the candidate at `p` (ENU x, y), descend, look at it obliquely from inspect_views
    points around it (config.py says why) and end over it, at `yaw` throughout (the offsets then
    lie along the camera's axes)."""
    cfg = plan.config
    lim = cfg.limits
    ins = cfg.inspect_altitude_m
    pts = [here]
    target = plan.router.route(here[:2], p)
    for q in target[1:]:
        pts.append(np.array([q[0], q[1], here[2]]))
    legs = [Leg("inspect", -1, lim.transit_speed_mps, lim.climb_speed_mps, yaw)
            for _ in range(len(pts) - 1)]
    pts.append(np.array([pts[-1][0], pts[-1][1], ins]))
    legs.append(Leg("inspect", -1, lim.transit_speed_mps, lim.descent_speed_mps, yaw))
    r, n = cfg.inspect_offset_m, cfg.inspect_views
    views = [p + r * np.array([math.cos(yaw + 2 * math.pi * k / n),
                               math.sin(yaw + 2 * math.pi * k / n)])
             for k in range(n)] if r > 0 else []
    if views:
        # the views are searched too: a no-fly zone keeps its margin (the route avoids it)
        views = [v for v in views if not plan.router.blocked(p, v)]
    stops = [len(pts) - 1]
    for v in views + ([p] if views else []):
        pts.append(np.array([v[0], v[1], ins]))
        legs.append(Leg("inspect", -1, lim.transit_speed_mps, lim.descent_speed_mps, yaw))
        stops.append(len(pts) - 1)
    dwell = cfg.inspect_hover_s / len(stops)
    return Trajectory.through(np.array(pts), legs, lim, initial_velocity=velocity,
                              initial_yaw=yaw, dwell_s={i: dwell for i in stops})


def lane_yaws(search: SearchPath, yaw: float | None) -> dict[int, float]:
    """Grid-axis yaw of each lane of `search` not along the grid axis `yaw` (yaw_mode grid;
    None: no lane)."""
    if yaw is None:
        return {}
    out = {}
    for i, ln in enumerate(search.lane_of_leg):
        d = search.waypoints[i + 1] - search.waypoints[i]
        if ln < 0 or math.hypot(d[0], d[1]) < 1e-6:
            continue
        axis = math.atan2(d[1], d[0]) % math.pi
        off = abs((axis - yaw + math.pi / 2) % math.pi - math.pi / 2)
        if off > math.radians(5.0):
            out[ln] = axis
    return out
