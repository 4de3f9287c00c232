"""The run's Zenoh router: a zenoh-python session in router mode on bus.router_listen.

Services connect to it as clients by explicit endpoint. In a field deployment each host has
its own (`sar up --role vehicle|ground`): a vehicle's router also connects to the ground's
(`--connect`), retrying for as long as it runs, so either may start first and either may
restart; the services of a host never leave their own router. In a container deployment the
eclipse/zenoh zenohd image can play this role instead (see docker-compose.yml).
"""
from __future__ import annotations

import os
import sys

from services.common.bus import open_session
from services.common.service import setup_logging, stop_on_signals


RUNTIME_ENV = "ZENOH_RUNTIME"


def router_runtime(rx_threads: int, tx_threads: int) -> str:
    """zenoh's runtime settings (RON): threads of its link-reading (rx) and link-writing (tx)
    runtimes (bus.router_rx_threads, bus.router_tx_threads)."""
    return f"(rx: (worker_threads: {int(rx_threads)}), tx: (worker_threads: {int(tx_threads)}))"


def main(argv: list[str] | None = None) -> int:
    import argparse
    import threading

    from sar_app.cli import add_common_run_args, config_from_args

    p = argparse.ArgumentParser(prog="sar router")
    p.add_argument("--vehicle", default="fleet", help=argparse.SUPPRESS)
    p.add_argument("--listen", action="append", help="endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", default=[],
                   help="another router to link to, e.g. the ground's (repeatable)")
    add_common_run_args(p)
    args = p.parse_args(argv)
    log = setup_logging("router", "fleet")
    cfg = config_from_args(args)
    listen = args.listen or cfg.bus.router_listen
    stop = threading.Event()
    stop_on_signals(stop, log)
    from services.common.topics import vehicle_ids
    from sar_app.router_configs import COMPOSE_VEHICLES, acl_for
    acl = acl_for(cfg.bus.security, vehicle_ids(max(cfg.run.vehicles, COMPOSE_VEHICLES)))
    connect = [c for c in args.connect if c]   # an empty one (compose's ${VAR:-}): none
    # read once, when zenoh starts its first runtime: before the session opens
    os.environ.setdefault(RUNTIME_ENV, router_runtime(cfg.bus.router_rx_threads,
                                                      cfg.bus.router_tx_threads))
    session = open_session(cfg.bus, mode="router", listen=listen, connect=connect,
                           access_control=acl)
    log.info("zenoh router %s listening on %s%s", session.zid(), ", ".join(listen),
             f", linked to {', '.join(connect)}" if connect else "")
    stop.wait()
    session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
