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
from services.common.config import ServiceConfig
from services.common.clock import Clock, make_clock


@dataclass
class ServiceContext:
    name: str
    vehicle: str
    cfg: ServiceConfig   # run, bus, shared facts and this service's own sections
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
    # In a container nothing collects stderr into files (the launcher does that for `sar up`):
    # SAR_LOG_FILE_DIR (docker-compose.yml) adds <dir>/<service>-<vehicle>.log on the logs volume.
    log_dir = os.environ.get("SAR_LOG_FILE_DIR")
    path = os.path.join(log_dir, f"{name}-{vehicle}.log") if log_dir else ""
    root = logging.getLogger()
    if path and not any(getattr(h, "baseFilename", None) == os.path.abspath(path)
                        for h in root.handlers):
        from logging.handlers import RotatingFileHandler
        os.makedirs(log_dir, exist_ok=True)
        handler = RotatingFileHandler(path, maxBytes=20_000_000, backupCount=5)
        handler.setFormatter(root.handlers[0].formatter if root.handlers else None)
        root.addHandler(handler)
    return logging.getLogger(f"sar.{name}")


def stop_on_signals(stopping: threading.Event, log: logging.Logger | None = None,
                    signals=(signal.SIGTERM, signal.SIGINT)) -> None:
    """Set `stopping` on SIGTERM / SIGINT without taking a lock in a signal handler.

    A Python signal handler runs on the main thread between two bytecodes. Event.set() takes
    the event's lock, which the main thread itself holds inside stopping.wait() (and a second
    signal can land inside the first handler's set()): such a process never stops, and holds
    its ports. So the handler does nothing; the C-level handler writes the signal number to a
    wakeup pipe (signal.set_wakeup_fd), and a thread reading the pipe sets the event and logs.
    Call from the main thread."""
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    wanted = {int(s) for s in signals}
    for s in signals:
        signal.signal(s, lambda _signum, _frame: None)

    def watch() -> None:
        while True:
            try:
                got = os.read(r, 64)
            except OSError:
                return
            for signum in got:
                if signum in wanted:
                    if log is not None:
                        log.info("signal %s: stopping", signal.Signals(signum).name)
                    stopping.set()

    threading.Thread(target=watch, name="signals", daemon=True).start()


def serve(name: str, vehicle: str, cfg: ServiceConfig, run: Callable[[ServiceContext], None],
          log: logging.Logger, argv: list[str], args: Any = None) -> int:
    """Run one service until SIGTERM / SIGINT: clock, bus (liveliness, health), then `run`."""
    stopping = threading.Event()
    stop_on_signals(stopping, log)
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
