"""`sar bench detector` (held-out synthetic scenes: precision, recall, AP@0.5, false alarms per
altitude and weights; tile latency; frames/s) and `sar bench detector-latency`."""
from __future__ import annotations

import json
import math
import statistics
import time

from sar_app.bench.harness import progress, register
from sar_app.commands.detector import _load, detector_cfg


def bench_tile_latency(detector, n: int = 50, batch: int = 8) -> dict:
    """Median wall time of the network on 300x300 tiles through the detector's backend: one
    tile per forward, and per tile in forwards of `batch` tiles (how a frame's tiles go
    through)."""
    import numpy as np
    import torch
    rng = np.random.default_rng(0)
    h, w = detector.input_hw
    tiles = rng.integers(0, 256, size=(batch, h, w, 3), dtype=np.uint8)
    m = detector.model
    x1 = m.preprocess(torch.from_numpy(tiles[:1])).numpy()
    xb = m.preprocess(torch.from_numpy(tiles)).numpy()
    run = detector.runner

    def timed(x, reps):
        for _ in range(3):
            run(x)
        ts = []
        for _ in range(reps):
            t = time.perf_counter(); run(x); ts.append(time.perf_counter() - t)
        return statistics.median(ts) * 1000.0
    return {"median": round(timed(x1, n), 2),
            f"median_per_tile_batch{batch}": round(timed(xb, max(5, n // batch)) / batch, 2)}


def bench_backends(model, cfg, n: int = 30, threads=(1, 2)) -> dict:
    """Per-tile latency of every backend at 1 and 2 threads, measured in alternation (each
    round times every combination once) so machine load hits all of them alike; medians
    over rounds, and the torch / onnxruntime ratio per thread count."""
    from services.detector.detect import PersonDetector
    from services.detector.runtime import BACKENDS
    dets = {(b, t): PersonDetector(model, cfg.model_copy(update={"threads": t}), backend=b)
            for b in BACKENDS for t in threads}
    rounds = max(3, n // 10)
    samples: dict = {k: [] for k in dets}
    for _ in range(rounds):
        for k, d in dets.items():
            samples[k].append(bench_tile_latency(d, n=10, batch=cfg.max_batch)["median"])
    out: dict = {b: {str(t): round(statistics.median(samples[(b, t)]), 2) for t in threads}
                 for b in BACKENDS}
    out["torch_over_onnxruntime"] = {
        str(t): round(statistics.median(samples[("torch", t)])
                      / statistics.median(samples[("onnxruntime", t)]), 2) for t in threads}
    return out


def bench_frame(detector, altitude_m: float = 15.0, width=1280, height=720, hfov_deg=62.2,
                n: int = 5) -> dict:
    """Frames/s of tiled detection on a Pi-camera-sized frame at the given altitude."""
    import numpy as np
    from services.detector.tiling import person_width_px
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    ppx = person_width_px(fx, altitude_m, detector.cfg.person_width_m)
    img = np.random.default_rng(1).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    tiles = detector.plan((height, width), ppx)
    detector.detect(img, person_px=ppx, tiling=True)
    ts = []
    for _ in range(n):
        t = time.perf_counter(); detector.detect(img, person_px=ppx, tiling=True)
        ts.append(time.perf_counter() - t)
    med = statistics.median(ts)
    return {"altitude_m": altitude_m, "tiles": len(tiles), "tile_side_px": tiles[0].w,
            "frame_ms": round(med * 1000, 1), "fps": round(1.0 / med, 2)}


def run_latency(args, cfg) -> dict:
    cfg = detector_cfg(cfg, bench=True)
    det = _load(cfg, args.weights)
    out = {"weights": args.weights or cfg.weights, "threads": cfg.threads,
           "backend": det.backend,
           "tile_ms": bench_tile_latency(det, n=args.n, batch=cfg.max_batch),
           "frame": bench_frame(det, altitude_m=args.altitude)}
    out["fps"] = out["frame"]["fps"]
    # the service runs cfg.threads = 1 beside the rest of the stack: both counts, both backends
    out["tile_ms_by_backend_threads"] = bench_backends(det.model, cfg, n=args.n)
    return out


def _by_backend(by: dict) -> list[str]:
    """Lines of bench_backends' figures: per-tile ms per backend and thread count."""
    lines = [f"  {b:17s} " + "  ".join(f"{t} thread(s) {ms} ms" for t, ms in per.items())
             for b, per in by.items() if b != "torch_over_onnxruntime"]
    ratio = by.get("torch_over_onnxruntime") or {}
    if ratio:
        lines.append("  torch / onnxruntime: " + "  ".join(f"{t} thread(s) x{r}"
                                                           for t, r in ratio.items()))
    return lines


def format_latency(fig: dict) -> str:
    tile, frame = fig["tile_ms"], fig["frame"]
    batch = next((f"{v} ms per tile in forwards of {k.rsplit('batch', 1)[1]}"
                  for k, v in tile.items() if k.startswith("median_per_tile_batch")), "")
    return "\n".join([
        f"weights {fig['weights']}, backend {fig['backend']}, {fig['threads']} thread(s)",
        f"tile (300 x 300): {tile['median']} ms median" + (f", {batch}" if batch else ""),
        f"frame at {frame['altitude_m']:g} m: {frame['tiles']} tiles of {frame['tile_side_px']} "
        f"px, {frame['frame_ms']} ms, {frame['fps']} frames/s",
        "per tile by backend and threads (median of rounds, side by side):",
        *_by_backend(fig["tile_ms_by_backend_threads"])])


def scene_seeds(n_scenes: int) -> list[int]:
    """The held-out scenes' seeds (services/detector/evaluate.py eval_frames)."""
    from services.detector.evaluate import EVAL_SEED_BASE
    return [EVAL_SEED_BASE + i for i in range(n_scenes)]


def run_detector(args, cfg) -> dict:
    """Held-out synthetic scenes: accuracy per altitude for pretrained and fine-tuned weights,
    per-tile latency and the service's frames/s at the default tiling (15 m)."""
    from services.detector.detect import PersonDetector
    from services.detector.evaluate import AP_MIN_SCORE, eval_frames, evaluate
    from services.detector.pipeline import FramePipeline
    from services.detector.synth import camera_message
    from services.detector.weights import load_detector
    cfg = detector_cfg(cfg, bench=True)
    log = progress(args)
    altitudes = [float(a) for a in args.altitudes]
    t0 = time.monotonic()
    frames = eval_frames(args.scenes, altitudes, args.frames_per_altitude)
    log(f"rendered {sum(len(v) for v in frames.values())} held-out frames in "
        f"{time.monotonic() - t0:.0f} s")
    eval_cfg = cfg.model_copy(update={"score_threshold": min(AP_MIN_SCORE, cfg.score_threshold)})
    out = {"altitudes": {}}
    details = {}
    models = {}
    for name in args.weights:
        models[name] = load_detector(name, cfg.cache_dir, cfg.finetuned_path)
    for alt in altitudes:
        key = f"{alt:g}"
        out["altitudes"][key] = {}
        runs = [(name, model, None) for name, model in models.items()]
        # the default weights also through the other onnxruntime engine, side by side
        other = {"onnxruntime-int8": "onnxruntime", "onnxruntime": "onnxruntime-int8"}.get(
            cfg.backend)
        if other and cfg.weights in models:
            runs.append((f"{cfg.weights}@{other}", models[cfg.weights], other))
        for name, model, backend in runs:
            r = evaluate(PersonDetector(model, eval_cfg, backend=backend), frames[alt],
                         cfg.frame_threshold)
            out["altitudes"][key][name] = {k: r[k] for k in ("precision", "recall", "ap50",
                                                            "recall_at_p90", "fa_per_km2")}
            details[f"{key}/{name}"] = {k: r[k] for k in ("persons", "frames", "false_alarms")}
            log(f"{key} m {name}: {r}")
    default = cfg.weights if cfg.weights in models else next(iter(models))
    det = PersonDetector(models[default], cfg)
    out["tile_ms"] = {"median": bench_tile_latency(det, n=args.n)["median"],
                      "backend": det.backend, "threads": cfg.threads,
                      "by_backend_threads": bench_backends(det.model, cfg, n=args.n)}
    alt_fps = 15.0 if 15.0 in frames else altitudes[0]
    pipe = FramePipeline(det, cfg)
    msgs = [camera_message(lf, i, 0.1 * i) for i, lf in enumerate(frames[alt_fps])]
    pipe.process(msgs[0])
    ts = []
    for m in msgs:
        t = time.perf_counter(); pipe.process(m); ts.append(time.perf_counter() - t)
    out["fps"] = round(1.0 / statistics.median(ts), 2)
    if args.details:
        out["details"] = {"counts": details, "fps_weights": default, "fps_altitude_m": alt_fps,
                          "tiles_at_fps_altitude": len(det.plan(
                              frames[alt_fps][0].image_rgb.shape[:2],
                              frames[alt_fps][0].k[0, 0] * cfg.person_width_m
                              / frames[alt_fps][0].altitude_m)),
                          "frame_threshold": cfg.frame_threshold, "scenes": args.scenes,
                          "frames_per_altitude_per_scene": args.frames_per_altitude,
                          "threads": cfg.threads, "wall_s": round(time.monotonic() - t0, 1)}
    return out


def format_detector(fig: dict) -> str:
    lines = [f"{'altitude':>8s}  {'weights':28s} {'precision':>9s} {'recall':>7s} "
             f"{'AP@0.5':>7s} {'R@P90':>7s} {'FA/km^2':>8s}"]
    for alt, per in fig["altitudes"].items():
        for name, r in per.items():
            lines.append(f"{alt + ' m':>8s}  {name:28s} {r['precision']:9.4f} {r['recall']:7.4f} "
                         f"{r['ap50']:7.4f} {r['recall_at_p90']:7.4f} {r['fa_per_km2']:8.1f}")
    t = fig["tile_ms"]
    lines += [f"tile (300 x 300): {t['median']} ms median ({t['backend']}, {t['threads']} "
              f"thread(s)); by backend and threads:", *_by_backend(t["by_backend_threads"]),
              f"frames/s through the service's pipeline: {fig['fps']}"]
    if "details" in fig:
        lines.append("details: " + json.dumps(fig["details"]))
    return "\n".join(lines)


def add_commands(sub, bench) -> None:
    b = register(bench, "detector", run_detector, text=format_detector,
                 help="held-out synthetic scenes: precision, recall, AP@0.5, false alarms/km^2 "
                 "per altitude and weights; tile latency; frames/s",
                 seeds=lambda args, cfg: scene_seeds(args.scenes),
                 headline={"detector precision, synthetic held-out scenes, 15 m, finetuned":
                           "altitudes.15.finetuned.precision",
                           "detector recall, synthetic held-out scenes, 15 m, finetuned":
                           "altitudes.15.finetuned.recall",
                           "detector frames/s through the pipeline, synthetic frames": "fps"})
    b.add_argument("--scenes", type=int, default=20, help="held-out scenes (seeds from 900000)")
    b.add_argument("--frames-per-altitude", type=int, default=4, help="per scene and altitude")
    b.add_argument("--altitudes", nargs="+", type=float, default=[10.0, 15.0, 20.0])
    b.add_argument("--weights", nargs="+", default=["pretrained", "finetuned"])
    b.add_argument("--n", type=int, default=50, help="timed single-tile forwards")
    b.add_argument("--details", action="store_true", help="add counts and settings")
    b = register(bench, "detector-latency", run_latency, text=format_latency,
                 help="per-tile latency and tiled frames/s",
                 seeds=lambda args, cfg: [],
                 headline={"detector tile latency, 300 x 300, median [ms]": "tile_ms.median",
                           "detector frames/s, tiled 1280 x 720 frame": "fps"})
    b.add_argument("--weights")
    b.add_argument("--n", type=int, default=50, help="timed single-tile forwards")
    b.add_argument("--altitude", type=float, default=15.0)
