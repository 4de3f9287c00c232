"""The compose deployment for real (`make compose-smoke`, `sar bench compose`): images built,
containers up and healthy, a mission flown through the ground station's HTTPS port with a real
token, the persons found compared with `sar demo` on the same seed and area, the volumes holding
the database and the logs. Slow (minutes; `make test-all`), and skipped with the reason where no
container engine can run a container here."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import REPO

pytestmark = [pytest.mark.processes, pytest.mark.slow]


def engine_reason() -> str | None:
    if shutil.which("docker") and subprocess.run(["docker", "info"], capture_output=True,
                                                 timeout=60).returncode == 0:
        return None
    if not shutil.which("podman"):
        return "no container engine (docker info fails, podman absent)"
    if os.geteuid() != 0 and not shutil.which("newuidmap"):
        return "podman without root needs newuidmap (uidmap)"
    return None


def test_compose_smoke(tmp_path):
    reason = engine_reason()
    if reason:
        pytest.skip(reason)
    r = subprocess.run([sys.executable, "-m", "sar_app.cli", "bench", "compose", "--json",
                        "--record-dir", str(tmp_path), "--out",
                        str(REPO / "runs" / "compose")],
                       cwd=REPO, capture_output=True, text=True, timeout=5400)
    assert r.returncode == 0, r.stderr[-8000:]
    fig = json.loads(r.stdout)["figures"]
    assert fig["mission"]["state"] == "complete"
    assert fig["persons"]["same_as_demo"] and fig["persons"]["found_in_containers"]
    assert "ground_station.sqlite3" in fig["volumes"]["gs"]
    assert {"controller-v0.log", "detector-v0.log"} <= set(fig["volumes"]["logs"])
    assert fig["image_bytes"] <= 2.5e9
