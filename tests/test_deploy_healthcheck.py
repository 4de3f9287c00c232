"""`sar health-check SERVICE` (the compose healthcheck) against a real router and a live Bus."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from conftest import REPO, free_port
from services.common.bus import Bus
import pytest

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def health_check(endpoint: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
    env["SAR_BUS__CONNECT"] = json.dumps([endpoint])
    env["SAR_BUS__CONNECT_TIMEOUT_MS"] = "1000"
    return subprocess.run([sys.executable, "-m", "sar_app.cli", "health-check", *args],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=30)


def test_health_check_sees_live_service_only(router, cfg):
    with Bus(cfg, "detector", "v0", health=False):
        time.sleep(0.2)
        up = health_check(router.endpoint, "detector", "--vehicle", "v0")
        assert up.returncode == 0, up.stdout + up.stderr
        assert json.loads(up.stdout)["alive"] is True
        other_vehicle = health_check(router.endpoint, "detector", "--vehicle", "v1")
        assert other_vehicle.returncode == 1
        absent = health_check(router.endpoint, "controller", "--vehicle", "v0")
        assert absent.returncode == 1 and json.loads(absent.stdout)["alive"] is False
    time.sleep(0.3)  # token undeclared with the Bus
    gone = health_check(router.endpoint, "detector", "--vehicle", "v0")
    assert gone.returncode == 1


def test_health_check_fleet_service_and_errors(router, cfg):
    with Bus(cfg, "coordinator", "fleet", health=False):
        time.sleep(0.2)
        assert health_check(router.endpoint, "coordinator").returncode == 0
    bad = health_check(router.endpoint, "no_such_service")
    assert bad.returncode == 2 and "unknown service" in bad.stderr
    ep = f"tcp/127.0.0.1:{free_port()}"  # nothing listens
    down = health_check(ep, "coordinator")
    assert down.returncode == 3
    err = json.loads(down.stdout)["error"]
    assert "authentication failed or router unreachable" in err and ep in err


def test_health_check_router(router):
    """The healthcheck of the project's own router (deploy/compose/router-sar.yml)."""
    up = health_check(router.endpoint, "router")
    assert up.returncode == 0, up.stdout + up.stderr
    assert json.loads(up.stdout)["alive"] is True and json.loads(up.stdout)["routers"]
    down = health_check(f"tcp/127.0.0.1:{free_port()}", "router")
    assert down.returncode == 1 and json.loads(down.stdout)["alive"] is False
