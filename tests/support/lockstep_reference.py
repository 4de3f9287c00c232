"""A planner stand-in for tests that fly the sim in lockstep without the planner: one fixed
reference at each 50 Hz planner tick of sim time, reported on `lockstep/ack` as the planner
does, so the sim holds time for it (no tests in here)."""
from __future__ import annotations

import math
import threading

from services.common.messages import LockstepAckMsg, ReferenceMsg

TICK_S = 0.02


class LockstepReference(threading.Thread):
    def __init__(self, bus, pos, mode: str = "track", vehicle: str = "v0"):
        super().__init__(daemon=True)
        self.bus, self.pos, self.mode = bus, list(pos), mode
        self.stop_ev = threading.Event()
        self.pub = bus.publisher("reference", vehicle)
        self.ack = bus.publisher("lockstep/ack", vehicle)
        self.ticks = 0

    def run(self):
        clock = self.bus.clock
        k = math.ceil(clock.now() / TICK_S - 1e-6)
        while not self.stop_ev.is_set():
            t = k * TICK_S
            if not clock.wait_until(t - 1e-9, self.stop_ev, 0.05):
                continue
            self.pub.put(ReferenceMsg(pos=self.pos, mode=self.mode), stamp=t)
            self.ack.put(LockstepAckMsg(service="executor", period_s=TICK_S), stamp=t)
            self.ticks += 1
            k = max(k + 1, math.ceil(clock.now() / TICK_S - 1e-6))

    def stop(self):
        self.stop_ev.set()
        self.join(2.0)
