"""The world's textures and the drawing primitives its sprites share: seeded noise (fBm, periodic),
colour jitter, blob polygons, cv2 fixed-point coordinates; the terrain palettes, the coarse
ground texture (grass, soil, paths, trees, bushes, rocks and their shadows) and the periodic
detail texture (services/shared/world.py describes both)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.shared.camera_config import WorldConfig

# BGR palettes: grass (lush), grass (dry), soil, path, tree crown, rock.
PALETTES = {
    "meadow": dict(grass_a=(48, 112, 78), grass_b=(70, 132, 122), soil=(70, 98, 120),
                   path=(105, 135, 160), tree=(38, 80, 42), bush=(40, 95, 60), rock=(135, 140, 145)),
    "dry": dict(grass_a=(70, 130, 140), grass_b=(95, 155, 175), soil=(90, 118, 145),
                path=(130, 160, 185), tree=(45, 85, 65), bush=(60, 110, 110), rock=(150, 155, 160)),
    "heath": dict(grass_a=(55, 95, 85), grass_b=(80, 90, 112), soil=(55, 75, 95),
                  path=(95, 115, 135), tree=(40, 70, 45), bush=(70, 70, 95), rock=(120, 125, 130)),
}


@dataclass
class Tree:
    x: float
    y: float
    crown_radius_m: float
    height_m: float


def fbm(shape: tuple[int, int], rng: np.random.Generator, cells: float, octaves: int,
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


def periodic_noise(size: int, rng: np.random.Generator, res_m: float,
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


def jitter(bgr, rng: np.random.Generator, amount: float = 12.0) -> tuple[int, int, int]:
    c = np.asarray(bgr, float) + rng.normal(0, amount, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def grey_jitter(bgr, rng: np.random.Generator, amount: float = 15.0) -> tuple[int, int, int]:
    """Brightness-only variation (stones stay grey instead of turning pastel)."""
    c = np.asarray(bgr, float) * (1 + rng.normal(0, amount / 128.0)) + rng.normal(0, 3, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def blob_polygon(rng, cx, cy, radius, n=18, roughness=0.25):
    """Irregular closed polygon (float points) around (cx, cy)."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = radius * (1 + roughness * rng.uniform(-1, 1, n))
    return np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)


SHIFT = 4  # cv2 fixed-point sub-pixel bits for antialiased drawing


def fixed_pt(u: float, v: float) -> tuple[int, int]:
    return int(round(u * (1 << SHIFT))), int(round(v * (1 << SHIFT)))


def fixed_pts(points) -> np.ndarray:
    return np.round(np.asarray(points, float) * (1 << SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def palette_for(cfg: WorldConfig, rng) -> dict:
    name = cfg.terrain
    if name == "random":
        name = sorted(PALETTES)[rng.integers(len(PALETTES))]
    return dict(PALETTES[name], name=name)


def make_ground(cfg: WorldConfig, rng, palette) -> tuple[np.ndarray, list[Tree]]:
    r = cfg.ground_resolution_m
    W = int(round(cfg.size_m[0] / r))
    H = int(round(cfg.size_m[1] / r))
    area_ha = cfg.size_m[0] * cfg.size_m[1] / 1e4
    # Low-frequency fields on a 0.4 m grid, colour-mapped there, then upsampled.
    lw, lh = max(8, int(cfg.size_m[0] / 0.4)), max(8, int(cfg.size_m[1] / 0.4))
    cells = max(cfg.size_m) / 40.0  # largest structures ~40 m
    dry = fbm((lh, lw), rng, cells, 5)
    soil = fbm((lh, lw), rng, cells * 2, 4)
    lum = fbm((lh, lw), rng, cells * 4, 4)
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
        cv2.polylines(path_mask, [fixed_pts(pts)], False, 255, width_px, cv2.LINE_AA, SHIFT)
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
                cv2.circle(shade, fixed_pt(u, v), int(sr / r * (1 << SHIFT)), 255, -1, cv2.LINE_AA, SHIFT)
        if kind == "tree":
            pts = [to_px(x, y), to_px(x + sdx * L, y + sdy * L)]
            cv2.polylines(shade, [fixed_pts(pts)], False, 255, max(1, int(0.25 / r)), cv2.LINE_AA, SHIFT)
    for x, y, rad in rocks:
        u, v = to_px(x + sdx * rad * per_m * 0.6, y + sdy * rad * per_m * 0.6)
        cv2.circle(shade, fixed_pt(u, v), int(rad / r * (1 << SHIFT)), 255, -1, cv2.LINE_AA, SHIFT)
    k = max(3, int(0.3 / r) | 1)
    shade = cv2.GaussianBlur(shade, (k, k), 0)
    keep = (255 - (shade.astype(np.float32) * cfg.shadow_strength)).astype(np.uint8)
    ground = cv2.multiply(ground, cv2.merge([keep, keep, keep]), scale=1 / 255.0)
    del shade, keep
    for x, y, rad in rocks:
        poly = [to_px(px, py) for px, py in blob_polygon(rng, x, y, rad, n=9)]
        cv2.fillPoly(ground, [fixed_pts(poly)], grey_jitter(palette["rock"], rng), cv2.LINE_AA, SHIFT)
    (lx, ly) = (math.cos(math.radians(cfg.sun_azimuth_deg)), math.sin(math.radians(cfg.sun_azimuth_deg)))
    for kind, subs, h, colour in blobs:
        for sx, sy, sr in subs:
            base = jitter(colour, rng, 8)
            u, v = to_px(sx, sy)
            cv2.circle(ground, fixed_pt(u, v), int(sr / r * (1 << SHIFT)), base, -1, cv2.LINE_AA, SHIFT)
            lit = tuple(int(min(255, c * 1.25)) for c in base)
            u2, v2 = to_px(sx + lx * sr * 0.3, sy + ly * sr * 0.3)
            cv2.circle(ground, fixed_pt(u2, v2), int(sr * 0.55 / r * (1 << SHIFT)), lit, -1, cv2.LINE_AA, SHIFT)
    # Mid-frequency clumps (0.2 .. 2 m) as a luminance multiply, made at 1/2 resolution.
    h2, w2 = max(4, H // 2), max(4, W // 2)
    clump = (0.6 * fbm((h2, w2), rng, max(cfg.size_m) / 0.6, 2, gain=0.6)
             + 0.4 * fbm((h2, w2), rng, max(cfg.size_m) / 3.0, 2, gain=0.5))
    clump = np.clip(128 + 128 * 0.09 * clump, 0, 255).astype(np.uint8)
    clump = cv2.resize(clump, (W, H), interpolation=cv2.INTER_LINEAR)
    ground = cv2.multiply(ground, cv2.merge([clump, clump, clump]), scale=cfg.brightness / 128.0)
    return ground, trees


def make_detail(cfg: WorldConfig, rng) -> np.ndarray:
    """Periodic fine luminance texture: band-limited noise plus short random strokes (grass
    blades, twigs), folded so that it tiles seamlessly."""
    size, rd = cfg.detail_size_px, cfg.detail_resolution_m
    n = periodic_noise(size, rng, rd, 0.02, 0.4, beta=0.6)
    pad = int(math.ceil(0.1 / rd)) + 2
    strokes = np.zeros((2, size + 2 * pad, size + 2 * pad), np.uint8)
    count = int(size * size * (rd / 0.01) ** 2 * 0.05)
    for layer in range(2):  # 0: light strokes, 1: dark strokes
        p0 = rng.uniform(pad, size + pad, (count, 2))
        ang = rng.uniform(0, np.pi, count)
        length = rng.uniform(0.02, 0.07, count) / rd
        p1 = p0 + np.stack([np.cos(ang), np.sin(ang)], axis=1) * length[:, None]
        lines = fixed_pts(np.stack([p0, p1], axis=1).reshape(-1, 2)).reshape(-1, 2, 2)
        cv2.polylines(strokes[layer], list(lines), False, 255, 1, cv2.LINE_AA, SHIFT)
    folded = strokes[:, pad:pad + size, pad:pad + size].astype(np.float32)
    for (a, b), (c, d) in [((0, pad), (size, size + pad)), ((size + pad, size + 2 * pad), (pad, 2 * pad))]:
        folded[:, c - pad:d - pad, :] += strokes[:, a:b, pad:pad + size]
        folded[:, :, c - pad:d - pad] += strokes[:, pad:pad + size, a:b]
    folded = np.minimum(folded, 255) / 255.0
    lum = 0.5 * n / 2.0 + 0.6 * (folded[0] - folded[1])
    return np.clip(128 + 128 * cfg.detail_strength * lum, 0, 255).astype(np.uint8)
