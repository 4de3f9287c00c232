"""The body-fixed camera's geometry, one definition for the sim's renderer and the detector's
geolocation.

Frames (see services/common/frames.py for world ENU / body FLU / quaternion convention):

- Camera optical frame (OpenCV): x right in the image, y down in the image, z forward along the
  optical axis. A world point P projects to pixel (u, v) by
      p_cam = R_world_cam^T (P - t_world_cam),   [u, v, 1]^T ~ K p_cam   (p_cam z > 0).
  Pixel centres are at integer coordinates (OpenCV), so the image centre is ((W-1)/2, (H-1)/2);
  boxes are (x0, y0, x1, y1) in that continuous pixel coordinate. No lens distortion.

- Body FLU -> camera: with mount pitch 0 the optical axis is the body's forward axis, image
  right is body right (-y) and image down is body down (-z):
      R_body_cam0 = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]   (columns: cam x, y, z in body axes)
  A mount pitch p (deg, positive DOWN from forward) rotates the camera about the body y (left)
  axis by +p (which takes forward toward down):
      R_body_cam = R_y(p) @ R_body_cam0,   R_y(p) = [[cos p, 0, sin p], [0, 1, 0], [-sin p, 0, cos p]]
  At the default p = 90 deg (nadir) the optical axis is body down, image right is body right and
  image UP is body FORWARD. The camera centre sits at mount_offset_m (body FLU) from the body
  origin.
- Camera -> world:  R_world_cam = R(q_body_world) @ R_body_cam,
                    t_world_cam = p_body_world + R(q_body_world) @ mount_offset_m.
  `camera_to_world()` returns exactly these; `intrinsics()` returns K.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.frames import quat_normalize, quat_to_rotmat

R_BODY_CAM0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def mount_rotation(mount_pitch_deg: float) -> np.ndarray:
    """R_body_cam for a mount pitched `mount_pitch_deg` down from the body's forward axis."""
    p = math.radians(mount_pitch_deg)
    c, s = math.cos(p), math.sin(p)
    r_y = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return r_y @ R_BODY_CAM0


def intrinsics(cfg) -> np.ndarray:
    """Pinhole K (3x3) of the output image of a CameraConfig; square pixels, centred principal
    point."""
    f = cfg.fx_px
    return np.array([[f, 0.0, (cfg.width_px - 1) / 2.0], [0.0, f, (cfg.height_px - 1) / 2.0],
                     [0.0, 0.0, 1.0]])


def camera_pose_from_body(q_body, p_body, mount_pitch_deg: float,
                          mount_offset_m=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(R_world_cam, t_world_cam) of a body-fixed camera for body attitude `q_body` ([w, x, y,
    z], body FLU -> world ENU) and body position `p_body` (ENU, m)."""
    pos = np.asarray(p_body, dtype=float).reshape(-1)
    q = np.asarray(q_body, dtype=float).reshape(-1)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ValueError(f"camera pose: position must be 3 finite numbers, got {pos!r}")
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"camera pose: quaternion must be 4 finite numbers [w,x,y,z], got {q!r}")
    r_wb = quat_to_rotmat(quat_normalize(q))
    return (r_wb @ mount_rotation(mount_pitch_deg),
            pos + r_wb @ np.asarray(mount_offset_m, dtype=float))


def camera_to_world(pose_q, pos, mount) -> tuple[np.ndarray, np.ndarray]:
    """camera_pose_from_body with the mount (mount_pitch_deg, mount_offset_m) of a CameraConfig."""
    return camera_pose_from_body(pose_q, pos, mount.mount_pitch_deg, mount.mount_offset_m)


def project_points(points_world, r_wc, t_wc, k) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and camera-frame depths z (N,) of ENU points (N, 3). Pixels of points
    with z <= 0 (behind the camera) are meaningless; check the depths."""
    p = np.atleast_2d(np.asarray(points_world, dtype=float))
    pc = (p - t_wc) @ r_wc  # == (R_wc^T (P - t))^T
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ k.T)[:, :2] / z[:, None]
    return uv, z


def ground_homography(r_wc, t_wc, k, plane_z: float = 0.0) -> np.ndarray:
    """H (3x3): [x, y, 1] on the horizontal plane z = plane_z (ENU) -> homogeneous pixel."""
    m = np.array([[1.0, 0.0, -t_wc[0]], [0.0, 1.0, -t_wc[1]], [0.0, 0.0, plane_z - t_wc[2]]])
    return k @ r_wc.T @ m


def pixel_rays(u, v, r_wc, k) -> np.ndarray:
    """Unit ray directions (N, 3) in ENU through pixels (u, v)."""
    uv1 = np.stack([np.asarray(u, float).ravel(), np.asarray(v, float).ravel(),
                    np.ones(np.size(u))], axis=1)
    d = uv1 @ np.linalg.inv(k).T @ r_wc.T
    return d / np.linalg.norm(d, axis=1, keepdims=True)
