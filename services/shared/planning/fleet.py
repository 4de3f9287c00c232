"""Multi-vehicle search: split the area into N contiguous slabs of equal workload, one plan per
vehicle at its own altitude (altitude separation), and hand a lost vehicle's unflown lanes to
the others.

Workload of a part (the quantity balanced): the time to sweep it, area / spacing / search
speed, plus the take-off and transit time from home to it. Slabs are cut perpendicular to the
single-vehicle grid direction or along it, whichever gives the shorter makespan (the time by
which every part has been searched)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely import Polygon, box
from shapely.affinity import rotate

from services.shared.planning.areas import SearchArea, as_polygons
from services.shared.planning.config import PlannerConfig
from services.shared.planning.no_fly import NoFlyRouter
from services.shared.planning.plan import MissionPlan, build_plan, check_altitude, lane_spacing
from services.shared.planning.search_path import SearchPath


@dataclass
class FleetPlan:
    plans: list[MissionPlan]
    parts: list[SearchArea]
    split_angle_deg: float

    @property
    def makespan_s(self) -> float:
        """Time from launch until the last part has been searched."""
        return max(p.search_window[1] for p in self.plans)

    @property
    def completion_s(self) -> float:
        """Time until the last vehicle has landed."""
        return max(p.trajectory.duration for p in self.plans)


def vehicle_altitudes(cfg: PlannerConfig, n: int, altitude_m: float | None = None) -> list[float]:
    base = cfg.altitude_m if altitude_m is None else altitude_m
    alts = [base + i * cfg.fleet_altitude_step_m for i in range(n)]
    for i, a in enumerate(alts):
        check_altitude(a, cfg, f"vehicle {i} altitude")
    return alts


def _slab_parts(area: SearchArea, angle: float, cuts: list[float]) -> list:
    poly_r = rotate(area.polygon, -angle, origin=(0, 0))
    _, y0, _, y1 = poly_r.bounds
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        piece = poly_r.intersection(box(a, y0 - 1, b, y1 + 1))
        out.append(rotate(piece, angle, origin=(0, 0)))
    return out


def partition_area(area: SearchArea, n: int, cfg: PlannerConfig | None = None, *,
                   home_xy=(0.0, 0.0), altitude_m: float | None = None,
                   pattern: str = "parallel") -> FleetPlan:
    cfg = cfg or PlannerConfig()
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"number of vehicles must be an integer >= 1, got {n!r}")
    alts = vehicle_altitudes(cfg, n, altitude_m)
    homes = [np.asarray(home_xy, float) + np.array([3.0 * i, 0.0]) for i in range(n)]
    single = build_plan(area, cfg, pattern=pattern, altitude_m=alts[0], home_xy=home_xy,
                        check_energy=False)
    if n == 1:
        return FleetPlan([single], [area], 0.0)
    from services.shared.planning.camera import Camera
    cam = Camera.from_settings(cfg.camera)
    lim = cfg.limits
    spacings = [lane_spacing(cfg, cam, a) for a in alts]
    base_angle = single.search.grid_angle_deg or 0.0
    best = None
    for angle in (base_angle + 90.0, base_angle):
        poly_r = rotate(area.polygon, -angle, origin=(0, 0))
        xa, _, xb, _ = poly_r.bounds

        def work(i, a, b):
            parts = _slab_parts(area, angle, [a, b])[0]
            if parts.is_empty:
                return 0.0
            region = parts.difference(area.no_fly_union) if area.no_fly_zones else parts
            d = region.distance(_pt(homes[i]))
            return (region.area / spacings[i] / lim.search_speed_mps + d / lim.transit_speed_mps
                    + alts[i] / lim.climb_speed_mps)

        def cuts_for(target):
            cuts = [xa]
            for i in range(n - 1):
                lo, hi = cuts[-1], xb
                for _ in range(30):
                    mid = (lo + hi) / 2
                    lo, hi = (mid, hi) if work(i, cuts[-1], mid) < target else (lo, mid)
                cuts.append((lo + hi) / 2)
            cuts.append(xb)
            return cuts
        t_lo, t_hi = 0.0, work(0, xa, xb) + 1.0
        for _ in range(30):
            t = (t_lo + t_hi) / 2
            cuts = cuts_for(t)
            t_lo, t_hi = (t, t_hi) if work(n - 1, cuts[-2], cuts[-1]) > t else (t_lo, t)
        cuts = cuts_for(t_hi)
        pieces = _slab_parts(area, angle, cuts)
        if any(not isinstance(p, Polygon) or p.is_empty for p in pieces):
            continue  # a slab fell apart (concave area): not contiguous, try the other axis
        try:
            parts = [SearchArea(p, [z for z in area.no_fly if z.intersects(p.buffer(
                cfg.no_fly_margin_m + 50))], area.home, f"{area.name}/{i}")
                for i, p in enumerate(pieces)]
            plans = [build_plan(parts[i], cfg, pattern=pattern, altitude_m=alts[i],
                                home_xy=homes[i], check_energy=False) for i in range(n)]
        except ValueError:
            continue
        fp = FleetPlan(plans, parts, angle % 180.0)
        if best is None or fp.makespan_s < best.makespan_s:
            best = fp
    if best is None:
        raise ValueError(f"{area.name}: could not split the area into {n} contiguous parts")
    return best


def _pt(xy):
    from shapely import Point
    return Point(float(xy[0]), float(xy[1]))


def remaining_lanes(search: SearchPath, done: set[int]) -> list[int]:
    return [ln for ln in dict.fromkeys(search.lane_of_leg) if ln >= 0 and ln not in done]


def hand_out_lanes(orphan: SearchPath, done: set[int], lost: int,
                   ends: dict[int, np.ndarray]) -> dict[int, SearchPath]:
    """The unflown lanes of `orphan` (vehicle `lost`'s) in contiguous chunks of equal lane
    length, one per taker; the chunk nearest the end of a taker's own remaining work (`ends`)
    goes to it, flown from its nearer end. Lane ids of the pieces are offset by
    1000 * (lost + 1) so they stay unique."""
    from services.shared.planning.plan import slice_lanes
    takers = [v for v in ends if v != lost]
    if not takers:
        raise ValueError("no vehicle left to take over the lanes")
    lanes_left = remaining_lanes(orphan, done)
    if not lanes_left:
        return {}
    lengths = []
    lanes = orphan.lanes()
    for ln in lanes_left:
        a, b = lanes[ln]
        lengths.append(float(np.linalg.norm(b - a)))
    total, k = sum(lengths), len(takers)
    chunks, cur, acc = [], [], 0.0
    for ln, L in zip(lanes_left, lengths):
        cur.append(ln)
        acc += L
        if acc >= total * (len(chunks) + 1) / k - 1e-9 and len(chunks) < k - 1:
            chunks.append(cur)
            cur = []
    if cur:
        chunks.append(cur)
    free = set(takers)
    out = {}
    for chunk in chunks:
        piece = slice_lanes(orphan, chunk)
        piece = SearchPath(piece.pattern, piece.waypoints,
                           [ln + 1000 * (lost + 1) if ln >= 0 else -1 for ln in piece.lane_of_leg],
                           piece.spacing_m, piece.grid_angle_deg)
        e = {v: np.asarray(ends[v], float)[:2] for v in free}
        v = min(free, key=lambda v: min(np.linalg.norm(e[v] - piece.waypoints[0]),
                                        np.linalg.norm(e[v] - piece.waypoints[-1])))
        free.discard(v)
        if np.linalg.norm(e[v] - piece.waypoints[-1]) < np.linalg.norm(e[v] - piece.waypoints[0]):
            piece = SearchPath(piece.pattern, piece.waypoints[::-1].copy(),
                               piece.lane_of_leg[::-1], piece.spacing_m, piece.grid_angle_deg)
        out[v] = piece
    return out


def reassign_lanes(searches: dict[int, SearchPath], done: dict[int, set[int]], lost: int,
                   positions: dict[int, np.ndarray], router: NoFlyRouter | None = None
                   ) -> dict[int, SearchPath]:
    """New search paths for the surviving vehicles: each keeps its own unflown lanes and gets a
    contiguous chunk of the lost vehicle's unflown lanes (hand_out_lanes), joined after them."""
    from services.shared.planning.plan import slice_lanes
    if lost not in searches:
        raise ValueError(f"unknown vehicle {lost}")
    alive = [v for v in searches if v != lost]
    if not alive:
        raise ValueError("no vehicle left to take over the lanes")
    router = router or NoFlyRouter([], 0.0)
    own = {}
    for v in alive:
        rem = remaining_lanes(searches[v], done.get(v, set()))
        own[v] = slice_lanes(searches[v], rem) if rem else None
    ends = {v: (own[v].waypoints[-1] if own[v] is not None else np.asarray(positions[v])[:2])
            for v in alive}
    out = dict(own)
    for v, piece in hand_out_lanes(searches[lost], done.get(lost, set()), lost, ends).items():
        out[v] = piece if out.get(v) is None else join_paths(out[v], piece, router)
    return {v: s for v, s in out.items() if s is not None}


def join_paths(a: SearchPath, b: SearchPath, router: NoFlyRouter) -> SearchPath:
    conn = router.route(a.waypoints[-1], b.waypoints[0])[1:-1]
    wps = np.vstack([a.waypoints, *(np.atleast_2d(p) for p in conn), b.waypoints])
    legs = list(a.lane_of_leg) + [-1] * (len(conn) + 1) + list(b.lane_of_leg)
    return SearchPath(a.pattern, wps, legs, a.spacing_m, a.grid_angle_deg)


__all__ = ["FleetPlan", "partition_area", "reassign_lanes", "hand_out_lanes", "remaining_lanes", "join_paths",
           "vehicle_altitudes", "as_polygons", "math"]
