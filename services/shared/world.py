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

POSES = ("standing", "sitting", "lying")
DISTRACTOR_KINDS = ("rock", "log", "bag")

# BGR palettes: grass (lush), grass (dry), soil, path, tree crown, rock.
_PALETTES = {
    "meadow": dict(grass_a=(48, 112, 78), grass_b=(70, 132, 122), soil=(70, 98, 120),
                   path=(105, 135, 160), tree=(38, 80, 42), bush=(40, 95, 60), rock=(135, 140, 145)),
    "dry": dict(grass_a=(70, 130, 140), grass_b=(95, 155, 175), soil=(90, 118, 145),
                path=(130, 160, 185), tree=(45, 85, 65), bush=(60, 110, 110), rock=(150, 155, 160)),
    "heath": dict(grass_a=(55, 95, 85), grass_b=(80, 90, 112), soil=(55, 75, 95),
                  path=(95, 115, 135), tree=(40, 70, 45), bush=(70, 70, 95), rock=(120, 125, 130)),
}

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


@dataclass
class Tree:
    x: float
    y: float
    crown_radius_m: float
    height_m: float


# ----------------------------------------------------------------------------- noise helpers

def _fbm(shape: tuple[int, int], rng: np.random.Generator, cells: float, octaves: int,
         gain: float = 0.5) -> np.ndarray:
    """Fractal value noise (float32, ~zero mean, unit std) of `shape`, coarsest octave with
    `cells` cells across the larger side."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp = 1.0
    for k in range(octaves):
        n = cells * (2 ** k)
        gh = max(2, int(round(n * h / max(h, w))) + 2)
        gw = max(2, int(round(n * w / max(h, w))) + 2)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        amp *= gain
    out -= out.mean()
    out /= out.std() + 1e-9
    return out


def _periodic_noise(size: int, rng: np.random.Generator, res_m: float,
                    wl_min_m: float, wl_max_m: float, beta: float = 1.0) -> np.ndarray:
    """Tileable band-limited noise (unit std) via an inverse FFT: periodic by construction."""
    f = np.fft.fftfreq(size, d=res_m)
    fx, fy = np.meshgrid(f, f)
    fr = np.hypot(fx, fy)
    band = (fr >= 1.0 / wl_max_m) & (fr <= 1.0 / wl_min_m)
    amp = np.where(band, 1.0 / np.maximum(fr, 1e-6) ** beta, 0.0)
    phase = rng.uniform(0, 2 * np.pi, (size, size))
    n = np.real(np.fft.ifft2(amp * np.exp(1j * phase))).astype(np.float32)
    return (n - n.mean()) / (n.std() + 1e-9)


def _jitter(bgr, rng: np.random.Generator, amount: float = 12.0) -> tuple[int, int, int]:
    c = np.asarray(bgr, float) + rng.normal(0, amount, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def _grey_jitter(bgr, rng: np.random.Generator, amount: float = 15.0) -> tuple[int, int, int]:
    """Brightness-only variation (stones stay grey instead of turning pastel)."""
    c = np.asarray(bgr, float) * (1 + rng.normal(0, amount / 128.0)) + rng.normal(0, 3, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def _blob_polygon(rng, cx, cy, radius, n=18, roughness=0.25):
    """Irregular closed polygon (float points) around (cx, cy)."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = radius * (1 + roughness * rng.uniform(-1, 1, n))
    return np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)


_SHIFT = 4  # cv2 fixed-point sub-pixel bits for antialiased drawing


def _pt(u: float, v: float) -> tuple[int, int]:
    return int(round(u * (1 << _SHIFT))), int(round(v * (1 << _SHIFT)))


def _fp(points) -> np.ndarray:
    return np.round(np.asarray(points, float) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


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
    tex = 1.0 + texture * _fbm(alpha.shape, rng, cells=max(2.0, alpha.shape[0] * res / 0.08),
                                octaves=2)
    out = rgb.astype(np.float32) * (relief * tex)[..., None]
    return np.clip(out, 0, 255).astype(np.uint8) * (a[..., None] > 0)


def _fill(rgb, alpha, canvas: _Canvas, poly_local, colour):
    pts = _fp(canvas.px(poly_local))
    cv2.fillPoly(rgb, [pts], colour, lineType=cv2.LINE_AA, shift=_SHIFT)
    cv2.fillPoly(alpha, [pts], 255, lineType=cv2.LINE_AA, shift=_SHIFT)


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
    top = _jitter(pal[rng.integers(len(pal))], rng)
    bottom = _jitter(_DULL[rng.integers(len(_DULL))], rng)
    return style, top, bottom


def _camo(rgb, alpha, rng, res):
    """Overprint camouflage blotches inside the alpha mask."""
    m = alpha > 0
    if not m.any():
        return rgb
    noise = _fbm(alpha.shape, rng, cells=max(2.0, alpha.shape[0] * res / 0.12), octaves=2)
    out = rgb.copy()
    levels = np.quantile(noise[m], [0.3, 0.6, 0.85])
    for lv, col in zip(levels, rng.permutation(len(_CAMO))[:3]):
        out[(noise > lv) & m] = _CAMO[col]
    return out


def _person_layers(rng, pose: str, heading: float, res: float):
    """[(height_m, rgb, alpha)] in the local sprite canvas, and the canvas."""
    style, top, bottom = _clothing(rng)
    skin = _jitter(_SKIN[rng.integers(len(_SKIN))], rng, 8)
    hair = _jitter(_HAIR[rng.integers(len(_HAIR))], rng, 8)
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
        poly = _blob_polygon(rng, 0, 0, rng.uniform(0.22, 0.42), n=14, roughness=0.3)
        _fill(rgb, alpha, cv, poly, _grey_jitter(palette["rock"], rng))
        h = rng.uniform(0.2, 0.45)
    elif kind == "log":
        length, r = rng.uniform(1.2, 2.0), rng.uniform(0.1, 0.16)
        poly = [(-length / 2, -r), (length / 2, -r), (length / 2, r), (-length / 2, r)]
        _fill(rgb, alpha, cv, poly, _jitter((40, 70, 100), rng, 12))
        _fill(rgb, alpha, cv, _ellipse_local(length / 2, 0, 0.03, r), _jitter((110, 160, 190), rng, 10))
        h = 2 * r
    elif kind == "bag":
        colour = _jitter((_BRIGHT + _DULL)[rng.integers(len(_BRIGHT) + len(_DULL))], rng)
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


def _palette_for(cfg: WorldConfig, rng) -> dict:
    name = cfg.terrain
    if name == "random":
        name = sorted(_PALETTES)[rng.integers(len(_PALETTES))]
    return dict(_PALETTES[name], name=name)


def _make_ground(cfg: WorldConfig, rng, palette) -> tuple[np.ndarray, list[Tree]]:
    r = cfg.ground_resolution_m
    W = int(round(cfg.size_m[0] / r))
    H = int(round(cfg.size_m[1] / r))
    area_ha = cfg.size_m[0] * cfg.size_m[1] / 1e4
    # Low-frequency fields on a 0.4 m grid, colour-mapped there, then upsampled.
    lw, lh = max(8, int(cfg.size_m[0] / 0.4)), max(8, int(cfg.size_m[1] / 0.4))
    cells = max(cfg.size_m) / 40.0  # largest structures ~40 m
    dry = _fbm((lh, lw), rng, cells, 5)
    soil = _fbm((lh, lw), rng, cells * 2, 4)
    lum = _fbm((lh, lw), rng, cells * 4, 4)
    t = (1 / (1 + np.exp(-1.5 * dry)))[..., None]
    ga, gb = np.array(palette["grass_a"], np.float32), np.array(palette["grass_b"], np.float32)
    col = ga * (1 - t) + gb * t
    s = np.clip((soil - 1.3) * 2.0, 0, 1)[..., None]
    col = col * (1 - s) + np.array(palette["soil"], np.float32) * s
    col *= (1 + 0.08 * lum)[..., None]
    ground = cv2.resize(np.clip(col, 0, 255).astype(np.uint8), (W, H), interpolation=cv2.INTER_LINEAR)

    def to_px(x, y):  # world -> texel (float)
        return (x - cfg.origin_m[0]) / r - 0.5, (cfg.origin_m[1] + H * r - y) / r - 0.5

    # Paths: smooth random walks, drawn as a soft mask.
    path_mask = np.zeros((H, W), np.uint8)
    for _ in range(cfg.n_paths):
        x = cfg.origin_m[0] + rng.uniform(0, cfg.size_m[0])
        y = cfg.origin_m[1] + rng.uniform(0, cfg.size_m[1])
        head = rng.uniform(0, 2 * np.pi)
        pts = []
        for _ in range(int(max(cfg.size_m) / 2)):
            pts.append(to_px(x, y))
            head += rng.normal(0, 0.08)
            x += 2.0 * math.cos(head)
            y += 2.0 * math.sin(head)
        width_px = max(1, int(rng.uniform(0.8, 1.8) / r))
        cv2.polylines(path_mask, [_fp(pts)], False, 255, width_px, cv2.LINE_AA, _SHIFT)
    if cfg.n_paths:
        k = max(3, int(0.4 / r) | 1)
        path_mask = cv2.GaussianBlur(path_mask, (k, k), 0)
        pm = path_mask.astype(np.float32)[..., None] / 255.0
        ground = (ground * (1 - pm) + np.array(palette["path"], np.float32) * pm).astype(np.uint8)
        del pm

    # Shadows first (into a shade mask), then the things that cast them.
    (sdx, sdy) = (-math.cos(math.radians(cfg.sun_azimuth_deg)), -math.sin(math.radians(cfg.sun_azimuth_deg)))
    per_m = 1.0 / math.tan(math.radians(cfg.sun_elevation_deg))
    shade = np.zeros((H, W), np.uint8)
    trees: list[Tree] = []
    crowns = []
    for _ in range(int(rng.poisson(cfg.trees_per_ha * area_ha))):
        tr = Tree(cfg.origin_m[0] + rng.uniform(0, cfg.size_m[0]),
                  cfg.origin_m[1] + rng.uniform(0, cfg.size_m[1]),
                  rng.uniform(1.5, 4.0), rng.uniform(5.0, 12.0))
        trees.append(tr)
        crowns.append(("tree", tr.x, tr.y, tr.crown_radius_m, tr.height_m, palette["tree"]))
    for _ in range(int(rng.poisson(cfg.bushes_per_ha * area_ha))):
        crowns.append(("bush", cfg.origin_m[0] + rng.uniform(0, cfg.size_m[0]),
                       cfg.origin_m[1] + rng.uniform(0, cfg.size_m[1]), rng.uniform(0.4, 1.2),
                       rng.uniform(0.6, 1.5), palette["bush"]))
    rocks = [(cfg.origin_m[0] + rng.uniform(0, cfg.size_m[0]),
              cfg.origin_m[1] + rng.uniform(0, cfg.size_m[1]), rng.uniform(0.06, 0.3))
             for _ in range(int(rng.poisson(cfg.rocks_per_ha * area_ha)))]
    blobs = []
    for kind, x, y, rad, h, colour in crowns:
        subs = []
        nsub = 5 if kind == "tree" else 3
        for _ in range(nsub):
            a, d = rng.uniform(0, 2 * np.pi), rng.uniform(0, 0.45) * rad
            subs.append((x + d * math.cos(a), y + d * math.sin(a), rad * rng.uniform(0.5, 0.75)))
        blobs.append((kind, subs, h, colour))
        L = h * 0.75 * per_m  # crown centre height
        lo = 0.6 if kind == "tree" else 0.0  # a bush's shadow starts at its base
        for sx, sy, sr in subs:
            for f in np.linspace(lo, 1.0, 4):
                u, v = to_px(sx + sdx * L * f, sy + sdy * L * f)
                cv2.circle(shade, _pt(u, v), int(sr / r * (1 << _SHIFT)), 255, -1, cv2.LINE_AA, _SHIFT)
        if kind == "tree":
            pts = [to_px(x, y), to_px(x + sdx * L, y + sdy * L)]
            cv2.polylines(shade, [_fp(pts)], False, 255, max(1, int(0.25 / r)), cv2.LINE_AA, _SHIFT)
    for x, y, rad in rocks:
        u, v = to_px(x + sdx * rad * per_m * 0.6, y + sdy * rad * per_m * 0.6)
        cv2.circle(shade, _pt(u, v), int(rad / r * (1 << _SHIFT)), 255, -1, cv2.LINE_AA, _SHIFT)
    k = max(3, int(0.3 / r) | 1)
    shade = cv2.GaussianBlur(shade, (k, k), 0)
    keep = (255 - (shade.astype(np.float32) * cfg.shadow_strength)).astype(np.uint8)
    ground = cv2.multiply(ground, cv2.merge([keep, keep, keep]), scale=1 / 255.0)
    del shade, keep
    for x, y, rad in rocks:
        poly = [to_px(px, py) for px, py in _blob_polygon(rng, x, y, rad, n=9)]
        cv2.fillPoly(ground, [_fp(poly)], _grey_jitter(palette["rock"], rng), cv2.LINE_AA, _SHIFT)
    (lx, ly) = (math.cos(math.radians(cfg.sun_azimuth_deg)), math.sin(math.radians(cfg.sun_azimuth_deg)))
    for kind, subs, h, colour in blobs:
        for sx, sy, sr in subs:
            base = _jitter(colour, rng, 8)
            u, v = to_px(sx, sy)
            cv2.circle(ground, _pt(u, v), int(sr / r * (1 << _SHIFT)), base, -1, cv2.LINE_AA, _SHIFT)
            lit = tuple(int(min(255, c * 1.25)) for c in base)
            u2, v2 = to_px(sx + lx * sr * 0.3, sy + ly * sr * 0.3)
            cv2.circle(ground, _pt(u2, v2), int(sr * 0.55 / r * (1 << _SHIFT)), lit, -1, cv2.LINE_AA, _SHIFT)
    # Mid-frequency clumps (0.2 .. 2 m) as a luminance multiply, made at 1/2 resolution.
    h2, w2 = max(4, H // 2), max(4, W // 2)
    clump = (0.6 * _fbm((h2, w2), rng, max(cfg.size_m) / 0.6, 2, gain=0.6)
             + 0.4 * _fbm((h2, w2), rng, max(cfg.size_m) / 3.0, 2, gain=0.5))
    clump = np.clip(128 + 128 * 0.09 * clump, 0, 255).astype(np.uint8)
    clump = cv2.resize(clump, (W, H), interpolation=cv2.INTER_LINEAR)
    ground = cv2.multiply(ground, cv2.merge([clump, clump, clump]), scale=cfg.brightness / 128.0)
    return ground, trees


def _make_detail(cfg: WorldConfig, rng) -> np.ndarray:
    """Periodic fine luminance texture: band-limited noise plus short random strokes (grass
    blades, twigs), folded so that it tiles seamlessly."""
    size, rd = cfg.detail_size_px, cfg.detail_resolution_m
    n = _periodic_noise(size, rng, rd, 0.02, 0.4, beta=0.6)
    pad = int(math.ceil(0.1 / rd)) + 2
    strokes = np.zeros((2, size + 2 * pad, size + 2 * pad), np.uint8)
    count = int(size * size * (rd / 0.01) ** 2 * 0.05)
    for layer in range(2):  # 0: light strokes, 1: dark strokes
        p0 = rng.uniform(pad, size + pad, (count, 2))
        ang = rng.uniform(0, np.pi, count)
        length = rng.uniform(0.02, 0.07, count) / rd
        p1 = p0 + np.stack([np.cos(ang), np.sin(ang)], axis=1) * length[:, None]
        lines = _fp(np.stack([p0, p1], axis=1).reshape(-1, 2)).reshape(-1, 2, 2)
        cv2.polylines(strokes[layer], list(lines), False, 255, 1, cv2.LINE_AA, _SHIFT)
    folded = strokes[:, pad:pad + size, pad:pad + size].astype(np.float32)
    for (a, b), (c, d) in [((0, pad), (size, size + pad)), ((size + pad, size + 2 * pad), (pad, 2 * pad))]:
        folded[:, c - pad:d - pad, :] += strokes[:, a:b, pad:pad + size]
        folded[:, :, c - pad:d - pad] += strokes[:, pad:pad + size, a:b]
    folded = np.minimum(folded, 255) / 255.0
    lum = 0.5 * n / 2.0 + 0.6 * (folded[0] - folded[1])
    return np.clip(128 + 128 * cfg.detail_strength * lum, 0, 255).astype(np.uint8)


def generate_world(cfg: WorldConfig | None = None) -> World:
    """Build the world of `cfg` (deterministic in cfg.seed): ground, detail, persons, distractors."""
    cfg = cfg or WorldConfig()
    rng = np.random.default_rng([cfg.seed, 0])
    palette = _palette_for(cfg, rng)
    ground, trees = _make_ground(cfg, rng, palette)
    detail = _make_detail(cfg, rng)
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
