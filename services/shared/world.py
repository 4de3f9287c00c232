"""A seeded, procedurally made world seen from above, at true scale.

Multi-resolution, so a 300 x 250 m world fits in memory and a person at 15 m (1.4 cm/px) is
still properly sampled:
- `ground`: a coarse colour texture (default 5 cm/px, north-up: row 0 = north edge) with grass,
  soil patches, paths, tree crowns, bushes and rocks with their shadows.
- `detail`: a small periodic luminance texture (default 1024 px at 1 cm/px = 10.24 m period)
  that the camera multiplies on top where the ground sample distance is finer than the ground
  texture (grass tufts, pebbles).
- persons and distractors: high-resolution sprites (default 1 cm/px) in layers at their true
  heights above the ground (legs, torso, head, ...), plus a ground-level shadow layer; the camera
  warps each layer with the homography of its own horizontal plane, so parallax off nadir is
  right to first order. Sprites are drawn with their heading already applied, in world-aligned
  axes: texel (u, v) of a layer is at ENU (x0 + u r, y0 - v r, height_m).
Persons are not placed under tree crowns (nothing occludes a person; see camera.py).

Everything derives from WorldConfig.seed: the same config gives bit-identical textures,
sprites and ground truth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.shared.camera_config import WorldConfig
from services.shared.world_texture import (SHIFT, Tree, blob_polygon, fbm, fixed_pts,
                                           grey_jitter, jitter, make_detail, make_ground,
                                           palette_for)

POSES = ("standing", "sitting", "lying")
DISTRACTOR_KINDS = ("rock", "log", "bag")

# Clothing colours, BGR. Bright ones are easy; dull and camouflage ones are the hard cases.
_BRIGHT = [(40, 40, 200), (30, 120, 240), (40, 200, 230), (170, 90, 40), (225, 225, 225),
           (150, 60, 160)]
_DULL = [(80, 40, 20), (30, 30, 30), (110, 110, 110), (60, 120, 107), (100, 150, 170),
         (45, 70, 100), (50, 80, 50)]
_CAMO = [(60, 120, 107), (45, 70, 100), (50, 80, 50), (100, 150, 170)]
_SKIN = [(160, 190, 230), (120, 160, 210), (90, 120, 170), (60, 85, 120)]
_HAIR = [(20, 20, 25), (30, 50, 80), (80, 150, 200), (150, 150, 160), (40, 60, 100)]


@dataclass(frozen=True)
class Person:
    id: int
    x: float
    y: float
    pose: str  # standing | sitting | lying
    heading_rad: float  # ENU, CCW from east: where the person faces / the head points (lying)
    clothing: str  # bright | dull | camouflage
    top_height_m: float  # height of the highest rendered layer (head)

    def as_dict(self) -> dict:
        return dict(id=self.id, x=self.x, y=self.y, pose=self.pose, heading_rad=self.heading_rad,
                    clothing=self.clothing, top_height_m=self.top_height_m)


@dataclass(frozen=True)
class Distractor:
    id: int
    x: float
    y: float
    kind: str  # rock | log | bag
    heading_rad: float

    def as_dict(self) -> dict:
        return dict(id=self.id, x=self.x, y=self.y, kind=self.kind, heading_rad=self.heading_rad)


@dataclass
class SpriteLayer:
    """One horizontal layer of an object. rgba: BGR + alpha (uint8); a shadow layer has BGR 0.
    mips[k] is the layer at 2**k times the texel size (for rendering at coarser GSD)."""
    mips: list[np.ndarray]
    x0: float
    y0: float
    resolution_m: float
    height_m: float
    is_shadow: bool
    hull_px: np.ndarray  # (N, 2) convex hull of alpha >= 50 % in texel coords of mips[0]

    def hull_world(self) -> np.ndarray:
        """(N, 3) ENU points of the layer's silhouette hull."""
        u, v = self.hull_px[:, 0], self.hull_px[:, 1]
        return np.stack([self.x0 + u * self.resolution_m, self.y0 - v * self.resolution_m,
                         np.full(len(u), self.height_m)], axis=1)


@dataclass
class WorldObject:
    kind: str  # person | distractor
    ref: Person | Distractor
    layers: list[SpriteLayer]
    radius_m: float  # bound on the horizontal extent of all layers around (x, y)
    _silhouette: np.ndarray | None = None

    def silhouette_world(self) -> np.ndarray:
        """(N, 3) ENU hull points of all non-shadow layers (cached): the object's extent."""
        if self._silhouette is None:
            self._silhouette = np.concatenate([ly.hull_world() for ly in self.layers if not ly.is_shadow])
        return self._silhouette


# ----------------------------------------------------------------------------- sprites

class _Canvas:
    """Square sprite canvas in world-aligned axes centred on the object; shapes given in the
    object's local frame (metres, x forward along heading, y left)."""

    def __init__(self, half_m: float, res: float, heading: float):
        self.res = res
        self.n = int(math.ceil(2 * half_m / res)) | 1
        self.c = (self.n - 1) / 2.0
        self.cos, self.sin = math.cos(heading), math.sin(heading)

    def px(self, pts_local) -> np.ndarray:
        p = np.asarray(pts_local, float).reshape(-1, 2)
        xw = p[:, 0] * self.cos - p[:, 1] * self.sin
        yw = p[:, 0] * self.sin + p[:, 1] * self.cos
        return np.stack([self.c + xw / self.res, self.c - yw / self.res], axis=1)

    def new(self):
        return np.zeros((self.n, self.n, 3), np.uint8), np.zeros((self.n, self.n), np.uint8)


def _ellipse_local(cx, cy, ax, ay, rot=0.0, n=36):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = ax * np.cos(t), ay * np.sin(t)
    c, s = math.cos(rot), math.sin(rot)
    return np.stack([cx + x * c - y * s, cy + x * s + y * c], axis=1)


def _shade(rgb: np.ndarray, alpha: np.ndarray, rng, res, light_dir_px, strength=0.25,
           texture=0.10) -> np.ndarray:
    """Simple relief shading: brighter toward the sun side of each blob, plus cloth texture."""
    if not alpha.any():
        return rgb
    a = alpha.astype(np.float32) / 255.0
    # Distance-from-edge gradient, shifted toward the light, reads as a rounded body.
    dist = cv2.distanceTransform((alpha > 127).astype(np.uint8), cv2.DIST_L2, 3)
    dist = dist / (dist.max() + 1e-6)
    shifted = np.roll(dist, (int(round(light_dir_px[1])), int(round(light_dir_px[0]))), (0, 1))
    relief = 1.0 + strength * (0.6 * dist + 0.4 * shifted - 0.5)
    tex = 1.0 + texture * fbm(alpha.shape, rng, cells=max(2.0, alpha.shape[0] * res / 0.08),
                                octaves=2)
    out = rgb.astype(np.float32) * (relief * tex)[..., None]
    return np.clip(out, 0, 255).astype(np.uint8) * (a[..., None] > 0)


def _fill(rgb, alpha, canvas: _Canvas, poly_local, colour):
    pts = fixed_pts(canvas.px(poly_local))
    cv2.fillPoly(rgb, [pts], colour, lineType=cv2.LINE_AA, shift=SHIFT)
    cv2.fillPoly(alpha, [pts], 255, lineType=cv2.LINE_AA, shift=SHIFT)


def _clothing(rng) -> tuple[str, tuple, tuple]:
    """(style, top colour, bottom colour)."""
    r = rng.uniform()
    if r < 0.4:
        pal = _BRIGHT
        style = "bright"
    elif r < 0.8:
        pal = _DULL
        style = "dull"
    else:
        return "camouflage", _CAMO[rng.integers(len(_CAMO))], _CAMO[rng.integers(len(_CAMO))]
    top = jitter(pal[rng.integers(len(pal))], rng)
    bottom = jitter(_DULL[rng.integers(len(_DULL))], rng)
    return style, top, bottom


def _camo(rgb, alpha, rng, res):
    """Overprint camouflage blotches inside the alpha mask."""
    m = alpha > 0
    if not m.any():
        return rgb
    noise = fbm(alpha.shape, rng, cells=max(2.0, alpha.shape[0] * res / 0.12), octaves=2)
    out = rgb.copy()
    levels = np.quantile(noise[m], [0.3, 0.6, 0.85])
    for lv, col in zip(levels, rng.permutation(len(_CAMO))[:3]):
        out[(noise > lv) & m] = _CAMO[col]
    return out


def _person_layers(rng, pose: str, heading: float, res: float):
    """[(height_m, rgb, alpha)] in the local sprite canvas, and the canvas."""
    style, top, bottom = _clothing(rng)
    skin = jitter(_SKIN[rng.integers(len(_SKIN))], rng, 8)
    hair = jitter(_HAIR[rng.integers(len(_HAIR))], rng, 8)
    if rng.uniform() < 0.25:  # hat or hood in the top colour
        hair = top
    cv = _Canvas(1.0, res, heading)
    shapes: list[tuple[float, list]] = []  # (height, [(poly, colour)])
    if pose == "standing":
        s = rng.uniform(0.9, 1.1)
        shapes = [
            (0.45, [(_ellipse_local(0.02, 0.09 * s, 0.08, 0.07), bottom),
                    (_ellipse_local(0.02, -0.09 * s, 0.08, 0.07), bottom)]),
            (0.95, [(_ellipse_local(0.0, 0.0, 0.11, 0.17 * s), bottom)]),
            (1.40, [(_ellipse_local(0.0, 0.0, 0.13, 0.22 * s), top),
                    (_ellipse_local(0.02, 0.24 * s, 0.07, 0.05), top),
                    (_ellipse_local(0.02, -0.24 * s, 0.07, 0.05), top)]),
            (1.68 * s, [(_ellipse_local(-0.01, 0.0, 0.10, 0.085), hair),
                        (_ellipse_local(0.06, 0.0, 0.035, 0.05), skin)]),
        ]
    elif pose == "sitting":
        knees = rng.uniform(0.45, 0.6)
        shapes = [
            (0.12, [(_ellipse_local(knees / 2, 0.10, knees / 2, 0.075), bottom),
                    (_ellipse_local(knees / 2, -0.10, knees / 2, 0.075), bottom),
                    (_ellipse_local(knees + 0.03, 0.10, 0.05, 0.045), (35, 35, 40)),
                    (_ellipse_local(knees + 0.03, -0.10, 0.05, 0.045), (35, 35, 40))]),
            (0.75, [(_ellipse_local(-0.05, 0.0, 0.12, 0.21), top),
                    (_ellipse_local(0.12, 0.2, 0.16, 0.05, 0.3), top),
                    (_ellipse_local(0.12, -0.2, 0.16, 0.05, -0.3), top)]),
            (0.95, [(_ellipse_local(-0.04, 0.0, 0.10, 0.085), hair),
                    (_ellipse_local(0.03, 0.0, 0.035, 0.05), skin)]),
        ]
    elif pose == "lying":
        spread = rng.uniform() < 0.35
        arm = (_ellipse_local(0.35, 0.38, 0.06, 0.28, 0.4), _ellipse_local(0.35, -0.38, 0.06, 0.28, -0.4)) \
            if spread else (_ellipse_local(0.15, 0.27, 0.28, 0.05), _ellipse_local(0.15, -0.27, 0.28, 0.05))
        shapes = [
            (0.10, [(_ellipse_local(-0.45, 0.10, 0.42, 0.08), bottom),
                    (_ellipse_local(-0.45, -0.10, 0.42, 0.08), bottom),
                    (_ellipse_local(-0.88, 0.11, 0.05, 0.05), (35, 35, 40)),
                    (_ellipse_local(-0.88, -0.11, 0.05, 0.05), (35, 35, 40))]),
            (0.14, [(arm[0], top), (arm[1], top)]),
            (0.20, [(_ellipse_local(0.18, 0.0, 0.30, 0.21), top)]),
            (0.22, [(_ellipse_local(0.63, 0.0, 0.10, 0.085), hair),
                    (_ellipse_local(0.63, 0.0, 0.05, 0.04), skin if rng.uniform() < 0.5 else hair)]),
        ]
    else:
        raise ValueError(f"unknown person pose {pose!r}; expected one of {POSES}")
    layers = []
    for h, parts in shapes:
        rgb, alpha = cv.new()
        for poly, colour in parts:
            _fill(rgb, alpha, cv, poly, colour)
        if style == "camouflage" and h > 0.3:
            rgb = _camo(rgb, alpha, rng, res)
        layers.append((h, rgb, alpha))
    return style, layers, cv


def _distractor_layers(rng, kind: str, heading: float, res: float, palette: dict):
    cv = _Canvas(1.1, res, heading)
    rgb, alpha = cv.new()
    if kind == "rock":
        poly = blob_polygon(rng, 0, 0, rng.uniform(0.22, 0.42), n=14, roughness=0.3)
        _fill(rgb, alpha, cv, poly, grey_jitter(palette["rock"], rng))
        h = rng.uniform(0.2, 0.45)
    elif kind == "log":
        length, r = rng.uniform(1.2, 2.0), rng.uniform(0.1, 0.16)
        poly = [(-length / 2, -r), (length / 2, -r), (length / 2, r), (-length / 2, r)]
        _fill(rgb, alpha, cv, poly, jitter((40, 70, 100), rng, 12))
        _fill(rgb, alpha, cv, _ellipse_local(length / 2, 0, 0.03, r), jitter((110, 160, 190), rng, 10))
        h = 2 * r
    elif kind == "bag":
        colour = jitter((_BRIGHT + _DULL)[rng.integers(len(_BRIGHT) + len(_DULL))], rng)
        w, d = rng.uniform(0.4, 0.55), rng.uniform(0.28, 0.36)
        _fill(rgb, alpha, cv, _ellipse_local(0, 0, w / 2, d / 2, 0.0, 48) * [1, 1], colour)
        _fill(rgb, alpha, cv, [(-w / 2 + 0.05, -0.02), (w / 2 - 0.05, -0.02), (w / 2 - 0.05, 0.02),
                               (-w / 2 + 0.05, 0.02)], (30, 30, 30))
        h = rng.uniform(0.2, 0.3)
    else:
        raise ValueError(f"unknown distractor kind {kind!r}; expected one of {DISTRACTOR_KINDS}")
    return [(h, rgb, alpha)], cv


# ----------------------------------------------------------------------------- the world

@dataclass
class World:
    cfg: WorldConfig
    ground: np.ndarray  # (H, W, 3) uint8 BGR, row 0 = north edge
    detail: np.ndarray  # (D, D) uint8, 128 = neutral; periodic
    palette: dict
    trees: list[Tree] = field(default_factory=list)
    objects: list[WorldObject] = field(default_factory=list)

    # --- geometry
    @property
    def resolution_m(self) -> float:
        return self.cfg.ground_resolution_m

    def world_to_texture(self) -> np.ndarray:
        """3x3 affine: ENU (x, y, 1) -> ground texel (u, v, 1); texel centres at integers."""
        r = self.cfg.ground_resolution_m
        ox, oy = self.cfg.origin_m
        top = oy + self.ground.shape[0] * r
        return np.array([[1 / r, 0, -ox / r - 0.5], [0, -1 / r, top / r - 0.5], [0, 0, 1.0]])

    def world_to_detail(self) -> np.ndarray:
        rd = self.cfg.detail_resolution_m
        return np.array([[1 / rd, 0, 0], [0, -1 / rd, 0], [0, 0, 1.0]])

    @property
    def persons(self) -> list[Person]:
        return [o.ref for o in self.objects if o.kind == "person"]

    @property
    def distractors(self) -> list[Distractor]:
        return [o.ref for o in self.objects if o.kind == "distractor"]

    def ground_truth(self) -> dict:
        """JSON-able ground truth: persons and distractors with ENU positions."""
        return {"seed": self.cfg.seed, "persons": [p.as_dict() for p in self.persons],
                "distractors": [d.as_dict() for d in self.distractors]}

    # --- objects
    def _object_rng(self, kind: str, oid: int) -> np.random.Generator:
        # spawn_key, not [seed, kind, id]: the latter gave correlated first draws for small ids.
        return np.random.default_rng(np.random.SeedSequence(
            self.cfg.seed, spawn_key=(1 if kind == "person" else 2, oid)))

    def _sun_dirs(self):
        az = math.radians(self.cfg.sun_azimuth_deg)
        el = math.radians(self.cfg.sun_elevation_deg)
        # Shadow runs away from the sun: length per metre of height = 1 / tan(elevation).
        return (-math.cos(az), -math.sin(az)), 1.0 / math.tan(el), (math.cos(az), math.sin(az))

    def _build_layers(self, x, y, local_layers, canvas: _Canvas, rng) -> tuple[list[SpriteLayer], float]:
        res = canvas.res
        (sdx, sdy), per_m, (lx, ly) = self._sun_dirs()
        light_px = (lx * 0.03 / res, -ly * 0.03 / res)
        max_h = max(h for h, _, _ in local_layers)
        pad = int(math.ceil(max_h * per_m / res)) + 4
        n = canvas.n
        big = n + 2 * pad
        shadow = np.zeros((big, big), np.float32)
        for h, _, alpha in local_layers:
            a = np.zeros((big, big), np.float32)
            a[pad:pad + n, pad:pad + n] = alpha.astype(np.float32) / 255.0
            steps = max(2, int(math.ceil(h * per_m / 0.02)))
            for t in np.linspace(0.0, h * per_m, steps):
                m = np.float32([[1, 0, sdx * t / res], [0, 1, -sdy * t / res]])
                shadow = np.maximum(shadow, cv2.warpAffine(a, m, (big, big)))
        shadow = cv2.GaussianBlur(shadow, (0, 0), 0.02 / res)
        out: list[SpriteLayer] = []
        layers_rgba = [(0.0, np.zeros((big, big, 3), np.uint8),
                        np.clip(shadow * 255 * self.cfg.shadow_strength, 0, 255).astype(np.uint8), True)]
        for h, rgb, alpha in local_layers:
            rgb = _shade(rgb, alpha, rng, res, light_px)
            rgb = np.clip(rgb.astype(np.float32) * self.cfg.brightness, 0, 255).astype(np.uint8)
            R = np.zeros((big, big, 3), np.uint8)
            A = np.zeros((big, big), np.uint8)
            R[pad:pad + n, pad:pad + n] = rgb
            A[pad:pad + n, pad:pad + n] = alpha
            layers_rgba.append((h, R, A, False))
        c = canvas.c + pad  # canvas centre texel = object position
        radius = 0.0
        for h, rgb, alpha, is_shadow in layers_rgba:
            ys, xs = np.nonzero(alpha > 3)
            if len(xs) == 0:
                continue
            u0, u1, v0, v1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
            rgba = np.dstack([rgb[v0:v1, u0:u1], alpha[v0:v1, u0:u1]])
            solid = (alpha[v0:v1, u0:u1] >= 128).astype(np.uint8)
            pts = cv2.findNonZero(solid)
            if pts is None:
                pts = cv2.findNonZero((alpha[v0:v1, u0:u1] > 3).astype(np.uint8))
            hull = cv2.convexHull(pts).reshape(-1, 2).astype(float)
            mips = [rgba]
            while min(mips[-1].shape[:2]) >= 8 and len(mips) < 4:
                mips.append(cv2.pyrDown(mips[-1]))
            x0 = x + (u0 - c) * res
            y0 = y - (v0 - c) * res
            out.append(SpriteLayer(mips=mips, x0=x0, y0=y0, resolution_m=res, height_m=h,
                                   is_shadow=is_shadow, hull_px=hull))
            corners = np.array([[u0, v0], [u1, v0], [u0, v1], [u1, v1]], float) - c
            radius = max(radius, float(np.max(np.hypot(corners[:, 0], corners[:, 1]))) * res)
        return out, radius

    def add_person(self, x: float, y: float, pose: str = "standing", heading_rad: float = 0.0,
                   oid: int | None = None) -> Person:
        """Place a person (appearance seeded by world seed and id). Returns its ground truth."""
        if pose not in POSES:
            raise ValueError(f"unknown person pose {pose!r}; expected one of {POSES}")
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(heading_rad)):
            raise ValueError(f"person position/heading must be finite, got {(x, y, heading_rad)}")
        oid = len(self.persons) if oid is None else oid
        rng = self._object_rng("person", oid)
        style, local, canvas = _person_layers(rng, pose, heading_rad, self.cfg.sprite_resolution_m)
        layers, radius = self._build_layers(x, y, local, canvas, rng)
        person = Person(id=oid, x=float(x), y=float(y), pose=pose, heading_rad=float(heading_rad),
                        clothing=style, top_height_m=float(max(h for h, _, _ in local)))
        self.objects.append(WorldObject("person", person, layers, radius))
        return person

    def add_distractor(self, x: float, y: float, kind: str = "rock", heading_rad: float = 0.0,
                       oid: int | None = None) -> Distractor:
        if kind not in DISTRACTOR_KINDS:
            raise ValueError(f"unknown distractor kind {kind!r}; expected one of {DISTRACTOR_KINDS}")
        oid = len(self.distractors) if oid is None else oid
        rng = self._object_rng("distractor", oid)
        local, canvas = _distractor_layers(rng, kind, heading_rad, self.cfg.sprite_resolution_m,
                                           self.palette)
        layers, radius = self._build_layers(x, y, local, canvas, rng)
        d = Distractor(id=oid, x=float(x), y=float(y), kind=kind, heading_rad=float(heading_rad))
        self.objects.append(WorldObject("distractor", d, layers, radius))
        return d

    def clear_objects(self) -> None:
        self.objects.clear()


def generate_world(cfg: WorldConfig | None = None) -> World:
    """Build the world of `cfg` (deterministic in cfg.seed): ground, detail, persons, distractors."""
    cfg = cfg or WorldConfig()
    rng = np.random.default_rng([cfg.seed, 0])
    palette = palette_for(cfg, rng)
    ground, trees = make_ground(cfg, rng, palette)
    detail = make_detail(cfg, rng)
    world = World(cfg=cfg, ground=ground, detail=detail, palette=palette, trees=trees)
    place = np.random.default_rng([cfg.seed, 3])
    x0, y0, x1, y1 = cfg.scatter_area_m
    placed: list[tuple[float, float]] = []

    def free_spot() -> tuple[float, float]:
        for _ in range(2000):
            x, y = place.uniform(x0, x1), place.uniform(y0, y1)
            if any(math.hypot(x - px, y - py) < cfg.min_object_spacing_m for px, py in placed):
                continue
            if any(math.hypot(x - t.x, y - t.y) < t.crown_radius_m + 1.0 for t in trees):
                continue
            placed.append((x, y))
            return x, y
        raise ValueError(
            f"cannot place {cfg.n_persons} persons + {cfg.n_distractors} distractors "
            f"{cfg.min_object_spacing_m} m apart in scatter_area_m {cfg.scatter_area_m}")

    w = np.asarray(cfg.person_pose_weights, float)
    w = w / w.sum()
    for i in range(cfg.n_persons):
        x, y = free_spot()
        world.add_person(x, y, POSES[place.choice(3, p=w)], place.uniform(-np.pi, np.pi), oid=i)
    for i in range(cfg.n_distractors):
        x, y = free_spot()
        world.add_distractor(x, y, DISTRACTOR_KINDS[place.integers(3)], place.uniform(-np.pi, np.pi),
                             oid=i)
    return world
