"""The process entry point of every service:

    python -m sar_app.service services.controller.service --vehicle v0 [--set ...] [service flags]

The launcher, docker-compose.yml and `sar service NAME` start services this way. It imports the
service module (which defines NAME, run(ctx), optionally add_args(parser) and FLEET_LEVEL),
composes the run's config (SAR_CONFIG_JSON, --config, --set) and hands both to
services.common.service.serve: the service modules themselves know nothing of the composition.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from sar_app.cli import add_common_run_args, config_from_args
from services.common import topics as tp
from services.common.service import serve, setup_logging


def service_main(module_name: str, argv: list[str] | None = None) -> int:
    module = importlib.import_module(module_name)
    name = module.NAME
    fleet_level = bool(getattr(module, "FLEET_LEVEL", False))
    parser = argparse.ArgumentParser(prog=f"sar service {name}")
    parser.add_argument("--vehicle", default=os.environ.get("SAR_VEHICLE", "v0"))
    add_common_run_args(parser)
    add_args = getattr(module, "add_args", None)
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
    return serve(name, vehicle, cfg, module.run, log, rest, args)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0].startswith("-"):
        print("usage: python -m sar_app.service MODULE [--vehicle V] [--set K=V] ...",
              file=sys.stderr)
        return 2
    return service_main(argv[0], argv[1:])


if __name__ == "__main__":
    sys.exit(main())
