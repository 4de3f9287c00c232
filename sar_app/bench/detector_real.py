"""`sar bench detector-real`: person detection on real aerial frames with person boxes.

Data: `data/real_aerial/` (the sources shipped with the project, each with its source,
licence and split rule in its `source.toml`; data/real_aerial/README.md), and beside them each
`--data DIR`: a team's own folder (VOC / YOLO / COCO / VisDrone / LabelMe labels,
services/detector/datasets.py) or a clone of the ICG Semantic Drone Dataset mirror, read in
place (`--only-data` drops the shipped sources). By default only the *test* part is scored
(services/detector/splits.py): nothing is tuned on it. `--val-threshold` also chooses, per
source with persons, the threshold on that source's *val* part (max of min(precision, recall),
evaluate.choose_threshold) and scores the test part at it too.

Beside the real figures: the HERIDAL frame in ../shared/data/heridal (a named case, when that
folder is present: is its person found, how many false alarms above the threshold) and the
synthetic held-out scenes at 15 m, so real and synthetic are read side by side.

Tiles are sized from each frame's GSD as the service sizes them from altitude and intrinsics.
The tile cap is raised to evaluate.REAL_MAX_TILES (it says why).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from sar_app.bench.harness import progress, register
from sar_app.commands.detector import detector_cfg

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = REPO_ROOT / "data" / "real_aerial"
HERIDAL_DIR = REPO_ROOT.parent / "shared" / "data" / "heridal"
# ../shared/data/heridal/README.md: one person lying down, marked by hand; about 40 m. GSD:
# 40 m under a 94 deg horizontal field of view over 4000 px (a DJI Phantom 4 class camera,
# the kind HERIDAL was taken with): an assumption, stated as one, never fitted to the box.
HERIDAL_CASE = {"file": "heridal_test_MED_0004.jpg", "box": (3345, 285, 3425, 340),
                "altitude_m": 40.0, "gsd_cm": 2.14}


def heridal_case(detector, threshold: float, folder: Path = HERIDAL_DIR) -> dict | None:
    """The named HERIDAL frame: found (a detection >= threshold with IoU >= 0.5 on the person),
    its best matching score, and the false alarms >= threshold in the frame."""
    import numpy as np
    from services.detector.label_formats import image_size
    from services.detector.real_frame import RealFrame
    from services.detector.evaluate import detect_real
    p = folder / HERIDAL_CASE["file"]
    if not p.exists():
        return None
    w, h = image_size(p)
    f = RealFrame("heridal", p.name, p, np.array([HERIDAL_CASE["box"]], float),
                  np.zeros((0, 4)), w, h, HERIDAL_CASE["gsd_cm"] / 100.0,
                  HERIDAL_CASE["altitude_m"], "nadir", "rock", "test")
    r, = detect_real(detector, [f])
    above = r["scores"] >= threshold
    tp = (r["match"] == 1) & above
    best = r["scores"][r["match"] == 1]
    return {"file": str(p), "found": bool(tp.any()),
            "best_person_score": round(float(best.max()), 3) if len(best) else None,
            "false_alarms": int(((r["match"] == 0) & above).sum()),
            "detections_above_threshold": int(above.sum()), "frame_wh": [w, h],
            "gsd_cm": HERIDAL_CASE["gsd_cm"], "altitude_m": HERIDAL_CASE["altitude_m"]}


def _parity(model, cfg, frames, threshold: float) -> dict:
    """Box-by-box agreement of the int8 engine with the float graph on the scored frames."""
    from services.detector.detect import Detection, PersonDetector
    from services.detector.evaluate import box_agreement, detect_real

    def dets(backend):
        return [[Detection("person", float(s), tuple(b)) for s, b in zip(r["scores"], r["boxes"])]
                for r in detect_real(PersonDetector(model, cfg, backend=backend), frames)]
    return box_agreement(dets("onnxruntime"), dets("onnxruntime-int8"), threshold)


def _val_thresholds(det, val_frames, test_results, scored_split: str = "test") -> dict:
    """Per source with persons in its val part: the threshold chosen there, the val figures at
    it, and the test part scored at it (the test part decides nothing). With --split val (a
    choice among candidates, made on val alone) only the val figures."""
    from services.detector.evaluate import (choose_threshold, detect_real, real_scores,
                                            score_real, by_person_size)
    out = {}
    for src in sorted({f.source for f in val_frames}):
        vf = [f for f in val_frames if f.source == src]
        if not any(len(f.boxes) for f in vf):
            continue
        vr = detect_real(det, vf)
        try:
            ch = choose_threshold(*real_scores(vr))
        except ValueError as exc:
            out[src] = {"error": str(exc)}
            continue
        out[src] = {"threshold": ch["threshold"], "val": score_real(vr, ch["threshold"])}
        if scored_split == "val":
            continue
        test = [r for r in test_results if r["frame"].source == src]
        out[src].update({"test": score_real(test, ch["threshold"]),
                         "test_person_size": by_person_size(test, ch["threshold"])})
    return out


def run_detector_real(args, cfg) -> dict:
    from services.detector.datasets import load_sources, summary
    from services.detector.ensemble import open_detector
    from services.detector.evaluate import (AP_MIN_SCORE, REAL_MAX_TILES, detect_real,
                                            eval_frames, evaluate, summarise_real)
    from services.detector.manifest import seen_in_training
    from services.detector.weights import resolve_weights
    cfg = detector_cfg(cfg, bench=True)
    log = progress(args)
    roots = [] if args.only_data and args.data else [DEFAULT_DATA]
    roots += [Path(d) for d in args.data or ()]
    # each folder once, however it was named (data/real_aerial again would count it twice)
    named: set = set()
    roots = [r for r in roots if not (r.resolve() in named or named.add(r.resolve()))]
    split = None if args.split == "all" else args.split
    t0 = time.monotonic()

    def load(part):
        out = []
        for root in roots:
            user = root != DEFAULT_DATA
            out += load_sources(root, gsd_cm=args.gsd_cm if user else None,
                                altitude_m=args.altitude if user else None,
                                fmt=args.format if user else None, split=part)
        return out
    frames = load(split)
    if not frames:
        raise RuntimeError(f"no {args.split} frames under {', '.join(map(str, roots))}")
    val = load("val") if args.val_threshold else []
    log(f"{len(frames)} frames, {sum(len(f.boxes) for f in frames)} persons from "
        f"{', '.join(map(str, roots))}")
    eval_cfg = cfg.model_copy(update={"score_threshold": min(AP_MIN_SCORE, cfg.score_threshold),
                                      "max_tiles": max(cfg.max_tiles, REAL_MAX_TILES)})
    threshold = cfg.frame_threshold if args.threshold is None else args.threshold
    out = {"data": [str(r) for r in roots], "split": args.split, "threshold": threshold,
           "backend": cfg.backend, "sets": summary(frames), "weights": {}}
    sim = eval_frames(args.sim_scenes, [15.0], 4)[15.0] if args.sim_scenes > 0 else []
    for name in args.weights:
        path = resolve_weights(name, cfg.cache_dir, cfg.finetuned_path)
        det = open_detector(name, eval_cfg)
        # a frame these weights (any member of an ensemble) were trained on, at any stage of
        # their manifest, or one beside such a frame in its group, is never scored for them,
        # whatever part its source's rule now puts it in
        seen = {id(f) for f in seen_in_training(frames + val, path)}
        mine = [f for f in frames if id(f) not in seen]
        mine_val = [f for f in val if id(f) not in seen]
        t_detect = time.monotonic()
        results = detect_real(det, mine)
        t_detect = time.monotonic() - t_detect
        row = {"real": summarise_real(results, threshold),
               # the cost beside the figures: an ensemble pays one detector's time per member
               "detect_s_per_frame": round(t_detect / max(len(mine), 1), 3),
               "members": len(getattr(det, "members", [det])),
               "left_out_trained_on": {src: n for src in sorted({f.source for f in frames})
                                       if (n := sum(1 for f in frames if f.source == src)
                                           - sum(1 for f in mine if f.source == src))}}
        if val:
            row["val_threshold"] = _val_thresholds(det, mine_val, results, args.split)
        if name == cfg.weights and det.backend == "onnxruntime-int8" and not args.no_parity \
                and hasattr(det, "model"):
            row["int8_vs_float"] = _parity(det.model, eval_cfg, mine, threshold)
        if not args.no_heridal:
            row["heridal"] = heridal_case(det, threshold,
                                          Path(args.heridal) if args.heridal else HERIDAL_DIR)
        if sim:
            r = evaluate(det, sim, threshold)
            row["sim_15m"] = {k: r[k] for k in ("precision", "recall", "ap50", "fa_per_km2",
                                                 "persons", "frames")}
        out["weights"][name] = row
        log(f"{name}: {json.dumps(row['real']['all'])}")
    out["wall_s"] = round(time.monotonic() - t0, 1)
    return out


def _score_line(label: str, r: dict | None) -> str:
    """One score_real figure set as a line (a part with no frames: said so)."""
    def num(k, fmt=".3f"):
        return "-" if r.get(k) is None else format(r[k], fmt)

    if not r or not r.get("frames"):
        return f"  {label}: no frames"
    return (f"  {label}: {r['frames']} frames, {r['persons']} persons: recall {num('recall')}, "
            f"precision {num('precision')}, AP@0.5 {num('ap50')}, false alarms per frame "
            f"{num('fa_per_frame', '.2f')} ({num('fa_per_km2', '.1f')} per km^2)"
            + (f"; boxes pointing at a person: recall {pt['recall']}, precision "
               f"{pt['precision']}" if (pt := r.get("pointing")) else ""))


def format_detector_real(fig: dict) -> str:
    lines = [f"{', '.join(fig['data'])}: split {fig['split']}, threshold {fig['threshold']}, "
             f"backend {fig['backend']}"]
    for name, row in fig["weights"].items():
        real = row["real"]
        lines += [f"{name}:" + (f" {row['members']} members," if row.get("members", 1) > 1
                                else "")
                  + (f" {row['detect_s_per_frame']} s per frame" if "detect_s_per_frame" in row
                     else ""), _score_line("all", real["all"])]
        lines += [_score_line(f"{group} {k}", r) for group in ("source", "altitude_band", "view")
                  for k, r in real.get(group, {}).items()]
        for src, bands in real.get("person_size", {}).items():
            lines.append(f"  recall by person size, {src}: " + ", ".join(
                f"{band} {b['recall']}" for band, b in bands.items()))
        for src, v in row.get("val_threshold", {}).items():
            part = "test" if "test" in v else "val"
            lines.append(f"  {src}: {v['error']}" if "error" in v else _score_line(
                f"{src} {part} at its val threshold {v['threshold']}", v[part]))
        if row.get("left_out_trained_on"):
            lines.append(f"  left out (trained on): {row['left_out_trained_on']}")
        if row.get("int8_vs_float"):
            p = row["int8_vs_float"]
            lines.append(f"  int8 against float: {p['ref_boxes']} float boxes, share "
                         f"reproduced {p['reproduced']}, share new {p['new']}")
        if "heridal" in row:
            h = row["heridal"]
            lines.append("  HERIDAL frame: not present" if h is None else
                         f"  HERIDAL frame: {'found' if h['found'] else 'not found'} (best "
                         f"{h['best_person_score']}), {h['false_alarms']} false alarm(s)")
        if "sim_15m" in row:
            r = row["sim_15m"]
            lines.append(f"  synthetic at 15 m: precision {r['precision']}, recall "
                         f"{r['recall']}, AP@0.5 {r['ap50']} ({r['persons']} persons)")
    return "\n".join(lines)


def add_commands(sub, bench) -> None:
    from sar_app.bench.detector import scene_seeds
    b = register(bench, "detector-real", run_detector_real, text=format_detector_real,
                 help="real aerial frames with person boxes: recall, precision, AP@0.5, false "
                 "alarms per frame and km^2 per altitude band",
                 seeds=lambda args, cfg: scene_seeds(args.sim_scenes),
                 headline={"detector recall, real frames (test parts), finetuned":
                           "weights.finetuned.real.all.recall",
                           "detector precision, real frames (test parts), finetuned":
                           "weights.finetuned.real.all.precision",
                           "detector false alarms per frame, real frames (test parts), "
                           "finetuned": "weights.finetuned.real.all.fa_per_frame"})
    b.add_argument("--data", nargs="+", metavar="DIR",
                   help=f"source folders, folders of sources or an ICG clone, scored beside "
                        f"{DEFAULT_DATA.relative_to(REPO_ROOT)}")
    b.add_argument("--only-data", action="store_true",
                   help=f"score only --data, not {DEFAULT_DATA.relative_to(REPO_ROOT)}")
    b.add_argument("--split", choices=("test", "val", "train", "all"), default="test",
                   help="which part of the sources to score (default: test, the held-out part)")
    b.add_argument("--val-threshold", action="store_true",
                   help="also choose each source's threshold on its val part and score the "
                        "test part at it")
    from services.detector.datasets import FORMATS
    b.add_argument("--format", choices=FORMATS,
                   help="label format of --data when it has no source.toml (default: found)")
    b.add_argument("--gsd-cm", type=float, help="ground sample distance of --data's frames, "
                                                "cm/px (when its source.toml does not say)")
    b.add_argument("--altitude", type=float, help="flight height of --data's frames, m")
    b.add_argument("--weights", nargs="+", default=["pretrained", "finetuned"])
    b.add_argument("--threshold", type=float, help="score threshold (default: "
                                                   "detector.frame_threshold)")
    b.add_argument("--sim-scenes", type=int, default=10,
                   help="synthetic held-out scenes at 15 m scored beside (0: none)")
    b.add_argument("--heridal", help="folder with the HERIDAL frame (default: ../shared/data/"
                                     "heridal)")
    b.add_argument("--no-heridal", action="store_true")
    b.add_argument("--no-parity", action="store_true",
                   help="skip the int8-against-float box agreement (a second, float run)")
