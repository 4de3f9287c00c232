"""Search patterns over a SearchArea, as 2-D ENU polylines at one altitude.

- parallel: boustrophedon lanes `spacing` apart, the first half a spacing in from the edge,
  lanes running `turnaround_m` past the area edge so turns happen outside it, clipped to the
  area minus the no-fly zones (grown by a margin); concave areas are split into boustrophedon
  cells visited nearest-first; the grid angle minimises path length plus a cost per turn.
- spiral: inward offset rings of the area, `spacing` apart, the first half a spacing in.
- expanding_square: IAMSAR expanding square search from the area's centre (datum): legs of
  1, 1, 2, 2, 3, 3 ... spacings, turning 90 deg, until the square covers the area.

Each is a SearchPath (search_path.py); every connection that would cross a no-fly zone (plus
margin) is replaced by the shortest path around it (no_fly.NoFlyRouter), so no leg ever enters
one.
"""
from __future__ import annotations

import math

import numpy as np
import shapely
from shapely import LineString
from shapely.affinity import rotate
from shapely.prepared import prep

from services.shared.planning.areas import SearchArea, as_polygons
from services.shared.planning.no_fly import NoFlyRouter
from services.shared.planning.search_path import SearchPath

PATTERNS = ("parallel", "spiral", "expanding_square")


# --- parallel track -------------------------------------------------------------------------------
def _sweep_segments(lane_geom, region_r, y0: float, y1: float, spacing: float):
    """Lanes along +x in the rotated frame: [(line index, x_start, x_end, y)]."""
    segs = []
    xmin, _, xmax, _ = lane_geom.bounds
    region_p = prep(region_r)
    # As few lanes as cover the width at `spacing`; the first and the last half a spacing in
    # from the edges, the rest evenly between (so the actual spacing is at most `spacing`).
    width = y1 - y0
    n = max(1, int(math.ceil(width / spacing - 1e-9)))
    step = (width - spacing) / (n - 1) if n > 1 else 0.0
    for k in range(n):
        y = y0 + 0.5 * spacing + k * step if n > 1 else y0 + 0.5 * width
        line = LineString([(xmin - 1, y), (xmax + 1, y)])
        inter = lane_geom.intersection(line)
        pieces = [g for g in getattr(inter, "geoms", [inter]) if isinstance(g, LineString)
                  and not g.is_empty and g.length > 1e-6]
        for g in sorted(pieces, key=lambda g: g.bounds[0]):
            if region_p.intersects(g):
                segs.append((k, g.bounds[0], g.bounds[2], y))
    return segs


def _lane_frame(area: SearchArea, angle_deg: float, margin: float, turnaround: float):
    outline_r = rotate(area.outline, -angle_deg, origin=(0, 0))
    region_r = rotate(area.region, -angle_deg, origin=(0, 0))
    lane_geom = outline_r.buffer(turnaround) if turnaround > 0 else outline_r
    zones = area.no_fly_zones
    if zones:
        nf = rotate(shapely.union_all(zones), -angle_deg, origin=(0, 0))
        lane_geom = lane_geom.difference(nf.buffer(margin) if margin > 0 else nf)
    return region_r, lane_geom


def _angle_cost(area, angle, spacing, margin, turnaround, turn_cost) -> float:
    region_r, lane_geom = _lane_frame(area, angle, margin, turnaround)
    _, y0, _, y1 = region_r.bounds
    segs = _sweep_segments(lane_geom, region_r, y0, y1, spacing)
    if not segs:
        return math.inf
    n = len(segs)
    return sum(s[2] - s[1] for s in segs) + (n - 1) * (spacing + 2 * turn_cost)


def candidate_angles(area: SearchArea) -> list[float]:
    """Every 2 deg plus the directions of the outline's edges (lanes parallel to an edge)."""
    angs = set(float(a) for a in range(0, 180, 2))
    c = np.asarray(area.outline.exterior.coords)
    for p, q in zip(c[:-1], c[1:]):
        if np.linalg.norm(q - p) > 1e-6:
            angs.add(round(math.degrees(math.atan2(q[1] - p[1], q[0] - p[0])) % 180.0, 6))
    return sorted(angs)


def best_grid_angle(area, spacing, margin, turnaround, turn_cost) -> float:
    costs = [(_angle_cost(area, a, spacing, margin, turnaround, turn_cost), a)
             for a in candidate_angles(area)]
    return min(costs)[1]


def _cells(segs):
    """Boustrophedon cells: runs of segments on consecutive lines that overlap one-to-one."""
    by_line: dict[int, list[int]] = {}
    for i, s in enumerate(segs):
        by_line.setdefault(s[0], []).append(i)
    cell_of = {}
    cells: list[list[int]] = []
    for k in sorted(by_line):
        prev = by_line.get(k - 1, [])
        for i in by_line[k]:
            over = [j for j in prev if segs[j][1] < segs[i][2] and segs[i][1] < segs[j][2]]
            if len(over) == 1:
                j = over[0]
                back = [m for m in by_line[k] if segs[m][1] < segs[j][2] and segs[j][1] < segs[m][2]]
                if back == [i] and cells[cell_of[j]][-1] == j:
                    cell_of[i] = cell_of[j]
                    cells[cell_of[i]].append(i)
                    continue
            cell_of[i] = len(cells)
            cells.append([i])
    return cells


def _cell_variants(cell, segs):
    """The 4 ways to fly a cell: line order x first-lane direction -> (entry, exit, order, fwd)."""
    out = []
    for order in (cell, cell[::-1]):
        for forward in (True, False):
            first, last = segs[order[0]], segs[order[-1]]
            entry = np.array([first[1] if forward else first[2], first[3]])
            last_fwd = forward if len(order) % 2 == 1 else not forward
            exit_ = np.array([last[2] if last_fwd else last[1], last[3]])
            out.append((entry, exit_, order, forward))
    return out


def _order_cells(cells, segs, start):
    """Visiting order of the cells and how each is flown, minimising the straight-line length
    of the connections: exhaustive over orders for up to 6 cells (best variants by dynamic
    programming), nearest-first beyond."""
    import itertools
    variants = [_cell_variants(c, segs) for c in cells]
    dist = lambda a, b: float(np.linalg.norm(a - b))  # noqa: E731

    def best_for(perm):
        cost = [dist(start, v[0]) for v in variants[perm[0]]]
        back = []
        for a, b in zip(perm[:-1], perm[1:]):
            nc, bk = [], []
            for vb in variants[b]:
                c = [cost[k] + dist(va[1], vb[0]) for k, va in enumerate(variants[a])]
                k = int(np.argmin(c))
                nc.append(c[k])
                bk.append(k)
            cost, back = nc, back + [bk]
        k = int(np.argmin(cost))
        total, picks = cost[k], [k]
        for bk in reversed(back):
            k = bk[k]
            picks.append(k)
        return total, picks[::-1]

    if len(cells) <= 6:
        best = None
        for perm in itertools.permutations(range(len(cells))):
            total, picks = best_for(perm)
            if best is None or total < best[0] - 1e-9:
                best = (total, perm, picks)
        _, perm, picks = best
        return [(variants[c][k][2], variants[c][k][3]) for c, k in zip(perm, picks)]
    out, cur, todo = [], start, set(range(len(cells)))
    while todo:
        d, ci, v = min((dist(cur, v[0]), ci, v) for ci in todo for v in variants[ci])
        todo.discard(ci)
        out.append((v[2], v[3]))
        cur = v[1]
    return out


def parallel_track(area: SearchArea, spacing: float, *, start_xy=(0.0, 0.0),
                   grid_angle_deg: float | None = None, turnaround_m: float = 2.0,
                   no_fly_margin_m: float = 3.0, turn_cost_m: float = 10.0,
                   router: NoFlyRouter | None = None) -> SearchPath:
    _check_spacing(spacing)
    angle = (best_grid_angle(area, spacing, no_fly_margin_m, turnaround_m, turn_cost_m)
             if grid_angle_deg is None else float(grid_angle_deg) % 180.0)
    router = router or NoFlyRouter(area.no_fly_zones, no_fly_margin_m)
    region_r, lane_geom = _lane_frame(area, angle, no_fly_margin_m, turnaround_m)
    _, y0, _, y1 = region_r.bounds
    segs = _sweep_segments(lane_geom, region_r, y0, y1, spacing)
    if not segs:
        raise ValueError(f"{area.name}: no lane fits in the area (spacing {spacing:.1f} m)")
    cells = _cells(segs)
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    to_world = lambda x, y: np.array([c * x - s * y, s * x + c * y])  # noqa: E731
    sx, sy = start_xy
    cur = np.array([c * sx + s * sy, -s * sx + c * sy])  # start in the rotated frame
    lanes_r: list[tuple[np.ndarray, np.ndarray]] = []
    for order, forward in _order_cells(cells, segs, cur):
        for i in order:
            _, xa, xb, y = segs[i]
            a, b = (np.array([xa, y]), np.array([xb, y])) if forward else \
                (np.array([xb, y]), np.array([xa, y]))
            lanes_r.append((a, b))
            forward = not forward
    # Square off turns: extend the shorter of two consecutive lanes so the turn is a right
    # angle outside the area, when the extension stays clear of the no-fly zones.
    for i in range(len(lanes_r) - 1):
        (a0, b0), (a1, b1) = lanes_r[i], lanes_r[i + 1]
        if abs(b0[1] - a1[1]) > 1.5 * spacing or np.isclose(b0[0], a1[0]) \
                or abs(b0[0] - a1[0]) > 2 * spacing:
            continue
        dirn = np.sign(b0[0] - a0[0])
        if dirn * (a1[0] - b0[0]) > 0:  # next lane starts further on: extend this lane
            nb = np.array([a1[0], b0[1]])
            if not router.blocked(to_world(*b0), to_world(*nb)):
                lanes_r[i] = (a0, nb)
        else:  # this lane ends further on: start the next one there
            na = np.array([b0[0], a1[1]])
            if not router.blocked(to_world(*na), to_world(*a1)):
                lanes_r[i + 1] = (na, b1)
    pts: list[np.ndarray] = []
    lane_of_leg: list[int] = []
    for lane_id, (a, b) in enumerate(lanes_r):
        wa, wb = to_world(*a), to_world(*b)
        if pts:
            conn = router.route(pts[-1], wa)[1:]
            for p in conn:
                pts.append(p)
                lane_of_leg.append(-1)
        else:
            pts.append(wa)
        pts.append(wb)
        lane_of_leg.append(lane_id)
    return SearchPath("parallel", np.array(pts), lane_of_leg, spacing, angle,
                      {"cells": len(cells)})


# --- spiral ------------------------------------------------------------------------------------------
def inward_spiral(area: SearchArea, spacing: float, *, start_xy=(0.0, 0.0),
                  no_fly_margin_m: float = 3.0, router: NoFlyRouter | None = None) -> SearchPath:
    _check_spacing(spacing)
    router = router or NoFlyRouter(area.no_fly_zones, no_fly_margin_m)
    region = area.region
    cur = np.asarray(start_xy, float)
    pts: list[np.ndarray] = []
    lane_of_leg: list[int] = []
    ring_id = 0
    k = 0
    while True:
        inner = region.buffer(-(0.5 + k) * spacing, join_style="mitre")
        polys = as_polygons(inner)
        if not polys:
            break
        rings = [r for p in polys for r in [p.exterior, *p.interiors]]
        while rings:  # nearest ring first, entered at its nearest vertex
            best = None
            for ri, ring in enumerate(rings):
                co = np.asarray(ring.coords)[:-1]
                j = int(np.argmin(np.linalg.norm(co - cur, axis=1)))
                d = float(np.linalg.norm(co[j] - cur))
                if best is None or d < best[0]:
                    best = (d, ri, j)
            _, ri, j = best
            co = np.asarray(rings.pop(ri).coords)[:-1]
            loop = np.vstack([co[j:], co[:j], co[j:j + 1]])
            ring_pts = router.clean_polyline(loop)
            if len(ring_pts) < 2:
                continue
            if pts:
                for p in router.route(pts[-1], ring_pts[0])[1:]:
                    pts.append(p)
                    lane_of_leg.append(-1)
            else:
                pts.append(ring_pts[0])
            for p in ring_pts[1:]:
                pts.append(p)
                lane_of_leg.append(ring_id)
            ring_id += 1
            cur = pts[-1]
        k += 1
    if len(pts) < 2:
        raise ValueError(f"{area.name}: area too small for a spiral at spacing {spacing:.1f} m")
    return SearchPath("spiral", np.array(pts), lane_of_leg, spacing, None, {"rings": ring_id})


# --- IAMSAR expanding square ------------------------------------------------------------------
def expanding_square(area: SearchArea, spacing: float, *, datum_xy=None,
                     first_leg_deg: float = 90.0, no_fly_margin_m: float = 3.0,
                     router: NoFlyRouter | None = None) -> SearchPath:
    """Legs s, s, 2s, 2s, 3s, ... turning right (IAMSAR), first leg towards first_leg_deg
    (ENU, 90 = north), from the datum (default: a point inside the area near its centre)."""
    _check_spacing(spacing)
    router = router or NoFlyRouter(area.no_fly_zones, no_fly_margin_m)
    region = area.region
    if datum_xy is None:
        c = region.centroid
        datum = c if region.contains(c) else region.representative_point()
        datum_xy = (datum.x, datum.y)
    d0 = np.asarray(datum_xy, float)
    a = math.radians(first_leg_deg)
    u = np.array([math.cos(a), math.sin(a)])
    v = np.array([u[1], -u[0]])  # right of u
    co = np.asarray(area.outline.exterior.coords) - d0
    reach = float(np.max(np.maximum(np.abs(co @ u), np.abs(co @ v)))) + 0.5 * spacing
    dirs = [u, v, -u, -v]
    pts = [d0]
    n = 1
    leg = 0
    while True:
        p = pts[-1] + dirs[leg % 4] * n * spacing
        pts.append(p)
        if leg % 2 == 1:
            n += 1
        leg += 1
        if n * spacing / 2 > reach + spacing and leg % 4 == 0:
            break
    clean = router.clean_polyline(pts)
    return SearchPath("expanding_square", np.array(clean), [0] * (len(clean) - 1), spacing,
                      None, {"datum": [float(d0[0]), float(d0[1])]})


def make_pattern(name: str, area: SearchArea, spacing: float, *, start_xy=(0.0, 0.0),
                 grid_angle_deg=None, turnaround_m=2.0, no_fly_margin_m=3.0,
                 turn_cost_m=10.0) -> SearchPath:
    router = NoFlyRouter(area.no_fly_zones, no_fly_margin_m)
    if name == "parallel":
        return parallel_track(area, spacing, start_xy=start_xy, grid_angle_deg=grid_angle_deg,
                              turnaround_m=turnaround_m, no_fly_margin_m=no_fly_margin_m,
                              turn_cost_m=turn_cost_m, router=router)
    if name == "spiral":
        return inward_spiral(area, spacing, start_xy=start_xy, no_fly_margin_m=no_fly_margin_m,
                             router=router)
    if name == "expanding_square":
        return expanding_square(area, spacing, no_fly_margin_m=no_fly_margin_m, router=router)
    raise ValueError(f"unknown pattern {name!r} (one of {', '.join(PATTERNS)})")


def _check_spacing(spacing: float) -> None:
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"lane spacing must be a positive number of metres, got {spacing}")
