"""`sar`: the project's one command-line entry point.

Each area adds its own subcommands: a module listed in COMMAND_MODULES defines
`add_commands(sub, bench)`, where `sub` is the top-level subparsers object and `bench` the
subparsers of `sar bench`. Each subcommand sets `func=callable(args) -> int`.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = [
    # commands, one module an area
    "sar_app.commands.stack",           # up, status, echo, record, replay, router, service, config
    "sar_app.commands.planner",         # plan
    "sar_app.commands.detector",        # detect, detector fetch-weights|quantize|finetune|calibrate
    "sar_app.commands.mavlink",         # mavlink fuzz
    "sar_app.commands.ground_station",  # gs token|serve|fake-vehicle
    "sar_app.commands.px4",             # px4 build|sitl|mission (a real PX4 SIH SITL)
    "sar_app.certs",                    # certs, security router-config, health-check
    "sar_app.demo",                     # demo
    # benches: `sar bench NAME` is sar_app/bench/NAME.py (dashes as underscores), each
    # registered with sar_app.bench.harness.register; `sar bench report` renders docs/MEASURED.md
    "sar_app.bench.report",
    "sar_app.bench.bus",
    "sar_app.bench.sim",
    "sar_app.bench.tracking",           # tracking, control-rate
    "sar_app.bench.distributed",
    "sar_app.bench.coverage",
    "sar_app.bench.mavlink",
    "sar_app.bench.detector",           # detector, detector-latency
    "sar_app.bench.detector_real",
    "sar_app.bench.camera",
    "sar_app.bench.detector_pool",
    "sar_app.bench.ground_station",     # gs
    "sar_app.bench.gs_page",            # gs-page
    "sar_app.bench.fleet",
    "sar_app.bench.mission",
    "sar_app.bench.link",
    "sar_app.bench.compose",           # compose (make compose-smoke)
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
    from sar_app.config import load_config
    overrides = list(getattr(args, "set", []) or [])
    for flag, key in (("vehicles", "run.vehicles"), ("speed", "run.speed"), ("seed", "run.seed")):
        val = getattr(args, flag, None)
        if val is not None:
            overrides.append(f"{key}={val}")
    return load_config(getattr(args, "config", None), overrides)


# Commands run often and briefly (every container's healthcheck, every few seconds): parsed
# with their own module only, so they do not import every other command's dependencies.
LEAN_COMMANDS = {"health-check": "sar_app.certs"}


def build_parser(modules: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    bench_parser = sub.add_parser("bench", help="benchmarks that print their figures")
    bench = bench_parser.add_subparsers(dest="bench", required=True)
    for name in modules or COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub, bench)
    return parser


# Commands that hand everything after their own positionals to another program's parser
# (`sar router --listen ...`, `sar service detector --vehicle v0`): the words before it, and
# how many positionals of their own they take.
PASSTHROUGH = {("router",): 0, ("service",): 1, ("gs", "serve"): 0, ("gs", "fake-vehicle"): 0}


def _parse(argv: list[str]) -> argparse.Namespace:
    lean = LEAN_COMMANDS.get(argv[0]) if argv else None
    parser = build_parser([lean] if lean else None)
    for words, n_own in PASSTHROUGH.items():
        cut = len(words) + n_own
        if tuple(argv[:len(words)]) == words and len(argv) >= cut:
            args = parser.parse_args(argv[:cut])
            args.rest = argv[cut:]
            return args
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parse(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:  # config and input errors: one clear line, no traceback
        print(f"sar: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
