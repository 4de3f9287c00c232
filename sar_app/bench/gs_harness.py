"""Real processes for exercising the ground station (tests, `sar bench gs`): the service itself
and fake vehicles, each its own OS process on the bus given by the config."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from sar_app.bench.harness import REPO, child_env
from sar_app.config import SarConfig
from sar_app.launcher import free_port


class Proc:
    def __init__(self, argv: list[str], cfg: SarConfig, log_path: Path | None = None):
        self.argv, self.cfg, self.log_path = argv, cfg, log_path
        self.proc: subprocess.Popen | None = None

    def start(self):
        out = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        self.proc = subprocess.Popen([sys.executable, *self.argv], cwd=REPO,
                                     env=child_env(self.cfg),
                                     stdout=out, stderr=subprocess.STDOUT)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill9(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode if self.proc else None


class GroundStationProcess(Proc):
    def __init__(self, cfg: SarConfig, log_path: Path | None = None):
        super().__init__(["-m", "sar_app.service", "ground_station.service"], cfg, log_path)
        gs = cfg.ground_station
        self.url = f"http://{gs.host}:{gs.port}"

    def start(self, timeout: float = 30.0):
        super().start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.alive():
                raise RuntimeError(f"ground station exited with {self.proc.returncode}"
                                   + (f" (log {self.log_path})" if self.log_path else ""))
            try:
                if httpx.get(self.url + "/api/v1/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError("ground station did not answer in time")


def fake_vehicle(cfg: SarConfig, vehicle: str = "v0", rate: float = 50.0,
                 det_period: float = 2.0, log_path: Path | None = None) -> Proc:
    return Proc(["-m", "sar_app.bench.fake_vehicle", "--vehicle", vehicle, "--rate", str(rate),
                 "--det-period", str(det_period)], cfg, log_path).start()


def gs_config(base: SarConfig, db_path: str | Path, port: int | None = None,
              **gs_overrides) -> SarConfig:
    cfg = base.model_copy(deep=True)
    cfg.run.epoch = cfg.run.epoch or time.time()
    gs = cfg.ground_station.model_copy(update={"port": port or free_port(),
                                               "db_path": str(db_path), **gs_overrides})
    cfg.ground_station = gs
    return cfg
