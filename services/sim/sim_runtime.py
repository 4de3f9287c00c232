"""The sim service's loop parts, without Zenoh (services/sim/service.py is the thin adapter).

- `vehicle_index(id)`, `start_position(sim_cfg, i)`: vehicle i starts on the ground at
  home_offset_m + i * vehicle_spacing_m in +x (world ENU).
- `setpoint_from_msg(msg)`: a bus AttitudeSetpoint -> AttitudeThrust, or ValueError naming the
  bad field (NaN, negative thrust, a quaternion that is not 4 finite non-zero numbers).
- `ZenohLinkAutopilot`: what the sim does with setpoints that arrive straight from the bus
  (sim.link = "zenoh"): arm on the first setpoint, fly the newest one, and on setpoint loss run
  the PX4-like failsafe of services.sim.failsafe (hold after COM_OF_LOSS_T, then land, then
  disarm on the ground). Unarmed, the motors idle.
- `RealTimePacer`: how many physics control ticks are owed at a sim-clock reading, catching up
  after a stall but never by more than max_lag_s (the rest is dropped and counted).
- `RateDivider`: "is it time to publish" in sim time, for the state / truth / status streams.
- `CameraWorker`: renders camera frames on its own thread; on a wall clock a shot that comes
  while a render is still running is skipped (counted), in lockstep every shot is rendered.

All times are sim seconds.
"""
from __future__ import annotations

import collections
import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from services.common.flight import AttitudeThrust, VehicleState
from services.common.frames import quat_to_euler
from services.sim.failsafe import FailsafeMode, HoldLandLaw, SetpointLossFailsafe

_INDEX_RE = re.compile(r"(\d+)$")


def vehicle_index(vehicle: str) -> int:
    """v0 -> 0, v12 -> 12; an id without a trailing number is vehicle 0."""
    m = _INDEX_RE.search(vehicle or "")
    return int(m.group(1)) if m else 0


def start_position(sim_cfg, index: int) -> np.ndarray:
    """World ENU start of vehicle `index` (on the ground)."""
    if index < 0:
        raise ValueError(f"vehicle index must be >= 0, got {index}")
    p = np.array(sim_cfg.home_offset_m, dtype=float)
    p[0] += index * sim_cfg.vehicle_spacing_m
    p[2] = 0.0
    return p


def setpoint_from_msg(msg) -> AttitudeThrust:
    """Validate a bus AttitudeSetpointMsg and turn it into what Quadrotor.step takes."""
    thrust = msg.thrust_n
    if not (math.isfinite(thrust) and thrust >= 0.0):
        raise ValueError(f"setpoint thrust_n must be finite and >= 0, got {thrust!r}")
    q = msg.q_d
    if len(q) != 4:
        raise ValueError(f"setpoint q_d must have 4 values [w, x, y, z], got {len(q)}")
    qa = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(qa))
    if not (np.all(np.isfinite(qa)) and n > 1e-6):
        raise ValueError(f"setpoint q_d must be a finite non-zero quaternion, got {q!r}")
    if not math.isfinite(msg.yaw_rate_ff):
        raise ValueError(f"setpoint yaw_rate_ff must be finite, got {msg.yaw_rate_ff!r}")
    return AttitudeThrust(thrust_n=float(thrust), q_d=qa / n, yaw_rate_ff=float(msg.yaw_rate_ff),
                          saturated=bool(msg.saturated))


def idle_setpoint(q) -> AttitudeThrust:
    """Motors at idle, attitude held where it is (unarmed on the ground)."""
    return AttitudeThrust(thrust_n=0.0, q_d=np.array(q, dtype=float))


class ZenohLinkAutopilot:
    """The sim's stand-in for PX4 when setpoints come straight from the bus.

    setpoint_arrived(t, sp) from the receive side (any thread); decide(t, dt) once per control
    tick on the physics thread returns the setpoint to hold for the next dt."""

    def __init__(self, quad, failsafe_cfg):
        self.quad = quad
        self.failsafe = SetpointLossFailsafe.from_config(failsafe_cfg)
        self.hold_law = HoldLandLaw(quad.limits)
        self.armed = False
        self._lock = threading.Lock()
        self._newest: tuple[float, AttitudeThrust] | None = None
        self._current: AttitudeThrust | None = None
        self.setpoints_used = 0
        self.failsafe_events: list[tuple[float, str]] = []   # (t, mode) transitions
        self._last_mode = FailsafeMode.NORMAL

    def setpoint_arrived(self, t: float, sp: AttitudeThrust) -> None:
        with self._lock:
            self._newest = (t, sp)

    @property
    def mode(self) -> FailsafeMode:
        return self.failsafe.mode

    def decide(self, t: float, dt: float) -> AttitudeThrust:
        with self._lock:
            newest, self._newest = self._newest, None
        quad = self.quad
        if newest is not None:
            self._current = newest[1]
            self.setpoints_used += 1
            if not self.armed:   # a fresh stream arms (no arming protocol on this link)
                self.armed = True
                self.failsafe.reset(t)
                self.hold_law.reset()
            self.failsafe.setpoint_received(t)
        if not self.armed:
            return idle_setpoint(quad.truth.q)
        meas = quad.measured()
        yaw = quat_to_euler(meas.q)[2]
        mode = self.failsafe.update(t, meas.pos, on_ground=quad.on_ground, yaw=yaw)
        if mode is not self._last_mode:
            self.failsafe_events.append((t, mode.value))
            if self._last_mode is FailsafeMode.NORMAL:
                self.hold_law.reset()
            self._last_mode = mode
        if mode is FailsafeMode.NORMAL:
            return self._current
        if mode is FailsafeMode.LANDED:
            # PX4 disarms once the land detector is sure; the next stream re-arms
            self.armed = False
            self._current = None
            return idle_setpoint(quad.truth.q)
        return self.hold_law.update(meas, self.failsafe.reference(t), dt)


class RealTimePacer:
    """Physics ticks owed at sim-clock time `now` for a loop that started at `t_start`.
    Catches up after a stall (several ticks in a row), but a lag beyond max_lag_s is dropped:
    the physics' time base moves forward and the drop is counted (overruns, dropped_s)."""

    def __init__(self, t_start: float, dt: float, max_lag_s: float):
        if not (dt > 0 and max_lag_s > 0):
            raise ValueError(f"dt and max_lag_s must be > 0, got {dt}, {max_lag_s}")
        self.t_base = float(t_start)   # sim-clock time of physics t = 0
        self.dt = float(dt)
        self.max_lag_s = float(max_lag_s)
        self.overruns = 0
        self.dropped_s = 0.0
        self.max_lag_seen_s = 0.0

    def owed(self, now: float, physics_t: float) -> int:
        lag = now - self.t_base - physics_t
        self.max_lag_seen_s = max(self.max_lag_seen_s, lag)
        if lag > self.max_lag_s:
            drop = lag - self.max_lag_s
            self.t_base += drop
            self.dropped_s += drop
            self.overruns += 1
            lag = self.max_lag_s
        return max(0, int(math.floor(lag / self.dt + 1e-9)))

    def next_due(self, physics_t: float) -> float:
        """Sim-clock time at which the next tick is owed."""
        return self.t_base + physics_t + self.dt


class RateDivider:
    """True once per period of sim time (missed periods are skipped, not bunched)."""

    def __init__(self, hz: float, t0: float = 0.0):
        self.period = 1.0 / hz
        self.next_t = t0

    def due(self, t: float) -> bool:
        if t + 1e-9 < self.next_t:
            return False
        self.next_t += self.period * max(1, math.floor((t - self.next_t) / self.period + 1e-9) + 1)
        return True


@dataclass
class PoseSnapshot:
    t: float                 # sim time of capture
    pos: np.ndarray          # body position, world ENU
    q: np.ndarray            # body -> world
    omega: np.ndarray        # body rates (FLU)
    vel: np.ndarray          # world ENU
    number: int = -1         # the shot's frame number (set by CameraWorker.offer)


class CameraWorker:
    """Renders on its own thread; `publish(captured_frame)` is called on that thread. `camera`
    is a services.shared.camera.BodyCamera, or None until the world is ready.

    offer(snapshot) at each trigger. Wall clock: taken if the worker is idle, else the shot is
    skipped (counted): a slow machine loses frames, never lags. Lockstep (`lossless`): every
    shot is queued and rendered in order (the lockstep gates bound the queue: see
    services.sim.lockstep_gates); offer returns the shot's frame number, None when not taken."""

    def __init__(self, publish: Callable, camera=None, lossless: bool = False):
        self.camera = camera
        self._publish = publish
        self.lossless = lossless
        self._cv = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._busy = False
        self._stop = False
        self.offered = 0          # shots taken (frame numbers 0 .. offered - 1)
        self.done = 0             # shots finished (published or failed)
        self.rendered = 0
        self.skipped = 0
        self.errors = 0
        self.render_ms_last = 0.0
        self.render_ms_max = 0.0
        self._render_ms_sum = 0.0
        self._thread = threading.Thread(target=self._run, daemon=True, name="camera")
        self._thread.start()

    # Below this height the camera sees nothing useful (it sits 5 cm under the body, so on the
    # ground it is at or below the ground plane): no frame, and no error either.
    MIN_RENDER_ALT_M = 1.0

    def offer(self, snap: PoseSnapshot, missed_slots: int = 0) -> int | None:
        with self._cv:
            if self.camera is None:
                return None   # world not generated yet: no camera, nothing skipped
            if snap.pos[2] < self.MIN_RENDER_ALT_M:
                return None
            self.skipped += missed_slots
            if not self.lossless and (self._busy or self._queue):
                self.skipped += 1
                return None
            snap.number = self.offered
            self._queue.append(snap)
            self.offered += 1
            self._cv.notify()
            return self.offered - 1

    @property
    def backlog(self) -> int:
        """Shots taken and not finished yet."""
        return self.offered - self.done

    def stats(self) -> dict:
        n = max(1, self.rendered)
        return {"frames": self.rendered, "frames_skipped": self.skipped,
                "render_ms_mean": round(self._render_ms_sum / n, 2),
                "render_ms_last": round(self.render_ms_last, 2),
                "render_ms_max": round(self.render_ms_max, 2), "render_errors": self.errors}

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: bool(self._queue) or self._stop)
                if self._stop:
                    return
                snap = self._queue.popleft()
                self._busy = True
            try:
                t0 = time.perf_counter()
                self.camera.index = snap.number   # frame_id on the bus = the shot's number
                frame = self.camera.capture(snap.t, snap.pos, snap.q, body_rates=snap.omega,
                                            velocity=snap.vel)
                ms = (time.perf_counter() - t0) * 1e3
                self.rendered += 1
                self.render_ms_last = ms
                self.render_ms_max = max(self.render_ms_max, ms)
                self._render_ms_sum += ms
                self._publish(frame)
            except Exception:  # a bad pose must not kill the camera thread
                self.errors += 1
                import logging
                logging.getLogger("sar.sim.camera").exception("camera render failed")
            finally:
                with self._cv:
                    self._busy = False
                    self.done += 1

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2.0)


def state_to_fields(state: VehicleState) -> dict:
    """VehicleState -> the VehicleStateMsg field values (lists of floats)."""
    return {"pos": [float(v) for v in state.pos], "vel": [float(v) for v in state.vel],
            "q": [float(v) for v in state.q], "omega": [float(v) for v in state.omega]}
