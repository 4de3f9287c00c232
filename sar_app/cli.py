"""`sar`: the project's one command-line entry point.

Each area adds its own subcommands: a module listed in COMMAND_MODULES defines
`add_commands(sub, bench)`, where `sub` is the top-level subparsers object and `bench` the
subparsers of `sar bench`. Each subcommand sets `func=callable(args) -> int`.
Modules that do not exist yet are skipped, so the CLI grows with the tree.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

COMMAND_MODULES = [
    "services.common.commands",      # up, status, echo, record, replay, router, service, config
    "services.common.bench_bus",     # bench bus
    "services.sim.commands",         # bench sim
    "services.controller.commands",  # bench tracking
    "services.controller.bench_distributed",  # bench distributed
    "services.planner.commands",     # plan, bench coverage
    "services.detector.commands",    # detect, detector finetune, bench detector
    "services.mavlink_gateway.commands",  # bench mavlink
    "ground_station.commands",       # ground station helpers
    "services.common.demo",          # demo, bench mission
    "services.common.certs",         # certs, security router-config, health-check
    "services.common.bench_fleet",   # bench fleet
    "services.detector.bench_pool",  # bench detector-pool
]


def add_common_run_args(p: argparse.ArgumentParser) -> None:
    """Flags every run-like command honours, mapped onto the one config."""
    p.add_argument("--config", help="TOML config file")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one config value (repeatable)")
    p.add_argument("--vehicles", type=int, help="number of vehicles (run.vehicles)")
    p.add_argument("--speed", type=float, help="sim-time speed factor (run.speed)")
    p.add_argument("--seed", type=int, help="random seed (run.seed)")


def config_from_args(args: argparse.Namespace):
    from services.common.config import load_config
    overrides = list(getattr(args, "set", []) or [])
    for flag, key in (("vehicles", "run.vehicles"), ("speed", "run.speed"), ("seed", "run.seed")):
        val = getattr(args, flag, None)
        if val is not None:
            overrides.append(f"{key}={val}")
    return load_config(getattr(args, "config", None), overrides)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    bench_parser = sub.add_parser("bench", help="benchmarks that print their figures")
    bench = bench_parser.add_subparsers(dest="bench", required=True)
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue
        importlib.import_module(name).add_commands(sub, bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:  # config and input errors: one clear line, no traceback
        print(f"sar: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
