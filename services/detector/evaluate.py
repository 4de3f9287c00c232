"""Held-out evaluation of person detection on synthetic frames (`sar bench detector`).

Scenes: seeds EVAL_SEED_BASE + i on the EVAL_TERRAIN palette (services.detector.synth), never
used in training. Per frame the detector runs exactly as the service runs it (tiling from the
altitude and K). Scoring, per altitude:
- a detection is a true positive when it overlaps a not-yet-matched ground-truth person with
  IoU >= 0.5 (greedy in score order, VOC style); one overlapping a person cut by the frame edge
  (visible < synth.MIN_VISIBLE) with IoU >= 0.5 is ignored (neither TP nor FP); else it is a
  false alarm;
- precision and recall at the per-frame decision threshold `detector.frame_threshold`, chosen
  on validation scenes (VAL_SEED_BASE, same terrain, disjoint seeds) by `choose_threshold`, never
  on the held-out scenes themselves;
- recall at precision >= 0.9: the best recall along the held-out curve whose precision is >= 0.9
  (an oracle threshold on the held-out scenes: says what the model can do, not what it does);
- AP@0.5: area under the all-point interpolated precision/recall curve of all detections
  scored >= 0.05;
- false alarms per km^2: false alarms at the operating threshold / ground area imaged.
"""
from __future__ import annotations

import numpy as np
import torch

from services.detector.boxes import box_iou
from services.detector.detect import PersonDetector
from services.detector.synth import (EVAL_SEED_BASE, EVAL_TERRAIN, LabelledFrame,
                                     frame_person_px, render_frames)

AP_MIN_SCORE = 0.05


def eval_frames(n_scenes: int, altitudes=(10.0, 15.0, 20.0), per_altitude: int = 4,
                seed_base: int = EVAL_SEED_BASE, terrain: str = EVAL_TERRAIN
                ) -> dict[float, list[LabelledFrame]]:
    if n_scenes < 1 or per_altitude < 1:
        raise ValueError(f"need >= 1 scene and frame per altitude, got {n_scenes}, {per_altitude}")
    out: dict[float, list[LabelledFrame]] = {float(a): [] for a in altitudes}
    for i in range(n_scenes):
        frames = render_frames(seed_base + i, terrain, list(altitudes), per_altitude)
        for j, a in enumerate(altitudes):
            out[float(a)] += frames[j * per_altitude:(j + 1) * per_altitude]
    return out


def _centres_inside(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[len(a), len(b)]: the centre of box a[i] lies inside box b[j] (xyxy)."""
    c = (a[:, None, :2] + a[:, None, 2:]) / 2
    return ((c >= b[None, :, :2]) & (c <= b[None, :, 2:])).all(axis=2)


def _affinity(boxes: np.ndarray, gt: np.ndarray, criterion: str) -> np.ndarray:
    """[detections, persons] match strength: the IoU, or for "points" the IoU where one box's
    centre lies inside the other (else -1), so a pointing box of any IoU still matches."""
    if len(gt) == 0:
        return np.zeros((len(boxes), 0))
    b, g = np.asarray(boxes, float).reshape(-1, 4), np.asarray(gt, float).reshape(-1, 4)
    iou = box_iou(torch.as_tensor(b, dtype=torch.float32),
                  torch.as_tensor(g, dtype=torch.float32)).numpy()
    if criterion == "points":
        return np.where(_centres_inside(b, g) | _centres_inside(g, b).T, iou, -1.0)
    return iou


def match_frame(boxes: np.ndarray, scores: np.ndarray, gt: np.ndarray, ignore: np.ndarray,
                iou_threshold: float = 0.5, gt_index: np.ndarray | None = None,
                criterion: str = "iou") -> np.ndarray:
    """Per detection (in the given order): 1 = true positive, 0 = false alarm, -1 = ignored.
    `gt_index` (optional, [len(scores)] int): filled with the matched person's index (-1
    where none). criterion "iou": a match needs IoU >= iou_threshold (the benchmark's rule);
    "points": the detection's box centre lies inside the person's box or the person's centre
    inside the detection's (iou_threshold is not used): the box points the geolocation at the
    person, however loosely it bounds them."""
    if criterion not in ("iou", "points"):
        raise ValueError(f"match criterion must be 'iou' or 'points', got {criterion!r}")
    order = np.argsort(-scores, kind="stable")
    res = np.zeros(len(scores), dtype=np.int8)
    if gt_index is not None:
        gt_index[:] = -1
    if len(scores) == 0:
        return res
    if criterion == "points":
        iou_threshold = 0.0
    b = np.asarray(boxes, float).reshape(-1, 4)
    iou_gt = _affinity(b, gt, criterion)
    iou_ig = (_affinity(b, ignore, criterion).max(axis=1) if len(ignore)
              else np.full(len(b), -1.0))
    taken = np.zeros(len(gt), dtype=bool)
    for i in order:
        if len(gt):
            cand = np.where(~taken, iou_gt[i], -1.0)
            j = int(np.argmax(cand))
            if cand[j] >= iou_threshold:
                taken[j] = True
                res[i] = 1
                if gt_index is not None:
                    gt_index[i] = j
                continue
        res[i] = -1 if iou_ig[i] >= iou_threshold else 0
    return res


def average_precision(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """All-point interpolated AP (VOC 2010+) of scored detections marked tp (1) / fp (0)."""
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    t = tp[order].astype(float)
    ctp, cfp = np.cumsum(t), np.cumsum(1 - t)
    rec = ctp / n_gt
    prec = ctp / np.maximum(ctp + cfp, 1e-9)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def pr_curve(scores: np.ndarray, tp: np.ndarray, n_gt: int):
    """(thresholds, precision, recall) with each detection's score as a threshold, descending."""
    order = np.argsort(-scores, kind="stable")
    s, t = scores[order], tp[order].astype(float)
    ctp, cfp = np.cumsum(t), np.cumsum(1 - t)
    # a threshold keeps every detection scored >= it: take the last index of each tied score
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, bool)
    return s[last], (ctp / np.maximum(ctp + cfp, 1e-9))[last], (ctp / max(n_gt, 1))[last]


def recall_at_precision(scores: np.ndarray, tp: np.ndarray, n_gt: int, p_min: float) -> float:
    _, prec, rec = pr_curve(scores, tp, n_gt)
    ok = prec >= p_min
    return float(rec[ok].max()) if ok.any() else 0.0


def choose_threshold(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> dict:
    """The threshold that maximises min(precision, recall) (ties: the higher F1, then the higher
    threshold): the balanced operating point the 0.9 / 0.9 target asks for."""
    th, prec, rec = pr_curve(scores, tp, n_gt)
    if len(th) == 0:
        raise ValueError("no scored detections to choose a threshold from")
    f1 = 2 * prec * rec / np.maximum(prec + rec, 1e-9)
    i = max(range(len(th)), key=lambda k: (round(min(prec[k], rec[k]), 6), round(f1[k], 6), th[k]))
    # midway to the next lower score, so the choice does not sit on one detection's score
    lower = th[i + 1] if i + 1 < len(th) else th[i]
    return {"threshold": round(float(th[i] + lower) / 2, 3), "precision": round(float(prec[i]), 4),
            "recall": round(float(rec[i]), 4)}


def precision_gate(scores: np.ndarray, tp: np.ndarray, n_gt: int, p_min: float) -> dict:
    """The lowest score s such that, from the top of the curve down to s, precision never falls
    under p_min: a detection scored >= s is a person at least p_min of the time (the track
    confirmation's peak gate: such a track is worth the planner's close look)."""
    th, prec, rec = pr_curve(scores, tp, n_gt)
    ok = np.cumprod(prec >= p_min).astype(bool)
    if not ok.any():
        raise ValueError(f"no score keeps precision >= {p_min}")
    i = int(np.flatnonzero(ok)[-1])
    return {"score": round(float(th[i]), 3), "precision": round(float(prec[i]), 4),
            "recall": round(float(rec[i]), 4), "p_min": p_min}


def scored_detections(detector: PersonDetector, frames: list[LabelledFrame]):
    """(scores, tp, n_gt, area_m2) of all detections scored >= AP_MIN_SCORE on frames (the
    ignored ones left out)."""
    all_s, all_tp = [], []
    n_gt = 0
    area_m2 = 0.0
    for lf in frames:
        ppx = frame_person_px(lf, detector.cfg.person_width_m)
        dets = [d for d in detector.detect(lf.image_rgb, person_px=ppx) if d.score >= AP_MIN_SCORE]
        boxes = np.array([d.box_xyxy_px for d in dets], float).reshape(-1, 4)
        scores = np.array([d.score for d in dets], float)
        res = match_frame(boxes, scores, lf.boxes, lf.ignore)
        keep = res >= 0
        all_s.append(scores[keep])
        all_tp.append(res[keep])
        n_gt += len(lf.boxes)
        area_m2 += lf.footprint_m2
    s = np.concatenate(all_s) if all_s else np.zeros(0)
    tp = np.concatenate(all_tp) if all_tp else np.zeros(0, np.int8)
    return s, tp, n_gt, area_m2


def evaluate(detector: PersonDetector, frames: list[LabelledFrame], score_threshold: float
             ) -> dict:
    """Precision, recall, AP@0.5 and false alarms per km^2 of `detector` on frames. The
    detector must be built with a score threshold <= AP_MIN_SCORE so the curve is complete."""
    s, tp, n_gt, area_m2 = scored_detections(detector, frames)
    op = s >= score_threshold
    n_tp, n_fp = int(tp[op].sum()), int((1 - tp[op]).sum())
    return {"precision": round(n_tp / max(n_tp + n_fp, 1), 4) if n_tp + n_fp else 0.0,
            "recall": round(n_tp / n_gt, 4) if n_gt else float("nan"),
            "ap50": round(average_precision(s, tp, n_gt), 4),
            "recall_at_p90": round(recall_at_precision(s, tp, n_gt, 0.9), 4),
            "fa_per_km2": round(n_fp / max(area_m2 / 1e6, 1e-12), 1),
            "persons": n_gt, "frames": len(frames), "false_alarms": n_fp}


# ----------------------------------------------------------------------------- real frames

# per-altitude bands of the real-frame benchmark (flight height, m); the targets are on
# 10-40 m
ALTITUDE_BANDS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, 60.0),
                  (60.0, 1e9))
# false alarms per frame are also given per 4000 x 3000 px (a 12 MP survey camera's frame), so
# sources with small frames compare with large ones
REFERENCE_FRAME_PX = 4000 * 3000
# the tile cap on real frames: a 12 MP frame at 2 cm/px needs ~150 tiles (the service's
# detector.max_tiles is for its own camera); scoring real frames measures the network and the
# tiling, not a cap that would shrink the persons
REAL_MAX_TILES = 512


def altitude_band(alt: float | None) -> str:
    if alt is None:
        return "unknown"
    for lo, hi in ALTITUDE_BANDS:
        if lo <= alt < hi:
            return f"{lo:g}-{hi:g}" if hi < 1e9 else f">={lo:g}"
    return "unknown"


# person size bands of the real-frame benchmark: the box's short side in frame pixels (the
# service's camera sees a standing person at 15 m about 35 px wide)
SIZE_BANDS = ((0.0, 24.0), (24.0, 48.0), (48.0, 96.0), (96.0, 1e9))


def size_band(box) -> str:
    side = min(box[2] - box[0], box[3] - box[1])
    for lo, hi in SIZE_BANDS:
        if lo <= side < hi:
            return f"{lo:g}-{hi:g}px" if hi < 1e9 else f">={lo:g}px"
    return f">={SIZE_BANDS[-1][0]:g}px"


def by_person_size(results: list[dict], threshold: float) -> dict:
    """Per size band: recall (persons by their box's short side, matched at `threshold`) and
    precision (detections >= threshold by their own box's short side)."""
    out: dict = {}
    for r in results:
        f = r["frame"]
        keep = r["scores"] >= threshold
        boxes, scores = r["boxes"][keep], r["scores"][keep]
        gi = np.empty(len(scores), int)
        res = match_frame(boxes, scores, f.boxes, f.ignore, gt_index=gi)
        found = set(gi[res == 1].tolist())
        for j, b in enumerate(f.boxes):
            o = out.setdefault(size_band(b), {"persons": 0, "found": 0, "tp": 0, "fa": 0})
            o["persons"] += 1
            o["found"] += int(j in found)
        for b, m in zip(boxes, res):
            if m < 0:
                continue
            o = out.setdefault(size_band(b), {"persons": 0, "found": 0, "tp": 0, "fa": 0})
            o["tp" if m == 1 else "fa"] += 1
    order = [size_band((0, 0, lo, lo)) for lo, _ in SIZE_BANDS]
    return {k: {"persons": out[k]["persons"],
                "recall": round(out[k]["found"] / out[k]["persons"], 4) if out[k]["persons"]
                else None,
                "detections": out[k]["tp"] + out[k]["fa"],
                "precision": round(out[k]["tp"] / (out[k]["tp"] + out[k]["fa"]), 4)
                if out[k]["tp"] + out[k]["fa"] else None}
            for k in order if k in out}


def detect_real(detector: PersonDetector, frames) -> list[dict]:
    """Run the detector on real frames (services.detector.real_frame.RealFrame) as the service
    would (tiles sized from the GSD); per frame: scores, match result (1 TP / 0 FA / -1 ignored)
    and the frame's counts. The detector must have score_threshold <= AP_MIN_SCORE."""
    out = []
    for f in frames:
        img = f.load_rgb()
        dets = [d for d in detector.detect(img, person_px=f.person_px(detector.cfg.person_width_m))
                if d.score >= AP_MIN_SCORE]
        boxes = np.array([d.box_xyxy_px for d in dets], float).reshape(-1, 4)
        scores = np.array([d.score for d in dets], float)
        res = match_frame(boxes, scores, f.boxes, f.ignore)
        out.append({"frame": f, "scores": scores, "boxes": boxes, "match": res})
    return out


def real_scores(results: list[dict]):
    """(scores, tp, n_gt) of detect_real's results, the ignored detections left out: what
    the curve, AP and threshold choices take."""
    s = np.concatenate([r["scores"][r["match"] >= 0] for r in results])
    tp = np.concatenate([r["match"][r["match"] >= 0] for r in results]).astype(np.int8)
    return s, tp, sum(len(r["frame"].boxes) for r in results)


def pointing_figures(results: list[dict], threshold: float) -> dict:
    """Recall and precision at `threshold` when a detection counts as finding a person as soon
    as it points at them (match_frame's "points" criterion): what a search team sees (a box on
    the person), beside the IoU >= 0.5 figures, which also ask the box to bound the person as
    the annotators did."""
    n_tp = n_fp = n_gt = 0
    for r in results:
        f = r["frame"]
        keep = r["scores"] >= threshold
        res = match_frame(r["boxes"][keep], r["scores"][keep], f.boxes, f.ignore,
                          criterion="points")
        n_tp += int((res == 1).sum()); n_fp += int((res == 0).sum()); n_gt += len(f.boxes)
    return {"recall": round(n_tp / n_gt, 4) if n_gt else None,
            "precision": round(n_tp / (n_tp + n_fp), 4) if n_tp + n_fp else None,
            "false_alarms": n_fp}


def score_real(results: list[dict], threshold: float) -> dict:
    """Recall, precision, AP@0.5, recall at precision >= 0.8, false alarms per frame, per
    4000 x 3000 frame and per km^2 at `threshold`, over the given per-frame results; and
    `pointing`: recall / precision / false alarms when a box pointing at a person finds them
    (pointing_figures)."""
    if not results:
        return {"frames": 0, "persons": 0}
    s, tp, n_gt = real_scores(results)
    px = sum(r["frame"].width * r["frame"].height for r in results)
    area_km2 = sum(r["frame"].area_m2 for r in results) / 1e6
    op = s >= threshold
    n_tp, n_fp = int(tp[op].sum()), int((1 - tp[op]).sum())
    return {"frames": len(results), "persons": n_gt,
            "pointing": pointing_figures(results, threshold),
            "recall": round(n_tp / n_gt, 4) if n_gt else None,
            "precision": round(n_tp / (n_tp + n_fp), 4) if n_tp + n_fp else None,
            "ap50": round(average_precision(s, tp, n_gt), 4) if n_gt else None,
            "recall_at_p80": round(recall_at_precision(s, tp, n_gt, 0.8), 4) if n_gt else None,
            "false_alarms": n_fp,
            "fa_per_frame": round(n_fp / len(results), 2),
            "fa_per_12mp_frame": round(n_fp * REFERENCE_FRAME_PX / max(px, 1), 2),
            "fa_per_km2": round(n_fp / max(area_km2, 1e-12), 1)}


def evaluate_real(detector: PersonDetector, frames, threshold: float) -> dict:
    """score_real over all frames, and by altitude band, source and view; recall and precision
    by person size per source."""
    results = detect_real(detector, frames)
    return summarise_real(results, threshold)


def summarise_real(results: list[dict], threshold: float) -> dict:
    """evaluate_real's report of detect_real's results."""
    groups: dict[str, dict[str, list]] = {"altitude_band": {}, "source": {}, "view": {}}
    for r in results:
        f = r["frame"]
        groups["altitude_band"].setdefault(altitude_band(f.altitude_m), []).append(r)
        groups["source"].setdefault(f.source, []).append(r)
        groups["view"].setdefault(f.view, []).append(r)
    return {"all": score_real(results, threshold),
            **{g: {k: score_real(v, threshold) for k, v in sorted(d.items())}
               for g, d in groups.items()},
            "person_size": {k: by_person_size(v, threshold)
                            for k, v in sorted(groups["source"].items())
                            if any(len(r["frame"].boxes) for r in v)}}


def box_agreement(ref: list, other: list, threshold: float, iou_min: float = 0.5) -> dict:
    """Per-box parity of two engines on the same frames (lists of per-frame Detection lists):
    the share of `ref`'s detections >= threshold that `other` reproduces (a box of IoU >=
    iou_min, matched one to one, itself scored >= threshold), the share of `other`'s boxes
    that are new, and the score differences of the matched pairs."""
    n_ref = n_other = matched = 0
    diffs: list[float] = []
    for a, b in zip(ref, other, strict=True):
        a = [d for d in a if d.score >= threshold]
        b = [d for d in b if d.score >= threshold]
        n_ref += len(a); n_other += len(b)
        if not a or not b:
            continue
        iou = box_iou(torch.tensor([d.box_xyxy_px for d in a], dtype=torch.float32),
                      torch.tensor([d.box_xyxy_px for d in b], dtype=torch.float32)).numpy()
        taken = np.zeros(len(b), bool)
        for i in np.argsort([-d.score for d in a], kind="stable"):
            cand = np.where(~taken, iou[i], -1.0)
            j = int(np.argmax(cand))
            if cand[j] >= iou_min:
                taken[j] = True
                matched += 1
                diffs.append(abs(a[i].score - b[j].score))
    return {"ref_boxes": n_ref, "other_boxes": n_other,
            "reproduced": round(matched / n_ref, 4) if n_ref else None,
            "new": round((n_other - matched) / n_other, 4) if n_other else None,
            "score_diff_median": round(float(np.median(diffs)), 4) if diffs else None,
            "score_diff_p95": round(float(np.quantile(diffs, 0.95)), 4) if diffs else None}
