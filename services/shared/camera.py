"""The body-fixed camera: a fast renderer of the seeded world (services.shared.world).

Geometry (frames, mount, projection): services/shared/camera_geometry.py.

Rendering: the ground is a plane z = 0, so the image is the ground texture warped by a
homography (one cv2.warpPerspective); a periodic detail texture is warped the same way and
multiplied on when the ground sample distance is fine; each person/distractor layer is warped
with the homography of its own plane z = h; then vibration/motion blur, sensor noise and JPEG.
Limitations: the ground is flat; nothing occludes a person (persons are not placed under trees);
a standing person's sides are not drawn (only horizontal layers at true heights).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.common.frames import euler_to_quat, quat_normalize
from services.shared.camera_config import CameraConfig
from services.shared.camera_geometry import (camera_to_world, ground_homography, intrinsics,
                                             mount_rotation, pixel_rays, project_points)
from services.shared.world import Person, World

@dataclass(frozen=True)
class CameraPose:
    """The camera at capture: everything geolocation needs."""
    r_world_cam: np.ndarray
    t_world_cam: np.ndarray
    k: np.ndarray
    width_px: int
    height_px: int

    def as_dict(self) -> dict:
        return {"r_world_cam": self.r_world_cam.tolist(), "t_world_cam": self.t_world_cam.tolist(),
                "k": self.k.tolist(), "width_px": self.width_px, "height_px": self.height_px,
                "distortion": None}


@dataclass(frozen=True)
class PersonBox:
    person_id: int
    box_xyxy_px: tuple[float, float, float, float]  # clipped to the image
    visible_fraction: float  # clipped box area / unclipped box area
    person: Person


@dataclass
class RenderedFrame:
    image: np.ndarray  # (H, W, 3) uint8 BGR
    pose: CameraPose
    boxes: list[PersonBox]
    blur_px: float  # motion + vibration blur length applied
    stats: dict = field(default_factory=dict)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"encode_jpeg wants an (H, W, 3) uint8 image, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def _clip_halfplane(poly: list, a: float, b: float, c: float) -> list:
    """Sutherland-Hodgman: keep the part of polygon `poly` where a u + b v + c >= 0."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _motion_blur(img: np.ndarray, bu: float, bv: float, sigma: float) -> np.ndarray:
    """Blur along the image-motion vector (bu, bv) px (mean of sub-pixel shifted copies: an
    exact box kernel along the segment, far cheaper than a general 2-D filter), then a gaussian
    of `sigma` px for lens/demosaic softness."""
    length = math.hypot(bu, bv)
    # Samples 1.5 px apart: bilinear interpolation of each shift fills the gaps.
    n = min(16, int(math.ceil(length / 1.5)) + 1) if length >= 0.5 else 1
    if n > 1:
        acc = None
        for t in np.linspace(-0.5, 0.5, n):
            m = np.float32([[1, 0, t * bu], [0, 1, t * bv]])
            shifted = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]),
                                     borderMode=cv2.BORDER_REPLICATE)
            if acc is None:
                acc = shifted.astype(np.float32)
            else:
                cv2.accumulate(shifted, acc)
        img = cv2.convertScaleAbs(acc, alpha=1.0 / n)
    if sigma > 0.05:
        k = 2 * int(math.ceil(2.5 * sigma)) + 1
        img = cv2.GaussianBlur(img, (k, k), sigma)
    return img


class CameraRenderer:
    """Renders what the body-fixed camera of `cfg` sees of `world`. Deterministic: the same
    world, config, seed and sequence of render() calls give identical frames."""

    NOISE_PAD = 64

    def __init__(self, cfg: CameraConfig, world: World, seed: int = 0):
        self.cfg = cfg
        self.world = world
        self.k = intrinsics(cfg)
        self.k_inv = np.linalg.inv(self.k)
        self.rng = np.random.default_rng([seed, 77])
        h, w = cfg.height_px, cfg.width_px
        # A bank of unit gaussians; each frame takes a random window of it (fast, seeded).
        self._noise = self.rng.standard_normal((h + self.NOISE_PAD, w + self.NOISE_PAD, 3)).astype(np.float32)
        sig = np.sqrt(cfg.noise_read_dn ** 2 + cfg.noise_shot_gain * np.arange(256, dtype=np.float32))
        self._sigma_lut = sig.astype(np.float32).reshape(1, 256)
        self._world_to_tex = world.world_to_texture()
        self._world_to_det = world.world_to_detail()
        # The detail texture is periodic; a tiled copy wide enough for a whole footprint (up to
        # ~32 m, beyond which the detail has faded out) keeps warp coordinates in range, where
        # OpenCV's warp takes its fast path instead of the BORDER_WRAP one.
        period = world.detail.shape[0]
        reps = 1 + int(math.ceil(32.0 / (period * world.cfg.detail_resolution_m)))
        self._detail_period = period
        self._detail_tiled = np.tile(world.detail, (reps, reps))

    # ------------------------------------------------------------------ geometry
    def camera_pose(self, pos, q) -> CameraPose:
        r, t = camera_to_world(q, pos, self.cfg)
        return CameraPose(r, t, self.k.copy(), self.cfg.width_px, self.cfg.height_px)

    def person_boxes(self, pose: CameraPose) -> list[PersonBox]:
        """Ground-truth boxes of persons whose silhouette falls (partly) in the image."""
        w, h = self.cfg.width_px, self.cfg.height_px
        boxes = []
        for obj in self.world.objects:
            if obj.kind != "person":
                continue
            pts = obj.silhouette_world()
            uv, z = project_points(pts, pose.r_world_cam, pose.t_world_cam, pose.k)
            if np.any(z <= 0.05):
                continue
            # Hull points are texel centres; widen by half a texel's footprint.
            pad = 0.5 * obj.layers[0].resolution_m * pose.k[0, 0] / float(np.min(z))
            x0, y0 = uv[:, 0].min() - pad, uv[:, 1].min() - pad
            x1, y1 = uv[:, 0].max() + pad, uv[:, 1].max() + pad
            cx0, cy0, cx1, cy1 = max(x0, -0.5), max(y0, -0.5), min(x1, w - 0.5), min(y1, h - 0.5)
            if cx1 <= cx0 or cy1 <= cy0:
                continue
            frac = (cx1 - cx0) * (cy1 - cy0) / ((x1 - x0) * (y1 - y0))
            boxes.append(PersonBox(obj.ref.id, (float(cx0), float(cy0), float(cx1), float(cy1)),
                                   float(frac), obj.ref))
        return boxes

    # ------------------------------------------------------------------ rendering
    def render(self, pos, q, *, body_rates=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0),
               ground_bgr: np.ndarray | None = None) -> RenderedFrame:
        """Frame for body position `pos` (ENU m), attitude `q` ([w,x,y,z] body->world), body
        angular rates (FLU rad/s) and velocity (ENU m/s) during the exposure. `ground_bgr`: a
        real photo of ground (the frame's size, BGR) drawn instead of the world's ground
        texture, the world's objects composited on it and the camera's blur and noise applied
        to both (training frames with real ground: services/detector/synth.py)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        body_rates = np.asarray(body_rates, float).reshape(-1)
        velocity = np.asarray(velocity, float).reshape(-1)
        if body_rates.shape != (3,) or velocity.shape != (3,) or not (
                np.all(np.isfinite(body_rates)) and np.all(np.isfinite(velocity))):
            raise ValueError(f"render: body_rates and velocity must be 3 finite numbers each, "
                             f"got {body_rates!r}, {velocity!r}")
        q = np.asarray(q, float)
        if cfg.vibration_angle_rms_rad > 0:  # mount jitter: small random rotation of the body
            e = self.rng.normal(0.0, cfg.vibration_angle_rms_rad, 3)
            from services.common.frames import quat_multiply
            q = quat_multiply(quat_normalize(q), euler_to_quat(*e))
        pose = self.camera_pose(pos, q)
        r_wc, t_wc = pose.r_world_cam, pose.t_world_cam
        w, h = cfg.width_px, cfg.height_px
        if t_wc[2] <= 0.05:
            raise ValueError(f"render: camera must be above the ground (z > 0.05 m), got z = {t_wc[2]:.3f}")

        h0 = ground_homography(r_wc, t_wc, self.k, 0.0)
        img_to_world = np.linalg.inv(h0)
        if ground_bgr is not None:
            if ground_bgr.shape != (h, w, 3) or ground_bgr.dtype != np.uint8:
                raise ValueError(f"render: ground_bgr must be uint8 [{h}, {w}, 3], got "
                                 f"{ground_bgr.dtype} {ground_bgr.shape}")
            img = ground_bgr.copy()
        else:
            img = cv2.warpPerspective(self.world.ground, self._world_to_tex @ img_to_world,
                                      (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_REFLECT_101)
        # Which part of the image sees the ground: ray z-component is linear in (u, v).
        corners = [(-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5)]
        row = (r_wc @ self.k_inv)[2]  # d_z(u, v) = row . [u, v, 1] (unnormalised)
        eps = 1e-3 * np.linalg.norm(row)  # ground farther than ~1000 x altitude counts as sky
        ground_poly = _clip_halfplane(corners, -row[0], -row[1], -row[2] - eps)
        sky = len(ground_poly) < 4 or any(row[0] * u + row[1] * v + row[2] > -eps for u, v in corners)

        # Ground sample distance at the image centre (m/px), for detail fading and sprite mips.
        centre_ray = pixel_rays([(w - 1) / 2], [(h - 1) / 2], r_wc, self.k)[0]
        if centre_ray[2] < -1e-3:
            rng_c = t_wc[2] / -centre_ray[2]
            gsd = rng_c / self.k[0, 0] / max(0.2, -centre_ray[2])
        else:
            gsd = math.inf
        fade = float(np.clip((0.035 - gsd) / 0.015, 0.0, 1.0)) if math.isfinite(gsd) else 0.0
        if fade > 0 and not sky and ground_bgr is None:
            m = self._world_to_det @ img_to_world
            cu = np.array([[u, v, 1.0] for u, v in corners]) @ m.T
            cu = cu[:, :2] / cu[:, 2:3]
            d = self._detail_period
            shift = -np.floor(cu.min(axis=0) / d) * d  # footprint starts in the first period
            m = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]]) @ m
            # Nearest is enough for texel <= pixel noise (the optics blur follows), and cheaper.
            det = cv2.warpPerspective(self._detail_tiled, m, (w, h),
                                      flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_WRAP)
            if fade < 1.0:
                det = cv2.addWeighted(det, fade, det, 0.0, 128.0 * (1.0 - fade))
            img = cv2.multiply(img, cv2.merge([det, det, det]), scale=1.0 / 128.0)

        t_warp = time.perf_counter()
        n_layers = self._composite_objects(img, r_wc, t_wc, gsd)
        t_obj = time.perf_counter()

        if sky:
            mask = np.full((h, w), 255, np.uint8)
            if len(ground_poly) >= 3:
                pts = np.round(np.array(ground_poly) * 16).astype(np.int32)
                cv2.fillPoly(mask, [pts], 0, cv2.LINE_AA, 4)
            sky_img = np.empty_like(img)
            sky_img[:] = cfg.sky_bgr
            a = cv2.merge([mask, mask, mask])
            img = cv2.add(cv2.multiply(img, 255 - a, scale=1 / 255.0), cv2.multiply(sky_img, a, scale=1 / 255.0))

        # Blur: image motion during the exposure from body rates (+ vibration) and velocity.
        rates = body_rates.copy()
        if cfg.vibration_rate_rms_rad_s > 0:
            rates = rates + self.rng.normal(0.0, cfg.vibration_rate_rms_rad_s, 3)
        r_bc = mount_rotation(cfg.mount_pitch_deg)
        w_cam = r_bc.T @ rates  # camera-frame angular rate
        v_cam = r_wc.T @ velocity
        f = self.k[0, 0]
        depth = t_wc[2] / max(1e-3, -centre_ray[2]) if centre_ray[2] < -1e-3 else math.inf
        # A static point seen by a camera rotating at w moves at -w x (bearing) in the image;
        # at the centre (bearing = z) that is f * (-w_y, w_x); translation adds -f v_xy / depth.
        bu = cfg.exposure_s * f * (-w_cam[1] - (v_cam[0] / depth if math.isfinite(depth) else 0.0))
        bv = cfg.exposure_s * f * (w_cam[0] - (v_cam[1] / depth if math.isfinite(depth) else 0.0))
        blen = math.hypot(bu, bv)
        if blen > cfg.max_blur_px:
            bu, bv = bu * cfg.max_blur_px / blen, bv * cfg.max_blur_px / blen
            blen = cfg.max_blur_px
        img = _motion_blur(img, bu, bv, cfg.optics_blur_sigma_px)
        t_blur = time.perf_counter()

        if cfg.noise_read_dn > 0 or cfg.noise_shot_gain > 0:
            oy, ox = self.rng.integers(0, self.NOISE_PAD, 2)
            unit = self._noise[oy:oy + h, ox:ox + w]
            sigma = cv2.LUT(img, np.repeat(self._sigma_lut[..., None], 3, axis=2))
            img = cv2.add(img, cv2.multiply(unit, sigma), dtype=cv2.CV_8U)  # saturating

        boxes = self.person_boxes(pose)
        t_end = time.perf_counter()
        stats = {"render_ms": (t_end - t0) * 1e3, "ground_ms": (t_warp - t0) * 1e3,
                 "objects_ms": (t_obj - t_warp) * 1e3, "blur_ms": (t_blur - t_obj) * 1e3,
                 "noise_boxes_ms": (t_end - t_blur) * 1e3, "gsd_m": gsd, "layers": n_layers}
        return RenderedFrame(img, pose, boxes, blen, stats)

    def _composite_objects(self, img, r_wc, t_wc, gsd) -> int:
        """Alpha-composite visible object layers: all shadows first, then bodies low to high."""
        h, w = img.shape[:2]
        jobs = []
        for obj in self.world.objects:
            ref = obj.ref
            c = np.array([[ref.x, ref.y, 0.0]])
            uv, z = project_points(c, r_wc, t_wc, self.k)
            if z[0] <= 0.1:
                continue
            rad_px = (obj.radius_m + 2.0) * self.k[0, 0] / z[0]
            if (uv[0, 0] < -rad_px or uv[0, 0] > w + rad_px or uv[0, 1] < -rad_px
                    or uv[0, 1] > h + rad_px):
                continue
            for ly in obj.layers:
                jobs.append((0 if ly.is_shadow else 1, ly.height_m, ly))
        jobs.sort(key=lambda j: (j[0], j[1]))
        count = 0
        for _, _, ly in jobs:
            count += self._draw_layer(img, ly, r_wc, t_wc, gsd)
        return count

    def _draw_layer(self, img, ly, r_wc, t_wc, gsd) -> int:
        h, w = img.shape[:2]
        # Pick the mip whose texel is no finer than about the ground sample distance.
        level = 0
        while (level + 1 < len(ly.mips) and math.isfinite(gsd)
               and ly.resolution_m * 2 ** (level + 1) <= gsd * 1.2):
            level += 1
        sprite = ly.mips[level]
        s = 2 ** level
        res = ly.resolution_m * s
        sh, sw = sprite.shape[:2]
        # Texel (u, v) of this mip -> ENU on the plane z = height.
        x0 = ly.x0 + (s - 1) / 2.0 * ly.resolution_m
        y0 = ly.y0 - (s - 1) / 2.0 * ly.resolution_m
        a = np.array([[res, 0.0, x0], [0.0, -res, y0], [0.0, 0.0, 1.0]])
        hl = ground_homography(r_wc, t_wc, self.k, ly.height_m) @ a
        corners = np.array([[-0.5, -0.5, 1], [sw - 0.5, -0.5, 1], [sw - 0.5, sh - 0.5, 1],
                            [-0.5, sh - 0.5, 1]], float) @ hl.T
        if np.any(corners[:, 2] <= 1e-6):
            return 0
        uv = corners[:, :2] / corners[:, 2:3]
        u0, v0 = max(0, int(math.floor(uv[:, 0].min()))), max(0, int(math.floor(uv[:, 1].min())))
        u1, v1 = min(w, int(math.ceil(uv[:, 0].max())) + 1), min(h, int(math.ceil(uv[:, 1].max())) + 1)
        if u1 <= u0 or v1 <= v0:
            return 0
        m = np.array([[1.0, 0, -u0], [0, 1.0, -v0], [0, 0, 1.0]]) @ hl
        warped = cv2.warpPerspective(sprite, m, (u1 - u0, v1 - v0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        alpha = warped[..., 3:4].astype(np.float32) * (1.0 / 255.0)
        roi = img[v0:v1, u0:u1]
        if ly.is_shadow:
            roi[:] = (roi * (1.0 - alpha)).astype(np.uint8)
        else:
            roi[:] = (roi * (1.0 - alpha) + warped[..., :3] * alpha).astype(np.uint8)
        return 1


@dataclass
class CapturedFrame:
    """What the sim publishes for one capture: JPEG bytes plus pose, intrinsics and sim time."""
    index: int
    sim_time: float
    jpeg: bytes
    pose: CameraPose
    boxes: list[PersonBox]  # ground truth, for training/evaluation only

    def metadata(self) -> dict:
        return {"index": self.index, "sim_time": self.sim_time, **self.pose.as_dict(),
                "gt_persons": [{"id": b.person_id, "box_xyxy_px": list(b.box_xyxy_px),
                                "visible_fraction": b.visible_fraction} for b in self.boxes]}


class BodyCamera:
    """The camera at its frame rate in sim time: `due(t)` says a frame is owed, `capture()`
    renders and JPEG-encodes it. Missed slots are skipped (never a backlog)."""

    def __init__(self, cfg: CameraConfig, world: World, seed: int = 0):
        self.cfg = cfg
        self.renderer = CameraRenderer(cfg, world, seed)
        self.period = 1.0 / cfg.rate_hz
        self.next_time = 0.0
        self.index = 0

    def due(self, sim_time: float) -> bool:
        return sim_time >= self.next_time - 1e-9

    def capture(self, sim_time: float, pos, q, body_rates=(0.0, 0.0, 0.0),
                velocity=(0.0, 0.0, 0.0)) -> CapturedFrame:
        if not math.isfinite(sim_time):
            raise ValueError(f"capture: sim_time must be finite, got {sim_time!r}")
        frame = self.renderer.render(pos, q, body_rates=body_rates, velocity=velocity)
        out = CapturedFrame(self.index, float(sim_time), encode_jpeg(frame.image, self.cfg.jpeg_quality),
                            frame.pose, frame.boxes)
        self.index += 1
        slots = math.floor((sim_time - self.next_time) / self.period + 1e-9) + 1
        self.next_time += max(1, slots) * self.period
        return out


def level_pose(x: float, y: float, altitude: float, yaw: float = 0.0, roll: float = 0.0,
               pitch: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(pos, q) for a body at (x, y, altitude) ENU with ZYX Euler angles (rad): a convenience
    for training-data generation and tests."""
    return np.array([x, y, altitude], float), euler_to_quat(roll, pitch, yaw)

