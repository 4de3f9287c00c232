"""SSD box machinery as the TF Object Detection API does it: the `ssd_anchor_generator` grid
anchors, the Faster R-CNN box coder (scale factors 10, 10, 5, 5), sigmoid scores and greedy
per-class non-maximum suppression (own torch implementation; torchvision is not used).

Boxes inside the model are normalised [ymin, xmin, ymax, xmax] like TF; pixel boxes handed to
callers are [x0, y0, x1, y1].
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class AnchorSpec:
    """Per feature map: the (scale, aspect ratio) pairs of each box at a grid location."""
    layers: list[list[tuple[float, float]]] = field(default_factory=list)

    @property
    def per_location(self) -> list[int]:
        return [len(layer) for layer in self.layers]


def ssd_anchor_spec(num_layers: int = 6, min_scale: float = 0.2, max_scale: float = 0.95,
                    aspect_ratios=(1.0, 2.0, 0.5, 3.0, 0.3333),
                    interpolated_scale_aspect_ratio: float = 1.0,
                    reduce_boxes_in_lowest_layer: bool = True) -> AnchorSpec:
    """TF OD API `ssd_anchor_generator` (anchor_generators/multiple_grid_anchor_generator.py,
    create_ssd_anchors): linear scales from min to max over the layers, one extra box per
    location at the geometric mean of this and the next scale; the lowest layer gets only three
    boxes (0.1 @ 1:1, min_scale @ 2:1 and 1:2)."""
    if num_layers < 1:
        raise ValueError(f"num_layers must be >= 1, got {num_layers}")
    if num_layers == 1:
        scales = [min_scale]
    else:
        scales = [min_scale + (max_scale - min_scale) * i / (num_layers - 1)
                  for i in range(num_layers)]
    scales = scales + [1.0]
    layers = []
    for i in range(num_layers):
        s, s_next = scales[i], scales[i + 1]
        if i == 0 and reduce_boxes_in_lowest_layer:
            specs = [(0.1, 1.0), (s, 2.0), (s, 0.5)]
        else:
            specs = [(s, float(a)) for a in aspect_ratios]
            if interpolated_scale_aspect_ratio > 0.0:
                specs.append((math.sqrt(s * s_next), interpolated_scale_aspect_ratio))
        layers.append(specs)
    return AnchorSpec(layers)


def grid_anchors(spec: AnchorSpec, grid_sizes: list[tuple[int, int]],
                 image_hw: tuple[int, int] = (1, 1)) -> torch.Tensor:
    """All anchors, [N, 4] normalised yxyx, in the order the box predictors emit them:
    feature map, then grid row, then grid column, then box of the location (tile_anchors)."""
    if len(grid_sizes) != len(spec.layers):
        raise ValueError(f"{len(grid_sizes)} feature maps but anchors for {len(spec.layers)}")
    h_img, w_img = image_hw
    # TF normalises base anchor size by the shorter image side (square inputs: 1, 1).
    min_side = min(h_img, w_img)
    base_h, base_w = min_side / h_img, min_side / w_img
    out = []
    for (gh, gw), layer in zip(grid_sizes, spec.layers):
        scales = np.array([s for s, _ in layer], dtype=np.float32)
        ratio_sqrt = np.sqrt(np.array([a for _, a in layer], dtype=np.float32))
        heights = scales / ratio_sqrt * np.float32(base_h)
        widths = scales * ratio_sqrt * np.float32(base_w)
        stride_y, stride_x = np.float32(1.0) / np.float32(gh), np.float32(1.0) / np.float32(gw)
        yc = np.arange(gh, dtype=np.float32) * stride_y + np.float32(0.5) * stride_y
        xc = np.arange(gw, dtype=np.float32) * stride_x + np.float32(0.5) * stride_x
        yy = np.broadcast_to(yc[:, None, None], (gh, gw, len(layer)))
        xx = np.broadcast_to(xc[None, :, None], (gh, gw, len(layer)))
        hh = np.broadcast_to(heights[None, None, :], (gh, gw, len(layer)))
        ww = np.broadcast_to(widths[None, None, :], (gh, gw, len(layer)))
        a = np.stack([yy - hh / 2, xx - ww / 2, yy + hh / 2, xx + ww / 2], axis=-1)
        out.append(a.reshape(-1, 4))
    return torch.from_numpy(np.concatenate(out).astype(np.float32))


def decode_boxes(rel_codes: torch.Tensor, anchors: torch.Tensor,
                 scale_factors=(10.0, 10.0, 5.0, 5.0)) -> torch.Tensor:
    """FasterRcnnBoxCoder.decode: codes [..., 4] = (ty, tx, th, tw) against yxyx anchors."""
    ya = (anchors[..., 0] + anchors[..., 2]) / 2
    xa = (anchors[..., 1] + anchors[..., 3]) / 2
    ha = anchors[..., 2] - anchors[..., 0]
    wa = anchors[..., 3] - anchors[..., 1]
    ty = rel_codes[..., 0] / scale_factors[0]
    tx = rel_codes[..., 1] / scale_factors[1]
    th = rel_codes[..., 2] / scale_factors[2]
    tw = rel_codes[..., 3] / scale_factors[3]
    h = torch.exp(th) * ha
    w = torch.exp(tw) * wa
    yc = ty * ha + ya
    xc = tx * wa + xa
    return torch.stack([yc - h / 2, xc - w / 2, yc + h / 2, xc + w / 2], dim=-1)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU matrix of [N,4] and [M,4] boxes (either corner order; TF normalises min/max)."""
    a0 = torch.minimum(a[:, :2], a[:, 2:]); a1 = torch.maximum(a[:, :2], a[:, 2:])
    b0 = torch.minimum(b[:, :2], b[:, 2:]); b1 = torch.maximum(b[:, :2], b[:, 2:])
    area_a = (a1 - a0).prod(dim=1)
    area_b = (b1 - b0).prod(dim=1)
    lo = torch.maximum(a0[:, None, :], b0[None, :, :])
    hi = torch.minimum(a1[:, None, :], b1[None, :, :])
    inter = (hi - lo).clamp(min=0).prod(dim=2)
    union = area_a[:, None] + area_b[None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
        score_threshold: float = float("-inf"), max_output: int | None = None) -> torch.Tensor:
    """Greedy NMS like TF NonMaxSuppressionV3: candidates with score > score_threshold, highest
    first (ties: lower index first); a box is dropped when its IoU with a kept one exceeds
    iou_threshold. Returns kept indices, best first."""
    if boxes.ndim != 2 or boxes.shape[-1] != 4 or scores.shape != boxes.shape[:1]:
        raise ValueError(f"nms wants boxes [N,4] and scores [N], got {tuple(boxes.shape)} "
                         f"and {tuple(scores.shape)}")
    cand = torch.nonzero(scores > score_threshold).flatten()
    if cand.numel() == 0:
        return cand
    order = cand[torch.argsort(-scores[cand], stable=True)]
    limit = order.numel() if max_output is None else min(max_output, order.numel())
    iou = box_iou(boxes[order], boxes[order]).numpy()
    suppressed = np.zeros(order.numel(), dtype=bool)
    keep = []
    for i in range(order.numel()):
        if suppressed[i]:
            continue
        keep.append(i)
        if len(keep) >= limit:
            break
        suppressed |= iou[i] > iou_threshold
    return order[torch.as_tensor(keep, dtype=torch.long)]


def multiclass_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
                   score_threshold: float, max_per_class: int, max_total: int,
                   clip: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """TF OD API multiclass_non_max_suppression for one image: boxes [N,4] (shared by all
    classes), scores [N,C] (background already removed). NMS per class, clip to [0,1] and drop
    boxes left with no area, sort all classes together, keep max_total.
    Returns (boxes [K,4], scores [K], classes [K], 0-based)."""
    all_b, all_s, all_c = [], [], []
    for c in range(scores.shape[1]):
        idx = nms(boxes, scores[:, c], iou_threshold, score_threshold, max_per_class)
        b = boxes[idx]
        if clip:
            b = b.clamp(0.0, 1.0)
            area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
            ok = area > 0
            b, idx = b[ok], idx[ok]
        all_b.append(b)
        all_s.append(scores[idx, c])
        all_c.append(torch.full((idx.numel(),), c, dtype=torch.long))
    b = torch.cat(all_b); s = torch.cat(all_s); c = torch.cat(all_c)
    order = torch.argsort(-s, stable=True)[:max_total]
    return b[order], s[order], c[order]
