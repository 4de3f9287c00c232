"""Person detection on whole frames: tiling (or the TF graph's whole-image resize), one batched
forward for all tiles, merge across tiles on the full frame."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.detector.boxes import box_iou
from services.detector.config import DetectorConfig, target_person_px
from services.detector.model import SSD, tf_resize_bilinear
from services.detector.runtime import make_runner
from services.detector.tiling import Tile, cut_tiles, plan_tiles, tile_overlap_px


@dataclass
class Detection:
    label: str
    score: float
    box_xyxy_px: tuple[float, float, float, float]  # pixels of the original image

    def to_json(self) -> dict:
        return {"label": self.label, "score": round(float(self.score), 4),
                "box_xyxy_px": [round(float(v), 1) for v in self.box_xyxy_px]}


def merge_across_tiles(boxes: np.ndarray, scores: np.ndarray, edge_touch: np.ndarray,
                       iou_threshold: float, contain_threshold: float = 0.7) -> np.ndarray:
    """Full-frame greedy NMS over the detections of all tiles. Besides the IoU rule, a box cut
    by an inner tile border (edge_touch) is dropped when a better box covers most of it
    (intersection / its own area > contain_threshold): a half person from one tile must not
    survive next to the whole person from the neighbour."""
    if len(scores) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    b = torch.from_numpy(boxes[order].astype(np.float32))
    iou = box_iou(b, b).numpy()
    lo = np.maximum(boxes[order][:, None, :2], boxes[order][None, :, :2])
    hi = np.minimum(boxes[order][:, None, 2:], boxes[order][None, :, 2:])
    inter = np.clip(hi - lo, 0, None).prod(axis=2)
    area = np.clip(boxes[order][:, 2:] - boxes[order][:, :2], 0, None).prod(axis=1)
    cover = inter / np.maximum(area[None, :], 1e-9)  # [kept i, candidate j]: share of j inside i
    touch = edge_touch[order]
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(order[i])
        suppressed |= iou[i] > iou_threshold
        suppressed |= touch & (cover[i] > contain_threshold)
    return np.array(keep, dtype=np.int64)


class PersonDetector:
    """A loaded SSD plus the detector config; `detect(image)` gives full-frame detections."""

    def __init__(self, model: SSD, cfg: DetectorConfig | None = None,
                 backend: str | None = None):
        self.cfg = cfg or DetectorConfig()
        # torch still decodes and NMSes: on more than one thread (more than the configured
        # ones for the torch backend) its OpenMP workers spin for a core the stack needs
        backend = backend or self.cfg.backend
        torch.set_num_threads(self.cfg.threads if backend == "torch" else 1)
        self.model = model.eval()
        self.input_hw = tuple(model.spec.input_hw)
        self.target_person_px = target_person_px(self.cfg, model)
        self._mul = np.float32(model.spec.preprocess_mul)
        self._sub = np.float32(model.spec.preprocess_sub)
        self.person_label_ids = torch.tensor(
            [k for k, v in model.spec.labels.items() if v == "person"])
        # onnxruntime by default (services/detector/runtime.py says why); torch for training
        self.runner = make_runner(self.model, backend or self.cfg.backend, self.cfg.threads,
                                  self.cfg)

    @property
    def backend(self) -> str:
        return self.runner.name

    def _forward(self, batch_uint8: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        n = self.cfg.max_batch
        out = []
        for i in range(0, len(batch_uint8), n):
            out += self._forward_batch(batch_uint8[i:i + n])
        return out

    def _infer(self, x: np.ndarray) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """float32 NCHW preprocessed batch -> per image (boxes yxyx, scores, label ids)."""
        rel, logits = self.runner(x)
        return self.model.postprocess(rel, logits, tuple(x.shape[-2:]),
                                      score_threshold=self.cfg.score_threshold,
                                      iou_threshold=self.cfg.nms_iou)

    def _forward_batch(self, batch_uint8: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        # SSD.preprocess in float32 in place after one transposing copy of the bytes: the
        # same values as torch's cast + scale, ~10x cheaper on a batch of 8 tiles
        x = np.ascontiguousarray(batch_uint8.transpose(0, 3, 1, 2)).astype(np.float32)
        x *= self._mul
        x -= self._sub
        out = []
        for b, s, c in self._infer(x):
            person = torch.isin(c, self.person_label_ids)
            out.append((b[person].numpy(), s[person].numpy()))
        return out

    def detect_whole(self, image_rgb: np.ndarray) -> list[Detection]:
        """The TF graph's own path: the whole image resized (anisotropically) to 300 x 300."""
        img = _check_image(image_rgb)
        h, w = img.shape[:2]
        resized = tf_resize_bilinear(img, *self.input_hw)
        x = torch.from_numpy(resized).permute(2, 0, 1)[None]
        x = (x * self.model.spec.preprocess_mul - self.model.spec.preprocess_sub)
        (b, s, c), = self._infer(np.ascontiguousarray(x.numpy(), np.float32))
        keep = torch.isin(c, self.person_label_ids)
        dets = []
        for (y0, x0, y1, x1), sc in zip(b[keep].tolist(), s[keep].tolist()):
            dets.append(Detection("person", sc, (x0 * w, y0 * h, x1 * w, y1 * h)))
        return dets

    def plan(self, image_hw: tuple[int, int], person_px: float | None) -> list[Tile]:
        ov = tile_overlap_px(person_px, self.cfg.person_width_m, self.cfg.person_length_m,
                             self.cfg.tile_overlap_px)
        return plan_tiles(image_hw, person_px, self.input_hw, self.target_person_px, ov,
                          self.cfg.max_tiles)

    def detect_tiled(self, image_rgb: np.ndarray, person_px: float | None = None
                     ) -> list[Detection]:
        """person_px: expected body width in source pixels (from altitude and intrinsics, see
        tiling.person_width_px); None = tiles of model size at 1:1."""
        img = _check_image(image_rgb)
        scales = self.cfg.tile_scales if person_px is not None else [1.0]
        tiles = [t for k in scales for t in self.plan(
            img.shape[:2], None if person_px is None else person_px * k)]
        results = self._forward(cut_tiles(img, tiles, self.input_hw))
        h, w = img.shape[:2]
        all_b, all_s, all_t = [], [], []
        for t, (b, s) in zip(tiles, results):
            if len(s) == 0:
                continue
            px = np.stack([t.x0 + b[:, 1] * t.w, t.y0 + b[:, 0] * t.h,
                           t.x0 + b[:, 3] * t.w, t.y0 + b[:, 2] * t.h], axis=1)
            # cut by an inner tile border: touches a tile edge that is not the image edge
            eps = 2.0
            touch = (((px[:, 0] <= t.x0 + eps) & (t.x0 > 0))
                     | ((px[:, 2] >= t.x0 + t.w - eps) & (t.x0 + t.w < w))
                     | ((px[:, 1] <= t.y0 + eps) & (t.y0 > 0))
                     | ((px[:, 3] >= t.y0 + t.h - eps) & (t.y0 + t.h < h)))
            all_b.append(px); all_s.append(s); all_t.append(touch)
        if not all_s:
            return []
        boxes, scores, touch = np.concatenate(all_b), np.concatenate(all_s), np.concatenate(all_t)
        keep = merge_across_tiles(boxes, scores, touch, self.cfg.merge_iou)
        return [Detection("person", float(scores[i]), tuple(float(v) for v in boxes[i]))
                for i in keep]

    def detect(self, image_rgb: np.ndarray, person_px: float | None = None,
               tiling: bool | None = None) -> list[Detection]:
        use_tiles = self.cfg.tiling if tiling is None else tiling
        return self.detect_tiled(image_rgb, person_px) if use_tiles else self.detect_whole(image_rgb)


def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be uint8 RGB [H, W, 3], got {img.dtype} {img.shape}")
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise ValueError(f"image {img.shape[:2]} is too small")
    return img
