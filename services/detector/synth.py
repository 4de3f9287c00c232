"""Labelled synthetic frames from the sim's renderer (services.shared.camera / world), for
fine-tuning and for the held-out evaluation.

A *scene* is a small seeded world (scatter area 40 x 40 m, dense persons and distractors so few
frames hold many examples) with domain-randomised appearance: terrain palette, sun azimuth and
elevation, shadow strength, brightness, vegetation/rock density, paths; the camera gets random
exposure (motion/vibration blur), lens softness and sensor noise; the vehicle flies at 10-25 m
with random heading and small roll/pitch. Persons' poses (standing/sitting/lying) and clothing
(bright/dull/camouflage) come from the world's own seeded draws.

Seed ranges keep training and evaluation apart: training scenes use seeds
TRAIN_SEED_BASE + i on the TRAIN_TERRAINS palettes; the evaluation uses EVAL_SEED_BASE + i on
the EVAL_TERRAIN palette, never seen in training.

`tile_examples` cuts a frame into model-input tiles exactly as the service does
(PersonDetector.plan + tiling.cut_tiles with person_px from the altitude and K) and maps the
ground-truth boxes into each tile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.detector.tiling import Tile, cut_tiles, person_width_px
from services.shared.camera import CameraRenderer, RenderedFrame, level_pose
from services.shared.camera_config import CameraConfig, WorldConfig
from services.shared.world import World, generate_world

TRAIN_SEED_BASE = 100_000
EVAL_SEED_BASE = 900_000
# Validation scenes (the per-frame decision threshold is chosen on these, never on the held-out
# EVAL scenes): the held-out terrain, as the operating point depends on it, on disjoint seeds.
VAL_SEED_BASE = 800_000
# Hard-negative scenes for training (no persons, dense bushes, rocks and distractors): a bush
# with a rock beside it seen from 15 m was confirmed as a person at 0.91 in a mission bench
# (seed 7), a clutter the ordinary training scenes hold too rarely.
CLUTTER_SEED_BASE = 200_000
# Scenes drawn over real ground (render_frames real_ground): training only
GROUND_SEED_BASE = 300_000
TRAIN_TERRAINS = ("meadow", "dry")
EVAL_TERRAIN = "heath"
SCATTER = (0.0, 0.0, 40.0, 40.0)
# ground truth boxes less visible than this (cut by the frame or tile edge) are "ignore":
# neither required nor penalised
MIN_VISIBLE = 0.6


def scene_world(seed: int, terrain: str, randomise: bool = True, n_persons: int = 24,
                n_distractors: int = 24, clutter: bool = False) -> World:
    """A small seeded world; `randomise` draws light and clutter from the seed. `clutter`: a
    hard-negative scene, no persons, 3-10x the usual bushes and rocks, twice the distractors."""
    rng = np.random.default_rng([seed, 11])
    if clutter:
        n_persons, n_distractors = 0, 2 * n_distractors
    kw = dict(seed=seed, terrain=terrain, origin_m=(-18.0, -18.0), size_m=(76.0, 76.0),
              scatter_area_m=SCATTER, n_persons=n_persons, n_distractors=n_distractors,
              min_object_spacing_m=3.5)
    if randomise:
        kw.update(sun_azimuth_deg=float(rng.uniform(0, 360)),
                  sun_elevation_deg=float(rng.uniform(25, 80)),
                  shadow_strength=float(rng.uniform(0.25, 0.7)),
                  brightness=float(rng.uniform(0.7, 1.3)),
                  trees_per_ha=float(rng.uniform(0, 25)),
                  bushes_per_ha=float(rng.uniform(150, 500) if clutter else rng.uniform(10, 80)),
                  rocks_per_ha=float(rng.uniform(600, 2000) if clutter else rng.uniform(50, 400)),
                  n_paths=int(rng.integers(0, 4)))
    return generate_world(WorldConfig(**kw))


def scene_camera(seed: int, randomise: bool = True) -> CameraConfig:
    """The sim's camera; randomised exposure, blur and noise for training."""
    if not randomise:
        return CameraConfig()
    rng = np.random.default_rng([seed, 12])
    return CameraConfig(exposure_s=float(rng.uniform(0.001, 0.012)),
                        vibration_rate_rms_rad_s=float(rng.uniform(0.1, 1.2)),
                        optics_blur_sigma_px=float(rng.uniform(0.3, 1.2)),
                        noise_read_dn=float(rng.uniform(0.5, 4.0)),
                        noise_shot_gain=float(rng.uniform(0.01, 0.12)),
                        jpeg_quality=int(rng.integers(60, 95)))


@dataclass
class LabelledFrame:
    image_rgb: np.ndarray           # decoded from the JPEG the sim would publish
    altitude_m: float               # camera height above the (flat) ground
    k: np.ndarray                   # intrinsics
    frame: RenderedFrame            # pose + ground-truth boxes
    boxes: np.ndarray               # [N,4] xyxy px, persons visible >= MIN_VISIBLE
    ignore: np.ndarray              # [M,4] xyxy px, partly visible persons
    footprint_m2: float             # ground area the frame images


def footprint_area_m2(r_wc: np.ndarray, t_wc: np.ndarray, k: np.ndarray, w: int, h: int
                      ) -> float:
    """Area of the ground polygon seen by the frame (nadir-ish views; 0 if a corner misses)."""
    kinv = np.linalg.inv(k)
    pts = []
    for u, v in ((-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5)):
        d = r_wc @ (kinv @ np.array([u, v, 1.0]))
        if d[2] >= -1e-6:
            return 0.0
        t = -t_wc[2] / d[2]
        pts.append(t_wc[:2] + t * d[:2])
    p = np.array(pts)
    x, y = p[:, 0], p[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def render_frames(seed: int, terrain: str, altitudes, per_altitude: int,
                  randomise: bool = True, clutter: bool = False,
                  real_ground=()) -> list[LabelledFrame]:
    """Frames of one scene: `per_altitude` views at each altitude, centred on random points of
    the scatter area (heading uniform, roll/pitch up to ~6 deg, random body rates).
    `real_ground` (real_frame.RealFrame of person-free ground): each view is drawn over a random
    crop of one of them instead of the world's ground, from the height that gives the sim
    camera the photo's GSD (the altitudes are then not used), so the persons and the world's
    bushes and rocks sit on real ground at its real sharpness, and the camera's blur and noise
    apply to all of it."""
    world = scene_world(seed, terrain, randomise, clutter=clutter)
    cam_cfg = scene_camera(seed, randomise)
    renderer = CameraRenderer(cam_cfg, world, seed=seed)
    rng = np.random.default_rng([seed, 13])
    x0, y0, x1, y1 = SCATTER
    out = []
    grounds = [g for g in real_ground if g.width >= cam_cfg.width_px
               and g.height >= cam_cfg.height_px]
    if len(real_ground) and not grounds:
        raise ValueError(f"real ground frames must be at least {cam_cfg.width_px} x "
                         f"{cam_cfg.height_px} px (the sim camera's frame)")
    for alt in altitudes:
        for _ in range(per_altitude):
            a = float(alt) if not isinstance(alt, tuple) else float(rng.uniform(*alt))
            ground = None
            if grounds:
                g = grounds[int(rng.integers(len(grounds)))]
                a = g.gsd_m * float(renderer.k[0, 0])
                gy = int(rng.integers(0, g.height - cam_cfg.height_px + 1))
                gx = int(rng.integers(0, g.width - cam_cfg.width_px + 1))
                ground = cv2.imread(str(g.path), cv2.IMREAD_COLOR)[
                    gy:gy + cam_cfg.height_px, gx:gx + cam_cfg.width_px].copy()
            pos, q = level_pose(rng.uniform(x0 + 4, x1 - 4), rng.uniform(y0 + 4, y1 - 4), a,
                                yaw=rng.uniform(-math.pi, math.pi),
                                roll=rng.normal(0, 0.05), pitch=rng.normal(0, 0.05))
            rates = rng.normal(0, 0.15, 3)
            vel = np.array([*rng.normal(0, 2.5, 2), 0.0])
            fr = renderer.render(pos, q, body_rates=rates, velocity=vel, ground_bgr=ground)
            ok, buf = cv2.imencode(".jpg", fr.image, [cv2.IMWRITE_JPEG_QUALITY,
                                                      cam_cfg.jpeg_quality])
            img = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            good = [b.box_xyxy_px for b in fr.boxes if b.visible_fraction >= MIN_VISIBLE]
            bad = [b.box_xyxy_px for b in fr.boxes if b.visible_fraction < MIN_VISIBLE]
            t = fr.pose.t_world_cam
            out.append(LabelledFrame(
                img, float(t[2]), fr.pose.k, fr, np.array(good, float).reshape(-1, 4),
                np.array(bad, float).reshape(-1, 4),
                footprint_area_m2(fr.pose.r_world_cam, t, fr.pose.k, cam_cfg.width_px,
                                  cam_cfg.height_px)))
    return out


def frame_person_px(lf: LabelledFrame, person_width_m: float) -> float:
    """Expected body width in px: what the service derives from cam_pos z and K."""
    return person_width_px(float(lf.k[0, 0]), lf.altitude_m, person_width_m)


@dataclass
class TileExample:
    image: np.ndarray   # uint8 [mh, mw, 3] RGB, model input
    boxes: np.ndarray   # [N,4] normalised yxyx (TF order) of persons in the tile
    ignore: np.ndarray  # [M,4] normalised yxyx of persons cut by the tile/frame edge


def _to_tile(boxes_xyxy: np.ndarray, t: Tile) -> tuple[np.ndarray, np.ndarray]:
    """Boxes clipped to tile t, normalised yxyx, and the visible fraction of each."""
    if len(boxes_xyxy) == 0:
        return np.zeros((0, 4)), np.zeros(0)
    b = boxes_xyxy
    cx0 = np.clip(b[:, 0], t.x0, t.x0 + t.w); cx1 = np.clip(b[:, 2], t.x0, t.x0 + t.w)
    cy0 = np.clip(b[:, 1], t.y0, t.y0 + t.h); cy1 = np.clip(b[:, 3], t.y0, t.y0 + t.h)
    area = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-9)
    vis = np.maximum(cx1 - cx0, 0) * np.maximum(cy1 - cy0, 0) / area
    yxyx = np.stack([(cy0 - t.y0) / t.h, (cx0 - t.x0) / t.w,
                     (cy1 - t.y0) / t.h, (cx1 - t.x0) / t.w], axis=1)
    return yxyx, vis


def tile_examples(lf: LabelledFrame, tiles: list[Tile], model_hw=(300, 300)
                  ) -> list[TileExample]:
    return cut_examples(lf.image_rgb, lf.boxes, lf.ignore, tiles, model_hw)


def cut_examples(image_rgb: np.ndarray, boxes: np.ndarray, ignore: np.ndarray,
                 tiles: list[Tile], model_hw=(300, 300)) -> list[TileExample]:
    """Any labelled frame (synthetic or real: boxes and ignore regions xyxy px) cut into
    model-input tiles with the boxes mapped into each."""
    crops = cut_tiles(image_rgb, tiles, model_hw)
    out = []
    for crop, t in zip(crops, tiles):
        yb, vb = _to_tile(boxes, t)
        yi, vi = _to_tile(ignore, t)
        pos = yb[vb >= MIN_VISIBLE]
        ign = np.concatenate([yb[(vb > 0.02) & (vb < MIN_VISIBLE)], yi[vi > 0.02]])
        out.append(TileExample(crop, pos.astype(np.float32), ign.astype(np.float32)))
    return out


def camera_message(lf: LabelledFrame, frame_id: int = 0, stamp: float = 0.0, quality: int = 90):
    """The CameraFrameMsg the sim would publish for this frame (JPEG, K, camera pose)."""
    from services.common.frames import rotmat_to_quat
    from services.common.messages import CameraFrameMsg
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(lf.image_rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    h, w = lf.image_rgb.shape[:2]
    return CameraFrameMsg(stamp=stamp, frame_id=frame_id, jpeg=buf.tobytes(), width=w, height=h,
                          K=[float(v) for v in lf.k.ravel()],
                          cam_pos=[float(v) for v in lf.frame.pose.t_world_cam],
                          cam_q=[float(v) for v in rotmat_to_quat(lf.frame.pose.r_world_cam)])
