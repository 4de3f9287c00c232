"""Geolocation: the ray through a detection's box point, intersected with the ground plane,
and the uncertainty of that point from pose, attitude, time-skew and pixel errors.

Frames (services/common/frames.py: world ENU, body FLU, q = [w, x, y, z] body -> world):
- Camera optical frame (OpenCV, the same as services/shared/camera_geometry.py and CameraFrameMsg.cam_q):
  x right in the image, y down in the image, z forward along the optical axis. Pixel (u, v)
  with centres at integer coordinates; the ray of a pixel is K^-1 [u, v, 1] in that frame.
- Body -> optical and camera -> world: services/shared/camera_geometry.py (mount pitch p deg
  down from the body's forward axis; R_world_cam = R(q_body) @ R_body_cam,
  c = p_body + R(q_body) @ mount_offset).

Ground point of pixel (u, v): c + t d, d = R_world_cam K^-1 [u, v, 1], t = (z_g - c_z) / d_z,
valid when d_z < 0 (the ray goes down) and the range is below max_range_m.

Which box point: the box CENTRE by default. The camera looks straight down by default and SAR
casualties are mostly lying or sitting, whose body centre projects to the box centre. A standing
person at nadir appears displaced radially from the principal point by height parallax: the box
centre is at most (h/2) / (H - h/2) * r from the feet (0.6 m at the edge of a 15 m frame), well
inside the 3 m confirmation radius. `bottom_centre` suits oblique (forward-tilted) mounts where
standing persons' feet are the box bottom.

Uncertainty: an unscented transform (symmetric sigma points, no extra tuning constants) of the
ground intersection over 9 error terms: camera position (3, ENU), attitude (3, small rotations
about the vehicle's heading-aligned roll/pitch axes and the vertical), time skew between capture
and pose stamp (1; moves the camera by v dt and turns it by omega dt) and the pixel position (2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def box_point(box_xyxy, which: str = "centre") -> tuple[float, float]:
    x0, y0, x1, y1 = box_xyxy
    if which == "centre":
        return (x0 + x1) / 2.0, (y0 + y1) / 2.0
    if which == "bottom_centre":
        return (x0 + x1) / 2.0, float(y1)
    raise ValueError(f"box point must be centre or bottom_centre, got {which!r}")


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """Rotation matrices [N,3,3] of rotation vectors [N,3] (Rodrigues)."""
    th = np.linalg.norm(w, axis=1)
    k = np.where(th[:, None] > 1e-12, w / np.maximum(th, 1e-12)[:, None], 0.0)
    kx = np.zeros((len(w), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2] = -k[:, 2], k[:, 1]
    kx[:, 1, 0], kx[:, 1, 2] = k[:, 2], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * kx + (1 - c) * (kx @ kx)


def ground_intersect(uv: np.ndarray, k: np.ndarray, r_wc: np.ndarray, c: np.ndarray,
                     ground_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Ground points [N,3] and ranges [N] of pixels uv [N,2]; r_wc [3,3] or [N,3,3], c [3] or
    [N,3]. Rays that do not go down get NaN."""
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    rays_c = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(k).T
    r = np.asarray(r_wc, dtype=float)
    d = np.einsum("nij,nj->ni", r, rays_c) if r.ndim == 3 else rays_c @ r.T
    c = np.broadcast_to(np.asarray(c, dtype=float), d.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ground_z - c[:, 2]) / d[:, 2]
    t = np.where((d[:, 2] < 0) & (t > 0), t, np.nan)
    p = c + t[:, None] * d
    return p, t * np.linalg.norm(d, axis=1)


@dataclass
class PoseErrors:
    pos_sigma_m: tuple[float, float, float] = (1.0, 1.0, 0.5)
    att_sigma_rad: tuple[float, float, float] = (0.02, 0.02, 0.05)
    time_skew_sigma_s: float = 0.02
    pixel_sigma_px: float = 3.0

    @classmethod
    def from_config(cls, g) -> "PoseErrors":
        return cls(tuple(g.pos_sigma_m), tuple(g.att_sigma_rad), g.time_skew_sigma_s,
                   g.pixel_sigma_px)


@dataclass
class GroundFix:
    pos: np.ndarray    # [3] ENU, on the ground plane
    cov_xy: np.ndarray  # [2,2] m^2
    range_m: float


def geolocate(uv, k, r_wc, cam_pos, errors: PoseErrors | None = None, *, ground_z: float = 0.0,
              velocity=(0.0, 0.0, 0.0), ang_vel_world=(0.0, 0.0, 0.0),
              heading_rad: float | None = None, max_range_m: float = 200.0
              ) -> list[GroundFix | None]:
    """Ground fixes of pixels uv [N,2] (None where the ray misses the ground or is too far).
    `heading_rad` orients the roll/pitch attitude errors (ENU yaw of the vehicle); by default
    it is taken from the camera (its image-up direction at nadir, its axis otherwise)."""
    k = np.asarray(k, dtype=float)
    r_wc = np.asarray(r_wc, dtype=float)
    c = np.asarray(cam_pos, dtype=float)
    if k.shape != (3, 3) or r_wc.shape != (3, 3) or c.shape != (3,):
        raise ValueError(f"geolocate wants K [3,3], R_world_cam [3,3], camera position [3]; got "
                         f"{k.shape}, {r_wc.shape}, {c.shape}")
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    if uv.shape[1] != 2:
        raise ValueError(f"pixels must be [N, 2], got {uv.shape}")
    errors = errors or PoseErrors()
    mean, rng = ground_intersect(uv, k, r_wc, c, ground_z)
    if heading_rad is None:
        fwd = r_wc[:, 2] if abs(r_wc[2, 2]) < 0.9 else -r_wc[:, 1]  # axis, or image up at nadir
        heading_rad = math.atan2(fwd[1], fwd[0])
    ch, sh = math.cos(heading_rad), math.sin(heading_rad)
    r_head = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
    sig = np.concatenate([np.asarray(errors.pos_sigma_m, float), np.asarray(errors.att_sigma_rad, float),
                          [errors.time_skew_sigma_s], [errors.pixel_sigma_px] * 2])
    n = len(sig)
    # symmetric sigma points at +-sqrt(n) sigma, weight 1/(2n) each (unscented, lambda = 0)
    pts = np.concatenate([np.eye(n), -np.eye(n)]) * (math.sqrt(n) * sig)[None, :]
    dp, dth, dt, duv = pts[:, :3], pts[:, 3:6], pts[:, 6], pts[:, 7:9]
    v = np.asarray(velocity, float); w = np.asarray(ang_vel_world, float)
    # errors of the pose at the capture instant: position/attitude errors plus time skew
    dc = dp + dt[:, None] * v[None, :]
    drot = dth @ r_head.T + dt[:, None] * w[None, :]
    r_pert = _rotvec_matrix(drot) @ r_wc[None]
    out: list[GroundFix | None] = []
    for i in range(len(uv)):
        if not np.isfinite(rng[i]) or rng[i] > max_range_m:
            out.append(None)
            continue
        p_sig, _ = ground_intersect(uv[i][None] + duv, k, r_pert, c[None] + dc, ground_z)
        if not np.all(np.isfinite(p_sig)):
            out.append(GroundFix(mean[i], np.full((2, 2), np.inf), float(rng[i])))
            continue
        e = p_sig[:, :2] - mean[i, :2]
        out.append(GroundFix(mean[i], (e.T @ e) / (2 * n), float(rng[i])))
    return out
