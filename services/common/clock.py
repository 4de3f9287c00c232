"""Sim time: one clock abstraction for every process of a run (ROS's /clock + use_sim_time).

    clock = make_clock(cfg)            # what serve() hands every service as ctx.clock
    t = clock.now()                    # sim seconds
    clock.wait_until(t + 0.02, stop)   # until sim time reaches t + 0.02 (or stop, or a wall cap)

Two kinds, chosen by `run.clock`:
- `WallClock` ("wall"): sim time = (wall - run.epoch) * run.speed, the same in every process
  of a run. For a real autopilot (PX4 SITL without lockstep, hardware), where nobody can hold
  time back and the stack has to keep up (it reports frame drops and setpoint gaps).
- `LockstepClock` ("lockstep", the default with the simulator): sim time is what the clock
  owner (the sim, services/sim/lockstep_gates.py) last published on `sar/fleet/clock`. Time stands
  still until the owner advances it, and the owner advances a control tick only when the
  controller has answered the last state, the detector has finished its frames and the planner
  has ticked (each with a stall timeout). `run.speed` is then a ceiling, not a rate.

Wall-clock durations (link timeouts, retries, liveliness) stay wall-clock in both kinds: a
MAVLink link or a process that died times out in seconds of the machine, whatever the sim does.
"""
from __future__ import annotations

import math
import threading
import time


class Clock:
    """Sim time for one process. `lockstep` says whether time can stand still."""
    lockstep = False

    def now(self) -> float:
        raise NotImplementedError

    def wait_until(self, t_sim: float, stop: threading.Event | None = None,
                   max_wall_s: float = 0.05) -> bool:
        """Block until sim time >= t_sim, `stop` is set, or max_wall_s of wall time passed.
        True when t_sim was reached."""
        raise NotImplementedError

    def sleep(self, dt_sim: float, stop: threading.Event | None = None) -> None:
        """Wait dt_sim of sim time (however long that takes in wall time), or until stop."""
        target = self.now() + dt_sim
        while not (stop is not None and stop.is_set()):
            if self.wait_until(target, stop, 0.25):
                return

    @property
    def speed(self) -> float:
        """Nominal sim seconds per wall second (WallClock: exact; lockstep: the ceiling,
        0 = none). Only for reports: no service may turn sim durations into wall durations."""
        raise NotImplementedError


class WallClock(Clock):
    """Sim time = (wall - epoch) * speed. All processes of a run share epoch and speed."""

    def __init__(self, speed: float = 1.0, epoch: float | None = None):
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"a wall clock needs a speed > 0, got {speed!r}")
        self._speed = float(speed)
        self.epoch = time.time() if not epoch else float(epoch)

    @property
    def speed(self) -> float:
        return self._speed

    def now(self) -> float:
        return (time.time() - self.epoch) * self._speed

    def wait_until(self, t_sim, stop=None, max_wall_s=0.05) -> bool:
        left = (t_sim - self.now()) / self._speed
        if left <= 0:
            return True
        wait = min(left, max_wall_s)
        if stop is not None:
            stop.wait(wait)
        else:
            time.sleep(wait)
        return self.now() >= t_sim


class LockstepClock(Clock):
    """Sim time as the clock owner publishes it: `advance(t)` (the owner calls it directly;
    every other process through `attach(bus)`, a subscription to `sar/fleet/clock`).
    Before the first tick now() is 0; time never goes backwards (a stale message is ignored)."""
    lockstep = True

    def __init__(self, speed_ceiling: float = 0.0):
        self._ceiling = float(speed_ceiling)
        self._t = 0.0
        self._cv = threading.Condition()
        self.ticks = 0
        self.last_tick_wall = -math.inf

    @property
    def speed(self) -> float:
        return self._ceiling

    def now(self) -> float:
        return self._t

    def advance(self, t_sim: float) -> None:
        with self._cv:
            if t_sim > self._t:
                self._t = float(t_sim)
                self.ticks += 1
                self.last_tick_wall = time.monotonic()
                self._cv.notify_all()

    def wait_until(self, t_sim, stop=None, max_wall_s=0.05) -> bool:
        deadline = time.monotonic() + max_wall_s
        with self._cv:
            while self._t < t_sim:
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                # short slices: `stop` is an Event, not part of this condition
                self._cv.wait(min(left, 0.05))
        return True

    def attach(self, bus) -> "LockstepClock":
        """Follow the owner's `clock` topic on this bus."""
        bus.subscribe_topic("clock", lambda _k, msg: self.advance(msg.stamp))
        return self


def make_clock(cfg) -> Clock:
    """The clock of a run's process: lockstep when run.clock says so, else wall."""
    run = cfg.run
    if run.clock == "lockstep":
        return LockstepClock(run.speed)
    return WallClock(run.speed, run.epoch)
