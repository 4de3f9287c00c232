"""SAR_LOG_FILE_DIR: a service in a container also writes its log to <dir>/<service>-<vehicle>.log
(the logs volume of docker-compose.yml); without it the log goes to stderr only."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import REPO

pytestmark = pytest.mark.processes  # a fresh interpreter: logging is configured once per process

SCRIPT = ("from services.common.service import setup_logging\n"
          "log = setup_logging('detector', 'v1')\n"
          "setup_logging('detector', 'v1')\n"       # twice: still one file handler
          "log.warning('a line for the volume')\n")


def run(env_extra: dict) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)


def test_log_file_on_the_volume(tmp_path):
    r = run({"SAR_LOG_FILE_DIR": str(tmp_path / "logs")})
    assert r.returncode == 0, r.stderr
    assert "a line for the volume" in r.stderr
    lines = (tmp_path / "logs" / "detector-v1.log").read_text().splitlines()
    assert len(lines) == 1 and "WARNING detector[v1]" in lines[0]


def test_no_file_without_the_setting(tmp_path):
    r = run({})
    assert r.returncode == 0 and "a line for the volume" in r.stderr
    assert not list(tmp_path.iterdir())
