"""Fine-tuning the SSDLite on synthetic SAR frames (`sar detector finetune`), on the CPU.

Data: frames of domain-randomised training scenes (services.detector.synth: training seeds and
terrains only), cut into model-input tiles exactly as the service cuts them (PersonDetector.plan
with person_px from the altitude and K; the altitude is jittered by -15..+20 % so the model
tolerates scale error). Tiles holding a person are all kept; empty ones (grass, rocks, logs,
bags: the negatives that matter) with probability `empty_keep`. Altitudes are drawn from
`altitude_m` (default 7-25 m: the search flies at 15 m, inspects from 12 m, and a mission may
set either lower).

Hard negatives (`clutter_frames`): frames of person-free clutter scenes (synth.scene_world
clutter: dense bushes, rocks and distractors) are tiled the same way and scored by the model
being trained, before training; a tile is kept when its best person score reaches `mine_score`
(the bush-and-rock patterns the model mistakes for persons; Felzenszwalb et al.'s hard-negative
mining, done once up front) or, at random, with probability `empty_keep` / 3.

Model: starts from the pretrained pedestrian SSDLite; the stem and the first inverted residual
blocks up to `freeze_through` (stride 8: generic edges and textures) are frozen, and their
output is computed once per tile and cached (fp16), so each epoch runs only the trainable part.

Loss (SSD, as the TF OD API's SSD meta-architecture, with a focal classification term):
- matching: an anchor is positive for the ground-truth box of highest IoU when IoU >= 0.5, and
  every ground-truth box gets its best anchor (bipartite-style forced match, so even boxes
  smaller than the smallest anchor are learnt); negative when its best IoU < 0.4; the rest, and
  anchors overlapping persons cut by a tile edge (IoU >= 0.4 with an "ignore" box), are ignored;
- classification: sigmoid focal loss (alpha 0.25, gamma 2; Lin et al. 2017) on the person logit
  over positives and negatives: consistent with the model's sigmoid scores (the background
  logit is not used at inference and is left untouched);
- boxes: smooth-L1 (Huber, delta 1) on the Faster R-CNN box encodings (scale 10, 10, 5, 5) of
  the positives; both terms normalised by the number of positives.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from services.detector.boxes import box_iou
from services.detector.config import DetectorConfig
from services.detector.detect import PersonDetector
from services.detector.model import SSD
from services.detector.runtime import denormals_flushed
from services.detector.augment import augment_tile
from services.detector.synth import (CLUTTER_SEED_BASE, GROUND_SEED_BASE, TRAIN_SEED_BASE,
                                     TRAIN_TERRAINS,
                                     cut_examples, frame_person_px, render_frames,
                                     tile_examples)

POS_IOU = 0.5
NEG_IOU = 0.4


def encode_boxes(gt_yxyx: torch.Tensor, anchors: torch.Tensor,
                 scale=(10.0, 10.0, 5.0, 5.0)) -> torch.Tensor:
    """Inverse of boxes.decode_boxes: (ty, tx, th, tw) of gt boxes against anchors."""
    ya = (anchors[:, 0] + anchors[:, 2]) / 2; xa = (anchors[:, 1] + anchors[:, 3]) / 2
    ha = anchors[:, 2] - anchors[:, 0]; wa = anchors[:, 3] - anchors[:, 1]
    y = (gt_yxyx[:, 0] + gt_yxyx[:, 2]) / 2; x = (gt_yxyx[:, 1] + gt_yxyx[:, 3]) / 2
    h = (gt_yxyx[:, 2] - gt_yxyx[:, 0]).clamp(min=1e-4)
    w = (gt_yxyx[:, 3] - gt_yxyx[:, 1]).clamp(min=1e-4)
    return torch.stack([(y - ya) / ha * scale[0], (x - xa) / wa * scale[1],
                        torch.log(h / ha) * scale[2], torch.log(w / wa) * scale[3]], dim=1)


def match_anchors(anchors: torch.Tensor, gt: np.ndarray, ignore: np.ndarray,
                  scale=(10.0, 10.0, 5.0, 5.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """labels [A] int8 (1 person, 0 background, -1 ignored) and box targets [A,4] (valid where
    label == 1) for one tile."""
    a = anchors.shape[0]
    labels = torch.zeros(a, dtype=torch.int8)
    targets = torch.zeros(a, 4)
    if len(ignore):
        iou_ign = box_iou(torch.as_tensor(ignore, dtype=torch.float32), anchors).max(dim=0).values
        labels[iou_ign >= NEG_IOU] = -1
    if len(gt) == 0:
        return labels, targets
    g = torch.as_tensor(gt, dtype=torch.float32)
    iou = box_iou(g, anchors)                       # [G, A]
    best_iou, best_gt = iou.max(dim=0)
    labels[(best_iou >= NEG_IOU) & (best_iou < POS_IOU)] = -1
    pos = best_iou >= POS_IOU
    forced = iou.argmax(dim=1)                      # every gt keeps its best anchor
    best_gt[forced] = torch.arange(len(g))
    pos[forced] = True
    labels[pos] = 1
    targets[pos] = encode_boxes(g[best_gt[pos]], anchors[pos], scale)
    return labels, targets


def ssd_loss(rel: torch.Tensor, logits: torch.Tensor, labels: torch.Tensor,
             targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """(classification, box) losses of a batch; rel/logits from SSD.forward, labels [N,A]
    (1/0/-1), targets [N,A,4]."""
    person = logits[..., 1]
    valid = labels >= 0
    y = (labels == 1).float()
    n_pos = y.sum().clamp(min=1.0)
    ce = F.binary_cross_entropy_with_logits(person, y, reduction="none")
    p = torch.sigmoid(person)
    p_t = p * y + (1 - p) * (1 - y)
    a_t = alpha * y + (1 - alpha) * (1 - y)
    focal = a_t * (1 - p_t) ** gamma * ce
    cls = (focal * valid).sum() / n_pos
    pos = labels == 1
    box = F.smooth_l1_loss(rel[pos], targets[pos].float(), beta=1.0, reduction="sum") / n_pos
    return cls, box


# ----------------------------------------------------------------------------- the model split

def split_point(model: SSD, freeze_through: str) -> int:
    names = list(model.features.keys())
    if freeze_through not in names:
        raise ValueError(f"freeze_through {freeze_through!r} is not a block of the model "
                         f"(blocks: {', '.join(names)})")
    k = names.index(freeze_through) + 1
    tapped = {b for b, _ in model.spec.taps}
    if tapped & set(names[:k]):
        raise ValueError(f"freeze_through {freeze_through!r} freezes a block that feeds a box "
                         "predictor")
    return k


def run_prefix(model: SSD, x: torch.Tensor, k: int) -> torch.Tensor:
    for name in list(model.features.keys())[:k]:
        x, _ = model.features[name](x)
    return x


def run_suffix(model: SSD, x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """SSD.forward from block k on (same taps and predictors)."""
    return model(x, start=k)


# ----------------------------------------------------------------------------- data

@dataclass
class TileSet:
    features: torch.Tensor  # [N, C, h, w] fp16 frozen-prefix output
    labels: torch.Tensor    # [N, A] int8
    targets: torch.Tensor   # [N, A, 4] fp16
    n_persons: int
    n_frames: int
    n_hard_negatives: int = 0
    n_real_tiles: int = 0
    n_real_persons: int = 0


def build_tiles(model: SSD, det_cfg: DetectorConfig, n_frames: int, k: int, seed: int = 0,
                frames_per_scene: int = 8, empty_keep: float = 0.3,
                altitude_m: tuple[float, float] = (7.0, 25.0), clutter_frames: int = 0,
                mine_score: float = 0.1, augment_p: float = 0.0, real_frames=(),
                real_repeat: int = 1, ground_frames: int = 0, mine_real_empty: bool = False,
                log=print) -> TileSet:
    """Render n_frames training frames (and clutter_frames hard-negative frames), tile them as
    the service does, match anchors, and cache the frozen prefix's features. `augment_p`: each
    photometric / sensor transform of services.detector.augment is applied to a tile with this
    probability. `real_frames` (real_frame.RealFrame, the real *train* split): labelled ones are
    tiled from their GSD the same way, each `real_repeat` times with its own scale jitter and
    augmentation; person-free ones (a `negatives` source) are mined for hard negatives, and
    `ground_frames` more training frames are rendered over crops of them (synth.render_frames
    `real_ground`: the scenes' persons and clutter on real ground, at its GSD).
    `mine_real_empty`: a labelled real frame's person-free tiles are mined (kept when the
    current model scores a person >= mine_score, the rest with probability empty_keep) rather
    than kept at random only: the real ground beside real persons is where the false alarms
    on real frames are."""
    detector = PersonDetector(model, det_cfg, backend="torch")  # weights change in training
    anchors = model.anchors(tuple(model.spec.input_hw))
    rng = np.random.default_rng([seed, 21])
    feats, labels, targets = [], [], []
    n_persons = 0
    done = 0
    scene = 0
    t0 = time.monotonic()
    batch_imgs: list[np.ndarray] = []

    def add(ex) -> int:
        lab, tgt = match_anchors(anchors, ex.boxes, ex.ignore, model.spec.box_scale)
        labels.append(lab); targets.append(tgt.half())
        batch_imgs.append(augment_tile(ex.image, rng, augment_p) if augment_p > 0 else ex.image)
        if len(batch_imgs) == 32:
            flush()
        return len(ex.boxes)

    n_mined_real = 0

    def add_frame(image, boxes, ignore, person_px, mine: bool = False) -> tuple[int, int]:
        """One labelled frame tiled as the service tiles it (scale jittered): tiles with a
        person all kept, empty ones with probability empty_keep (or mined, `mine`); (tiles,
        persons) added."""
        nonlocal n_mined_real
        tiles = detector.plan(image.shape[:2], person_px * rng.uniform(0.85, 1.2))
        n_t = n_p = 0
        empties = []
        for ex in cut_examples(image, boxes, ignore, tiles, detector.input_hw):
            if len(ex.boxes) == 0 and len(ex.ignore) == 0 and mine:
                empties.append(augment_tile(ex.image, rng, augment_p) if augment_p > 0
                               else ex.image)
                continue
            if len(ex.boxes) == 0 and rng.uniform() > empty_keep:
                continue
            n_p += add(ex)
            n_t += 1
        if empties:
            flush()  # _keep_hard appends features and labels together: none may be pending
            kept, _ = _keep_hard(model, k, len(anchors), empties, mine_score, empty_keep, rng,
                                 feats, labels, targets)
            n_t += kept
            n_mined_real += kept
        return n_t, n_p

    def flush():
        if not batch_imgs:
            return
        x = model.preprocess(torch.from_numpy(np.stack(batch_imgs)))
        with torch.inference_mode():
            feats.append(run_prefix(model, x.contiguous(memory_format=torch.channels_last),
                                    k).half().contiguous())
        batch_imgs.clear()

    while done < n_frames:
        s = TRAIN_SEED_BASE + seed * 10_000 + scene
        terrain = TRAIN_TERRAINS[scene % len(TRAIN_TERRAINS)]
        scene += 1
        per = min(frames_per_scene, n_frames - done)
        frames = render_frames(s, terrain, [tuple(altitude_m)], per, randomise=True)
        for lf in frames:
            n_persons += add_frame(lf.image_rgb, lf.boxes, lf.ignore,
                                   frame_person_px(lf, det_cfg.person_width_m))[1]
        done += len(frames)
        if scene % 10 == 0:
            log(f"  {done}/{n_frames} frames, {len(labels)} tiles, {n_persons} persons "
                f"({time.monotonic() - t0:.0f} s)")
    n_real = n_real_persons = 0
    labelled = [f for f in real_frames if f.kind == "labelled"]
    negatives = [f for f in real_frames if f.kind == "negatives"]
    for rep in range(real_repeat if labelled else 0):
        for f in labelled:
            n_t, n_p = add_frame(f.load_rgb(), f.boxes, f.ignore,
                                 f.person_px(det_cfg.person_width_m), mine=mine_real_empty)
            n_persons += n_p; n_real_persons += n_p; n_real += n_t
        log(f"  real frames, pass {rep + 1}/{real_repeat}: {n_real} tiles, "
            f"{n_real_persons} persons ({time.monotonic() - t0:.0f} s)")
    flush()
    if ground_frames > 0:
        if not negatives:
            raise ValueError("ground_frames needs real person-free frames (a negatives source)")
        done_g = scene_g = 0
        while done_g < ground_frames:
            s = GROUND_SEED_BASE + seed * 10_000 + scene_g
            per = min(frames_per_scene, ground_frames - done_g)
            for lf in render_frames(s, TRAIN_TERRAINS[scene_g % len(TRAIN_TERRAINS)],
                                    [tuple(altitude_m)], per, randomise=True,
                                    real_ground=negatives):
                n_persons += add_frame(lf.image_rgb, lf.boxes, lf.ignore,
                                       frame_person_px(lf, det_cfg.person_width_m))[1]
            scene_g += 1
            done_g += per
        log(f"  {ground_frames} frames over real ground ({time.monotonic() - t0:.0f} s)")
        flush()
    n_mined = n_mined_real
    if mine_real_empty and labelled:
        log(f"real frames' person-free tiles: {n_mined_real} kept (scored >= {mine_score} or "
            f"at random {empty_keep})")
    if negatives:
        n_mined += _mine_real_negatives(model, detector, det_cfg, len(anchors), k, negatives,
                                        empty_keep, mine_score, rng, feats, labels, targets,
                                        log, augment_p)
    if clutter_frames > 0:
        n_mined += _mine_clutter(model, detector, det_cfg, len(anchors), k, seed, clutter_frames,
                                frames_per_scene, empty_keep, altitude_m, mine_score, rng,
                                feats, labels, targets, log, augment_p)
    if not labels:
        raise ValueError(f"no training tiles from {done} frames and {clutter_frames} clutter "
                         "frames: render more frames or raise empty_keep / lower mine_score")
    return TileSet(torch.cat(feats), torch.stack(labels), torch.stack(targets), n_persons,
                   done, n_mined, n_real, n_real_persons)


def _keep_hard(model, k, n_anchors, imgs, mine_score, rand_keep, rng, feats, labels, targets
               ) -> tuple[int, list[float]]:
    """Person-free tiles the current model scores >= mine_score (or at random, rand_keep)
    appended as all-background tiles; returns (kept, every tile's best score)."""
    kept = 0
    scores: list[float] = []
    for i in range(0, len(imgs), 32):
        x = model.preprocess(torch.from_numpy(np.stack(imgs[i:i + 32])))
        with torch.inference_mode():
            f = run_prefix(model, x.contiguous(memory_format=torch.channels_last), k)
            _, logits = run_suffix(model, f, k)
        score = torch.sigmoid(logits[..., 1]).amax(dim=1)
        keep = (score >= mine_score) | torch.from_numpy(rng.uniform(size=len(score)) < rand_keep)
        scores += [float(v) for v in score]
        if keep.any():
            n_keep = int(keep.sum())
            feats.append(f[keep].half().contiguous())
            # no person in these tiles: every anchor is background
            labels += [torch.zeros(n_anchors, dtype=torch.int8)] * n_keep
            targets += [torch.zeros(n_anchors, 4, dtype=torch.float16)] * n_keep
            kept += n_keep
    return kept, scores


def _quantiles_note(scores: list[float]) -> str:
    q = np.quantile(scores, [0.5, 0.9, 0.99]) if scores else [0, 0, 0]
    return f"best-score quantiles 50/90/99 % {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}"


def _mine_clutter(model, detector, det_cfg, n_anchors, k, seed, n_frames, frames_per_scene,
                  empty_keep, altitude_m, mine_score, rng, feats, labels, targets, log,
                  augment_p=0.0) -> int:
    """Hard negatives: clutter-scene tiles the current model scores >= mine_score (appended
    to feats/labels/targets as all-background tiles); returns how many were kept."""
    t0 = time.monotonic()
    kept = seen = done = scene = 0
    best_scores: list[float] = []
    while done < n_frames:
        s = CLUTTER_SEED_BASE + seed * 10_000 + scene
        terrain = TRAIN_TERRAINS[scene % len(TRAIN_TERRAINS)]
        scene += 1
        per = min(frames_per_scene, n_frames - done)
        imgs = []
        for lf in render_frames(s, terrain, [tuple(altitude_m)], per, randomise=True,
                                clutter=True):
            ppx = frame_person_px(lf, det_cfg.person_width_m) * rng.uniform(0.85, 1.2)
            imgs += [augment_tile(ex.image, rng, augment_p) if augment_p > 0 else ex.image
                     for ex in tile_examples(lf, detector.plan(lf.image_rgb.shape[:2], ppx),
                                             detector.input_hw)]
        done += per
        n, sc = _keep_hard(model, k, n_anchors, imgs, mine_score, empty_keep / 3, rng, feats,
                           labels, targets)
        kept += n; seen += len(sc); best_scores += sc
        if scene % 5 == 0:
            log(f"  clutter: {done}/{n_frames} frames, {kept} of {seen} tiles kept "
                f"({time.monotonic() - t0:.0f} s)")
    log(f"clutter: {kept} hard-negative tiles of {seen} ({_quantiles_note(best_scores)}) in "
        f"{time.monotonic() - t0:.0f} s")
    return kept


def _mine_real_negatives(model, detector, det_cfg, n_anchors, k, frames, empty_keep,
                         mine_score, rng, feats, labels, targets, log, augment_p=0.0) -> int:
    """Hard negatives from real person-free frames (a `negatives` source: real rocks, bushes,
    logs and ground at their real sharpness), tiled from their GSD, mined as the clutter
    scenes are."""
    t0 = time.monotonic()
    kept = 0
    best_scores: list[float] = []
    for f in frames:
        img = f.load_rgb()
        tiles = detector.plan(img.shape[:2], f.person_px(det_cfg.person_width_m)
                              * rng.uniform(0.85, 1.2))
        imgs = [augment_tile(ex.image, rng, augment_p) if augment_p > 0 else ex.image
                for ex in cut_examples(img, f.boxes, f.ignore, tiles, detector.input_hw)]
        n, sc = _keep_hard(model, k, n_anchors, imgs, mine_score, empty_keep / 3, rng, feats,
                           labels, targets)
        kept += n; best_scores += sc
    log(f"real negatives: {kept} hard-negative tiles of {len(best_scores)} from {len(frames)} "
        f"frames ({_quantiles_note(best_scores)}) in {time.monotonic() - t0:.0f} s")
    return kept


# ----------------------------------------------------------------------------- training

def finetune(model: SSD, det_cfg: DetectorConfig, n_frames: int = 400, epochs: int = 6,
             batch: int = 16, lr: float = 3e-4, freeze_through: str = "expanded_conv_5",
             seed: int = 0, altitude_m: tuple[float, float] = (7.0, 25.0),
             clutter_frames: int = 0, mine_score: float = 0.1, augment_p: float = 0.0,
             real_frames=(), real_repeat: int = 1, ground_frames: int = 0,
             mine_real_empty: bool = False, log=print) -> dict:
    """Fine-tune `model` in place; returns a summary (counts, losses, seconds)."""
    with denormals_flushed():
        return _finetune(model, det_cfg, n_frames, epochs, batch, lr, freeze_through, seed,
                         altitude_m, clutter_frames, mine_score, augment_p, real_frames,
                         real_repeat, ground_frames, mine_real_empty, log)


def _finetune(model, det_cfg, n_frames, epochs, batch, lr, freeze_through, seed, altitude_m,
              clutter_frames, mine_score, augment_p, real_frames, real_repeat, ground_frames,
              mine_real_empty, log) -> dict:
    if n_frames < 1 or epochs < 1 or batch < 1:
        raise ValueError(f"finetune needs frames, epochs and batch >= 1, got {n_frames}, "
                         f"{epochs}, {batch}")
    if not (0 < altitude_m[0] <= altitude_m[1]) or clutter_frames < 0:
        raise ValueError(f"finetune needs 0 < altitude min <= max and clutter frames >= 0, got "
                         f"{altitude_m}, {clutter_frames}")
    torch.manual_seed(seed)
    torch.set_num_threads(det_cfg.threads)
    t0 = time.monotonic()
    model.eval()
    k = split_point(model, freeze_through)
    log(f"rendering {n_frames} training frames (seeds from {TRAIN_SEED_BASE + seed * 10_000}, "
        f"terrains {', '.join(TRAIN_TERRAINS)})")
    if any(f.split != "train" for f in real_frames):
        raise ValueError("finetune trains on the real *train* split only: a test frame was given")
    data = build_tiles(model, det_cfg, n_frames, k, seed=seed, altitude_m=altitude_m,
                       clutter_frames=clutter_frames, mine_score=mine_score,
                       augment_p=augment_p, real_frames=real_frames, real_repeat=real_repeat,
                       ground_frames=ground_frames, mine_real_empty=mine_real_empty, log=log)
    t_data = time.monotonic() - t0
    n = len(data.labels)
    log(f"{n} tiles ({data.n_persons} persons, {data.n_hard_negatives} hard negatives) from "
        f"{data.n_frames} + {clutter_frames} frames in {t_data:.0f} s")
    names = list(model.features.keys())
    params = []
    for i, name in enumerate(names):
        for p in model.features[name].parameters():
            p.requires_grad_(i >= k)
            if i >= k:
                params.append(p)
    params += list(model.box_predictors.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    steps = epochs * math.ceil(n / batch)
    warm = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: min(1.0, (i + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(i, steps) / steps)))
    model.train()
    gen = torch.Generator().manual_seed(seed)
    history = []
    for ep in range(epochs):
        order = torch.randperm(n, generator=gen)
        tot_c = tot_b = 0.0
        nb = 0
        te = time.monotonic()
        for i in range(0, n, batch):
            idx = order[i:i + batch]
            x = data.features[idx].float().contiguous(memory_format=torch.channels_last)
            rel, logits = run_suffix(model, x, k)
            cls, box = ssd_loss(rel, logits, data.labels[idx], data.targets[idx])
            loss = cls + box
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            opt.step(); sched.step()
            tot_c += float(cls.detach()); tot_b += float(box.detach()); nb += 1
        history.append({"epoch": ep + 1, "cls": round(tot_c / nb, 4), "box": round(tot_b / nb, 4),
                        "s": round(time.monotonic() - te, 1)})
        log(f"epoch {ep + 1}/{epochs}: cls {tot_c / nb:.4f} box {tot_b / nb:.4f} "
            f"({time.monotonic() - te:.0f} s)")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return {"frames": data.n_frames, "tiles": n, "persons": data.n_persons,
            "altitude_m": list(altitude_m), "clutter_frames": clutter_frames,
            "mine_score": mine_score, "hard_negatives": data.n_hard_negatives,
            "augment_p": augment_p, "real_tiles": data.n_real_tiles,
            "real_persons": data.n_real_persons, "real_repeat": real_repeat,
            "ground_frames": ground_frames, "mine_real_empty": mine_real_empty, "epochs": epochs,
            "batch": batch, "lr": lr, "freeze_through": freeze_through, "seed": seed,
            "data_s": round(t_data, 1), "total_s": round(time.monotonic() - t0, 1),
            "history": history}
