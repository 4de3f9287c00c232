"""Record and replay of bus traffic.

Format (why not MCAP): our payloads already are self-describing msgpack messages with type and
schema version inside, so the log is a plain msgpack stream: a header map
{"format": "sar-rec", "version": 1, "started_wall": float, "keys": str} followed by one array
[t_rel_s, key, payload] per sample, t_rel_s being wall seconds since the recording started.
msgpack items are self-delimiting, so the file is appendable, needs no index and survives a
crash: a truncated last record is detected and ignored on read. MCAP would add a dependency and
a schema layer that duplicates the catalog for no gain here.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import BinaryIO, Iterator

import msgpack
import zenoh

from services.common.bus import qos_kwargs
from services.common.topics import qos_for_key

FORMAT = "sar-rec"
VERSION = 1


class Recorder:
    """Subscribes to `keys` on a session and appends every sample to `path`."""

    def __init__(self, session: zenoh.Session, path: str | Path, keys: str = "sar/**"):
        self.path = Path(path)
        self._f: BinaryIO = self.path.open("wb")
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self.count = 0
        self._f.write(msgpack.packb({"format": FORMAT, "version": VERSION,
                                     "started_wall": time.time(), "keys": keys}))
        self._sub = session.declare_subscriber(keys, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        rec = msgpack.packb([time.monotonic() - self._t0, str(sample.key_expr),
                             sample.payload.to_bytes()], use_bin_type=True)
        with self._lock:
            if self._f.closed:
                return
            self._f.write(rec)
            self.count += 1

    def close(self) -> None:
        self._sub.undeclare()
        with self._lock:
            self._f.flush()
            self._f.close()


def read_recording(path: str | Path) -> tuple[dict, Iterator[tuple[float, str, bytes]]]:
    """Header and an iterator over (t_rel_s, key, payload). Raises ValueError if the file is not
    a recording; a truncated tail ends the iteration quietly."""
    f = Path(path).open("rb")
    unpacker = msgpack.Unpacker(f, raw=False)
    try:
        header = next(unpacker)
    except (StopIteration, ValueError, msgpack.UnpackException) as exc:
        f.close()
        raise ValueError(f"{path}: not a sar recording ({exc.__class__.__name__})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        f.close()
        raise ValueError(f"{path}: not a sar recording (bad header)")
    if header.get("version") != VERSION:
        f.close()
        raise ValueError(f"{path}: recording version {header.get('version')}, expected {VERSION}")

    def records():
        try:
            for item in unpacker:
                if (not isinstance(item, list) or len(item) != 3
                        or not isinstance(item[1], str) or not isinstance(item[2], bytes)):
                    raise ValueError(f"{path}: corrupt record {item!r:.60}")
                yield float(item[0]), item[1], item[2]
        except msgpack.OutOfData:
            return
        finally:
            f.close()

    return header, records()


def replay(session: zenoh.Session, path: str | Path, speed: float = 1.0,
           stop: threading.Event | None = None) -> int:
    """Republish a recording with its original relative timing divided by `speed`, each key with
    its catalog QoS. Returns the number of samples sent."""
    if speed <= 0:
        raise ValueError("replay speed must be > 0")
    _, records = read_recording(path)
    pubs: dict[str, zenoh.Publisher] = {}
    t_start = time.monotonic()
    n = 0
    for t_rel, key, payload in records:
        if stop is not None and stop.is_set():
            break
        delay = t_start + t_rel / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pub = pubs.get(key)
        if pub is None:
            pub = pubs[key] = session.declare_publisher(key, **qos_kwargs(qos_for_key(key)))
        pub.put(payload)
        n += 1
    for pub in pubs.values():
        pub.undeclare()
    return n
