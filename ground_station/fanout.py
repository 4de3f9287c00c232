"""The station's fan-out to live-stream clients, on the web server's event loop.

The ticker sends each vehicle's newest telemetry at `stream_rate_hz`. Each client holds at most
one pending telemetry message per vehicle (a slow client gets fewer, never older, updates) and a
bounded queue of discrete messages (detections, persons, events); overflowing that queue, or a
send blocked longer than `client_send_timeout_s`, drops the client. Messages are JSON-encoded
once for all clients; `broadcast` may be called from any thread.

Fanout is a part of ground_station.station.GroundStation (it uses the station's `gs` config,
`lock`, `vehicles`, `store`, `mosaic` and the live picture's views).
"""
from __future__ import annotations

import asyncio
import collections
import json
import logging
import time

from ground_station.json_safe import plain

log = logging.getLogger("sar.ground_station")


class StreamClient:
    """One live-stream connection's outbox (see module docstring)."""

    def __init__(self, name: str, maxlen: int):
        self.name = name
        self.queue: collections.deque[str] = collections.deque()
        self.maxlen = maxlen
        self.telemetry: dict[str, str] = {}
        self.wake = asyncio.Event()
        self.dropped: str = ""
        self.sent = 0
        self.coalesced = 0

    def push(self, text: str) -> None:
        if self.dropped:
            return
        if len(self.queue) >= self.maxlen:
            self.dropped = f"queue overflow ({self.maxlen} messages not taken)"
        else:
            self.queue.append(text)
        self.wake.set()

    def push_telemetry(self, vehicle: str, text: str) -> None:
        if vehicle in self.telemetry:
            self.coalesced += 1
        self.telemetry[vehicle] = text
        self.wake.set()

    async def next_batch(self) -> list[str]:
        """Wait for something to send; discrete messages first, then newest telemetry."""
        while not (self.queue or self.telemetry or self.dropped):
            self.wake.clear()
            await self.wake.wait()
        out = list(self.queue)
        self.queue.clear()
        out.extend(self.telemetry.values())
        self.telemetry.clear()
        return out


class Fanout:
    """Stream clients and what is sent to them."""

    def attach_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def broadcast(self, msg: dict) -> None:
        """Thread-safe: queue `msg` for every stream client."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        text = json.dumps(plain(msg), separators=(",", ":"))
        try:
            loop.call_soon_threadsafe(self._fanout, text)
        except RuntimeError:  # loop closing
            pass

    def _fanout(self, text: str) -> None:
        for c in list(self.clients):
            c.push(text)

    async def ticker(self) -> None:
        period = 1.0 / self.gs.stream_rate_hz
        next_t = time.monotonic()
        health_every = max(int(round(self.gs.stream_rate_hz)), 1)
        n = 0
        while True:
            next_t += period
            await asyncio.sleep(max(next_t - time.monotonic(), 0.0))
            if next_t < time.monotonic() - 1.0:
                next_t = time.monotonic()  # fell far behind: do not burst
            n += 1
            with self.lock:
                lives = list(self.vehicles.values())
            for live in lives:
                if live.state is None or live.state_n == live.state_sent_n:
                    continue
                live.state_sent_n = live.state_n
                t = self.telemetry(live)
                text = json.dumps(t, separators=(",", ":"))
                for c in list(self.clients):
                    c.push_telemetry(live.vehicle, text)
            if n % health_every == 0 and self.clients:
                links = {live.vehicle: self.link(live) for live in lives}
                home = self.home()
                text = json.dumps({"type": "link", "vehicles": links,
                                   "home": plain(home.__dict__) if home else None,
                                   "mosaic": plain(self.mosaic_info()) if self.mosaic else None,
                                   "db": {"available": self.store.available,
                                          "error": self.store.error}}, separators=(",", ":"))
                for c in list(self.clients):
                    c.push_telemetry("__link__", text)

    def add_client(self, name: str) -> StreamClient:
        c = StreamClient(name, self.gs.client_queue_len)
        self.clients.add(c)
        c.push(json.dumps(plain(self.snapshot()), separators=(",", ":")))
        return c

    def remove_client(self, c: StreamClient) -> None:
        if c in self.clients:
            self.clients.discard(c)
            if c.dropped:
                self.clients_dropped += 1
                log.warning("stream client %s dropped: %s", c.name, c.dropped)
