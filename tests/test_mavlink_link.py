"""Gateway <-> sim endpoint over real UDP sockets: OFFBOARD protocol, failsafe on setpoint loss,
commands (retries, refusals), signing, frame conversions."""
from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from conftest import wait_until
from services.common import frames
from services.common.clock import WallClock
from services.common.flight import GRAVITY
from services.common.messages import AttitudeSetpointMsg
from services.shared.mavlink import convert, px4
from services.mavlink_gateway.gateway import Gateway
from services.shared.mavlink.link import (FrameStats, mavlink, new_parser, parse_datagram,
                                           setup_signing, signing_key_bytes)
from services.shared.airframes import get_airframe
from services.sim.px4_runner import EndpointRunner

from support.mavlink_rig import link_cfg, make_gateway


class Controller:
    """Stands in for the controller service: a hover-ish setpoint at 100 Hz until stopped."""

    def __init__(self, gw, thrust_n):
        self.gw, self.thrust_n = gw, thrust_n
        self.stop_ev = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop_ev.wait(0.01):
            self.gw.set_attitude_setpoint(AttitudeSetpointMsg(thrust_n=self.thrust_n, q_d=[1, 0, 0, 0]))

    def start(self):
        self.th.start()
        return self

    def stop(self):
        self.stop_ev.set()
        self.th.join()


class RawClient:
    """A bare MAVLink client on the gateway's port (what PX4 SITL talks to)."""

    def __init__(self, cfg, key=None, sysid=1, compid=191):
        g = cfg.mavlink_gateway
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((g.host, g.gateway_port))
        self.sock.settimeout(0.05)
        self.remote = (g.host, g.autopilot_port)
        self.stats = FrameStats()
        self.mav = new_parser(sysid, compid)
        setup_signing(self.mav, key, 3, self.stats)
        self.seen: list = []

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.remote)

    def pump(self, duration):
        end = time.monotonic() + duration
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.seen.extend(parse_datagram(self.mav, data, self.stats))

    def command(self, cmd, *p, wait=1.0):
        p = list(p) + [0.0] * (7 - len(p))
        self.seen.clear()
        self.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        end = time.monotonic() + wait
        while time.monotonic() < end:
            self.pump(0.05)
            for m in self.seen:
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result
        return None

    def last(self, kind):
        for m in reversed(self.seen):
            if m.get_type() == kind:
                return m
        return None

    def close(self):
        self.sock.close()


# ------------------------------------------------------------------------------- frames

def test_frame_conversions_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(200):
        v = rng.normal(size=3)
        assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
        assert np.allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)
        q = frames.quat_normalize(rng.normal(size=4))
        q_ned = frames.quat_enu_flu_to_ned_frd(q)
        back = frames.quat_ned_frd_to_enu_flu(q_ned)
        assert min(np.linalg.norm(back - q), np.linalg.norm(back + q)) < 1e-9
        # the same physical vector, expressed in both conventions
        r_enu, r_ned = frames.quat_to_rotmat(q), frames.quat_to_rotmat(q_ned)
        assert np.allclose(frames.enu_to_ned(r_enu @ v), r_ned @ frames.flu_to_frd(v))
    # yaw: facing north is ENU yaw +90 deg, NED yaw 0
    assert frames.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    q = frames.euler_to_quat(0.1, -0.2, math.pi / 2)
    r, p, y = frames.quat_to_euler(frames.quat_enu_flu_to_ned_frd(q))
    assert (r, p, y) == pytest.approx((0.1, 0.2, 0.0), abs=1e-9)


def test_setpoint_conversions_round_trip():
    af = get_airframe("f450_jetson")
    model = convert.HoverThrustModel(af.mass_kg, af.hover_throttle)
    # hover newtons <-> MPC_THR_HOVER, and gateway -> endpoint newtons are the identity
    assert model.to_normalised(af.mass_kg * GRAVITY) == pytest.approx(af.hover_throttle)
    q = frames.euler_to_quat(0.2, 0.1, 1.0)
    q_n, thr, yr = convert.attitude_setpoint_to_mavlink(q, 12.0, 0.3, model)
    q_back, f_back, yr_back = convert.attitude_target_from_mavlink(q_n, thr, yr, af.thrust_max_n)
    assert min(np.linalg.norm(q_back - q), np.linalg.norm(q_back + q)) < 1e-9
    assert f_back == pytest.approx(12.0) and yr_back == pytest.approx(0.3)
    assert model.to_normalised(1e6) == 1.0 and model.to_normalised(-5) == 0.0
    with pytest.raises(ValueError, match="MPC_THR_HOVER"):
        convert.HoverThrustModel(1.5, 1.2)
    # position targets: the masks PX4 expects
    mask, xyz, v, a, yaw, _ = convert.position_target_to_ned([1, 2, 3], yaw_enu=math.pi / 2)
    assert xyz == [2, 1, -3] and yaw == pytest.approx(0)
    assert mask == 0x0DF8 ^ 0x400  # yaw given: only the yaw-ignore bit differs from 0x0DF8
    mask, *_ = convert.position_target_to_ned([1, 2, 3])
    assert mask == 0x0DF8
    mask, xyz, v, a, yaw, _ = convert.position_target_to_ned([1, 2, 3], [4, 5, 6], [7, 8, 9], 0.0)
    assert mask == 0x0800
    parts = convert.position_target_from_ned(mask, xyz, v, a, yaw, 0.0)
    assert np.allclose(parts["pos"], [1, 2, 3]) and np.allclose(parts["vel"], [4, 5, 6])
    assert np.allclose(parts["acc"], [7, 8, 9]) and parts["yaw"] == pytest.approx(0.0)
    assert parts["yaw_rate"] is None
    assert px4.decode_custom_mode(px4.custom_mode_of("OFFBOARD")) == (6, 0)
    assert px4.mode_name(px4.encode_custom_mode(4, 3)) == "HOLD"


# ------------------------------------------------------------------------------- OFFBOARD

def test_offboard_refused_without_stream_accepted_after():
    cfg = link_cfg()
    runner = EndpointRunner(cfg, gcs_link=False).start()
    client = RawClient(cfg)
    try:
        # the physics runs before the first command: on a loaded machine its first step (the
        # compiled kernel loading, a second or more) outlasted the command's 1 s wait for an ack
        assert wait_until(lambda: runner.quad.t > 0.0, 30)
        set_mode = (mavlink.MAV_CMD_DO_SET_MODE, px4.BASE_CUSTOM, px4.MAIN_OFFBOARD, 0)
        assert client.command(*set_mode) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        # a few setpoints are not a stream yet
        sp = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 3, [1, 0, 0, 0], 0, 0, 0, 0.0)
        for _ in range(5):
            client.send(sp)
            client.pump(0.02)
        assert client.command(*set_mode) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        end = time.monotonic() + 1.3
        while time.monotonic() < end:
            client.send(sp)
            client.pump(0.02)
        assert client.command(*set_mode) == mavlink.MAV_RESULT_ACCEPTED
        client.pump(1.1)
        hb = client.last("HEARTBEAT")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert px4.mode_name(hb.custom_mode) == "OFFBOARD"
        assert not hb.base_mode & px4.BASE_ARMED
    finally:
        client.close()
        runner.stop()


def test_offboard_waits_while_mpc_thr_hover_is_being_read():
    """OFFBOARD asked for while MPC_THR_HOVER is still being read (attitude setpoints withheld,
    no stream yet) waits for it and the pre-stream instead of being refused at once: refusing
    spent the planner's OFFBOARD attempts while a loaded machine was still reading it."""
    cfg = link_cfg()
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = Gateway(cfg.mavlink_gateway, 0, clock=WallClock(cfg.run.speed),
                 mass_kg=get_airframe(cfg.sim.airframe).mass_kg)
    read = gw.read_params

    def late_read(names, deadline_s=None):
        if px4.PARAM_MPC_THR_HOVER in names:
            time.sleep(1.0)   # the parameter's answer comes late (a loaded machine)
        return read(names, deadline_s)

    gw.read_params = late_read
    gw.start()
    ctl = None
    try:
        assert gw.wait_connected(5)
        ctl = Controller(gw, thrust_n=get_airframe(cfg.sim.airframe).mass_kg * GRAVITY).start()
        assert gw.thrust_model is None
        ack = gw.command("offboard")
        assert ack.accepted, ack.result
        assert gw.thrust_model is not None
        assert wait_until(lambda: gw.status().mode == "OFFBOARD", 3), gw.status()
    finally:
        if ctl:
            ctl.stop()
        gw.close()
        runner.stop()


def test_gateway_offboard_flight_and_setpoint_loss_failsafe():
    """The gateway refuses OFFBOARD without a controller, streams > 1 s, enters OFFBOARD, flies;
    when the controller goes silent it stops streaming and the autopilot fails safe: HOLD after
    COM_OF_LOSS_T, then LAND, then disarm on the ground."""
    cfg = link_cfg("sim.failsafe.hold_s=1.0", speed=2.0)
    runner = EndpointRunner(cfg, gcs_link=False).start()
    events = []
    gw = make_gateway(cfg, events)
    ctl = None
    try:
        assert gw.wait_connected(5)
        assert wait_until(lambda: gw.thrust_model is not None, 5)
        ack = gw.command("offboard")
        assert not ack.accepted and "controller silent" in ack.result
        m = runner.quad.airframe.mass_kg
        ctl = Controller(gw, thrust_n=1.15 * m * GRAVITY).start()
        t0 = time.monotonic()
        ack = gw.command("offboard")   # waits for the 1.2 s pre-stream (0.6 s wall at x2)
        assert ack.accepted, ack.result
        assert (time.monotonic() - t0) * cfg.run.speed >= cfg.mavlink_gateway.offboard_prestream_s - 0.05
        assert gw.command("arm").accepted
        assert wait_until(lambda: runner.quad.truth.pos[2] > 1.0, 5)
        assert wait_until(lambda: gw.status().mode == "OFFBOARD" and gw.status().armed, 3)
        fig = gw.stream_figures(1.0)
        assert fig["setpoint_hz"] > 40 and fig["max_gap_ms"] < 100
        ctl.thrust_n = m * GRAVITY   # hover-ish
        ack = gw.command("disarm")
        assert not ack.accepted and "DENIED" in ack.result and "not landed" in ack.result
        t_stop = runner.t
        ctl.stop()
        ctl = None
        assert wait_until(lambda: runner.ep.ap.mode == "HOLD", 3)
        t_hold = runner.t
        assert runner.ep.ap.failsafe == "offboard_loss"
        # controller_timeout 0.3 s + COM_OF_LOSS_T 1 s (sim)
        assert 1.0 <= t_hold - t_stop <= 1.8
        assert any("controller silent" in t for _, t in events)
        assert wait_until(lambda: runner.ep.ap.mode == "LAND", 3)
        assert wait_until(lambda: not gw.tel.armed, 15)   # landed, auto-disarmed
        assert runner.quad.on_ground
        assert wait_until(lambda: any("Disarmed by landing" in t for _, t in events), 3)
        assert runner.error is None
    finally:
        if ctl:
            ctl.stop()
        gw.close()
        runner.stop()


def test_position_setpoints_fly_px4_position_loop():
    cfg = link_cfg(speed=2.0)
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = make_gateway(cfg)
    stop = threading.Event()

    def stream():
        while not stop.wait(0.02):
            gw.set_position_setpoint(pos=[1.0, -1.0, 2.0], yaw=0.0)
    th = threading.Thread(target=stream, daemon=True)
    try:
        assert gw.wait_connected(5)
        th.start()
        assert gw.command("offboard").accepted
        assert gw.command("arm").accepted
        assert wait_until(lambda: np.linalg.norm(runner.quad.truth.pos - [1, -1, 2]) < 0.3, 12)
        assert runner.ep.counters["position_setpoints"] > 50
    finally:
        stop.set()
        th.join()
        gw.close()
        runner.stop()


# ------------------------------------------------------------------------------- commands

class FakeAutopilot:
    """Heartbeats and COMMAND_ACKs on demand: drops the first `drop` commands; never answers
    if drop < 0."""

    def __init__(self, cfg, drop=0, key=None, params=None, param_drop=0):
        g = cfg.mavlink_gateway
        # parameters it answers PARAM_REQUEST_READ for, after ignoring the first param_drop
        # requests (a lossy or busy link); None: answers none
        self.params, self.param_drop, self.param_requests = params, param_drop, []
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((g.host, g.autopilot_port))
        self.sock.settimeout(0.02)
        self.remote = (g.host, g.gateway_port)
        self.mav = new_parser(1, 1)
        self.stats = FrameStats()
        setup_signing(self.mav, key, 0, self.stats)
        self.drop, self.commands = drop, []
        self.camera = []   # camera trigger commands: never answered (no camera, as PX4 SITL)
        self.stop_ev = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        next_hb = 0.0
        while not self.stop_ev.is_set():
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 0.2
                self.sock.sendto(mavlink.MAVLink_heartbeat_message(
                    2, mavlink.MAV_AUTOPILOT_PX4, 1, px4.custom_mode_of("HOLD"), 3, 3).pack(self.mav),
                    self.remote)
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in parse_datagram(self.mav, data, self.stats):
                if m.get_type() == "PARAM_REQUEST_READ" and self.params is not None:
                    name = px4.param_id_str(m.param_id)
                    self.param_requests.append((time.monotonic(), name))
                    if len(self.param_requests) > self.param_drop and name in self.params:
                        self.sock.sendto(mavlink.MAVLink_param_value_message(
                            name.encode(), self.params[name], mavlink.MAV_PARAM_TYPE_REAL32,
                            len(self.params), 0).pack(self.mav), self.remote)
                if m.get_type() == "COMMAND_LONG" and m.command in (
                        mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
                        mavlink.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL):
                    self.camera.append(m.command)
                if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_NAV_LAND:
                    self.commands.append(m.confirmation)
                    if 0 <= self.drop < len(self.commands):
                        self.sock.sendto(mavlink.MAVLink_command_ack_message(
                            m.command, 0, 0, 0, m.get_srcSystem(), m.get_srcComponent()
                        ).pack(self.mav), self.remote)

    def close(self):
        self.stop_ev.set()
        self.th.join()
        self.sock.close()


def test_parameter_read_backs_off_until_answered():
    """PARAM_REQUEST_READ is re-sent after 0.1, 0.2, 0.4 ... s (wall) until the answer comes:
    the first five requests are lost and the read still succeeds, well within its deadline."""
    cfg = link_cfg("mavlink_gateway.param_timeout_s=0.1", "mavlink_gateway.param_retry_max_s=1.0",
                   "mavlink_gateway.thr_hover=0.5")
    ap = FakeAutopilot(cfg, params={"MPC_THR_HOVER": 0.42, "COM_OF_LOSS_T": 1.0},
                       param_drop=1000)
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(3)
        ap.param_requests.clear()
        ap.param_drop = 5
        t0 = time.monotonic()
        got = gw.read_params(["MPC_THR_HOVER"], deadline_s=20.0)
        assert got == {"MPC_THR_HOVER": pytest.approx(0.42)}
        tries = [t for t, n in ap.param_requests if n == "MPC_THR_HOVER"]
        assert len(tries) == 6 and time.monotonic() - t0 < 10.0
        # backing off: 0.1 + 0.2 + 0.4 + 0.8 + 1.0 s between the six tries (not 6 x 0.1 s)
        assert tries[-1] - tries[0] > 2.0 and tries[-1] - tries[-2] > 0.8
        # never answered: the read gives up at its deadline, empty-handed
        ap.param_drop = 10 ** 6
        t0 = time.monotonic()
        assert gw.read_params(["MPC_THR_HOVER"], deadline_s=1.0) == {}
        assert 0.9 < time.monotonic() - t0 < 3.0
    finally:
        gw.close()
        ap.close()


def test_mpc_thr_hover_read_goes_on_after_its_deadline():
    """The configuration's MPC_THR_HOVER read ran out of its deadline (every request lost):
    the gateway reports it and keeps reading in the background, so the answer that finally
    comes still enables attitude setpoints (a busy machine delays a mission, it does not
    keep it from starting)."""
    cfg = link_cfg("mavlink_gateway.param_timeout_s=0.1", "mavlink_gateway.param_retry_max_s=0.3",
                   "mavlink_gateway.param_deadline_s=1.0")
    events = []
    ap = FakeAutopilot(cfg, params={"MPC_THR_HOVER": 0.42}, param_drop=10 ** 6)
    gw = make_gateway(cfg, events)
    try:
        assert gw.wait_connected(3)
        assert wait_until(lambda: any("still trying" in t for _, t in events), 10)
        assert gw.thrust_model is None
        ap.param_drop = 0
        assert wait_until(lambda: gw.thrust_model is not None, 10)
        assert gw.thrust_model.thr_hover == pytest.approx(0.42)
    finally:
        gw.close()
        ap.close()


def test_command_retries_and_timeout():
    cfg = link_cfg("mavlink_gateway.command_timeout_s=0.2", "mavlink_gateway.command_retries=3",
                   "mavlink_gateway.param_timeout_s=0.05")
    ap = FakeAutopilot(cfg, drop=2)
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(3)
        ack = gw.command("land")
        assert ack.accepted and ap.commands == [0, 1, 2]   # confirmation counts the re-sends
        ap.drop = -1
        ap.commands.clear()
        ack = gw.command("land")
        assert not ack.accepted and ack.result.startswith("TIMEOUT") and "4 tries" in ack.result
        assert len(ap.commands) == 4
        assert not gw.command("fly-to-the-moon").accepted
    finally:
        gw.close()
        ap.close()


def test_an_unanswered_camera_trigger_is_not_sent_again():
    """PX4 SITL has no camera trigger module and never answers: the first camera trigger times
    out, later ones are answered at once (not 4 retries each, blocking the command path), and
    other commands still go to the autopilot."""
    cfg = link_cfg("mavlink_gateway.command_timeout_s=0.2", "mavlink_gateway.command_retries=3",
                   "mavlink_gateway.param_timeout_s=0.05")
    ap = FakeAutopilot(cfg)
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(3)
        ack = gw.command("camera_trigger", [5.0, 0.0])
        assert not ack.accepted and ack.result.startswith("TIMEOUT") and len(ap.camera) == 4
        t0 = time.monotonic()
        ack = gw.command("camera_trigger", [0.0, 0.5])
        assert not ack.accepted and ack.result.startswith("UNSUPPORTED"), ack
        assert time.monotonic() - t0 < 0.1 and len(ap.camera) == 4
        assert gw.command("land").accepted and len(ap.commands) == 1
    finally:
        gw.close()
        ap.close()


def test_command_refusals_carry_reasons():
    cfg = link_cfg("sim.px4.battery_start_frac=0.05")
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(5)
        ack = gw.command("arm")
        assert not ack.accepted and ack.result.startswith("DENIED") and "battery" in ack.result
        ack = gw.command("takeoff")
        assert not ack.accepted and "disarmed" in ack.result
        assert gw.command("land").accepted
        assert wait_until(lambda: gw.status().mode == "LAND", 3)
    finally:
        gw.close()
        runner.stop()
    gw2 = make_gateway(link_cfg())   # nobody there
    try:
        ack = gw2.command("arm")
        assert not ack.accepted and "not connected" in ack.result
    finally:
        gw2.close()


def test_link_lost_within_3_s():
    cfg = link_cfg()
    runner = EndpointRunner(cfg, gcs_link=False).start()
    events = []
    gw = make_gateway(cfg, events)
    try:
        assert gw.wait_connected(5)
        runner.stop()
        t0 = time.monotonic()
        assert wait_until(lambda: not gw.status().connected, 4)
        assert time.monotonic() - t0 <= 3.2
        assert wait_until(lambda: any("link lost" in t for _, t in events), 1)
        assert gw.status().failsafe == "link lost"
    finally:
        gw.close()


# ------------------------------------------------------------------------------- signing

def test_signing_on_and_off():
    key = "a" * 64
    # both signed: works
    cfg = link_cfg(f"mavlink_gateway.signing_key={key!r}".replace("'", '"'))
    assert signing_key_bytes(cfg.mavlink_gateway.signing_key) == bytes.fromhex(key)
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(5)
        assert wait_until(lambda: "MPC_THR_HOVER" in gw.params, 5)
        # its configuration done (rates, parameters): no more commands of its own go out
        assert gw.configured.wait(10)
        # an unsigned and a wrongly signed client are ignored by the endpoint
        g = cfg.mavlink_gateway
        for k in (None, signing_key_bytes("wrong key")):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            mav = new_parser(1, 190)
            setup_signing(mav, k, 0, FrameStats())
            before = runner.ep.counters["commands"]
            rejected = runner.ep.stats.unsigned_rejected
            s.sendto(mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),
                (g.host, g.autopilot_port))
            assert wait_until(lambda: runner.ep.stats.unsigned_rejected > rejected, 2)
            assert runner.ep.counters["commands"] == before and runner.ep.ap.mode == "HOLD"
            s.close()
        assert gw.stats.unsigned_rejected == 0
    finally:
        gw.close()
        runner.stop()
    # gateway signed, autopilot not: nothing is admitted
    cfg2 = link_cfg('mavlink_gateway.signing_key="passphrase"')
    cfg_unsigned = cfg2.model_copy(deep=True)
    cfg_unsigned.mavlink_gateway.signing_key = ""
    runner = EndpointRunner(cfg_unsigned, gcs_link=False).start()
    gw = make_gateway(cfg2)
    try:
        assert not gw.wait_connected(1.5)
        assert gw.stats.unsigned_rejected > 10
    finally:
        gw.close()
        runner.stop()
    # wrong key on the autopilot: rejected too (the allow_unsigned path must not admit it)
    cfg_wrong = cfg2.model_copy(deep=True)
    cfg_wrong.mavlink_gateway.signing_key = "another passphrase"
    runner = EndpointRunner(cfg_wrong, gcs_link=False).start()
    gw = make_gateway(cfg2)
    try:
        assert not gw.wait_connected(1.5)
        assert gw.stats.snapshot()["bad_reasons"].get("signature", 0) > 10
    finally:
        gw.close()
        runner.stop()
