"""A third-party MAVLink client flies the sim's PX4-compatible endpoint: MAVSDK-Python 3.17.4
with its bundled mavsdk_server (the 4.x `mavsdk` wheel is a native binding without it).

Real processes, real sockets, every port the test's own: a Zenoh router and the sim service
(`python -m sar_app.service services.sim.service`, sim.link "mavlink", camera off, run.speed x1: MAVSDK expects
real time) on 127.0.0.1; mavsdk_server listens for the sim on `udpin://127.0.0.1:<gateway_port>`
(where the sim streams, as PX4 SITL streams to 14540) and serves gRPC on a port it picks itself
(`-p 0`, read back from its log). The flight: connect, health (local / global position, home,
armable), arm, offboard position setpoints (climb, then move), refusals a PX4 user sees
("Disarming denied: not landed" in the air), offboard stop, land, auto-disarm.
"""
from __future__ import annotations

import asyncio
import importlib.resources
import math
import os
import re
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import pytest

from conftest import REPO, bus_config, free_udp_port, stop_process

# importing mavsdk warns that the `mavsdk` name moves to the native binding (FutureWarning) and
# switches the whole process to uvloop's event-loop policy: keep the warning out of the report
# and the policy as it was, for every other test of the session
_policy = asyncio.get_event_loop_policy()
with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)
    mavsdk = pytest.importorskip("mavsdk", reason="mavsdk==3.17.4 (pip install -e .[dev])")
asyncio.set_event_loop_policy(_policy)

from mavsdk import System  # noqa: E402
from mavsdk.action import ActionError  # noqa: E402
from mavsdk.offboard import OffboardError, PositionNedYaw  # noqa: E402


STARTUP_S = 60.0          # wall seconds for the sim / mavsdk_server to come up (loaded 2-core box)
FLIGHT_S = 60.0           # the whole MAVSDK session, connect to disarmed
CLIMB = (0.0, 0.0, -3.0)  # NED from the EKF origin (where the vehicle starts)
MOVE = (2.0, 1.5, -3.0)
TOL_M = 0.4


def _server_binary() -> Path:
    path = Path(str(importlib.resources.files("mavsdk.bin") / "mavsdk_server"))
    if not path.is_file():
        pytest.skip(f"this mavsdk wheel has no bundled mavsdk_server ({path})")
    return path


class MavsdkServer:
    """mavsdk_server in its own process; its gRPC port read from its own log line."""

    def __init__(self, url: str, log_path: Path):
        self.log_path = log_path
        self.lines: list[str] = []
        self.grpc_port: int | None = None
        self._found = threading.Event()
        self.proc = subprocess.Popen([str(_server_binary()), "-p", "0", url],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        with open(self.log_path, "w") as log:
            for raw in self.proc.stdout:
                line = re.sub(r"\x1b\[[0-9;]*m", "", raw.decode("utf-8", "replace")).rstrip()
                self.lines.append(line)
                log.write(line + "\n")
                log.flush()
                m = re.search(r"Server set to listen on [^:\s]+:(\d+)", line)
                if m:
                    self.grpc_port = int(m.group(1))
                    self._found.set()

    def wait_grpc(self, timeout: float) -> int:
        if not self._found.wait(timeout):
            raise AssertionError(f"mavsdk_server did not start its gRPC server in {timeout} s "
                                 f"(rc {self.proc.poll()}):\n" + "\n".join(self.lines[-20:]))
        return self.grpc_port

    def stop(self) -> None:
        stop_process(self.proc)
        self._reader.join(timeout=5)


class SimProcess:
    """The sim service (sim.link "mavlink") in its own process, output in log_path."""

    def __init__(self, cfg, log_path: Path):
        self.log_path = log_path
        env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
        env.update(SAR_CONFIG_JSON=cfg.model_dump_json(), PYTHONUNBUFFERED="1")
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sar_app.service", "services.sim.service", "--vehicle", "v0"], cwd=REPO, env=env,
            stdout=self._log, stderr=subprocess.STDOUT)

    def stop(self) -> None:
        stop_process(self.proc)
        self._log.close()


async def _first(agen, pred=lambda v: True, timeout: float = 10.0, what: str = "telemetry"):
    """The first value of a MAVSDK stream for which pred holds."""
    async def scan():
        async for v in agen:
            if pred(v):
                return v
    try:
        return await asyncio.wait_for(scan(), timeout)
    except asyncio.TimeoutError:
        raise AssertionError(f"no {what} within {timeout} s") from None


async def _position(drone):
    return (await _first(drone.telemetry.position_velocity_ned(), what="position NED")).position


def _dist(p, target) -> float:
    return math.dist((p.north_m, p.east_m, p.down_m), target)


async def _fly_to(drone, target, timeout: float) -> None:
    await drone.offboard.set_position_ned(PositionNedYaw(*target, 0.0))
    p = await _first(drone.telemetry.position_velocity_ned(),
                     lambda pv: _dist(pv.position, target) < TOL_M, timeout,
                     f"position NED within {TOL_M} m of {target}")
    assert _dist(p.position, target) < TOL_M


async def _flight(grpc_port: int) -> dict:
    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await drone.connect()
    await _first(drone.core.connection_state(), lambda s: s.is_connected, 15, "connection")
    texts: list[str] = []

    async def collect_texts():
        async for st in drone.telemetry.status_text():
            texts.append(st.text)
    text_task = asyncio.ensure_future(collect_texts())
    try:
        health = await _first(drone.telemetry.health(),
                              lambda h: (h.is_local_position_ok and h.is_global_position_ok
                                         and h.is_home_position_ok and h.is_armable),
                              15, "health with position, home and armable ok")
        home = await _first(drone.telemetry.home(), what="home")
        assert abs(home.latitude_deg) > 1e-6 and abs(home.longitude_deg) > 1e-6
        assert await _first(drone.telemetry.armed(), what="armed") is False
        assert await _first(drone.telemetry.in_air(), what="in_air") is False
        start = await _position(drone)
        assert _dist(start, (0.0, 0.0, 0.0)) < 0.3   # the EKF origin is where it starts

        # client-side: MAVSDK will not start offboard before a setpoint was set
        with pytest.raises(OffboardError) as e:
            await drone.offboard.start()
        assert e.value._result.result == e.value._result.result.NO_SETPOINT_SET

        await drone.action.arm()
        await _first(drone.telemetry.armed(), bool, 5, "armed True")
        await drone.offboard.set_position_ned(PositionNedYaw(*CLIMB, 0.0))
        # the sim, as PX4's docs say, takes OFFBOARD only once the setpoint stream has run > 1 s
        # (sim.px4.offboard_min_stream_s); MAVSDK streams the setpoint at 20 Hz meanwhile
        await asyncio.sleep(1.2)
        deadline = time.monotonic() + 5.0
        while True:
            try:
                await drone.offboard.start()
                break
            except OffboardError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.25)
        assert await drone.offboard.is_active()
        await _fly_to(drone, CLIMB, 15)
        assert await _first(drone.telemetry.in_air(), bool, 5, "in_air True")
        rel = (await _first(drone.telemetry.position(), what="position")).relative_altitude_m
        assert abs(rel - 3.0) < 0.5

        # server-side refusal, PX4's: no disarm in the air without force
        with pytest.raises(ActionError) as e:
            await drone.action.disarm()
        assert e.value._result.result == e.value._result.result.COMMAND_DENIED
        assert await _first(drone.telemetry.armed(), what="armed") is True

        await _fly_to(drone, MOVE, 15)

        await drone.offboard.stop()   # to HOLD (AUTO.LOITER)
        await drone.action.land()
        await _first(drone.telemetry.in_air(), lambda v: not v, 20, "in_air False")
        await _first(drone.telemetry.armed(), lambda v: not v, 10, "armed False (auto-disarm)")
        landed = await _position(drone)
        assert math.dist((landed.north_m, landed.east_m), MOVE[:2]) < 1.0
        assert abs(landed.down_m) < 0.3
        await asyncio.sleep(0.2)   # let the last STATUSTEXTs arrive
        return {"health": health, "texts": list(texts)}
    finally:
        text_task.cancel()
        try:
            await text_task
        except (asyncio.CancelledError, Exception):
            pass


@pytest.mark.processes   # starts OS processes (tests/conftest.py checks)
def test_mavsdk_connects_arms_flies_offboard_and_lands(router, tmp_path):
    ports = {f"mavlink_gateway.{k}": free_udp_port()
             for k in ("gateway_port", "autopilot_port", "gcs_port", "gcs_bind_port")}
    cfg = bus_config(router.endpoint, **{"run.speed": 1.0, "sim.link": '"mavlink"',
                                         "sim.camera_enabled": "false", **ports})
    cfg.run.epoch = time.time()   # the run's sim clock, as the launcher sets it
    sim = server = None

    def logs() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                         for p in sorted(tmp_path.glob("*.log")))
    try:
        sim = SimProcess(cfg, tmp_path / "sim.log")
        server = MavsdkServer(f"udpin://127.0.0.1:{ports['mavlink_gateway.gateway_port']}",
                              tmp_path / "mavsdk_server.log")
        # mavsdk_server starts gRPC once it has discovered the system (the sim's HEARTBEATs)
        grpc_port = server.wait_grpc(STARTUP_S)
        assert sim.proc.poll() is None, logs()
        try:
            res = asyncio.run(asyncio.wait_for(_flight(grpc_port), FLIGHT_S))
        except BaseException:
            print(logs())
            raise
        texts = res["texts"]
        assert "Disarming denied: not landed" in texts, texts
        assert any(t.startswith("Armed by") for t in texts), texts
        assert sim.proc.poll() is None, logs()
    finally:
        if server is not None:
            server.stop()
        if sim is not None:
            sim.stop()
