"""The autopilot's camera trigger, as PX4's camera_trigger module drives a survey camera. The
sim's autopilot fires its camera with it; the planner runs the same rule to count the coverage
of the shots it commands.

    trig = CameraTrigger.from_config(cfg.sim.camera)
    trig.set_distance(2.5, pos_xy, t)      # MAV_CMD_DO_SET_CAM_TRIGG_DIST (PX4 TRIG_DIST)
    trig.set_interval(0.5, t)              # MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL (TRIG_INTERVAL)
    trig.off()
    if trig.due(t, pos_xy): capture()      # once per control tick

Distance mode fires each time the vehicle has moved `distance_m` over the ground (horizontal,
as PX4 measures it) since the last shot, and once at once when switched on; interval mode
every `interval_s` of sim time. `sim.camera.trigger` picks the mode at start: "commanded" (off
until the mission commands it, PX4's TRIG_MODE 4 "on command"; what the planner does: distance
while it searches, interval while it inspects) or "interval" (always on at rate_hz, TRIG_MODE 2:
the benches and tests that want a plain frame stream, and the fixed-rate camera the distance
trigger is measured against). A fixed trigger refuses the mission's commands (`fixed`).
"""
from __future__ import annotations

import math


class CameraTrigger:
    def __init__(self, mode: str = "off", interval_s: float = 0.1, distance_m: float = 0.0,
                 fixed: bool = False):
        self.fixed = fixed
        self.mode = "off"
        self.interval_s = interval_s
        self.distance_m = distance_m
        self._next_t = -math.inf
        self._last_xy: tuple[float, float] | None = None
        self._pending_now = False
        self.fired = 0
        if mode == "interval":
            self.set_interval(interval_s, 0.0)
        elif mode == "distance":
            self.set_distance(distance_m, None, 0.0)

    def refusal(self) -> str:
        """Why a mission's trigger command is refused ('' = taken): a fixed trigger keeps its rate."""
        if self.fixed:
            return f"camera trigger fixed at {1.0 / self.interval_s:g} Hz (sim.camera.trigger = interval)"
        return ""

    @classmethod
    def from_config(cls, camera_cfg) -> "CameraTrigger":
        if camera_cfg.trigger == "interval":
            return cls("interval", interval_s=1.0 / camera_cfg.rate_hz, fixed=True)
        return cls("off", interval_s=1.0 / camera_cfg.rate_hz)

    def set_interval(self, interval_s: float, t: float) -> None:
        if not (math.isfinite(interval_s) and interval_s > 0):
            raise ValueError(f"trigger interval must be > 0 s, got {interval_s!r}")
        self.mode, self.interval_s = "interval", float(interval_s)
        self._next_t = t

    def set_distance(self, distance_m: float, pos_xy, t: float, now: bool = True) -> None:
        """distance_m <= 0 stops triggering (as PX4's DO_SET_CAM_TRIGG_DIST 0)."""
        if not math.isfinite(distance_m):
            raise ValueError(f"trigger distance must be finite, got {distance_m!r}")
        if distance_m <= 0:
            self.off()
            return
        self.mode, self.distance_m = "distance", float(distance_m)
        self._last_xy = None if pos_xy is None else (float(pos_xy[0]), float(pos_xy[1]))
        self._pending_now = now

    def off(self) -> None:
        self.mode = "off"
        self._pending_now = False

    def due(self, t: float, pos_xy) -> bool:
        """Fire now? (call once per control tick; counts what it fires)."""
        fire = False
        if self.mode == "interval":
            if t + 1e-9 >= self._next_t:
                fire = True
                # the schedule, not t: a late tick does not shift every later shot
                self._next_t = max(self._next_t + self.interval_s, t - self.interval_s / 2)
        elif self.mode == "distance":
            x, y = float(pos_xy[0]), float(pos_xy[1])
            if self._last_xy is None:
                self._last_xy = (x, y)
            if self._pending_now:
                fire, self._pending_now = True, False
                self._last_xy = (x, y)
            elif math.hypot(x - self._last_xy[0], y - self._last_xy[1]) >= self.distance_m:
                fire = True
                self._last_xy = (x, y)
        if fire:
            self.fired += 1
        return fire

    def describe(self) -> str:
        if self.mode == "interval":
            return f"every {self.interval_s:g} s"
        if self.mode == "distance":
            return f"every {self.distance_m:g} m"
        return "off"
