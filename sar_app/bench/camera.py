"""`sar bench camera`: the sim camera's cost (world generation, render and JPEG per frame)."""
from __future__ import annotations

import time

import cv2
import numpy as np

from services.shared.camera import CameraRenderer, encode_jpeg, level_pose
from services.shared.camera_config import CameraConfig, WorldConfig
from services.shared.world import generate_world

from sar_app.bench.harness import register


def bench_camera(n_frames: int = 40, altitude: float = 15.0, world_cfg: WorldConfig | None = None,
                 camera_cfg: CameraConfig | None = None) -> dict:
    """Time world generation, render and JPEG encode over a pass across the search area.
    Returns JSON-able figures (ms)."""
    cam = camera_cfg or CameraConfig()
    t0 = time.perf_counter()
    world = generate_world(world_cfg or WorldConfig())
    gen_s = time.perf_counter() - t0
    renderer = CameraRenderer(cam, world, seed=1)
    x0, y0, x1, y1 = world.cfg.scatter_area_m
    render_ms, jpeg_ms, sizes, layers = [], [], [], []
    stages: dict[str, list] = {k: [] for k in ("ground_ms", "objects_ms", "blur_ms", "noise_boxes_ms")}
    for i in range(n_frames + 3):
        frac = i / max(1, n_frames + 2)
        pos, q = level_pose(x0 + frac * (x1 - x0), (y0 + y1) / 2, altitude, yaw=0.3, roll=0.03)
        frame = renderer.render(pos, q, body_rates=(0.1, -0.05, 0.02), velocity=(5.0, 0.0, 0.0))
        t1 = time.perf_counter()
        data = encode_jpeg(frame.image, cam.jpeg_quality)
        t2 = time.perf_counter()
        if i >= 3:  # warm-up frames excluded
            render_ms.append(frame.stats["render_ms"])
            jpeg_ms.append((t2 - t1) * 1e3)
            sizes.append(len(data))
            layers.append(frame.stats["layers"])
            for k in stages:
                stages[k].append(frame.stats[k])
    total = np.add(render_ms, jpeg_ms)
    return {
        "frames": n_frames, "altitude_m": altitude,
        "resolution": [cam.width_px, cam.height_px],
        "world_generation_s": round(gen_s, 3),
        "render_ms": {"median": float(np.median(render_ms)), "p90": float(np.percentile(render_ms, 90))},
        "stage_ms_median": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
        "jpeg_ms": {"median": float(np.median(jpeg_ms))},
        "render_plus_jpeg_ms": {"median": float(np.median(total)), "p90": float(np.percentile(total, 90))},
        "jpeg_kb": {"median": float(np.median(sizes)) / 1024.0},
        "object_layers_per_frame": {"mean": float(np.mean(layers))},
        "opencv_threads": cv2.getNumThreads(),
    }


def run_camera(args, cfg) -> dict:
    """The sim camera's cost with the run's sim.camera / sim.world config."""
    return bench_camera(n_frames=args.frames, altitude=args.altitude, world_cfg=cfg.sim.world,
                        camera_cfg=cfg.sim.camera)


def add_commands(sub, bench) -> None:
    b = register(bench, "camera", run_camera,
                 help="sim camera: world generation, render + JPEG per frame (1280 x 720 by "
                      "default, sim.camera / sim.world config)",
                 headline={"sim camera render + JPEG per frame, median [ms]":
                           "render_plus_jpeg_ms.median"})
    b.add_argument("--frames", type=int, default=40)
    b.add_argument("--altitude", type=float, default=15.0)
