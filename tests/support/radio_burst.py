"""Run inside a vehicle host (a network namespace, tests/test_field_link_blocking.py): one
service's Bus publishes its state at 100 Hz (heard on board only) and its autopilot status at
10 Hz (heard by the ground, DROP) while `senders` services (each a Bus of its own, the state's
among them) send the ground more events than a rate-limited link can take at once; a separate
session on the same host listens to the state and prints the largest gap between two states
(JSON on stdout).

mode "live": the events are published while the ground listens. Mode "history": they are
published first, into each service's cache, and the line "cached" printed; the ground then
joins (the test starts it) and takes them as history, every cache answering at once, as when a
vehicle's link comes back. The test creates the file GO once the ground has subscribed, and the
window runs AFTER_S from then: a ground that was slow to start must not leave its catch-up
outside the window (or cut it short), where no gap would be measured.

    python -m tests.support.radio_burst SENDERS live|history [GO]  (config from SAR_CONFIG_JSON)"""
from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time

from sar_app.config import load_config
from services.common.bus import Bus
from services.common.messages import AutopilotStatusMsg, EventMsg, VehicleStateMsg

BURST = 400            # events of ~2 kB per sender: 800 kB, ~6 s of a 1 Mbit/s link (a
                       # quarter of it each from the caches)
BEFORE_S, AFTER_S = 2.0, 8.0
GO_TIMEOUT_S = 120.0
SENDERS = ("sim", "executor", "detector", "downlink", "mavlink_gateway")


def main() -> None:
    senders = int(sys.argv[1]) if len(sys.argv) > 1 else 1
    mode = sys.argv[2] if len(sys.argv) > 2 else "live"
    go = sys.argv[3] if len(sys.argv) > 3 else None
    cfg = load_config(overrides=[], env={"SAR_CONFIG_JSON": os.environ["SAR_CONFIG_JSON"]})
    gaps: list[float] = []
    last = [None]

    def on_state(_k, _m):
        t = time.monotonic()
        if last[0] is not None:
            gaps.append(t - last[0])
        last[0] = t

    with contextlib.ExitStack() as stack:
        buses = [stack.enter_context(Bus(cfg, s, "v0")) for s in SENDERS[:senders]]
        bus = buses[0]
        watcher = stack.enter_context(Bus(cfg, "controller", "v0"))
        watcher.subscribe_topic("state", on_state, vehicle="v0")
        stop = threading.Event()

        put_s = [0.0]     # the longest publish call: a stall in the sender, not the router

        def stream():
            n = 0
            while not stop.is_set():
                t0 = time.monotonic()
                bus.publish("state", VehicleStateMsg(pos=[0.0, 0.0, 15.0]))
                put_s[0] = max(put_s[0], time.monotonic() - t0)
                if n % 10 == 0:
                    bus.publish("autopilot/status", AutopilotStatusMsg(connected=True))
                n += 1
                time.sleep(0.01)

        def burst(b: Bus):
            for i in range(BURST if mode == "live" else BURST // 4):
                b.publish("events", EventMsg(source=b.service, text=f"{i:04d} " + "x" * 2000))

        if mode == "history":
            for b in buses:
                burst(b)
            print("cached", flush=True)
        th = threading.Thread(target=stream)
        th.start()
        time.sleep(BEFORE_S)
        # history: the ground may join at any moment after "cached"; every gap counts
        n0 = len(gaps) if mode == "live" else 0
        if mode == "live":
            for b in buses:
                threading.Thread(target=burst, args=(b,), daemon=True).start()
        elif go:
            deadline = time.monotonic() + GO_TIMEOUT_S
            while not os.path.exists(go):
                if time.monotonic() > deadline:
                    print(f"no {go} within {GO_TIMEOUT_S:.0f} s", flush=True)
                    os._exit(3)
                time.sleep(0.05)
        time.sleep(AFTER_S)
        stop.set()
        th.join()
        # a stream that stopped and never came back is the longest gap of all
        if last[0] is not None:
            gaps.append(time.monotonic() - last[0])
        during = gaps[n0:]
        print(json.dumps({"senders": senders, "mode": mode, "states": len(gaps) + 1,
                          "max_gap_before_ms": round(max(gaps[:n0]) * 1e3, 1) if n0 else None,
                          "max_gap_burst_ms": round(max(during) * 1e3, 1),
                          "max_state_put_ms": round(put_s[0] * 1e3, 1)}), flush=True)
        os._exit(0)   # the sessions' threads may hold the interpreter on a congested link


if __name__ == "__main__":
    main()
