"""`sar bench detector-pool`: one detector per vehicle, or a shared pool of workers?

For each mode (`--modes 0,1,2`: 0 = one detector process per vehicle, K = a pool of K shared
workers, detector.pool_workers) the launcher starts a router and the detector processes only;
the bench itself plays N cameras: it publishes real rendered frames (a held-out scene at 15 m,
JPEG with pose and intrinsics, as the sim publishes them) for every vehicle at `--camera-hz`,
and after a warm-up (every vehicle has had a frame processed) measures over a window:
  fps_per_vehicle     processed frames per second of each vehicle (DetectionBatch received);
                      min and median over vehicles
  fps_total           sum over vehicles
  latency_ms          frame published -> its DetectionBatch received (median, p90)
  dropped_frac        frames published in the window and never processed
  cpu_pct             CPU time of the detector processes over the window, % of one core
  rss_mb              resident memory of the detector processes at the end (sum)
Figures: {"detector_pool": {"per_vehicle": {...}, "pool1": {...}, ...}, "machine": {...}}
("machine": the CPU count and the run's settings: vehicles, camera rate, window, threads per
process, backend).
"""
from __future__ import annotations

import json
import os
import statistics
import tempfile
import threading
import time

from sar_app.bench.detector import scene_seeds
from sar_app.bench.harness import comma_ints, cpu_seconds, progress, register


def _rss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
        except OSError:
            continue
    return total / 1024.0


def _frames(n: int):
    from services.detector.evaluate import eval_frames
    from services.detector.synth import camera_message
    frames = eval_frames(1, (15.0,), n)[15.0]
    return [camera_message(lf, i, 0.0) for i, lf in enumerate(frames)]


def run_mode(n_vehicles: int, workers: int, base_cfg, frames, camera_hz: float,
             warmup_s: float, window_s: float, log=lambda s: None) -> dict:
    from services.common import topics as tp
    from sar_app.launcher import free_port
    from services.common.bus import Bus
    from sar_app.launcher import SERVICES, Launcher
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = base_cfg.model_copy(deep=True)
    cfg.run.vehicles = n_vehicles
    cfg.run.clock = "wall"   # detectors alone against a real-time camera stream
    cfg.run.speed = 1.0
    cfg.run.epoch = time.time()
    cfg.bus.connect, cfg.bus.router_listen = [ep], [ep]
    cfg.detector.pool_workers = workers
    vehicles = tp.vehicle_ids(n_vehicles)
    launcher = Launcher(cfg, services=[s for s in SERVICES if s.name == "detector"],
                        log_dir=tempfile.mkdtemp(prefix="sar-bench-detpool-"),
                        console=lambda s: None)
    lock = threading.Lock()
    sent: dict[tuple[str, int], float] = {}          # (vehicle, frame id) -> wall time sent
    n_pub = [0]                                      # frames published since the window began
    got: dict[str, list[tuple[float, float]]] = {v: [] for v in vehicles}  # (t_rx, latency)
    stop = threading.Event()
    launcher.start()
    bus = Bus(cfg, "bench_detector_pool", tp.FLEET, liveliness=False, health=False)

    def on_batch(key: str, msg) -> None:
        v = key.split("/")[1]
        now = time.monotonic()
        with lock:
            t_sent = sent.pop((v, msg.frame_id), None)
            if t_sent is not None and v in got:
                got[v].append((now, now - t_sent))

    bus.subscribe_topic("detections", on_batch)
    pubs = {v: bus.publisher("camera/frame", v) for v in vehicles}

    def cameras() -> None:
        period = 1.0 / camera_hz
        i = 0
        t_next = time.monotonic()
        while not stop.is_set():
            for v in vehicles:
                m = frames[i % len(frames)]
                m.frame_id, m.stamp = i, bus.clock.now()
                with lock:
                    sent[(v, i)] = time.monotonic()
                    n_pub[0] += 1
                pubs[v].put(m, stamp=m.stamp)
            i += 1
            t_next += period
            stop.wait(max(t_next - time.monotonic(), 0.0))

    cam = threading.Thread(target=cameras, daemon=True, name="bench-cameras")
    try:
        cam.start()
        deadline = time.monotonic() + warmup_s
        while time.monotonic() < deadline:
            launcher.poll()
            with lock:
                if all(got[v] for v in vehicles):
                    break
            time.sleep(0.2)
        time.sleep(2.0)   # past the first, slower frames
        pids = [c.proc.pid for c in launcher.children if c.proc and c.spec.name == "detector"]
        with lock:
            for v in vehicles:
                got[v].clear()
            n_pub[0] = 0
        c0, w0 = cpu_seconds(pids), time.monotonic()
        time.sleep(window_s)
        c1, w1 = cpu_seconds(pids), time.monotonic()
        with lock:
            res = {v: list(got[v]) for v in vehicles}
            published = n_pub[0]
        rss = _rss_mb(pids)
        restarts = sum(c.restarts for c in launcher.children)
    finally:
        stop.set()
        cam.join(timeout=2)
        bus.close()
        launcher.stop()
    fps = {v: len(res[v]) / (w1 - w0) for v in vehicles}
    lat = sorted(x[1] for v in vehicles for x in res[v])
    processed = sum(len(x) for x in res.values())
    return {
        "processes": len(pids),
        "fps_per_vehicle": {"min": round(min(fps.values()), 2),
                            "median": round(statistics.median(fps.values()), 2)},
        "fps_total": round(sum(fps.values()), 2),
        "latency_ms": ({"median": round(1e3 * statistics.median(lat), 1),
                        "p90": round(1e3 * lat[int(0.9 * (len(lat) - 1))], 1)} if lat else None),
        "dropped_frac": round(1.0 - processed / published, 3) if published else None,
        "cpu_pct": round((c1 - c0) / (w1 - w0) * 100.0, 1),
        "rss_mb": round(rss, 0),
        "restarts": restarts,
    }


def run_detector_pool(args, cfg) -> dict:
    modes = comma_ints(args.modes, "--modes", 0, 32, "worker counts (0 = one detector per vehicle)")
    if args.fleet_size < 1 or args.window <= 0 or args.warmup <= 0 or args.camera_hz <= 0:
        raise ValueError("--fleet-size >= 1; --window, --warmup and --camera-hz > 0")
    say = progress(args)
    frames = _frames(4)
    out: dict = {"detector_pool": {}}
    for k in modes:
        name = "per_vehicle" if k == 0 else f"pool{k}"
        out["detector_pool"][name] = run_mode(args.fleet_size, k, cfg, frames, args.camera_hz,
                                              args.warmup, args.window, say)
        say(json.dumps({name: out["detector_pool"][name]}))
    out["machine"] = {"cpus": os.cpu_count(), "vehicles": args.fleet_size,
                      "camera_hz": args.camera_hz, "window_s": args.window,
                      "threads_per_process": cfg.detector.threads,
                      "backend": cfg.detector.backend}
    return out


def format_detector_pool(fig: dict) -> str:
    m = fig["machine"]
    lines = [f"{m['vehicles']} vehicles, cameras at {m['camera_hz']:g} Hz, {m['window_s']:g} s "
             f"window, {m['threads_per_process']} thread(s) per process ({m['backend']}), "
             f"{m['cpus']} CPUs"]
    for name, r in fig["detector_pool"].items():
        lat = r["latency_ms"] or {}
        lines.append(
            f"{name:12s} {r['processes']} process(es): {r['fps_total']} frames/s in all, per "
            f"vehicle min {r['fps_per_vehicle']['min']} / median {r['fps_per_vehicle']['median']};"
            f" latency median {lat.get('median')} / p90 {lat.get('p90')} ms; dropped "
            f"{r['dropped_frac']}; CPU {r['cpu_pct']} %; {r['rss_mb']:.0f} MB; restarts "
            f"{r['restarts']}")
    return "\n".join(lines)


def add_commands(sub, bench) -> None:
    p = register(bench, "detector-pool", run_detector_pool, text=format_detector_pool,
                 help="one detector per vehicle vs a shared pool: frames/s per vehicle, "
                 "latency, CPU, memory",
                 seeds=lambda args, cfg: scene_seeds(1),
                 headline={"detection in a fleet, one detector per vehicle, frames/s in all":
                           "detector_pool.per_vehicle.fps_total",
                           "detection in a fleet, one shared worker, frames/s in all":
                           "detector_pool.pool1.fps_total"})
    p.add_argument("--fleet-size", type=int, default=3, help="vehicles (cameras) to serve")
    p.add_argument("--modes", default="0,1,2",
                   help="worker counts to compare, 0 = one detector per vehicle (default %(default)s)")
    p.add_argument("--camera-hz", type=float, default=10.0, help="frames/s per vehicle")
    p.add_argument("--warmup", type=float, default=60.0, help="max seconds to the first frames")
    p.add_argument("--window", type=float, default=30.0)
