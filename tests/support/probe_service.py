"""A minimal real service for foundation tests: subscribes `state`, counts, publishes nothing.

It runs through the same entry point as every stack service (`python -m sar_app.service
probe_service`: bus, liveliness, health, signals).
`--crash-after S` makes it exit with code 7 after S seconds (to test the launcher's restarts).
"""
import sys
import time


NAME = "probe"


def run(ctx):
    seen = []
    ctx.bus.subscribe_topic("state", lambda k, m: seen.append(m.seq), vehicle=ctx.vehicle)
    crash_after = float(ctx.argv[ctx.argv.index("--crash-after") + 1]) if "--crash-after" in ctx.argv else None
    t0 = time.monotonic()
    while not ctx.stopping.wait(0.05):
        ctx.bus.info["states_seen"] = len(seen)
        if crash_after is not None and time.monotonic() - t0 > crash_after:
            ctx.log.error("crashing on purpose")
            sys.exit(7)

