"""Run a quadrotor + its MAVLink endpoint in real time (scaled by run.speed) on a thread: what the
sim service does on a wall clock, in a few lines, for tests, benches and `sar` tools that need a
live PX4-like vehicle without the whole stack (its peers use a WallClock of run.speed).

    runner = EndpointRunner(cfg, vehicle_index=0).start()
    ... talk MAVLink to 127.0.0.1:(autopilot_port + i) ...
    runner.stop()
"""
from __future__ import annotations

import threading
import time

from services.sim.mavlink_endpoint import SimMavlinkEndpoint
from services.sim.quadrotor import Quadrotor


class EndpointRunner:
    def __init__(self, cfg, vehicle_index: int = 0, pos=(0.0, 0.0, 0.0), gcs_link: bool = True,
                 record_setpoints: bool = False, quad: Quadrotor | None = None):
        self.cfg = cfg
        self.quad = quad or Quadrotor(cfg.sim.airframe, cfg.sim, seed=cfg.run.seed + vehicle_index)
        if quad is None:
            self.quad.reset(pos=pos)
        self.ep = SimMavlinkEndpoint(self.quad, cfg, vehicle_index, gcs_link=gcs_link,
                                     record_setpoints=record_setpoints, wall_clock=True)
        self.dt = 1.0 / cfg.sim.control_hz
        self.speed = cfg.run.speed
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._th: threading.Thread | None = None
        self.overruns = 0
        self.error: BaseException | None = None

    @property
    def t(self) -> float:
        return self.quad.t

    def start(self) -> "EndpointRunner":
        self._th = threading.Thread(target=self._loop, name="sim-px4", daemon=True)
        self._th.start()
        return self

    def _loop(self) -> None:
        period = self.dt / self.speed
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                with self._lock:
                    sp = self.ep.step(self.quad.t, self.dt)
                    self.quad.step(sp, self.dt)
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -0.5:     # far behind: do not sprint to catch up
                    self.overruns += 1
                    next_t = time.monotonic()
        except BaseException as exc:  # surfaced to the test / bench that owns the runner
            self.error = exc

    def locked(self):
        """Hold the sim still while reading or poking its state from another thread."""
        return self._lock

    def stop(self) -> None:
        self._stop.set()
        if self._th is not None:
            self._th.join(timeout=5)
        self.ep.close()
