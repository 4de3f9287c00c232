"""Compose projects for `sar bench compose`: one project (docker-compose.yml's, or one host's of
the field topology), bringing it up while watching for containers that exit or keep restarting,
and running the healthchecks for an engine that does not (podman without systemd)."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

from sar_app.bench.compose_engine import Engine, sh
from sar_app.bench.harness import REPO

PROJECT = "sar-smoke"        # the compose project (-p); the field topology: PROJECT-<host>
# the ticker's period while a container is not yet healthy, and after (the compose files'
# interval for the services)
HEALTH_START_S, HEALTH_INTERVAL_S = 3.0, 10.0


class Compose:
    """One compose project: docker-compose.yml's, or one host's of the field topology (its
    files' paths relative to the first file's folder, as a user runs them)."""

    def __init__(self, engine: Engine, files: list[str], env: dict, project: str = PROJECT):
        self.engine = engine
        self.project = project
        self.base = [*engine.compose_cmd, "-p", project]
        for f in files:
            self.base += ["-f", str(REPO / f)]
        self.env = {**engine.env, **env}

    def __call__(self, *args: str, **kw) -> subprocess.CompletedProcess:
        return sh([*self.base, *args], env=self.env, **kw)

    def ps(self) -> list[dict]:
        r = self("ps", "-a", "--format", "json", check=False, timeout=60)
        out = []
        for line in (r.stdout or "").splitlines():
            line = line.strip()
            if line.startswith("["):
                out += json.loads(line)
            elif line:
                out.append(json.loads(line))
        return out

    def dump_logs(self, services: list[str]) -> None:
        for s in services:
            r = self("logs", "--no-color", "--tail", "60", s, check=False, timeout=60)
            print(f"----- logs of {s} -----\n{(r.stdout or '')[-6000:]}{r.stderr or ''}",
                  file=sys.stderr)


class HealthTicker:
    """Runs every running container's healthcheck, for an engine that does not (podman
    without systemd), at the compose files' interval."""

    def __init__(self, engine: Engine, projects: list[str]):
        self.engine = engine
        self.projects = projects
        self.stop = threading.Event()
        self.all_healthy = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True, name="healthchecks")

    def _loop(self) -> None:
        while not self.stop.is_set():
            names = []
            for project in self.projects:
                r = self.engine.run("ps", "--filter",
                                    f"label=com.docker.compose.project={project}",
                                    "--format", "{{.Names}}", check=False, timeout=60)
                names += [n for n in (r.stdout or "").split() if n]
            threads = [threading.Thread(target=self.engine.run, args=("healthcheck", "run", n),
                                        kwargs={"check": False, "timeout": 30}) for n in names]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            self.stop.wait(HEALTH_INTERVAL_S if self.all_healthy.is_set() else HEALTH_START_S)


def restarts(engine: Engine, project: str) -> dict[str, int]:
    """Restart count of each of the project's containers, by compose service."""
    r = engine.run("ps", "-a", "-q", "--filter", f"label=com.docker.compose.project={project}",
                   check=False, timeout=60)
    ids = (r.stdout or "").split()
    if not ids:
        return {}
    r = engine.run("inspect", "--format", '{{index .Config.Labels "com.docker.compose.service"}}'
                   " {{.RestartCount}}", *ids, check=False, timeout=60)
    out = {}
    for line in (r.stdout or "").splitlines():
        name, _, n = line.rpartition(" ")
        if name and n.isdigit():
            out[name] = int(n)
    return out


def up_and_wait_healthy(compose: Compose, engine: Engine, timeout_s: float) -> list[dict]:
    """`compose up -d` (which itself waits for the healthy dependencies) while watching for a
    container that exits or keeps restarting: such a failure is reported at once, with its
    log, rather than after the timeout."""
    log_path = compose.engine.out / f"{compose.project}-up.log"
    log = open(log_path, "w")
    up = subprocess.Popen([*compose.base, "up", "-d", "--no-build"], env=compose.env, cwd=REPO,
                          stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            time.sleep(2.0)
            looping = [s for s, n in restarts(engine, compose.project).items() if n >= 2]
            if looping:
                raise ComposeFailure(looping, f"restarting again and again: {', '.join(looping)}")
            ps = compose.ps()
            # the one-shot run-epoch exits 0; any other container that stops has failed
            bad = [c for c in ps if c.get("State") in ("exited", "dead") and (
                   c.get("Service") != "run-epoch" or c.get("ExitCode") != 0)]
            if bad:
                raise ComposeFailure([c["Service"] for c in bad], "exited: " + ", ".join(
                    f"{c['Service']} ({c.get('State')}, rc {c.get('ExitCode')})" for c in bad))
            waiting = [c["Service"] for c in ps if c.get("Service") != "run-epoch"
                       and c.get("Health") != "healthy"]
            if up.poll() is not None and up.returncode != 0:
                raise ComposeFailure(waiting, f"compose up failed (rc {up.returncode}): "
                              f"{log_path.read_text()[-2000:]}")
            if ps and not waiting and up.poll() == 0:
                return ps
            if time.monotonic() > deadline:
                raise ComposeFailure(waiting, f"not healthy after {timeout_s:g} s: "
                              f"{', '.join(waiting)}")
    finally:
        if up.poll() is None:
            up.terminate()
        log.close()


class ComposeFailure(RuntimeError):
    """A step failed; `services` are the compose services whose logs tell why."""

    def __init__(self, services: list[str], msg: str):
        super().__init__(msg)
        self.services = services
