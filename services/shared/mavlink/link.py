"""MAVLink 2 plumbing shared by the gateway and the sim's endpoint: per-datagram parsing with
bad-frame counting, signing set-up that never admits a wrongly signed message, key parsing and
key files.

pymavlink's `allow_unsigned_callback` is consulted for unsigned messages AND for messages whose
signature failed (wrong key, replayed timestamp): a callback that admits "unsigned" messages
therefore also admits forged ones. With a key configured we admit neither: the callback only
counts and always refuses.
"""
from __future__ import annotations

import collections
import hashlib
import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")  # pymavlink's mavutil picks the v2 dialects by this

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

_HEX = set("0123456789abcdefABCDEF")


def signing_key_bytes(text: str) -> bytes | None:
    """Config text -> 32-byte secret key: 64 hex digits as they are, any other text SHA-256
    hashed (a passphrase, like MAVProxy's `signing setup`); '' -> None (signing off)."""
    text = (text or "").strip()
    if not text:
        return None
    if len(text) == 64 and set(text) <= _HEX:
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode()).digest()


def load_signing_key_file(path: str | os.PathLike) -> bytes:
    """The 32-byte key from a file (raw, or 64 hex digits): refused unless only its owner can
    read it, since whoever reads it can fly the vehicle."""
    from pathlib import Path
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"MAVLink signing key file {p} not found (make one with `sar mavlink "
                         f"setup-signing --new-key --key-file {p} ...`)")
    mode = p.stat().st_mode & 0o777
    if mode & 0o077:
        raise ValueError(f"MAVLink signing key file {p} is readable by others (mode "
                         f"{mode:o}): chmod 600 {p}")
    data = p.read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("ascii", "replace").strip()
    if len(text) == 64 and set(text) <= _HEX:
        return bytes.fromhex(text)
    raise ValueError(f"MAVLink signing key file {p} must hold the 32-byte key, raw or as 64 hex "
                     f"digits")


def write_signing_key_file(path: str | os.PathLike, key: bytes, force: bool = False) -> None:
    """Write a key as 64 hex digits, mode 0600 (atomically: a half-written key locks the
    vehicle's link)."""
    from pathlib import Path
    p = Path(path)
    if len(key) != 32:
        raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
    if p.exists() and not force:
        raise ValueError(f"{p} exists: use --force to replace the key")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(tmp, 0o600)
    os.replace(tmp, p)


def resolve_signing_key(text: str, file: str) -> bytes | None:
    """The link's key from config: `signing_key` text (hex or passphrase) or
    `signing_key_file`; neither: signing off."""
    if text and file:
        raise ValueError("MAVLink signing: set signing_key or signing_key_file, not both")
    return load_signing_key_file(file) if file else signing_key_bytes(text)


def signing_timestamp_now() -> int:
    """MAVLink signing timestamp: 10 us units since 2015-01-01 00:00 UTC."""
    return int((max(time.time(), 1420070400) - 1420070400) * 100_000)


class FrameStats:
    """Thread-safe counters of what came off a link."""

    def __init__(self):
        self._lock = threading.Lock()
        self.datagrams = 0        # what came off the link (datagrams, or stream reads)
        self.messages = 0
        self.bad_frames = 0
        self.bad_reasons: collections.Counter = collections.Counter()
        self.unsigned_rejected = 0

    def bad(self, reason: str) -> None:
        with self._lock:
            self.bad_frames += 1
            self.bad_reasons[_reason_class(reason)] += 1

    def received(self) -> None:
        with self._lock:
            self.datagrams += 1

    def good(self, n: int = 1) -> None:
        with self._lock:
            self.messages += n

    def snapshot(self) -> dict:
        with self._lock:
            return {"datagrams": self.datagrams, "messages": self.messages,
                    "bad_frames": self.bad_frames,
                    "bad_reasons": dict(self.bad_reasons),
                    "unsigned_or_bad_signature": self.unsigned_rejected}


def _reason_class(reason: str) -> str:
    r = reason.lower()
    for key in ("signature", "crc", "length", "prefix", "truncated", "unpack"):
        if key in r:
            return key
    return "other"


def new_parser(sysid: int, compid: int) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, sysid, compid)
    mav.robust_parsing = True   # bad data comes back as MAVLink_bad_data, not an exception
    return mav


def reset_parser(mav) -> int:
    """Forget a partial frame (UDP: a datagram never continues in the next one). Returns the
    number of bytes dropped."""
    left = len(mav.buf) - mav.buf_index
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False
    return left


def parse_datagram(mav, data: bytes, stats: FrameStats, datagram: bool = True) -> list:
    """Every good message in `data`; bad frames (CRC, length, signature, junk) are counted in
    stats, never raised. datagram=False for stream links (serial/TCP) keeps partial frames."""
    out = []
    stats.received()
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception as exc:  # pymavlink raises several types on hostile input
        stats.bad(f"{type(exc).__name__}: {exc}")
        msgs = []
        if not datagram:
            reset_parser(mav)
    for m in msgs:
        if m.get_type() == "BAD_DATA":
            stats.bad(str(getattr(m, "reason", "bad data")))
        elif m.get_type() == "UNKNOWN" or getattr(m, "_type", "").startswith("UNKNOWN"):
            stats.bad("unknown message id")
        else:
            out.append(m)
    if datagram and reset_parser(mav) > 0:
        stats.bad("truncated frame")
    if out:
        stats.good(len(out))
    return out


def setup_signing(mav, key: bytes | None, link_id: int, stats: FrameStats) -> None:
    """Sign everything we send with `key` and refuse every unsigned or wrongly signed message
    (counted in stats.unsigned_rejected). key None: signing off, everything admitted."""
    s = mav.signing
    if key is None:
        s.secret_key = None
        s.sign_outgoing = False
        s.allow_unsigned_callback = None
        return
    if len(key) != 32:
        raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")

    def refuse(_mav, _msg_id) -> bool:
        with stats._lock:
            stats.unsigned_rejected += 1
        return False

    s.secret_key = key
    s.link_id = int(link_id)
    s.timestamp = signing_timestamp_now()
    s.sign_outgoing = True
    s.allow_unsigned_callback = refuse


# The autopilot's telemetry is ~230 datagrams per sim second (mavlink_gateway.rates), ~700 per
# wall second at x3; the kernel's default UDP receive buffer (212992 bytes, ~1 KiB charged per
# datagram) holds a third of a second of it. A longer stall of this process (a loaded machine,
# a GC) then dropped datagrams the link had delivered: a STATUSTEXT saying why a failsafe fired,
# a COMMAND_ACK. 4 MiB holds seconds of it (capped by net.core.rmem_max unless it may force it).
RX_BUFFER_BYTES = 4 << 20


def grow_rx_buffer(sock) -> None:
    if not isinstance(sock, socket.socket):
        return
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RX_BUFFER_BYTES)
            return
        except OSError:
            continue
