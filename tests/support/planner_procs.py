"""Support for the planner service tests: processes (the coordinator, one executor per vehicle,
point-mass vehicles) on a real router, and an observer that records events, statuses and
plans."""
from __future__ import annotations

import collections
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from conftest import REPO, bus_config, wait_until
from services.common.bus import Bus
from services.common.messages import MissionCommandMsg

COORDINATOR = "services.planner.service_coordinator"
EXECUTOR = "services.planner.service_executor"
VEHICLE = "tests.support.service_pointmass"

SPEED = 10.0
SMALL_AREA = {"type": "Polygon",
              "coordinates": [[[0, 0], [60, 0], [60, 40], [0, 40], [0, 0]]]}


def run_config(router, vehicles: int = 1, **sets):
    over = {"run.speed": SPEED, "run.epoch": time.time(), "run.vehicles": vehicles,
            "planner.inspect_hover_s": 3.0,
            # a loaded 2-core machine can take seconds to start a process: don't time out
            "planner.preflight_timeout_s": 300.0, **sets}
    return bus_config(router.endpoint, **over)


class Proc:
    def __init__(self, cfg, module: str, vehicle: str, log_dir: Path, *args: str, tag: str = ""):
        env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
        if module == EXECUTOR:   # its saved flight in the test's own folder
            svc = cfg.planner.service.model_copy(update={"state_dir": str(log_dir / "executor")})
            cfg = cfg.model_copy(update={"planner": cfg.planner.model_copy(
                update={"service": svc})})
        env["SAR_CONFIG_JSON"] = cfg.model_dump_json()
        env["PYTHONUNBUFFERED"] = "1"
        self.log_path = log_dir / f"{module.rsplit('.', 1)[-1]}-{vehicle}{tag}.log"
        self.logf = open(self.log_path, "wb")
        self.p = subprocess.Popen([sys.executable, "-m", "sar_app.service", module, "--vehicle", vehicle, *args],
                                  cwd=REPO, env=env, stdout=self.logf, stderr=subprocess.STDOUT)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGKILL)
            self.p.wait(5)

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self.logf.close()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def planner(cfg, vehicles, log_dir: Path) -> list[Proc]:
    """The planner of a fleet: its coordinator and one executor per vehicle."""
    return [Proc(cfg, COORDINATOR, "fleet", log_dir),
            *(Proc(cfg, EXECUTOR, v, log_dir) for v in vehicles)]


def logs(procs) -> str:
    return "\n".join(f"--- {p.log_path.name}\n{p.log()[-3000:]}" for p in procs)


class Observer:
    """The test's own bus client: sends mission commands, records what the planner says."""

    def __init__(self, cfg):
        self.bus = Bus(cfg, "test", liveliness=False, health=False)
        self.lock = threading.Lock()
        self.events: list = []
        self.status: dict[str, list] = collections.defaultdict(list)
        self.plans: dict[str, list] = collections.defaultdict(list)
        self.fleet: list = []
        self.bus.subscribe_topic("events", self._on_event)
        self.bus.subscribe_topic("mission/fleet", lambda k, m: self.fleet.append(m))
        self.bus.subscribe_topic("mission/status", self._on_status)
        self.bus.subscribe_topic("mission/plan", self._on_plan)

    def _on_event(self, key, msg):
        with self.lock:
            self.events.append(msg)

    def _on_status(self, key, msg):
        with self.lock:
            self.status[key.split("/")[1]].append(msg)

    def _on_plan(self, key, msg):
        with self.lock:
            self.plans[key.split("/")[1]].append(msg)

    def send(self, command: str, vehicle: str = "", mission_id: str = "m1", **args) -> str:
        cid = uuid.uuid4().hex[:8]
        self.bus.publish("mission/command", MissionCommandMsg(
            command=command, mission_id=mission_id, vehicle=vehicle, issued_by="test",
            command_id=cid, args=args))
        return cid

    def answer(self, cid: str, timeout: float = 10.0):
        found = []
        wait_until(lambda: bool(found.extend(e for e in self.texts_events() if e.command_id == cid)
                                or found), timeout)
        return found[0] if found else None

    def texts_events(self) -> list:
        with self.lock:
            return list(self.events)

    def texts(self) -> list[str]:
        return [e.text for e in self.texts_events()]

    def has_text(self, *parts: str) -> bool:
        return any(all(p in t for p in parts) for t in self.texts())

    def last_status(self, vehicle: str):
        with self.lock:
            s = self.status.get(vehicle)
            return s[-1] if s else None

    def states_seen(self, vehicle: str) -> list[str]:
        with self.lock:
            out = []
            for s in self.status.get(vehicle, []):
                if not out or out[-1] != s.state:
                    out.append(s.state)
            return out

    def first_plans(self, vehicles, timeout: float = 10.0) -> dict:
        """Each vehicle's first mission plan, waited for: a plan and the answer to the command
        that made it travel on different topics, and the answer can come first."""
        assert wait_until(lambda: all(self.plans.get(v) for v in vehicles), timeout), \
            {v: len(self.plans.get(v, [])) for v in vehicles}
        with self.lock:
            return {v: self.plans[v][0] for v in vehicles}

    def wait_state(self, vehicle: str, state: str, timeout: float) -> bool:
        return wait_until(lambda: (s := self.last_status(vehicle)) is not None
                          and s.state == state, timeout, 0.05)

    def fleet_coverage(self) -> float:
        """The coordinator's fleet coverage (its newest FleetStatus)."""
        with self.lock:
            return self.fleet[-1].coverage if self.fleet else 0.0

    def close(self):
        self.bus.close()
