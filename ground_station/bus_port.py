"""What the ground station needs of a bus (StationBus), and InMemoryBus: the same in one process,
without zenoh, for tests and tools that drive a station directly.

services.common.bus.Bus is the real one: the station only subscribes to catalog topics (and the
health wildcard), publishes catalog messages and reads the run's clock.
"""
from __future__ import annotations

import threading
from typing import Callable, Protocol

from services.common import topics as tp
from services.common.clock import Clock, WallClock
from services.common.messages import Message


class StationBus(Protocol):
    clock: Clock

    def subscribe_topic(self, topic: str, callback: Callable[[str, Message], None],
                        vehicle: str | None = None): ...

    def subscribe(self, key: str, msg_type: type, callback: Callable[[str, Message], None],
                  durable: bool = False): ...

    def publish(self, topic: str, msg: Message, vehicle: str | None = None) -> None: ...


def key_matches(pattern: str, key: str) -> bool:
    """A zenoh key expression's `*` (one chunk) and `**` (any number of chunks) on `/` chunks."""
    def match(p: list[str], k: list[str]) -> bool:
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])
    return match(pattern.split("/"), key.split("/"))


class InMemoryBus:
    """Catalog topics delivered to subscribers in this process, synchronously on the
    publisher's thread, through the wire encoding (what a subscriber gets is decoded bytes, as
    from zenoh). `published` keeps every (key, message) put, for tests to read."""

    def __init__(self, clock: Clock | None = None):
        self.clock = clock or WallClock()
        self._subs: list[tuple[str, type, Callable]] = []
        self._lock = threading.Lock()
        self.published: list[tuple[str, Message]] = []

    def subscribe(self, key: str, msg_type: type, callback: Callable[[str, Message], None],
                  durable: bool = False):
        with self._lock:
            self._subs.append((key, msg_type, callback))

    def subscribe_topic(self, topic: str, callback: Callable[[str, Message], None],
                        vehicle: str | None = None):
        t = tp.TOPICS[topic]
        key = t.key() if t.scope == tp.FLEET else (t.key(vehicle) if vehicle else t.wildcard())
        return self.subscribe(key, t.msg, callback)

    def put(self, key: str, msg: Message) -> None:
        """Deliver `msg` on the concrete `key` (what a publisher elsewhere would send)."""
        payload = msg.encode()
        with self._lock:
            self.published.append((key, msg))
            subs = [s for s in self._subs if key_matches(s[0], key)]
        for _pattern, msg_type, callback in subs:
            callback(key, msg_type.decode(payload))

    def publish(self, topic: str, msg: Message, vehicle: str | None = None) -> None:
        if not msg.stamp:
            msg.stamp = self.clock.now()
        self.put(tp.TOPICS[topic].key(vehicle), msg)
