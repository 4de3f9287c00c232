"""Altitude-aware tiling: cut a frame into tiles whose resize to the model input (300 x 300)
makes a person at least `target_person_px` wide.

Why: at 15 m a 0.5 m wide person is 0.5 * fx / 15 = 35 px wide in a 1280 px Pi-camera frame,
and only 8 px once the whole frame is squeezed into 300 px; SSD's smallest anchors (0.1 of the
input = 30 px) never fire on that. A tile of T source pixels resized to 300 scales a person of
w px to w * 300 / T, so T = 300 * w / target.

Neighbouring tiles overlap by at least a person's length (default 1.8 m) so that every person
lies whole inside some tile; duplicates across tiles are merged by NMS on the full frame
(services.detector.detect).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tile:
    x0: int
    y0: int
    w: int
    h: int

    @property
    def box_xyxy(self) -> tuple[int, int, int, int]:
        return self.x0, self.y0, self.x0 + self.w, self.y0 + self.h


def person_width_px(fx_px: float, range_m: float, width_m: float = 0.5) -> float:
    """Image width of a body of width_m seen at range_m by a pinhole of focal length fx_px."""
    if fx_px <= 0 or range_m <= 0 or width_m <= 0:
        raise ValueError(f"person_width_px needs positive fx, range and width, got "
                         f"{fx_px}, {range_m}, {width_m}")
    return fx_px * width_m / range_m


def ground_range_m(altitude_m: float, off_nadir_rad: float = 0.0) -> float:
    """Distance along the optical axis to flat ground from a camera altitude_m above it whose
    axis is off_nadir_rad from straight down (the centre of the frame; sizes the tiles)."""
    if altitude_m <= 0:
        raise ValueError(f"altitude must be > 0 m, got {altitude_m}")
    c = math.cos(off_nadir_rad)
    if c < 0.05:
        raise ValueError(f"optical axis {math.degrees(off_nadir_rad):.1f} deg off nadir does "
                         "not meet the ground near the frame centre")
    return altitude_m / c


def _starts(length: int, tile: int, overlap: int) -> list[int]:
    if tile >= length:
        return [0]
    step = max(tile - overlap, 1)
    n = math.ceil((length - tile) / step) + 1
    # spread evenly so the first tile starts at 0 and the last ends at the border
    return [round(i * (length - tile) / (n - 1)) for i in range(n)]


def plan_tiles(image_hw: tuple[int, int], person_px: float | None, model_hw=(300, 300),
               target_px: float = 30.0, overlap_px: int = 32, max_tiles: int = 64
               ) -> list[Tile]:
    """Tiles covering the frame. person_px = expected body width in source pixels (None: tiles
    of model size, 1:1). The tile side never exceeds the frame; when the cap `max_tiles` would
    be exceeded, tiles grow (persons get smaller than target_px) rather than being skipped."""
    h, w = image_hw
    if h < 1 or w < 1:
        raise ValueError(f"image size {image_hw} is empty")
    mh, mw = model_hw
    if person_px is None:
        side = float(min(mh, mw))
    else:
        if person_px <= 0:
            raise ValueError(f"person_px must be > 0, got {person_px}")
        side = min(mh, mw) * person_px / target_px
    side = max(side, 16.0)
    while True:
        tw, th = min(int(round(side)), w), min(int(round(side)), h)
        ov = min(overlap_px, tw // 2, th // 2)
        xs, ys = _starts(w, tw, ov), _starts(h, th, ov)
        if len(xs) * len(ys) <= max_tiles or (tw == w and th == h):
            return [Tile(x, y, tw, th) for y in ys for x in xs]
        side *= 1.1


def tile_overlap_px(person_px: float | None, person_width_m: float, person_length_m: float,
                    min_overlap_px: int) -> int:
    """Overlap = a person's length in source pixels (a lying person must fit whole in a tile)."""
    if person_px is None:
        return min_overlap_px
    return max(min_overlap_px, int(math.ceil(person_px * person_length_m / person_width_m)))


def cut_tiles(image: np.ndarray, tiles: list[Tile], model_hw=(300, 300)) -> np.ndarray:
    """uint8 [N, mh, mw, 3] batch of the tiles resized to the model input."""
    import cv2
    mh, mw = model_hw
    out = np.empty((len(tiles), mh, mw, 3), dtype=np.uint8)
    for i, t in enumerate(tiles):
        crop = image[t.y0:t.y0 + t.h, t.x0:t.x0 + t.w]
        if crop.shape[:2] == (mh, mw):
            out[i] = crop
        else:
            shrink = t.w > mw or t.h > mh
            out[i] = cv2.resize(crop, (mw, mh),
                                interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out
