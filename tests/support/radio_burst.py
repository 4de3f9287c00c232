"""Run inside a vehicle host (a network namespace, tests/test_field_link_blocking.py): one
service's Bus publishes its state at 100 Hz while it sends a burst of events that the ground,
over a rate-limited link, cannot take at once; a second session on the same host listens to the
state and prints the largest gap between two states (JSON on stdout).

    python -m tests.support.radio_burst  (config from SAR_CONFIG_JSON)"""
from __future__ import annotations

import json
import os
import threading
import time

from sar_app.config import load_config
from services.common.bus import Bus
from services.common.messages import EventMsg, VehicleStateMsg

BURST = 400            # events of ~2 kB: 800 kB, ~6 s of a 1 Mbit/s link
BEFORE_S, AFTER_S = 2.0, 8.0


def main() -> None:
    cfg = load_config(overrides=[], env={"SAR_CONFIG_JSON": os.environ["SAR_CONFIG_JSON"]})
    gaps: list[float] = []
    last = [None]

    def on_state(_k, _m):
        t = time.monotonic()
        if last[0] is not None:
            gaps.append(t - last[0])
        last[0] = t

    with Bus(cfg, "sim", "v0") as bus, Bus(cfg, "controller", "v0") as watcher:
        watcher.subscribe_topic("state", on_state, vehicle="v0")
        stop = threading.Event()

        def stream():
            while not stop.is_set():
                bus.publish("state", VehicleStateMsg(pos=[0.0, 0.0, 15.0]))
                time.sleep(0.01)
        th = threading.Thread(target=stream)
        th.start()
        time.sleep(BEFORE_S)
        n0 = len(gaps)
        for i in range(BURST):
            bus.publish("events", EventMsg(source="sim", text=f"{i:04d} " + "x" * 2000))
        time.sleep(AFTER_S)
        stop.set()
        th.join()
    during = gaps[n0:]
    print(json.dumps({"states": len(gaps) + 1, "max_gap_before_ms": round(max(gaps[:n0]) * 1e3, 1),
                      "max_gap_burst_ms": round(max(during) * 1e3, 1)}), flush=True)
    os._exit(0)   # the sessions' threads may hold the interpreter on a congested link


if __name__ == "__main__":
    main()
