"""A gateway on its own loopback UDP ports, for the MAVLink tests (tests/test_mavlink_*.py)."""
from __future__ import annotations

from conftest import free_udp_port
from sar_app.config import load_config
from services.common.clock import WallClock
from services.mavlink_gateway.gateway import Gateway
from services.shared.airframes import get_airframe


def link_cfg(*sets, speed=1.0):
    ports = [free_udp_port() for _ in range(4)]
    base = [f"mavlink_gateway.gateway_port={ports[0]}", f"mavlink_gateway.autopilot_port={ports[1]}",
            f"mavlink_gateway.gcs_port={ports[2]}", f"mavlink_gateway.gcs_bind_port={ports[3]}",
            f"run.speed={speed}", "run.clock=\"wall\"", "mavlink_gateway.command_timeout_s=0.5"]
    return load_config(overrides=base + list(sets), env={})


def make_gateway(cfg, events=None):
    ev = events if events is not None else []
    gw = Gateway(cfg.mavlink_gateway, 0, clock=WallClock(cfg.run.speed),
                 mass_kg=get_airframe(cfg.sim.airframe).mass_kg,
                 on_event=lambda lvl, text: ev.append((lvl, text)))
    return gw.start()
