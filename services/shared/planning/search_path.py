"""A search path: 2-D ENU waypoints at one altitude, each leg tagged with its lane, and the
measures of a polyline (length, turns) it is judged by."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely import LineString

TURN_THRESHOLD_DEG = 20.0  # a heading change above this counts as a turn


@dataclass
class SearchPath:
    """waypoints (N, 2) ENU [m]; lane_of_leg[i] = lane id of the leg waypoints[i] ->
    waypoints[i+1] (-1 for turns, connectors and detours)."""
    pattern: str
    waypoints: np.ndarray
    lane_of_leg: list[int]
    spacing_m: float
    grid_angle_deg: float | None = None
    meta: dict = field(default_factory=dict)

    @property
    def length_m(self) -> float:
        return polyline_length(self.waypoints)

    @property
    def turns(self) -> int:
        return count_turns(self.waypoints)

    @property
    def lane_count(self) -> int:
        return len({i for i in self.lane_of_leg if i >= 0})

    def lanes(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        out = {}
        for i, lane in enumerate(self.lane_of_leg):
            if lane >= 0:
                a = out.get(lane, (self.waypoints[i], None))[0]
                out[lane] = (a, self.waypoints[i + 1])
        return out

    def as_linestring(self) -> LineString:
        return LineString(self.waypoints)

    def to_dict(self) -> dict:
        """The path as plain data (an order to an executor, its saved state)."""
        return {"pattern": self.pattern, "waypoints": np.asarray(self.waypoints, float).tolist(),
                "lane_of_leg": [int(x) for x in self.lane_of_leg], "spacing_m": self.spacing_m,
                "grid_angle_deg": self.grid_angle_deg}

    @classmethod
    def from_dict(cls, d: dict) -> "SearchPath":
        """The inverse of to_dict; malformed data raises ValueError naming the problem."""
        try:
            wps = np.asarray(d["waypoints"], float)
            legs = [int(x) for x in d["lane_of_leg"]]
            spacing = float(d["spacing_m"])
            angle = d.get("grid_angle_deg")
            path = cls(str(d.get("pattern", "parallel")), wps, legs, spacing,
                       None if angle is None else float(angle))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad search path: {exc!r}") from None
        if wps.ndim != 2 or wps.shape[1] != 2 or len(wps) != len(legs) + 1 or not legs \
                or not np.all(np.isfinite(wps)):
            raise ValueError("bad search path: needs (N, 2) finite waypoints and N - 1 legs")
        return path


def polyline_length(pts) -> float:
    pts = np.asarray(pts, float)
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0


def count_turns(pts, threshold_deg: float = TURN_THRESHOLD_DEG) -> int:
    pts = _dedupe(np.asarray(pts, float))
    if len(pts) < 3:
        return 0
    d = np.diff(pts, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    dh = np.abs(np.angle(np.exp(1j * np.diff(h))))
    return int(np.sum(dh > math.radians(threshold_deg)))


def _dedupe(pts: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    if len(pts) == 0:
        return pts
    keep = [0]
    for i in range(1, len(pts)):
        if np.linalg.norm(pts[i] - pts[keep[-1]]) > tol:
            keep.append(i)
    return pts[keep]
