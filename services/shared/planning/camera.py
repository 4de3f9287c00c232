"""Body-fixed pinhole camera: ground footprint, ground sample distance (GSD), transect spacing and
trigger distance.

Spacing and trigger distance follow QGroundControl's CameraCalc (landscape orientation: the
image width lies across track):
    GSD [cm/px]        = alt * sensor_w * 100 / (image_w * f)
    footprint side [m] = image_w * GSD / 100,  footprint front [m] = image_h * GSD / 100
    spacing            = footprint side  * (1 - side_overlap)
    trigger distance   = footprint front * (1 - front_overlap)
(portrait swaps width and height). `project_*` do the same geometry in 3-D for any attitude,
which is what coverage accounting needs with a camera fixed to the body.

Camera frame: x_c right in the image, y_c down in the image, z_c the optical axis. Mounted
with the image top towards the nose, so for mount pitch 0 (nadir) z_c = -z_body,
y_c = -x_body, x_c = -y_body; a positive mount pitch tilts the axis forward.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.frames import quat_to_rotmat
from services.shared.planning.config import CameraSettings


@dataclass(frozen=True)
class Camera:
    sensor_width_mm: float = 3.68
    sensor_height_mm: float = 2.76
    focal_length_mm: float = 3.04
    image_width_px: int = 1280
    image_height_px: int = 720
    mount_pitch_deg: float = 0.0
    landscape: bool = True

    @classmethod
    def from_settings(cls, s: CameraSettings) -> "Camera":
        return cls(s.sensor_width_mm, s.sensor_height_mm, s.focal_length_mm, s.image_width_px,
                   s.image_height_px, s.mount_pitch_deg, s.landscape)

    # --- the sensor area the stream actually uses -----------------------------------------------
    @property
    def pixel_pitch_mm(self) -> float:
        """Square pixels across the full sensor width (a 16:9 stream crops the 4:3 height)."""
        return self.sensor_width_mm / self.image_width_px

    @property
    def active_height_mm(self) -> float:
        return min(self.sensor_height_mm, self.pixel_pitch_mm * self.image_height_px)

    @property
    def tan_half_fov(self) -> tuple[float, float]:
        """(horizontal, vertical) tan of the half field of view of the stream."""
        f = self.focal_length_mm
        return self.sensor_width_mm / 2 / f, self.active_height_mm / 2 / f

    @property
    def fov_deg(self) -> tuple[float, float]:
        th, tv = self.tan_half_fov
        return math.degrees(2 * math.atan(th)), math.degrees(2 * math.atan(tv))

    # --- QGroundControl CameraCalc ------------------------------------------------------------
    def _check_alt(self, altitude_m: float) -> None:
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"altitude must be a positive number of metres, got {altitude_m}")

    def gsd_cm(self, altitude_m: float) -> float:
        """Nadir ground sample distance [cm/px], QGC's formula."""
        self._check_alt(altitude_m)
        if self.landscape:
            return altitude_m * self.sensor_width_mm * 100 / (self.image_width_px *
                                                             self.focal_length_mm)
        return altitude_m * self.active_height_mm * 100 / (self.image_height_px *
                                                          self.focal_length_mm)

    def footprint_m(self, altitude_m: float) -> tuple[float, float]:
        """(side = across track, front = along track) nadir footprint [m]."""
        g = self.gsd_cm(altitude_m)
        w, h = self.image_width_px * g / 100, self.image_height_px * g / 100
        return (w, h) if self.landscape else (h, w)

    def transect_spacing_m(self, altitude_m: float, side_overlap: float) -> float:
        _check_overlap(side_overlap, "side_overlap")
        return self.footprint_m(altitude_m)[0] * (1 - side_overlap)

    def trigger_distance_m(self, altitude_m: float, front_overlap: float) -> float:
        _check_overlap(front_overlap, "front_overlap")
        return self.footprint_m(altitude_m)[1] * (1 - front_overlap)

    def altitude_for_gsd(self, gsd_cm: float) -> float:
        return gsd_cm / self.gsd_cm(1.0)

    # --- 3-D projection -----------------------------------------------------------------------
    def body_from_camera(self) -> np.ndarray:
        """Columns: camera x, y, z axes expressed in body FLU."""
        p = math.radians(self.mount_pitch_deg)
        z_c = np.array([math.sin(p), 0.0, -math.cos(p)])
        y_c = np.array([-math.cos(p), 0.0, -math.sin(p)])
        x_c = np.array([0.0, -1.0, 0.0])
        if not self.landscape:  # image width along track
            x_c, y_c = -y_c, x_c
        return np.column_stack([x_c, y_c, z_c])

    def world_from_camera(self, q) -> np.ndarray:
        return quat_to_rotmat(q) @ self.body_from_camera()

    def footprint_polygon(self, pos, q, max_range_m: float | None = None) -> np.ndarray:
        """Ground (z = 0) points of the four image corners, (4, 2) ENU. Rays at or above the
        horizon are cut at max_range_m horizontally (default 10 x height)."""
        pos = np.asarray(pos, float)
        r_wc = self.world_from_camera(q)
        th, tv = self.tan_half_fov
        h = max(pos[2], 1e-3)
        max_range_m = max_range_m or 10 * h
        out = []
        for u, v in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            d = r_wc @ np.array([u * th, v * tv, 1.0])
            horiz = math.hypot(d[0], d[1])
            if d[2] < 0 and h / -d[2] * horiz <= max_range_m:
                t = h / -d[2]
            else:
                t = max_range_m / max(horiz, 1e-9)
            out.append(pos[:2] + t * d[:2])
        return np.array(out)

    def ground_gsd_cm(self, pos, q, pts_xy: np.ndarray) -> np.ndarray:
        """GSD [cm/px] at ground points (N, 2) seen from pos/q; inf where outside the image.
        Ground area per pixel = R^2 * (p/f)^2 cos^3(alpha) / cos(incidence), with R the slant
        range and alpha the angle off the optical axis; GSD is its square root (nadir centre:
        alt * p / f, QGC's value)."""
        pos = np.asarray(pos, float)
        r = np.column_stack([pts_xy[:, 0] - pos[0], pts_xy[:, 1] - pos[1],
                             np.full(len(pts_xy), -pos[2])])
        rc = r @ self.world_from_camera(q)  # rows: r in camera axes
        th, tv = self.tan_half_fov
        zc = rc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inside = (zc > 1e-9) & (np.abs(rc[:, 0]) <= th * zc) & (np.abs(rc[:, 1]) <= tv * zc)
            rng = np.linalg.norm(r, axis=1)
            cos_a = zc / rng
            cos_inc = pos[2] / rng
            gsd = rng * (self.pixel_pitch_mm / self.focal_length_mm) * cos_a ** 1.5 \
                / np.sqrt(cos_inc) * 100.0
        return np.where(inside & (pos[2] > 0), gsd, np.inf)

    def max_useful_range_m(self, max_gsd_cm: float) -> float:
        """No ground point farther than this (slant range) can be imaged at max_gsd_cm or finer."""
        th, tv = self.tan_half_fov
        cos_corner = 1 / math.sqrt(1 + th * th + tv * tv)
        return max_gsd_cm / 100 / ((self.pixel_pitch_mm / self.focal_length_mm) *
                                   cos_corner ** 1.5)


def _check_overlap(x: float, name: str) -> None:
    if not (math.isfinite(x) and 0.0 <= x < 1.0):
        raise ValueError(f"{name} must be in [0, 1), got {x}")
