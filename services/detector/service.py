"""The detector service: camera frames in, geolocated detections and confirmed persons out.

    python -m services.detector.service --vehicle v0      (started by the launcher)

- subscribes `camera/frame` of its vehicle through a drop-oldest queue of `detector.queue_len`
  frames: when detection is slower than the camera, the oldest frames are dropped (counted as
  `frames_dropped_queue` in the health info), never queued without bound;
- each frame goes through services.detector.pipeline.FramePipeline (validation, altitude-aware
  tiling, detection, geolocation, confirmation). A corrupt JPEG, a missing pose (zero
  quaternion), bad intrinsics or a wrong size is dropped and counted per reason
  (`frames_rejected` in the health info), never fatal;
- publishes `detections` (one DetectionBatch per processed frame, crops included) and
  `persons` (a ConfirmedPerson whenever a person is confirmed or updated), and every
  `detector.republish_period_s` all confirmed persons again, so late joiners and restarted
  consumers get them. State is in memory only: a restarted detector starts with no persons and
  re-confirms them from new frames under new ids (see pipeline.py: consumers merge by position);
- lat/lon of persons from `detector.home_lat/home_lon`, else from autopilot/status' home;
- lowers its own priority by `detector.nice` at start (flight control first, see config.py);
- weights per `detector.weights`; if they are missing it logs the set-up command and exits 4
  (the launcher restarts it with back-off).
"""
from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

from services.common.frames import quat_to_rotmat
from services.common.service import ServiceContext, service_main

EXIT_NO_WEIGHTS = 4


def _home(cfg, status_latest) -> tuple[float, float, float] | None:
    if cfg.home_lat is not None and cfg.home_lon is not None:
        return float(cfg.home_lat), float(cfg.home_lon), float(cfg.home_alt)
    st = status_latest.get()
    if st is not None and math.isfinite(st.home_lat) and math.isfinite(st.home_lon):
        alt = st.home_alt if math.isfinite(st.home_alt) else 0.0
        return float(st.home_lat), float(st.home_lon), float(alt)
    return None


def _motion(state_latest) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (ENU) and angular velocity (world) of the newest state, zeros if none."""
    st = state_latest.get()
    if st is None:
        return np.zeros(3), np.zeros(3)
    try:
        w = quat_to_rotmat(np.asarray(st.q, float)) @ np.asarray(st.omega, float)
        v = np.asarray(st.vel, float)
        if np.all(np.isfinite(w)) and np.all(np.isfinite(v)):
            return v, w
    except ValueError:
        pass
    return np.zeros(3), np.zeros(3)


def run(ctx: ServiceContext) -> None:
    from services.detector.detect import PersonDetector
    from services.detector.pipeline import FramePipeline
    from services.detector.weights import load_detector

    cfg = ctx.cfg.detector
    if cfg.nice:
        try:
            os.nice(cfg.nice)  # see DetectorConfig.nice: perception yields to flight control
        except OSError as exc:
            ctx.log.warning("could not lower the detector's priority: %s", exc)
    try:
        model = load_detector(cfg.weights, cfg.cache_dir, cfg.finetuned_path)
    except ValueError as exc:
        ctx.log.error("cannot load detector weights %r: %s", cfg.weights, exc)
        raise SystemExit(EXIT_NO_WEIGHTS)
    pipeline = FramePipeline(PersonDetector(model, cfg), cfg, ctx.vehicle)
    ctx.log.info("weights %s: %s; tiles for %.0f px persons", cfg.weights,
                 model.spec.source or "?", cfg.target_person_px)

    frames = ctx.bus.queue("camera/frame", maxlen=cfg.queue_len)
    state = ctx.bus.latest("state")
    status = ctx.bus.latest("autopilot/status")
    pub_det = ctx.bus.publisher("detections")
    pub_person = ctx.bus.publisher("persons")
    last_republish = time.monotonic()
    t_window, n_window, fps = time.monotonic(), 0, 0.0

    while not ctx.stopping.is_set():
        item = frames.get(timeout=0.2)
        now = time.monotonic()
        if item is not None:
            _, msg = item
            home = _home(cfg, status)
            vel, omega = _motion(state)
            t_rx = time.perf_counter()
            batch, persons = pipeline.process(msg, home=home, velocity=vel, ang_vel_world=omega)
            if batch is not None:
                batch.latency_s = time.perf_counter() - t_rx
                pub_det.put(batch, stamp=batch.stamp)
                n_window += 1
            for p in persons:
                pub_person.put(p, stamp=p.stamp)
            for p in pipeline.take_new():
                ctx.log.info("person %s confirmed at E %.1f N %.1f (score %.2f)",
                             p.person_id, p.world_pos[0], p.world_pos[1], p.score)
        if now - last_republish >= cfg.republish_period_s:
            last_republish = now
            for p in pipeline.all_persons(_home(cfg, status)):
                pub_person.put(p, stamp=p.stamp)
        if now - t_window >= 2.0:
            fps = n_window / (now - t_window)
            t_window, n_window = now, 0
        ctx.bus.info.update(pipeline.info(), frames_dropped_queue=frames.dropped,
                            fps=round(fps, 2), weights=cfg.weights)


if __name__ == "__main__":
    sys.exit(service_main("detector", run))
