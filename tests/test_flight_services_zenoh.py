"""The sim and controller services as real processes over a real Zenoh router (sim.link "zenoh"):
hover step to a target in lockstep, camera frames and world truth, the sim's setpoint-loss
failsafe when the controller is SIGKILLed (the lockstep goes on without it; hold, then land,
then disarm), malformed setpoints dropped and counted while the sim keeps running,
camera_only rendering from a published state (wall clock: an external autopilot), and the
mavlink link's start-up. The tests publish the reference themselves (no planner)."""
from __future__ import annotations

import importlib.util
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from conftest import REPO, bus_config, free_udp_port, wait_until
from support.lockstep_reference import LockstepReference
from services.common import topics as tp
from services.common.bus import Bus
from services.common.messages import (AttitudeSetpointMsg, AutopilotStatusMsg, ReferenceMsg,
                                      ServiceHealthMsg, VehicleStateMsg, WorldTruthMsg)
import pytest

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

SPEED = 3.0
STARTUP_S = 90.0   # wall seconds a service may take to come up (generous: shared 2-core box)
SMALL_WORLD = {  # a 60 x 60 m world and a 160 x 90 camera: fast to build and render
    "sim.camera.width_px": 160, "sim.camera.height_px": 90,
    "sim.world.size_m": "[60.0, 60.0]", "sim.world.origin_m": "[-20.0, -20.0]",
    "sim.world.scatter_area_m": "[0.0, 0.0, 30.0, 30.0]", "sim.world.n_persons": 3,
    "sim.world.n_distractors": 2, "sim.world.ground_resolution_m": 0.1,
}


def flight_config(endpoint: str, link: str = "zenoh", **extra):
    over = {"run.speed": SPEED, "sim.link": f'"{link}"', "sim.failsafe.hold_s": 2.0,
            "sim.camera.trigger": '"interval"', **SMALL_WORLD, **extra}
    cfg = bus_config(endpoint, **over)
    cfg.run.epoch = time.time()   # one sim clock for every process of the run (as the launcher)
    return cfg


class Services:
    """Service processes of one test, output in tmp_path/<name>.log (shown on failure)."""

    def __init__(self, cfg, tmp_path: Path):
        self.cfg, self.tmp = cfg, tmp_path
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, vehicle: str = "v0") -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
        env.update(SAR_CONFIG_JSON=self.cfg.model_dump_json(), PYTHONUNBUFFERED="1")
        log = open(self.tmp / f"{name}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "sar_app.service", f"services.{name}.service", "--vehicle",
                              vehicle, *args], cwd=REPO, env=env, stdout=log,
                             stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n" + (self.tmp / f"{n}.log").read_text()[-3000:]
                         for n in self.procs)

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class ReferencePublisher(threading.Thread):
    """A tiny planner stand-in: one fixed target at 50 Hz sim."""

    def __init__(self, bus: Bus, pos, mode: str = "track"):
        super().__init__(daemon=True)
        self.bus, self.pos, self.mode = bus, list(pos), mode
        self.stop_ev = threading.Event()
        self.pub = bus.publisher("reference")

    def run(self):
        while not self.stop_ev.wait(0.02 / SPEED):
            self.pub.put(ReferenceMsg(pos=self.pos, mode=self.mode), stamp=self.bus.clock.now())


class Health:
    def __init__(self, bus: Bus):
        self.info: dict[str, dict] = {}
        self.drops: dict[str, dict] = {}
        bus.subscribe("sar/v0/health/*", ServiceHealthMsg, self._on)

    def _on(self, key, msg):
        self.info[msg.service] = msg.info
        self.drops[msg.service] = msg.drops


def test_hover_step_camera_world_truth_then_failsafe_on_controller_kill(router, tmp_path):
    cfg = flight_config(router.endpoint, **{"run.clock": '"lockstep"'})
    svc = Services(cfg, tmp_path)
    bus = Bus(cfg, "test", "v0", liveliness=False, health=False)
    bus.clock.attach(bus)
    target = np.array([1.0, 0.5, 3.0])
    refpub = LockstepReference(bus, target)
    try:
        truth = bus.latest("truth")
        truths: list[VehicleStateMsg] = []
        bus.subscribe_topic("truth", lambda k, m: truths.append(m), "v0")
        states: list[VehicleStateMsg] = []
        statuses: list[AutopilotStatusMsg] = []
        bus.subscribe_topic("state", lambda k, m: states.append(m), "v0")
        bus.subscribe_topic("autopilot/status", lambda k, m: statuses.append(m), "v0")
        frames = bus.queue("camera/frame", 500)
        world = []
        bus.subscribe_topic("world/truth", lambda k, m: world.append(m))
        health = Health(bus)
        svc.start("sim")
        svc.start("controller", "--law", "sfthosmc")
        # start-up may be slow on a loaded machine (numba recompiles after a source change)
        assert wait_until(lambda: truth.get() is not None, STARTUP_S), svc.logs()
        refpub.start()

        def near():
            m = truth.get()
            return m is not None and np.linalg.norm(np.array(m.pos) - target) < 0.15 \
                and np.linalg.norm(m.vel) < 0.3
        assert wait_until(near, 120.0), f"never reached the target: {truth.get()}\n{svc.logs()}"
        # it got there by flying: the sim armed on the controller's stream, took off
        assert any(s.armed and not s.landed for s in states)
        # a full health window in flight (the first one spans the start-up)
        assert wait_until(lambda: health.info.get("controller", {}).get("publish_hz", 0) > 80,
                          10.0), health.info
        assert wait_until(lambda: health.info.get("sim", {}).get("setpoints_used", 0) > 100, 10.0)
        ci, si = health.info["controller"], health.info["sim"]
        # per sim second, whatever the machine: lockstep answers every state
        assert 85.0 <= ci["loop_hz"] <= 105.0 and ci["mode"] == "track", ci
        assert ci["compute_us_mean"] > 0
        assert si["failsafe"] == "normal" and si["armed"] and si["setpoints_used"] > 100, si
        # lockstep: never faster than the ceiling, the controller and the planner stand-in in
        # the lockstep, nobody stalled
        assert si["clock"] == "lockstep" and si["rtf"] <= SPEED * 1.1, si
        assert si["controller_in_sync"] and si["lockstep_stalls"] == 0, si
        assert "executor" in si["members"], si

        # camera: frames at 10 Hz sim, every one of them, rendered from the true pose
        got = []
        while len(frames):
            got.append(frames.get()[1])
        assert len(got) >= 10, si
        f = got[-1]
        assert (f.width, f.height) == (160, 90) and f.jpeg[:2] == b"\xff\xd8"
        assert f.K[0] > 0 and f.K[8] == 1.0
        assert abs(f.cam_pos[2] - 3.0) < 0.3     # camera 5 cm below the body at ~3 m
        stamps = [g.stamp for g in got]
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        assert np.allclose(np.diff(stamps), 0.1, atol=1e-6)
        assert [g.frame_id for g in got] == list(range(got[0].frame_id, got[0].frame_id + len(got)))
        # world truth: published on start, and answered on request
        assert wait_until(lambda: world, 5.0)
        replies = list(bus.session.get(tp.TOPICS["world/truth"].key(), timeout=5.0))
        wt = WorldTruthMsg.decode(replies[0].ok.payload.to_bytes())
        assert len(wt.persons) == 3 and wt.persons == world[0].persons
        assert wt.world_seed == cfg.run.seed

        # SIGKILL the controller: the lockstep goes on without it once it has stalled, and the
        # sim's autopilot holds after COM_OF_LOSS_T of sim time, then lands and disarms
        hold_pos = np.array(truth.get().pos)
        svc.procs["controller"].send_signal(signal.SIGKILL)
        t_kill = bus.clock.now()
        assert wait_until(lambda: statuses and statuses[-1].failsafe == "offboard_loss", 30.0)
        t_hold = statuses[-1].stamp
        assert statuses[-1].mode == "AUTO_LOITER"
        # (the status that shows it comes at sim.status_pub_hz, 2 Hz of sim time)
        assert cfg.sim.failsafe.loss_timeout_s - 0.05 <= t_hold - t_kill < \
            cfg.sim.failsafe.loss_timeout_s + 1.0 / cfg.sim.status_pub_hz + 0.1
        assert wait_until(lambda: health.info.get("sim", {}).get("lockstep_stalls", 0) >= 1, 10)
        # holding: stays put through hold_s of sim time (the last setpoint was flown until
        # COM_OF_LOSS_T, as PX4 does, so it may have drifted a little before the hold)
        # (judged from the truth history: the clock runs on without the test once the
        # controller has stalled)
        assert wait_until(lambda: statuses[-1].mode == "AUTO_LAND", 30.0)
        held = [m for m in list(truths)
                if t_hold <= m.stamp <= t_hold + cfg.sim.failsafe.hold_s - 0.3]
        assert len(held) >= 5, [m.stamp for m in list(truths)[-5:]]
        assert max(np.linalg.norm(np.array(m.pos) - hold_pos) for m in held) < 1.0
        assert wait_until(lambda: states[-1].landed and not states[-1].armed, 30.0), \
            f"did not land: {truth.get()}"
        assert truth.get().pos[2] < 0.05
        assert np.linalg.norm(np.array(truth.get().pos[:2]) - hold_pos[:2]) < 1.0
    finally:
        refpub.stop()
        bus.close()
        svc.stop()


def test_malformed_setpoints_are_dropped_and_counted_while_the_sim_runs(router, tmp_path):
    cfg = flight_config(router.endpoint, **{"sim.camera_enabled": "false"})
    svc = Services(cfg, tmp_path)
    bus = Bus(cfg, "test", "v0", liveliness=False, health=False)
    try:
        states: list[VehicleStateMsg] = []
        bus.subscribe_topic("state", lambda k, m: states.append(m), "v0")
        health = Health(bus)
        sim = svc.start("sim")
        assert wait_until(lambda: len(states) > 10, STARTUP_S), svc.logs()
        key = tp.TOPICS["setpoint/attitude"].key("v0")
        raw = bus.session.declare_publisher(key)
        pub = bus.publisher("setpoint/attitude")
        garbage = [b"", b"\x00\x01\x02", msgpack.packb(["AttitudeSetpoint", 1, 0.0]),
                   msgpack.packb({"thrust_n": 3}), ReferenceMsg().encode(),
                   msgpack.packb(["AttitudeSetpoint", 99, 0.0, 0, 1.0])]
        for _ in range(5):
            for g in garbage:
                raw.put(g)
        for bad in (AttitudeSetpointMsg(thrust_n=float("nan")), AttitudeSetpointMsg(thrust_n=-3.0),
                    AttitudeSetpointMsg(q_d=[1.0, 0.0]), AttitudeSetpointMsg(q_d=[0.0] * 4)):
            for _ in range(3):
                pub.put(bad)
        n_before = len(states)

        def counted():
            si, dr = health.info.get("sim", {}), health.drops.get("sim", {})
            return dr.get(key, 0) == 30 and si.get("setpoints_rejected") == 12
        assert wait_until(counted, 8.0), (health.info.get("sim"), health.drops.get("sim"))
        assert sim.poll() is None
        assert wait_until(lambda: len(states) > n_before + 50, 5.0)   # still publishing
        assert not states[-1].armed and states[-1].landed   # nothing valid came: still idle
        assert health.info["sim"]["setpoints_used"] == 0
        seqs = [s.seq for s in states[-50:]]   # one publisher, never restarted
        assert all(b > a for a, b in zip(seqs, seqs[1:]))
    finally:
        bus.close()
        svc.stop()


def test_camera_only_renders_from_the_published_state(router, tmp_path):
    cfg = flight_config(router.endpoint, link="camera_only",
                        **{"sim.home_offset_m": "[2.0, 0.0, 0.0]",
                           "sim.external_state_from_home": "true"})
    svc = Services(cfg, tmp_path)
    bus = Bus(cfg, "gateway", "v1", liveliness=False, health=False)
    stop = threading.Event()
    publisher = None
    try:
        frames = bus.queue("camera/frame", 100, vehicle="v1")
        truths = bus.queue("truth", 10, vehicle="v1")
        svc.start("sim", vehicle="v1")
        pub = bus.publisher("state")

        def publish_state():
            while not stop.wait(0.02 / SPEED):
                pub.put(VehicleStateMsg(pos=[10.0, 5.0, 15.0], armed=True, landed=False,
                                        source="px4"), stamp=bus.clock.now())
        publisher = threading.Thread(target=publish_state, daemon=True)
        publisher.start()
        assert wait_until(lambda: len(frames) >= 3, STARTUP_S), svc.logs()
        f = frames.get()[1]
        # a state from the vehicle's own home: v1's home is home_offset + 1 * 3 m in x
        np.testing.assert_allclose(f.cam_pos, [10.0 + 2.0 + 3.0, 5.0, 15.0 - 0.05], atol=1e-6)
        assert len(truths) == 0   # no physics, no truth
    finally:
        # the publishing thread ends before its session closes (a put on a closed session
        # raises in that thread)
        stop.set()
        if publisher is not None:
            publisher.join(5)
        bus.close()
        svc.stop()


def test_mavlink_link_start(router, tmp_path):
    """Without services/sim/mavlink_endpoint.py the mavlink link refuses with a clear error;
    with it, the sim flies its physics (truth) and camera behind the endpoint."""
    ports = {f"mavlink_gateway.{k}": free_udp_port()
             for k in ("gateway_port", "autopilot_port", "gcs_port", "gcs_bind_port")}
    cfg = flight_config(router.endpoint, link="mavlink", **ports)
    svc = Services(cfg, tmp_path)
    bus = Bus(cfg, "test", "v0", liveliness=False, health=False)
    try:
        truths = bus.queue("truth", 10)
        sim = svc.start("sim")
        if importlib.util.find_spec("services.sim.mavlink_endpoint") is None:
            assert sim.wait(STARTUP_S) == 2
            assert "needs services/sim/mavlink_endpoint.py" in svc.logs()
        else:
            assert wait_until(lambda: len(truths) > 3, STARTUP_S), svc.logs()
            assert sim.poll() is None
            # and the endpoint talks MAVLink 2 to where the gateway would listen
            gw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            gw.bind(("127.0.0.1", ports["mavlink_gateway.gateway_port"]))
            gw.settimeout(10.0)
            try:
                data, _ = gw.recvfrom(2048)
            finally:
                gw.close()
            assert data[0] == 0xFD
    finally:
        bus.close()
        svc.stop()
