"""The detector service: camera frames in, geolocated detections and confirmed persons out.

    python -m sar_app.service services.detector.service --vehicle v0      (started by the launcher)

- subscribes `camera/frame` of its vehicle through a drop-oldest queue of `detector.queue_len`
  frames: on a wall clock, when detection is slower than the camera, the oldest frames are
  dropped (counted as `frames_dropped_queue` in the health info), never queued without bound;
  in lockstep it reports each frame done on `lockstep/ack` (and once a second while idle), and
  the sim holds time while sim.lockstep.max_frames_in_flight of its frames are not done, so
  none is dropped;
- each frame goes through services.detector.pipeline.FramePipeline (validation, altitude-aware
  tiling, detection, geolocation, confirmation). A corrupt JPEG, a missing pose (zero
  quaternion), bad intrinsics or a wrong size is dropped and counted per reason
  (`frames_rejected` in the health info), never fatal;
- publishes `detections` (one DetectionBatch per processed frame, crops included) and
  `persons` (a ConfirmedPerson whenever a person is confirmed or updated) on the catalog's
  durable topic: a late joiner (a ground station restarted from empty) and the ground after a
  lost link get them from the publisher's cache (zenoh.ext, services/common/bus.py), nothing is
  sent twice. State is in memory only: a restarted detector starts with no persons and
  re-confirms them from new frames under new ids (see pipeline.py: consumers merge by position);
- lat/lon of persons from `detector.home_lat/home_lon`, else from autopilot/status' home;
- lowers its own priority by `detector.nice` at start (flight control first, see config.py);
- one process per vehicle (default), or a worker of a shared pool (`detector.pool_workers` > 0:
  the launcher starts that many workers, `poolK --serve v..`, and gives worker k the vehicles
  i with i % K == k); a worker holds one network and a queue, pipeline and confirmation per
  vehicle, and takes frames round robin; its health info is per vehicle under `vehicles`;
- weights per `detector.weights`; if they are missing it logs the set-up command and exits 4
  (the launcher restarts it with back-off).
"""
from __future__ import annotations

import collections
import math
import os
import threading
import time

import numpy as np

from services.common.frames import quat_to_rotmat
from services.common.messages import LockstepAckMsg
from services.common.service import ServiceContext


NAME = "detector"

EXIT_NO_WEIGHTS = 4


def _home(cfg, status_latest) -> tuple[float, float, float] | None:
    if cfg.home_lat is not None and cfg.home_lon is not None:
        return float(cfg.home_lat), float(cfg.home_lon), float(cfg.home_alt)
    st = status_latest.get()
    if st is not None and math.isfinite(st.home_lat) and math.isfinite(st.home_lon):
        alt = st.home_alt if math.isfinite(st.home_alt) else 0.0
        return float(st.home_lat), float(st.home_lon), float(alt)
    return None


class StateHistory:
    """The vehicle's recent states, so a frame is geolocated with the motion at its own capture
    time (the newest state would depend on when the frame got processed). In lockstep, the
    state of the sim tick before the capture: it was sent before the frame was taken, but the
    bus may deliver the frame first, so it is waited for (up to STATE_WAIT_WALL_S, then not
    again until the next state comes: a vehicle whose states stopped)."""

    def __init__(self, maxlen: int = 400, tick_s: float | None = None):
        self._cv = threading.Condition()
        self._states: collections.deque = collections.deque(maxlen=maxlen)
        self.tick_s = tick_s
        self._late = False

    def put(self, _key, msg) -> None:
        with self._cv:
            self._states.append(msg)
            self._late = False
            self._cv.notify_all()

    def at(self, stamp: float):
        """The newest state stamped at or before `stamp` (lockstep: at or before the tick
        before it); else the oldest; None if none."""
        with self._cv:
            if not self._states:
                return None
            limit = stamp + 1e-6
            if self.tick_s is not None and math.isfinite(stamp):
                limit = stamp - self.tick_s + 1e-6
                newest = self._states[-1].stamp
                if newest < limit - 2e-6 and stamp - newest < 1.0 and not self._late:
                    if not self._cv.wait_for(lambda: self._states[-1].stamp >= limit - 2e-6,
                                             STATE_WAIT_WALL_S):
                        self._late = True
            for st in reversed(self._states):
                if st.stamp <= limit:
                    return st
            return self._states[0]


# lockstep: how long (wall s) a frame waits for the state of the tick before its capture
STATE_WAIT_WALL_S = 1.0


def _motion(st) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (ENU) and angular velocity (world) of a state, zeros if none."""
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


class _VehicleLane:
    """One served vehicle: its frame queue, latest state and status, pipeline and publishers."""

    def __init__(self, ctx: ServiceContext, vehicle: str, detector, ready) -> None:
        from services.detector.pipeline import FramePipeline
        cfg = ctx.cfg.detector
        self.vehicle = vehicle
        self.frames = ctx.bus.queue("camera/frame", cfg.queue_len, vehicle, notify=ready)
        self.states = StateHistory(tick_s=1.0 / ctx.cfg.shared.control_hz if ctx.clock.lockstep
                                   else None)
        ctx.bus.subscribe_topic("state", self.states.put, vehicle)
        self.status = ctx.bus.latest("autopilot/status", vehicle)
        self.pub_det = ctx.bus.publisher("detections", vehicle)
        self.pub_person = ctx.bus.publisher("persons", vehicle)
        # lockstep (services/sim/lockstep_gates.py): the sim holds its next tick while too
        # many of its frames wait here; this tells it which frame is done
        self.pub_ack = ctx.bus.publisher("lockstep/ack", vehicle) if ctx.clock.lockstep else None
        self.frame_done = -1
        self.ack_wall = -math.inf
        self.pipeline = FramePipeline(detector, cfg, vehicle)
        self.t_window, self.n_window, self.fps = time.monotonic(), 0, 0.0

    def process(self, ctx: ServiceContext, msg) -> None:
        cfg = ctx.cfg.detector
        vel, omega = _motion(self.states.at(getattr(msg, "stamp", math.inf)))
        t_rx = time.perf_counter()
        batch, persons = self.pipeline.process(msg, home=_home(cfg, self.status), velocity=vel,
                                               ang_vel_world=omega)
        if batch is not None:
            batch.latency_s = time.perf_counter() - t_rx
            self.pub_det.put(batch, stamp=batch.stamp)
            self.n_window += 1
        for p in persons:
            self.pub_person.put(p, stamp=p.stamp)
        for p in self.pipeline.take_new():
            ctx.log.info("%s: person %s confirmed at E %.1f N %.1f (score %.2f)", self.vehicle,
                         p.person_id, p.world_pos[0], p.world_pos[1], p.score)
        if isinstance(getattr(msg, "frame_id", None), int):
            self.frame_done = max(self.frame_done, msg.frame_id)
        self.ack(ctx)

    def ack(self, ctx: ServiceContext, stamp: float | None = None) -> None:
        if self.pub_ack is not None:
            self.pub_ack.put(LockstepAckMsg(service="detector", frame_id=self.frame_done),
                             stamp=ctx.clock.now() if stamp is None else stamp)
            self.ack_wall = time.monotonic()

    def info(self, now: float) -> dict:
        if now - self.t_window >= 2.0:
            self.fps = self.n_window / (now - self.t_window)
            self.t_window, self.n_window = now, 0
        return {**self.pipeline.info(), "frames_dropped_queue": self.frames.dropped,
                "fps": round(self.fps, 2)}


def served_vehicles(ctx: ServiceContext) -> list[str]:
    """The vehicles this process detects for: its own (one detector per vehicle), or, as a
    worker of a shared pool (`--serve v0,v2`, set by the launcher), the ones it was given."""
    from services.common import topics as tp
    serve = getattr(getattr(ctx, "args", None), "serve", None)
    if not serve:
        return [ctx.vehicle]
    vehicles = [tp.check_vehicle_id(v.strip()) for v in serve.split(",") if v.strip()]
    if not vehicles:
        raise ValueError(f"--serve {serve!r}: no vehicle ids")
    return vehicles


def run(ctx: ServiceContext) -> None:
    from services.detector.ensemble import open_detector

    cfg = ctx.cfg.detector
    if cfg.nice:
        try:
            os.nice(cfg.nice)  # see DetectorConfig.nice: perception yields to flight control
        except OSError as exc:
            ctx.log.warning("could not lower the detector's priority: %s", exc)
    try:
        detector = open_detector(cfg.weights, cfg)   # one detector for every served vehicle
    except ValueError as exc:
        ctx.log.error("cannot load detector weights %r: %s", cfg.weights, exc)
        raise SystemExit(EXIT_NO_WEIGHTS)
    ready = threading.Event()
    lanes = [_VehicleLane(ctx, v, detector, ready) for v in served_vehicles(ctx)]
    source = ", ".join(m.model.spec.source or "?" for m in getattr(detector, "members",
                                                                    [detector]))
    ctx.log.info("weights %s: %s; tiles for %.0f px persons; serving %s", cfg.weights,
                 source, detector.target_person_px,
                 ", ".join(lane.vehicle for lane in lanes))
    for lane in lanes:
        lane.ack(ctx)   # here: the sim's lockstep waits for this detector's frames from now on

    while not ctx.stopping.is_set():
        # Round robin, one frame per vehicle per pass, so one busy camera cannot starve the
        # others; each vehicle's queue drops its own oldest frames. Cleared before the pass:
        # a frame arriving during it sets the event again and the wait returns at once.
        ready.clear()
        busy = False
        for lane in lanes:
            item = lane.frames.get(timeout=0)
            if item is not None:
                busy = True
                lane.process(ctx, item[1])
        if not busy:
            ready.wait(0.2)
        now = time.monotonic()
        for lane in lanes:
            if now - lane.ack_wall >= 0.2:   # re-sent while idle: a lost ack costs 0.2 s
                lane.ack(ctx)
        if len(lanes) == 1 and lanes[0].vehicle == ctx.vehicle:
            ctx.bus.info.update(lanes[0].info(now), weights=cfg.weights)
        else:
            ctx.bus.info.update(vehicles={lane.vehicle: lane.info(now) for lane in lanes},
                                weights=cfg.weights)


def add_args(parser) -> None:
    parser.add_argument("--serve", help="pool worker: comma-separated vehicle ids to detect for "
                                        "(default: --vehicle's own)")
