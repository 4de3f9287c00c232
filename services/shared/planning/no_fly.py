"""Routing around no-fly zones: every connection that would cross a zone (plus margin) is
replaced by the shortest path around it (visibility graph over the grown zones' vertices), so
no leg ever enters one."""
from __future__ import annotations

import heapq
import math

import numpy as np
import shapely
from shapely import LineString, Point, Polygon
from shapely.prepared import prep

from services.shared.planning.areas import as_polygons


class NoFlyRouter:
    """Shortest obstacle-free connections around no-fly zones grown by `margin_m`.

    A leg is clear when it does not meet the zones grown by slightly less than the margin (so
    lane ends lying exactly on the margin are fine); detours run through vertices of the zones
    grown by slightly more, so they keep the whole margin."""

    def __init__(self, no_fly_zones: list[Polygon], margin_m: float):
        self.zones = [z for z in no_fly_zones if not z.is_empty]
        self.margin = margin_m
        if not self.zones:
            self.forbidden = Polygon()
            self._check = None
            self.nodes = np.zeros((0, 2))
            return
        union = shapely.union_all(self.zones)
        self.forbidden = union.buffer(margin_m) if margin_m > 0 else union
        shrink = min(0.1, 0.5 * margin_m) if margin_m > 0 else 0.0
        check = union.buffer(margin_m - shrink) if margin_m > 0 else union.buffer(-0.01)
        self._check = prep(check)
        grow = union.buffer(margin_m + max(0.15, 0.05 * margin_m), quad_segs=4)
        nodes = []
        for poly in as_polygons(grow):
            for ring in [poly.exterior, *poly.interiors]:
                nodes.extend(list(ring.coords)[:-1])
        nodes = np.array(nodes) if nodes else np.zeros((0, 2))
        keep = [not self._check.contains(Point(p)) for p in nodes]
        self.nodes = nodes[np.array(keep, bool)] if len(nodes) else nodes

    def blocked(self, a, b) -> bool:
        if self._check is None:
            return False
        if np.allclose(a, b):
            return self._check.contains(Point(a))
        return self._check.intersects(LineString([a, b]))

    def inside(self, p) -> bool:
        return self._check is not None and self._check.contains(Point(p))

    def route(self, a, b) -> list[np.ndarray]:
        """[a, ..., b] avoiding the zones (Dijkstra over the visibility graph)."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        if not self.blocked(a, b):
            return [a, b]
        pts = [a, b, *self.nodes]
        n = len(pts)
        dist = [math.inf] * n
        prev = [-1] * n
        dist[0] = 0.0
        heap = [(0.0, 0)]
        done = [False] * n
        while heap:
            d, i = heapq.heappop(heap)
            if done[i]:
                continue
            done[i] = True
            if i == 1:
                break
            for j in range(1, n):
                if done[j]:
                    continue
                nd = d + float(np.linalg.norm(pts[j] - pts[i]))
                if nd < dist[j] and not self.blocked(pts[i], pts[j]):
                    dist[j] = nd
                    prev[j] = i
                    heapq.heappush(heap, (nd, j))
        if not math.isfinite(dist[1]):
            raise ValueError("no path around the no-fly zones between "
                             f"({a[0]:.1f}, {a[1]:.1f}) and ({b[0]:.1f}, {b[1]:.1f})")
        path, i = [], 1
        while i != -1:
            path.append(pts[i])
            i = prev[i]
        return path[::-1]

    def clean_polyline(self, pts) -> list[np.ndarray]:
        """Drop points inside the zones and route every leg around them."""
        pts = [np.asarray(p, float) for p in pts if not self.inside(p)]
        if not pts:
            return []
        out = [pts[0]]
        for p in pts[1:]:
            out.extend(self.route(out[-1], p)[1:])
        return out
