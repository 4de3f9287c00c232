"""The downlink service (on board, one per vehicle): what the vehicle sends its ground station
over a radio link, thinned (services/downlink/thinning.py).

    in:  state (100 Hz sim), camera/frame (by distance), on the vehicle's own router
    out: downlink/state (downlink.state_hz), downlink/frame (downlink.frame_hz, downscaled)

With run.ground_link = "field" the ground station and the coordinator take these instead of
the full-rate topics, so only the thinned copies cross the link (zenoh routes a key only to
the hosts that subscribe to it). Persons, events, plans, statuses and detections are not
thinned: the ground needs every one.
"""
from __future__ import annotations

import threading
import time

from services.common.service import ServiceContext
from services.downlink.thinning import RateGate, thin_frame

NAME = "downlink"


def run(ctx: ServiceContext) -> None:
    cfg = ctx.cfg.downlink
    bus = ctx.bus
    state_pub = bus.publisher("downlink/state")
    frame_pub = bus.publisher("downlink/frame")
    state_gate, frame_gate = RateGate(cfg.state_hz), RateGate(cfg.frame_hz)
    pending: list = []
    wake = threading.Event()
    counts = {"state": 0, "frames": 0, "frames_bad": 0}

    def on_state(key, msg) -> None:
        if state_gate.passes(time.monotonic()):
            state_pub.put(msg, stamp=msg.stamp)
            counts["state"] += 1

    def on_frame(key, msg) -> None:
        if frame_gate.passes(time.monotonic()):
            pending[:] = [msg]       # re-encoded off the bus thread
            wake.set()

    bus.subscribe_topic("state", on_state, ctx.vehicle)
    bus.subscribe_topic("camera/frame", on_frame, ctx.vehicle)
    ctx.log.info("downlink of %s: state %.1f Hz, frames %.2f Hz at %d px", ctx.vehicle,
                 cfg.state_hz, cfg.frame_hz, cfg.frame_max_px)
    while not ctx.stopping.is_set():
        if not wake.wait(0.5):
            continue
        wake.clear()
        for msg in pending[:]:
            pending.clear()
            try:
                frame_pub.put(thin_frame(msg, cfg.frame_max_px, cfg.frame_jpeg_quality),
                              stamp=msg.stamp)
                counts["frames"] += 1
            except ValueError as exc:
                counts["frames_bad"] += 1
                ctx.log.warning("%s", exc)
        bus.info = dict(counts)
