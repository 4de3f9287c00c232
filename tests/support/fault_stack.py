"""Support for the fault-injection tests (no tests in here): the real flight chain (sim with
its MAVLink endpoint, gateway, controller, executor, coordinator) under the launcher on its own ports, and a
recorder of what the stack says on the bus (events, mission status, autopilot status)."""
from __future__ import annotations

import collections
import os
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from conftest import bus_config, free_port, free_udp_port, wait_until  # noqa: E402
from sar_app.launcher import SERVICES, Launcher  # noqa: E402
from support.planner_procs import SMALL_AREA, Observer  # noqa: E402

CHAIN = ("sim", "mavlink_gateway", "controller", "executor", "coordinator")


def chain_config(endpoint: str | None = None, speed: float = 3.0, **sets):
    """A run config for the chain: lockstep sim time (as `sar up` flies it; speed is its
    ceiling), camera off, own MAVLink ports."""
    ep = endpoint or f"tcp/127.0.0.1:{free_port()}"
    over = {"run.clock": '"lockstep"', "run.speed": speed, "run.epoch": time.time(),
            "planner.preflight_timeout_s": 600.0, "sim.camera_enabled": "false",
            "mavlink_gateway.gateway_port": free_udp_port(),
            "mavlink_gateway.autopilot_port": free_udp_port(),
            "mavlink_gateway.gcs_port": free_udp_port(),
            "mavlink_gateway.gcs_bind_port": free_udp_port(), **sets}
    return bus_config(ep, **over)


class Recorder(Observer):
    """Observer plus the autopilot status stream (mode, failsafe, armed, stream figures)."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.ap: dict[str, list] = collections.defaultdict(list)
        self.bus.subscribe_topic("autopilot/status", self._on_ap)

    def _on_ap(self, key, msg):
        with self.lock:
            self.ap[key.split("/")[1]].append((time.monotonic(), msg))

    def ap_since(self, t0: float, vehicle: str = "v0") -> list:
        with self.lock:
            return [m for t, m in self.ap.get(vehicle, []) if t >= t0]

    def first_since(self, t0: float, pred, vehicle: str = "v0") -> float | None:
        """Wall (monotonic) time the first status since t0 matching pred arrived."""
        with self.lock:
            return next((t for t, m in self.ap.get(vehicle, []) if t >= t0 and pred(m)), None)

    def last_ap_before(self, t0: float, vehicle: str = "v0"):
        """The last status that arrived before wall (monotonic) time t0."""
        with self.lock:
            return next((m for t, m in reversed(self.ap.get(vehicle, [])) if t < t0), None)

    def last_ap(self, vehicle: str = "v0"):
        with self.lock:
            s = self.ap.get(vehicle)
            return s[-1][1] if s else None


class Chain:
    """The chain under a supervising launcher thread, plus a recorder; use as a context."""

    def __init__(self, cfg, log_dir: Path, services=CHAIN):
        # the executor's saved flight in the test's own folder: one left in runs/executor by
        # a test that stopped mid-flight would be taken over by the next test's executor
        if not cfg.planner.service.state_dir:
            cfg.planner.service.state_dir = str(log_dir / "executor")
        self.cfg = cfg
        specs = [s for s in SERVICES if s.name in services]
        self.launcher = Launcher(cfg, services=specs, log_dir=log_dir,
                                 console=lambda s: self.console.append(s))
        self.console: list[str] = []
        self._stop = threading.Event()
        self.rec: Recorder | None = None

    def __enter__(self) -> "Chain":
        self.launcher.start()
        threading.Thread(target=self.launcher.run, args=(self._stop,), daemon=True).start()
        self.rec = Recorder(self.cfg)
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.launcher.stop()
        if self.rec:
            self.rec.close()

    def pid(self, name: str, vehicle: str = "v0") -> int:
        return self.launcher.child(name, vehicle if name != "coordinator" else "fleet").proc.pid

    def signal(self, name: str, sig: int, vehicle: str = "v0") -> None:
        os.kill(self.pid(name, vehicle), sig)

    def start_mission(self, area=SMALL_AREA, timeout: float = 60.0) -> None:
        rec = self.rec
        assert wait_until(lambda: rec.last_status("v0") is not None and rec.fleet, timeout), \
            self.console
        # Started at once, before the gateway has read MPC_THR_HOVER: its OFFBOARD waits for
        # that read now (it used to refuse at once, and on a loaded machine the planner's
        # OFFBOARD retries ran out first), and the planner's preflight waits for the vehicle.
        ans = rec.answer(rec.send("start", area=area, crs_enu=True), 30)
        assert ans is not None and ans.accepted, rec.texts()

    def wait_search(self, lanes_done: int = 0, timeout: float = 120.0) -> None:
        rec = self.rec
        assert wait_until(lambda: (s := rec.last_status("v0")) is not None and
                          s.state == "SEARCH" and s.lanes_done >= lanes_done, timeout, 0.1), \
            (rec.states_seen("v0"), rec.texts())

    def wait_complete(self, timeout: float = 240.0):
        rec = self.rec
        assert wait_until(lambda: rec.has_text("mission 'm1' complete"), timeout, 0.2), \
            (rec.states_seen("v0"), rec.texts())
        assert wait_until(lambda: rec.has_text("v0: landed and disarmed"), 30, 0.2), rec.texts()
        # mission/status comes at 2 Hz sim: the one after the event shows DONE
        wait_until(lambda: rec.last_status("v0").state == "DONE", 10, 0.1)
        return rec.last_status("v0")


def wait_mode(rec: Recorder, pred, timeout: float) -> bool:
    return wait_until(lambda: (a := rec.last_ap()) is not None and pred(a), timeout, 0.05)


SIGKILL, SIGSTOP, SIGCONT = signal.SIGKILL, signal.SIGSTOP, signal.SIGCONT
