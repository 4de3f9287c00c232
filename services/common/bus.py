"""The project's one way onto the Zenoh bus.

- `zenoh_config()` / `open_session()` turn the `[bus]` config section into a zenoh session
  (client, peer or router; explicit endpoints; multicast scouting off unless asked; lease and
  shared memory set deliberately).
- `Bus` wraps one session for one service: typed publishers that stamp and number messages and
  apply the topic's QoS from services.common.topics; typed subscribers whose decode failures are
  dropped, counted per key and logged at most once per `drop_log_interval_s`, never raised into
  the service; a liveliness token `sar/<vehicle>/alive/<service>`; and a health message with
  rx/tx rates and drop counters every `health_period_s`.
"""
from __future__ import annotations

import collections
import itertools
import json
import logging
import os
import threading
import time
from typing import Callable, Generic, TypeVar

import zenoh

from services.common import topics as tp
from services.common.clock import Clock, make_clock
from services.common.config import BusConfig, ProcessConfig, tx_queue_sizes
from services.common.messages import DecodeError, Message, ServiceHealthMsg
from services.common.security import identity as security_identity

log = logging.getLogger("sar.bus")
M = TypeVar("M", bound=Message)


def qos_kwargs(qos: tp.QoS) -> dict:
    """declare_publisher's keyword arguments for a catalog QoS."""
    return {"priority": getattr(zenoh.Priority, qos.priority),
            "congestion_control": getattr(zenoh.CongestionControl, qos.congestion),
            "express": qos.express}


def zenoh_config(bus: BusConfig, mode: str | None = None, listen: list[str] | None = None,
                 connect: list[str] | None = None, user: str | None = None,
                 access_control: dict | None = None) -> zenoh.Config:
    """`user`: the identity (login name, certificate) under a userpass/acl/mtls-acl profile
    when bus.security.user is empty (Bus passes its service's identity); `access_control`: a
    router's ACL under an acl profile (services.common.security.security_settings)."""
    mode = mode or bus.mode
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"bus.mode must be client, peer or router, not {mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    connect = bus.connect if connect is None else connect
    listen = (bus.router_listen if mode == "router" else bus.listen) if listen is None else listen
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(bus.multicast_scouting)))
    if mode != "client":
        # gossip would let peers learn each other's addresses outside the configured set
        conf.insert_json5("scouting/gossip/enabled", json.dumps(mode == "router"))
    conf.insert_json5("transport/link/tx/lease", json.dumps(int(bus.lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", json.dumps(int(bus.keep_alive)))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(bus.shared_memory)))
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                      json.dumps(int(bus.drop_wait_us)))
    # durable topics (AdvancedPublisher / AdvancedSubscriber) need every sample timestamped
    conf.insert_json5("timestamping/enabled", json.dumps({"router": True, "peer": True,
                                                          "client": True}))
    if mode == "router":
        # room for a burst to a congested link (the catch-up after an outage) in the link's
        # queue, instead of in the sender's thread (bus.router_tx_queue_batches)
        conf.insert_json5("transport/link/tx/queue/size",
                          json.dumps(tx_queue_sizes(bus.router_tx_queue_batches)))
    if mode == "router" and connect:
        # a router linked to another (a vehicle's to the ground's): never give up on it, and
        # reconnect after a lost link, whichever side went away
        conf.insert_json5("connect/timeout_ms", json.dumps(-1))
        conf.insert_json5("connect/exit_on_failure", json.dumps(False))
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 500,
                                                       "period_max_ms": 2000,
                                                       "period_increase_factor": 2}))
    if mode == "client":
        # Bounded first connect: a wrong password or certificate shows up only as a timeout,
        # which must end in an error. A session that did open still reconnects to a restarted
        # router (zenoh's client keeps retrying after a lost link; tested in tests/test_security_*).
        conf.insert_json5("connect/timeout_ms", json.dumps(int(bus.connect_timeout_ms)))
    sec = bus.security
    if sec.profile != "none":
        from services.common.security import apply_security, check_endpoints
        check_endpoints(sec, list(connect), "connect")
        check_endpoints(sec, list(listen), "listen")
        apply_security(conf, sec, mode, user, access_control)
    return conf


def open_session(bus: BusConfig, **kw) -> zenoh.Session:
    conf = zenoh_config(bus, **kw)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        endpoints = kw.get("connect") or bus.connect
        raise ConnectionError(
            f"could not open a zenoh session to {', '.join(endpoints)}: authentication failed "
            f"or router unreachable ({exc})") from None


class _Counters:
    """Per-key rx/tx counts and decode-drop totals, shared by a Bus's callbacks."""

    def __init__(self, log_interval_s: float):
        self.lock = threading.Lock()
        self.rx = collections.Counter()
        self.tx = collections.Counter()
        self.drops = collections.Counter()
        self._last_drop_log: dict[str, float] = {}
        self._suppressed = collections.Counter()
        self.log_interval_s = log_interval_s
        self._snap_t = time.monotonic()
        self._snap_rx = collections.Counter()
        self._snap_tx = collections.Counter()

    def drop(self, key: str, why: str) -> None:
        now = time.monotonic()
        with self.lock:
            self.drops[key] += 1
            last = self._last_drop_log.get(key, -1e9)
            if now - last < self.log_interval_s:
                self._suppressed[key] += 1
                return
            self._last_drop_log[key] = now
            n_sup, self._suppressed[key] = self._suppressed[key], 0
        more = f" (+{n_sup} more since last report)" if n_sup else ""
        log.warning("dropped malformed message on %s: %s%s", key, why, more)

    def rates(self) -> tuple[dict, dict]:
        with self.lock:
            now = time.monotonic()
            dt = max(now - self._snap_t, 1e-6)
            rx = {k: round((v - self._snap_rx[k]) / dt, 2) for k, v in self.rx.items()}
            tx = {k: round((v - self._snap_tx[k]) / dt, 2) for k, v in self.tx.items()}
            self._snap_t, self._snap_rx, self._snap_tx = now, self.rx.copy(), self.tx.copy()
        return rx, tx


# durable topics: how often a publisher says how far it got, so that a subscriber notices a
# sample it missed (a link that was down) and asks the publisher's cache for it
HEARTBEAT_S = 1.0


class TypedPublisher(Generic[M]):
    def __init__(self, bus: "Bus", key: str, msg_type: type[M], qos: tp.QoS, cache: int = 0):
        self.key, self.msg_type, self._bus = key, msg_type, bus
        session = bus.session_for(qos)
        if cache > 0:
            import zenoh.ext as zx
            self._pub = zx.declare_advanced_publisher(
                session, key, cache=zx.CacheConfig(max_samples=cache),
                sample_miss_detection=zx.MissDetectionConfig(heartbeat=HEARTBEAT_S),
                publisher_detection=True, **qos_kwargs(qos))
        else:
            self._pub = session.declare_publisher(key, **qos_kwargs(qos))
        self._seq = itertools.count(1)  # next() is atomic in CPython: no lock needed
        self._tx = bus.counters.tx

    def put(self, msg: M, stamp: float | None = None) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, not {type(msg).__name__}")
        msg.seq = next(self._seq)
        if stamp is not None:
            msg.stamp = stamp
        self._pub.put(msg.encode())
        self._tx[self.key] += 1  # diagnostics only: no lock on the hot path

    def undeclare(self) -> None:
        self._pub.undeclare()


class Latest(Generic[M]):
    """Holds the newest message of a subscription (thread-safe), with its receipt time (wall,
    and sim time on `clock` when one is given)."""

    def __init__(self, clock: Clock | None = None):
        self._lock = threading.Lock()
        self._clock = clock
        self.msg: M | None = None
        self.key: str | None = None
        self.received_at = 0.0
        self.received_sim = -float("inf")
        self.updated = threading.Event()

    def set(self, key: str, msg: M) -> None:
        sim = self._clock.now() if self._clock is not None else -float("inf")
        with self._lock:
            self.msg, self.key, self.received_at = msg, key, time.monotonic()
            self.received_sim = sim
        self.updated.set()

    def get(self) -> M | None:
        with self._lock:
            return self.msg

    def age_s(self) -> float:
        """Wall seconds since the newest message arrived (inf if none)."""
        return time.monotonic() - self.received_at if self.msg is not None else float("inf")

    def age_sim_s(self) -> float:
        """Sim seconds since the newest message arrived, on the bus's clock (inf if none)."""
        if self.msg is None or self._clock is None:
            return float("inf")
        return max(0.0, self._clock.now() - self.received_sim)


class Bus:
    """One service's view of the bus. Use as a context manager or call close()."""

    def __init__(self, cfg: ProcessConfig, service: str, vehicle: str = tp.FLEET,
                 clock: Clock | None = None, session: zenoh.Session | None = None,
                 liveliness: bool = True, health: bool = True, **session_kw):
        self.cfg, self.service, self.vehicle = cfg, service, vehicle
        if vehicle != tp.FLEET:
            tp.check_vehicle_id(vehicle)
        self.clock = clock or make_clock(cfg)
        self._owns_session = session is None
        self.session = session or open_session(
            cfg.bus, **{"user": security_identity(service, vehicle), **session_kw})
        # Over a radio link (run.ground_link = "field") what may wait for the link (BLOCK
        # topics: events, persons, plans, acks, and the durable topics' history replies) is
        # published from a session of its own. A zenoh router stops reading a session while
        # one of its BLOCK messages waits for room on a congested link, and with it that
        # session's state or setpoints: the control loop would stall each time the ground link
        # comes back and the ground catches up (docs/DEPLOYMENT.md, "Field topology").
        self._radio_session = None
        if self._owns_session and cfg.run.ground_link == "field":
            self._radio_session = open_session(
                cfg.bus, **{"user": security_identity(service, vehicle), **session_kw})
        self.counters = _Counters(cfg.bus.drop_log_interval_s)
        self.info: dict = {}  # service-specific figures, published in health
        self._subs: list = []
        self._pubs: dict[str, TypedPublisher] = {}
        self._closed = threading.Event()
        self._started = time.monotonic()
        self._token = (self.session.liveliness().declare_token(tp.alive_key(vehicle, service))
                       if liveliness else None)
        self._health_thread = None
        if health:
            self._health_pub = self.session.declare_publisher(
                tp.health_key(vehicle, service), **qos_kwargs(tp.HEALTH))
            self._health_thread = threading.Thread(target=self._health_loop, daemon=True,
                                                   name=f"health-{service}")
            self._health_thread.start()

    # -------------------------------------------------------------- publish
    def publisher(self, topic: str = "", vehicle: str | None = None, key: str | None = None,
                  msg_type: type[M] | None = None, qos: tp.QoS | None = None) -> TypedPublisher:
        """Publisher for a catalog topic (key and QoS from services.common.topics), or for an
        explicit key with an explicit type (benches, tests)."""
        cache = 0
        if key is None:
            t = tp.TOPICS[topic]
            key = t.key(vehicle or self.vehicle) if t.scope != tp.FLEET else t.key()
            msg_type, qos, cache = t.msg, t.qos, t.cache
        else:
            if msg_type is None:
                raise ValueError("an explicit key needs msg_type")
            qos = qos or tp.qos_for_key(key)
        if key not in self._pubs:
            self._pubs[key] = TypedPublisher(self, key, msg_type, qos, cache)
        return self._pubs[key]

    def publish(self, topic: str, msg: Message, vehicle: str | None = None) -> None:
        pub = self.publisher(topic, vehicle)
        pub.put(msg, stamp=msg.stamp if msg.stamp else self.clock.now())

    # -------------------------------------------------------------- subscribe
    def subscribe(self, key: str, msg_type: type[M], callback: Callable[[str, M], None],
                  durable: bool = False):
        """Decode every sample on `key` (wildcards allowed) as msg_type and call
        callback(concrete_key, msg) on zenoh's thread. Malformed payloads are dropped and
        counted; an exception in the callback is logged, never propagated into zenoh.
        durable: an AdvancedSubscriber (the publishers' cached history on joining, and the
        samples a lost link missed, recovered once it is back; each sample once)."""
        counters = self.counters
        rx = counters.rx
        decode = msg_type.decode

        fixed_key = None if ("*" in key or "$" in key) else key

        def on_sample(sample: zenoh.Sample) -> None:
            k = fixed_key or str(sample.key_expr)
            try:
                msg = decode(sample.payload.to_bytes())
            except DecodeError as exc:
                counters.drop(k, str(exc))
                return
            rx[k] += 1  # diagnostics only: no lock on the hot path
            try:
                callback(k, msg)
            except Exception:  # a service bug must not kill the zenoh callback thread
                log.exception("callback for %s failed", k)

        if durable:
            import zenoh.ext as zx
            sub = zx.declare_advanced_subscriber(
                self.session, key, on_sample,
                history=zx.HistoryConfig(detect_late_publishers=True),
                recovery=zx.RecoveryConfig(heartbeat=True), subscriber_detection=True)
        else:
            sub = self.session.declare_subscriber(key, on_sample)
        self._subs.append(sub)
        return sub

    def subscribe_topic(self, topic: str, callback: Callable[[str, Message], None],
                        vehicle: str | None = None):
        t = tp.TOPICS[topic]
        key = t.key() if t.scope == tp.FLEET else (t.key(vehicle) if vehicle else t.wildcard())
        return self.subscribe(key, t.msg, callback, durable=t.cache > 0)

    def latest(self, topic: str, vehicle: str | None = None) -> Latest:
        holder: Latest = Latest(self.clock)
        self.subscribe_topic(topic, holder.set, vehicle or self.vehicle)
        return holder

    def queue(self, topic: str, maxlen: int, vehicle: str | None = None,
              notify: threading.Event | None = None) -> "DropOldestQueue":
        """A bounded queue of the newest messages: when full, the oldest is dropped (counted).
        `notify` is set on every arrival (one waiter over several queues)."""
        q = DropOldestQueue(maxlen, notify)
        self.subscribe_topic(topic, q.put, vehicle or self.vehicle)
        return q

    # -------------------------------------------------------------- health
    def health(self) -> ServiceHealthMsg:
        rx, tx = self.counters.rates()
        with self.counters.lock:
            drops = dict(self.counters.drops)
        return ServiceHealthMsg(stamp=self.clock.now(), service=self.service,
                                vehicle=self.vehicle, pid=os.getpid(),
                                uptime_s=time.monotonic() - self._started,
                                rx_hz=rx, tx_hz=tx, drops=drops, info=dict(self.info))

    def _health_loop(self) -> None:
        period = self.cfg.bus.health_period_s
        while not self._closed.wait(period):
            try:
                self._health_pub.put(self.health().encode())
            except Exception:  # session closing underneath us
                if not self._closed.is_set():
                    log.exception("health publish failed")

    # -------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        if self._health_thread:
            self._health_thread.join(timeout=2)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
        if self._owns_session:
            self.session.close()
        if self._radio_session is not None:
            self._radio_session.close()

    def session_for(self, qos: tp.QoS) -> zenoh.Session:
        """The session a publisher of `qos` uses: BLOCK traffic apart over a radio link."""
        if self._radio_session is not None and qos.congestion == "BLOCK":
            return self._radio_session
        return self.session

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class DropOldestQueue:
    """Bounded FIFO for fast producers (camera frames): never blocks, never grows."""

    def __init__(self, maxlen: int, notify: threading.Event | None = None):
        self._q: collections.deque = collections.deque(maxlen=maxlen)
        self._cv = threading.Condition()
        self._notify = notify
        self.dropped = 0

    def put(self, key: str, msg) -> None:
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append((key, msg))
            self._cv.notify()
        if self._notify is not None:
            self._notify.set()

    def get(self, timeout: float | None = None):
        with self._cv:
            if not self._q and not self._cv.wait_for(lambda: bool(self._q), timeout):
                return None
            return self._q.popleft()

    def __len__(self) -> int:
        return len(self._q)
