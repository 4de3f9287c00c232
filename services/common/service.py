"""What every service process shares: its context, logging, bus, clean stop.

A service module defines `NAME`, `run(ctx: ServiceContext) -> None`, which loops until
`ctx.stopping` is set, and optionally `add_args(parser)` and `FLEET_LEVEL = True`. The process
entry point is the application's: `python -m sar_app.service services.<name>.service --vehicle
v0` parses the arguments, composes the run's config (SAR_CONFIG_JSON, --set) and calls `serve`.
SIGTERM / SIGINT set `ctx.stopping`; the bus (liveliness token, health) is closed on the way out.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable

from services.common.bus import Bus
from services.common.clock import Clock, make_clock


@dataclass
class ServiceContext:
    name: str
    vehicle: str
    cfg: Any           # the run's whole config (sar_app.config.SarConfig)
    bus: Bus
    clock: Clock
    stopping: threading.Event
    log: logging.Logger
    argv: list[str]


def setup_logging(name: str, vehicle: str, level: str | None = None) -> logging.Logger:
    level = level or os.environ.get("SAR_LOG_LEVEL", "INFO")
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
        format=f"%(asctime)s %(levelname)s {name}[{vehicle}] %(name)s: %(message)s",
        datefmt="%H:%M:%S")
    return logging.getLogger(f"sar.{name}")


def serve(name: str, vehicle: str, cfg: Any, run: Callable[[ServiceContext], None],
          log: logging.Logger, argv: list[str], args: Any = None) -> int:
    """Run one service until SIGTERM / SIGINT: clock, bus (liveliness, health), then `run`."""
    stopping = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stopping.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    clock = make_clock(cfg)
    try:
        bus = Bus(cfg, name, vehicle, clock=clock)
    except ConnectionError as exc:
        log.error("%s", exc)
        return 3
    if clock.lockstep:
        clock.attach(bus)   # sim time from the clock owner's `clock` topic
    ctx = ServiceContext(name, vehicle, cfg, bus, clock, stopping, log, argv)
    ctx.args = args  # type: ignore[attr-defined]
    log.info("up (pid %d, %s clock, speed %s)", os.getpid(), cfg.run.clock,
             f"x{cfg.run.speed:g}" if cfg.run.speed > 0 else "unlimited")
    try:
        run(ctx)
    finally:
        bus.close()
        log.info("stopped")
    return 0
