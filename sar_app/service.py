"""The process entry point of every service:

    python -m sar_app.service services.controller.service --vehicle v0 [--set ...] [service flags]

The launcher, docker-compose.yml and `sar service NAME` start services this way. It imports the
service module (which defines NAME, run(ctx), optionally add_args(parser) and FLEET_LEVEL),
composes the run's config (SAR_CONFIG_JSON, --config, --set) and hands the service its view of
it (services.common.config.ServiceConfig: run, bus, the shared facts and its own sections) and
the module to services.common.service.serve: the service modules know nothing of the composition.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from sar_app.cli import add_common_run_args, config_from_args
from services.common import topics as tp
from services.common.config import ServiceConfig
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
    view = ServiceConfig.of(cfg, config_sections(module, cfg))
    return serve(name, vehicle, view, module.run, log, rest, args)


def config_sections(module, cfg) -> tuple[str, ...]:
    """The config sections a service module reads: its CONFIG_SECTIONS, else the section
    named as the service (if there is one), else none (run, bus and shared only)."""
    sections = getattr(module, "CONFIG_SECTIONS", None)
    if sections is None:
        sections = (module.NAME,) if module.NAME in type(cfg).model_fields else ()
    return tuple(sections)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0].startswith("-"):
        print("usage: python -m sar_app.service MODULE [--vehicle V] [--set K=V] ...",
              file=sys.stderr)
        return 2
    return service_main(argv[0], argv[1:])


if __name__ == "__main__":
    sys.exit(main())
