"""The gateway's MAVLink link to one autopilot: opening it (pymavlink, MAVLink 2 signing), sending
(one sender at a time), receiving (a datagram or a read, parsed, bad frames counted) and the
receive side's health figures.
"""
from __future__ import annotations

import collections
import logging
import math
import select
import threading
import time

import numpy as np

from services.mavlink_gateway.config import GatewayConfig
from services.mavlink_gateway.stream import append_windowed
from services.shared.mavlink.link import (FrameStats, grow_rx_buffer, parse_datagram,
                                           resolve_signing_key, setup_signing)

log = logging.getLogger("sar.mavlink_gateway")


def connection_string(cfg: GatewayConfig, vehicle_index: int) -> str:
    if cfg.connection:
        return cfg.connection.replace("{port}", str(cfg.gateway_port + vehicle_index))
    return f"udpin:{cfg.host}:{cfg.gateway_port + vehicle_index}"


class RxHealth:
    """Arrival times and MAVLink sequence gaps of the autopilot's messages: what a lossy or
    delaying link shows on this side."""

    def __init__(self, target_system: int, window_s: float):
        self.target_system, self.window_s = target_system, window_s
        self.times: collections.deque = collections.deque(maxlen=20000)
        self.last_seq: dict[tuple[int, int], int] = {}
        self.received = 0
        self.lost = 0

    def note(self, msgs, now: float) -> None:
        """Count the autopilot's messages, and those its sequence numbers say went missing."""
        for m in msgs:
            if m.get_srcSystem() != self.target_system:
                continue
            src = (m.get_srcSystem(), m.get_srcComponent())
            seq = m.get_seq()
            last = self.last_seq.get(src)
            if last is not None:
                missing = (seq - last - 1) % 256
                if missing < 128:      # a larger jump is a reordered or repeated frame
                    self.lost += missing
            self.last_seq[src] = seq
            self.received += 1
            append_windowed(self.times, now, self.window_s)

    def figures(self, now: float, window_s: float | None = None) -> dict:
        """Largest gap [ms] between the autopilot's messages over the window (the silence now
        included), and the fraction of its messages lost so far (MAVLink sequence gaps)."""
        window = window_s or self.window_s
        ts = [t for t in list(self.times) if now - t <= window]
        gap = max([*(np.diff(ts) if len(ts) > 1 else []), now - ts[-1]]) if ts else math.nan
        total = self.received + self.lost
        return {"rx_max_gap_ms": float(gap * 1e3) if math.isfinite(gap) else None,
                "rx_lost": self.lost,
                "rx_loss_frac": round(self.lost / total, 4) if total else 0.0}


class Link:
    """One pymavlink connection, opened by open(); send() and receive() from any thread."""

    def __init__(self, cfg: GatewayConfig, conn_str: str, target_system: int, stats: FrameStats):
        self.cfg, self.conn_str, self.target_system, self.stats = cfg, conn_str, target_system, stats
        self.conn = None
        self._send_lock = threading.Lock()
        self._datagram = False
        self._udp_server = False

    def open(self) -> "Link":
        from pymavlink import mavutil
        key = resolve_signing_key(self.cfg.signing_key, self.cfg.signing_key_file)
        try:
            self.conn = mavutil.mavlink_connection(
                self.conn_str, source_system=self.target_system,
                source_component=self.cfg.component_id, dialect="common", autoreconnect=True)
        except Exception as exc:
            raise ConnectionError(f"cannot open MAVLink connection {self.conn_str!r}: {exc}") from None
        self._datagram = self.conn_str.startswith(("udp", "udpin", "udpout", "udpbcast"))
        self._udp_server = bool(getattr(self.conn, "udp_server", False))
        if self._datagram:
            grow_rx_buffer(getattr(self.conn, "port", None))
        self.conn.mav.robust_parsing = True
        setup_signing(self.conn.mav, key, self.cfg.signing_link_id, self.stats)
        return self

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass

    def send(self, msg) -> bool:
        if self.conn is None:
            return False
        try:
            with self._send_lock:
                self.conn.mav.send(msg)
            return True
        except Exception as exc:   # udpin before the first packet has no peer yet
            log.debug("send %s failed: %s", msg.get_type(), exc)
            return False

    def receive(self, timeout_s: float = 0.1) -> list:
        """The messages of one datagram (or read), [] when nothing came within timeout_s."""
        fd = getattr(self.conn, "fd", None)
        try:
            if fd is not None:
                r, _, _ = select.select([fd], [], [], timeout_s)
                if not r:
                    return []
            addr = None
            if self._udp_server:
                # read the socket ourselves: mavutil would point its replies at whoever sent the
                # last datagram, junk included; we follow only the autopilot
                data, addr = self.conn.port.recvfrom(65535)
            else:
                data = self.conn.recv()
        except BlockingIOError:
            return []
        except Exception as exc:
            log.debug("receive failed: %s", exc)
            time.sleep(0.05)
            return []
        if not data:
            if fd is None:
                time.sleep(0.005)
            return []
        msgs = parse_datagram(self.conn.mav, data, self.stats, datagram=self._datagram)
        if addr is not None and any(m.get_srcSystem() == self.target_system
                                    and m.get_type() == "HEARTBEAT" for m in msgs):
            if self.conn.clients != {addr}:
                self.conn.clients_last_alive[addr] = time.time()
                self.conn.clients = {addr}   # replies go to the autopilot alone
            self.conn.clients_last_alive[addr] = time.time()
        return msgs
