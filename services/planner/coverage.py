"""Coverage accounting: which part of the area the camera has imaged at or below the required GSD.

A raster of `cell_m` cells over the area's region (polygon minus no-fly zones); each flown pose
(position + body attitude; the camera is fixed to the body at its mount pitch) marks the cells
whose centres fall inside the image and are seen at GSD <= max_gsd_cm (flat ground z = 0).
Only the cells within the pose's footprint bounding box are tested, so a pose costs about
(footprint area / cell area) point tests.
"""
from __future__ import annotations

import math
import zlib

import numpy as np
import shapely

from services.shared.planning.camera import Camera


class CoverageGrid:
    def __init__(self, region, camera: Camera, max_gsd_cm: float, cell_m: float = 0.5):
        if region.is_empty or region.area <= 0:
            raise ValueError("coverage region is empty")
        if not (cell_m > 0 and math.isfinite(cell_m)):
            raise ValueError(f"coverage cell size must be > 0, got {cell_m}")
        self.camera = camera
        self.max_gsd_cm = float(max_gsd_cm)
        self.cell = float(cell_m)
        x0, y0, x1, y1 = region.bounds
        self.x0, self.y0 = x0, y0
        self.nx = max(1, int(math.ceil((x1 - x0) / cell_m)))
        self.ny = max(1, int(math.ceil((y1 - y0) / cell_m)))
        xs = x0 + (np.arange(self.nx) + 0.5) * cell_m
        ys = y0 + (np.arange(self.ny) + 0.5) * cell_m
        self.xs, self.ys = xs, ys
        gx, gy = np.meshgrid(xs, ys)
        self.mask = shapely.contains_xy(region, gx, gy)
        if not self.mask.any():
            raise ValueError("coverage region is smaller than one cell")
        self.covered = np.zeros_like(self.mask)
        self.poses = 0
        self._max_range = camera.max_useful_range_m(self.max_gsd_cm)

    def add_pose(self, pos, q) -> None:
        pos = np.asarray(pos, float)
        if pos[2] <= 0.05:
            return
        self.poses += 1
        corners = self.camera.footprint_polygon(pos, q, max_range_m=self._max_range)
        reach = math.sqrt(max(self._max_range ** 2 - pos[2] ** 2, 0.0))
        lo = np.maximum(corners.min(axis=0), pos[:2] - reach)
        hi = np.minimum(corners.max(axis=0), pos[:2] + reach)
        i0 = max(0, int(math.floor((lo[0] - self.x0) / self.cell)))
        i1 = min(self.nx, int(math.ceil((hi[0] - self.x0) / self.cell)))
        j0 = max(0, int(math.floor((lo[1] - self.y0) / self.cell)))
        j1 = min(self.ny, int(math.ceil((hi[1] - self.y0) / self.cell)))
        if i1 <= i0 or j1 <= j0:
            return
        gx, gy = np.meshgrid(self.xs[i0:i1], self.ys[j0:j1])
        pts = np.column_stack([gx.ravel(), gy.ravel()])
        ok = self.camera.ground_gsd_cm(pos, q, pts) <= self.max_gsd_cm
        sub = self.covered[j0:j1, i0:i1]
        sub |= ok.reshape(sub.shape)

    def add_poses(self, positions, quats) -> None:
        for p, q in zip(positions, quats):
            self.add_pose(p, q)

    @property
    def fraction(self) -> float:
        return float(np.count_nonzero(self.covered & self.mask) / np.count_nonzero(self.mask))

    @property
    def covered_area_m2(self) -> float:
        return float(np.count_nonzero(self.covered & self.mask)) * self.cell ** 2

    def packed(self) -> bytes:
        """The covered cells, bit-packed and compressed: what an executor reports so that the
        coordinator can add the fleet's coverage up (a few hundred bytes for a 200 x 150 m
        area)."""
        return zlib.compress(np.packbits(self.covered.ravel()).tobytes(), 6)

    def merge_packed(self, data: bytes) -> None:
        """OR in another grid's `packed()` cells (the same mission area and cell size); data
        of another shape raises ValueError."""
        try:
            bits = np.unpackbits(np.frombuffer(zlib.decompress(data), np.uint8))
        except zlib.error as exc:
            raise ValueError(f"coverage cells do not decompress: {exc}") from None
        n = self.covered.size
        if bits.size < n or bits.size >= n + 8:
            raise ValueError(f"coverage cells for {bits.size} cells, this grid has {n}")
        self.covered |= bits[:n].reshape(self.covered.shape).astype(bool)

    def uncovered_xy(self) -> np.ndarray:
        j, i = np.nonzero(self.mask & ~self.covered)
        return np.column_stack([self.xs[i], self.ys[j]])


def trajectory_coverage(traj, region, camera: Camera, max_gsd_cm: float, *,
                        frame_rate_hz: float = 5.0, cell_m: float = 0.5,
                        t_from: float | None = None, t_to: float | None = None) -> CoverageGrid:
    """Coverage of the frames the camera takes while flying `traj` (attitude from the
    reference's acceleration: what a perfectly tracking multirotor would do)."""
    from services.shared.planning.trajectory import attitudes_from_samples
    grid = CoverageGrid(region, camera, max_gsd_cm, cell_m)
    a = traj.t_start if t_from is None else t_from
    b = traj.duration if t_to is None else t_to
    ts = np.arange(a, b + 1e-9, 1.0 / frame_rate_hz)
    s = traj.sample_many(ts)
    grid.add_poses(s["pos"], attitudes_from_samples(s["acc"], s["yaw"]))
    return grid
