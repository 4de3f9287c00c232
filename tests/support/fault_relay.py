"""A lossy, delaying UDP relay for the MAVLink link (no tests in here).

    sim endpoint (binds autopilot_port, sends to gateway_port = relay.listen_port)
        <-> relay <->  gateway (udpin on its own port, answers the relay's second socket)

Each datagram is dropped with probability `loss` (per direction), or held `delay_s` before it
goes on; `blackout(direction, s)` drops everything one way (or both) for s wall seconds.
Directions: "up" = gateway -> sim (setpoints, commands), "down" = sim -> gateway (telemetry)."""
from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time

from services.shared.mavlink.link import grow_rx_buffer  # the gateway's own: 4 MiB


class UdpRelay:
    def __init__(self, autopilot_addr: tuple[str, int], gateway_addr: tuple[str, int],
                 seed: int = 0):
        self.autopilot_addr, self.gateway_addr = autopilot_addr, gateway_addr
        self.sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sim_side.bind(("127.0.0.1", 0))
        self.gw_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gw_side.bind(("127.0.0.1", 0))
        # The relay is a thread of the test process: when that stalls (a loaded machine), the
        # kernel's default 208 KiB buffer (a third of a second of telemetry) overflows and drops
        # datagrams the test did not mean to drop (a failsafe STATUSTEXT went missing once, in
        # the relay's buffer or the gateway's: both are 4 MiB now).
        for sock in (self.sim_side, self.gw_side):
            grow_rx_buffer(sock)
        self.listen_port = self.sim_side.getsockname()[1]
        self.loss = {"up": 0.0, "down": 0.0}
        self.delay_s = {"up": 0.0, "down": 0.0}
        self._black_until = {"up": 0.0, "down": 0.0}
        self.counts = {"up": 0, "down": 0, "dropped_up": 0, "dropped_down": 0}
        self.max_stall_s = 0.0           # longest wait between two loop turns (diagnostics)
        self._rng = random.Random(seed)
        self._held: list = []            # (release time, n, socket, address, data)
        self._n = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> "UdpRelay":
        self._th.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._th.join(2)
        self.sim_side.close()
        self.gw_side.close()

    def set(self, loss: float | None = None, delay_s: float | None = None,
            direction: str = "both") -> None:
        with self._lock:
            for d in (("up", "down") if direction == "both" else (direction,)):
                if loss is not None:
                    self.loss[d] = loss
                if delay_s is not None:
                    self.delay_s[d] = delay_s

    def blackout(self, seconds: float, direction: str = "both") -> float:
        """Drop everything for `seconds` from now; returns the monotonic start time."""
        t0 = time.monotonic()
        with self._lock:
            for d in (("up", "down") if direction == "both" else (direction,)):
                self._black_until[d] = t0 + seconds
        return t0

    def _forward(self, d: str, sock, addr, data: bytes, now: float) -> None:
        with self._lock:
            self.counts[d] += 1
            if now < self._black_until[d] or self._rng.random() < self.loss[d]:
                self.counts[f"dropped_{d}"] += 1
                return
            delay = self.delay_s[d]
            if delay <= 0:
                sock.sendto(data, addr)
                return
            self._n += 1
            heapq.heappush(self._held, (now + delay, self._n, sock, addr, data))

    def _loop(self) -> None:
        socks = [self.sim_side, self.gw_side]
        last = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                wait = min(0.05, max(0.0, self._held[0][0] - time.monotonic())) \
                    if self._held else 0.05
            r, _, _ = select.select(socks, [], [], wait)
            now = time.monotonic()
            self.max_stall_s = max(self.max_stall_s, now - last - wait)
            last = now
            for s in r:
                try:
                    data, _ = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.sim_side:     # from the sim's endpoint: telemetry to the gateway
                    self._forward("down", self.gw_side, self.gateway_addr, data, now)
                else:                      # from the gateway: setpoints to the autopilot
                    self._forward("up", self.sim_side, self.autopilot_addr, data, now)
            with self._lock:
                while self._held and self._held[0][0] <= now:
                    _, _, sock, addr, data = heapq.heappop(self._held)
                    try:
                        sock.sendto(data, addr)
                    except OSError:
                        pass

