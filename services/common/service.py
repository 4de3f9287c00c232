"""What every service process shares: argument parsing, config, logging, bus, clean stop.

A service module defines `run(ctx: ServiceContext) -> None`, which loops until
`ctx.stopping` is set, and ends with

    if __name__ == "__main__":
        sys.exit(service_main("controller", run))

The launcher starts it as `python -m services.<name>.service --vehicle v0` with the run's
merged config in SAR_CONFIG_JSON. SIGTERM / SIGINT set `ctx.stopping`; the bus (liveliness
token, health) is closed on the way out.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Callable

from services.common import topics as tp
from services.common.bus import Bus
from services.common.clock import Clock, make_clock
from services.common.config import SarConfig


@dataclass
class ServiceContext:
    name: str
    vehicle: str
    cfg: SarConfig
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


def service_main(name: str, run: Callable[[ServiceContext], None],
                 argv: list[str] | None = None, fleet_level: bool = False,
                 add_args: Callable[[argparse.ArgumentParser], None] | None = None) -> int:
    from services.common.cli import add_common_run_args, config_from_args

    parser = argparse.ArgumentParser(prog=f"sar service {name}")
    parser.add_argument("--vehicle", default=os.environ.get("SAR_VEHICLE", "v0"))
    add_common_run_args(parser)
    if add_args:
        add_args(parser)
    args, rest = parser.parse_known_args(argv)
    vehicle = tp.FLEET if fleet_level else tp.check_vehicle_id(args.vehicle)
    log = setup_logging(name, vehicle)
    try:
        cfg = config_from_args(args)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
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
    ctx = ServiceContext(name, vehicle, cfg, bus, clock, stopping, log, rest)
    ctx.args = args  # type: ignore[attr-defined]
    log.info("up (pid %d, %s clock, speed %s)", os.getpid(), cfg.run.clock,
             f"x{cfg.run.speed:g}" if cfg.run.speed > 0 else "unlimited")
    try:
        run(ctx)
    finally:
        bus.close()
        log.info("stopped")
    return 0
