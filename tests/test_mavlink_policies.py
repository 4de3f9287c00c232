"""The gateway's policies without sockets or threads (services/mavlink_gateway/stream.py,
commands.py, params.py, telemetry.py): times are given, nothing waits."""
from __future__ import annotations

import math
import struct
import threading
import time

import numpy as np
import pytest

from services.common.messages import AttitudeSetpointMsg
from services.mavlink_gateway.commands import (COMMANDS, CommandRefused, CommandRetry,
                                               ack_result, command_long)
from services.mavlink_gateway.link import RxHealth
from services.mavlink_gateway.params import ParamBackoff, ParamReader, param_value
from services.mavlink_gateway.stream import StreamPolicy, setpoint_message, stop_event
from services.mavlink_gateway import telemetry
from services.shared.mavlink import convert, px4
from services.shared.mavlink.link import mavlink, new_parser


def _policy(**kw) -> StreamPolicy:
    args = dict(setpoint_hz=50.0, setpoint_max_hz=200.0, controller_timeout_s=0.3, window_s=5.0)
    args.update(kw)
    return StreamPolicy(**args)


# ------------------------------------------------------------------------ the setpoint stream

def test_a_new_setpoint_goes_out_at_once_unless_faster_than_the_max_rate():
    p = _policy()
    assert p.setpoint_arrived(10.0)            # nothing sent yet
    p.sent_one(wall_now=100.0, sim_now=10.0)
    assert not p.setpoint_arrived(10.002)      # 2 ms after the last send: over 200 Hz
    assert p.setpoint_arrived(10.005)          # 5 ms: at the limit
    lock = _policy(lockstep=True)
    lock.sent_one(100.0, 10.0)
    assert lock.setpoint_arrived(10.0001)      # lockstep: the sim waits for this one


def test_the_stream_stops_when_the_controller_is_silent_and_says_so_once():
    p = _policy()
    p.setpoint_arrived(1.0)
    assert p.check(1.2) == (True, False)
    p.sent_one(50.0, 1.2)
    assert p.streaming and p.stream_start == 1.2 and p.age_s(1.5) == pytest.approx(0.3)
    assert p.check(1.31) == (False, True)      # 0.31 s of sim time since the last setpoint
    assert not p.streaming and p.age_s(1.5) == 0.0
    assert p.check(1.4) == (False, False)      # reported once
    p.setpoint_arrived(2.0)                     # the controller is back: a new stream
    assert p.check(2.0) == (True, False)
    p.sent_one(51.0, 2.0)
    assert p.stream_start == 2.0 and p.sent == 2


def test_the_stream_thread_resends_every_period_and_waits_out_the_max_rate_gap():
    p = _policy()                               # period 20 ms, gap 5 ms
    assert p.wait_s(0.0) == pytest.approx(0.02)     # nothing sent: a full period
    p.sent_one(wall_now=1.000, sim_now=7.000)
    assert p.wait_s(1.005) == pytest.approx(0.015)
    assert p.after_wake(False, 1.010, 7.010) is None          # timer woke early: nothing due
    assert p.after_wake(False, 1.020, 7.020) == 0.0           # a re-send is due
    assert p.after_wake(True, 1.002, 7.002) == pytest.approx(0.003)   # deferred: 3 ms more
    assert p.after_wake(True, 1.010, 7.010) == 0.0


def test_stream_figures_rate_gap_and_a_stopped_stream():
    p = _policy()
    p.setpoint_arrived(0.0)
    for k in range(51):
        p.sent_one(100.0 + 0.02 * k, 0.02 * k)
    f = p.figures(101.0)
    assert f["setpoint_hz"] == pytest.approx(50.0) and f["max_gap_ms"] == pytest.approx(20.0)
    p.check(10.0)                               # silent: stopped
    f = p.figures(102.0)
    assert f["setpoint_hz"] == 0.0 and f["max_gap_ms"] == pytest.approx(1000.0)
    assert math.isnan(_policy().figures(5.0)["max_gap_ms"])


def test_stop_event_warns_only_when_offboard_on_the_controllers_setpoints():
    assert stop_event("OFFBOARD", False)[0] == "warning"
    level, text = stop_event("OFFBOARD", True)
    assert level == "info" and "handed over" in text
    assert stop_event("AUTO.LAND", False) == ("info", stop_event("AUTO.LAND", True)[1])


def test_setpoint_messages():
    sp = AttitudeSetpointMsg(thrust_n=7.0, q_d=[1.0, 0, 0, 0], ref_stamp=3.25)
    assert setpoint_message("attitude", sp, 1, 500, None, None, np.zeros(3)) is None
    model = convert.HoverThrustModel(1.5, 0.5)
    msg = setpoint_message("attitude", sp, 2, 500, model, None, np.zeros(3), {3.25: 3250})
    assert msg.get_type() == "SET_ATTITUDE_TARGET" and msg.target_system == 2
    assert msg.time_boot_ms == 3250            # the answered state's time
    assert 0.0 < msg.thrust < 1.0
    msg = setpoint_message("position", dict(pos=[1.0, 2.0, 15.0], vel=None, acc=None, yaw=0.0,
                                            yaw_rate=None), 1, 500, None,
                           np.array([10.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.time_boot_ms == 500
    # ENU (1, 2, 15) minus the home's offset (1, 0, 0) -> NED (2, 0, -15), from the local home
    assert (msg.x, msg.y, msg.z) == pytest.approx((12.0, 0.0, -15.0))


# ------------------------------------------------------------------------ commands

def test_command_retry_times_out_after_every_try():
    r = CommandRetry(retries=2, timeout_s=1.0)
    assert [r.next_attempt(t) for t in (0.0, 1.0, 2.0)] == [0, 1, 2]
    assert r.left_s(2.5) == pytest.approx(0.5)
    assert r.next_attempt(3.0) is None and r.result is None and r.tries == 3


def test_command_retry_ignores_an_old_ack_and_extends_on_in_progress():
    r = CommandRetry(retries=3, timeout_s=1.0)
    r.next_attempt(10.0)
    assert not r.on_ack(mavlink.MAV_RESULT_ACCEPTED, received_at=9.5, now=10.1)   # before it
    assert r.on_ack(mavlink.MAV_RESULT_IN_PROGRESS, received_at=10.5, now=10.5)
    assert not r.done and r.left_s(11.2) == pytest.approx(0.3)   # the wait starts again
    assert r.on_ack(mavlink.MAV_RESULT_DENIED, received_at=11.3, now=11.3)
    assert r.done and r.result == mavlink.MAV_RESULT_DENIED and r.tries == 1
    assert r.next_attempt(12.0) is None


def test_command_long_mapping():
    cmd, p = command_long("offboard", [], takeoff_alt_m=2.5, home_alt_m=400.0)
    assert cmd == mavlink.MAV_CMD_DO_SET_MODE and p[1] == px4.MAIN_OFFBOARD
    cmd, p = command_long("takeoff", [], takeoff_alt_m=2.5, home_alt_m=400.0)
    assert cmd == mavlink.MAV_CMD_NAV_TAKEOFF and p[-1] == 402.5
    assert math.isnan(command_long("takeoff", [5.0], takeoff_alt_m=2.5,
                                   home_alt_m=math.nan)[1][-1])
    assert command_long("disarm", [21196], takeoff_alt_m=2.5, home_alt_m=0.0)[1] == [0, 21196]
    assert command_long("disarm", [], takeoff_alt_m=2.5, home_alt_m=0.0)[1] == [0, 0]
    assert command_long("camera_trigger", [10.0], takeoff_alt_m=1, home_alt_m=0)[0] == \
        mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST
    cmd, p = command_long("camera_trigger", [0.0, 0.5], takeoff_alt_m=1, home_alt_m=0)
    assert cmd == mavlink.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL and p == [500.0, -1]
    with pytest.raises(CommandRefused, match="camera_trigger needs"):
        command_long("camera_trigger", [-1.0], takeoff_alt_m=1, home_alt_m=0)
    with pytest.raises(CommandRefused, match="unknown command 'fly'"):
        command_long("fly", [], takeoff_alt_m=1, home_alt_m=0)
    for name in COMMANDS:
        assert command_long(name, [], takeoff_alt_m=1, home_alt_m=0)[0] > 0


def test_ack_result_texts():
    assert ack_result("arm", None, 4) == (False, "TIMEOUT: no COMMAND_ACK after 4 tries")
    assert ack_result("arm", mavlink.MAV_RESULT_ACCEPTED, 1) == (True, "ACCEPTED")
    assert ack_result("arm", mavlink.MAV_RESULT_DENIED, 1, "Arming denied: no GPS") == \
        (False, "DENIED: Arming denied: no GPS")


# ------------------------------------------------------------------------ parameters

def test_param_backoff_doubles_up_to_the_cap_and_stops_at_the_deadline():
    b = ParamBackoff(timeout_s=0.5, retry_max_s=1.5, deadline_s=4.0, now=0.0)
    ends, t = [], 0.0
    while True:
        ends.append(b.round_end(t))
        t = ends[-1]
        if not b.next_round(t):
            break
    assert ends == [0.5, 1.5, 3.0, 4.0]


@pytest.mark.parametrize("flushed", [False, True], ids=["fpu-default", "denormals-flushed"])
def test_param_value_decodes_px4_int32_bytes(flushed):
    """Also on a thread whose denormals are flushed to zero (as a numeric library's FPU mode
    leaves it): the int is read from the wire bytes, not through a float conversion."""
    import torch
    mav = new_parser(1, 1)
    as_float = struct.unpack("<f", struct.pack("<i", 7))[0]
    m = mavlink.MAVLink_param_value_message(b"COM_OF_LOSS_T", as_float,
                                            mavlink.MAV_PARAM_TYPE_INT32, 10, 1)
    wire = m.pack(mav)
    torch.set_flush_denormal(flushed)
    try:
        got = new_parser(1, 1).decode(bytearray(wire))
        assert param_value(got) == ("COM_OF_LOSS_T", 7.0)
        assert param_value(m) == ("COM_OF_LOSS_T", 7.0)
    finally:
        torch.set_flush_denormal(False)
    m = mavlink.MAVLink_param_value_message(b"MPC_THR_HOVER", 0.42,
                                            mavlink.MAV_PARAM_TYPE_REAL32, 10, 1)
    assert param_value(m)[1] == pytest.approx(0.42)


def test_param_reader_resends_what_is_missing_until_answered():
    cv, stop = threading.Condition(), threading.Event()
    sent: list[str] = []
    reader = ParamReader(cv, sent.append, stop, timeout_s=0.01, retry_max_s=0.02,
                         deadline_s=5.0)

    def answer(name):   # the autopilot answers A at once and B only to the third request
        sent.append(name)
        if name == "A" or sent.count("B") >= 3:
            value = mavlink.MAVLink_param_value_message(name.encode(), 1.0,
                                                        mavlink.MAV_PARAM_TYPE_REAL32, 2, 0)
            threading.Thread(target=reader.on_value, args=(value,)).start()
    reader.request = answer
    got = reader.read(["A", "B"])
    assert got == {"A": 1.0, "B": 1.0}
    assert sent.count("A") == 1 and sent.count("B") == 3
    t0 = time.monotonic()
    assert ParamReader(cv, lambda n: None, stop, 0.01, 0.02, 5.0).read(["C"], 0.1) == {}
    assert time.monotonic() - t0 < 2.0


# ------------------------------------------------------------------------ telemetry

def _msg(m, sysid=1):
    m.pack(new_parser(sysid, 1))
    return m


def test_telemetry_rejects_non_finite_and_non_unit_attitude():
    nan = _msg(mavlink.MAVLink_local_position_ned_message(0, math.nan, 0, 0, 0, 0, 0))
    assert telemetry.rejection(nan) == "non-finite telemetry"
    q = _msg(mavlink.MAVLink_attitude_quaternion_message(0, 0.5, 0, 0, 0, 0, 0, 0))
    assert telemetry.rejection(q) == "non-unit attitude quaternion"
    ok = _msg(mavlink.MAVLink_attitude_quaternion_message(0, 1.0, 0, 0, 0, 0, 0, 0))
    assert telemetry.rejection(ok) is None


def test_telemetry_update_and_the_euler_fallback():
    tel = telemetry.Telemetry()
    yawed = mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 0.5, 0, 0, 0)
    assert telemetry.update(tel, _msg(yawed), now=10.0)
    q_euler = tel.q.copy()
    assert telemetry.update(tel, _msg(mavlink.MAVLink_attitude_quaternion_message(
        0, 1.0, 0, 0, 0, 0, 0, 0)), now=11.0)
    q_quat = tel.q.copy()
    assert not np.allclose(q_euler, q_quat)
    telemetry.update(tel, _msg(yawed), now=11.2)        # a quaternion stream: Euler ignored
    assert np.allclose(tel.q, q_quat)
    telemetry.update(tel, _msg(mavlink.MAVLink_extended_sys_state_message(
        0, mavlink.MAV_LANDED_STATE_IN_AIR)), now=12.0)
    assert not tel.landed
    telemetry.update(tel, _msg(mavlink.MAVLink_sys_status_message(
        0, 0, 0, 0, 11800, -1, 55, 0, 0, 0, 0, 0, 0)), now=12.0)
    assert tel.battery_v == pytest.approx(11.8) and tel.battery_frac == pytest.approx(0.55)
    assert not telemetry.update(tel, _msg(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)),
                                now=12.0)


def test_timesync_offset_and_stamps():
    ts = telemetry.TimeSync(lockstep=False)
    assert ts.local_stamp(5.0, sim_now=105.0) == 105.0     # first stamp: offset 100
    ts.request(1, wall_now=0.0, sim_now=200.0)
    ts.on_reply(tc1=int(99.0e9), ts1=1, wall_now=0.02, sim_now=200.02)
    assert ts.offset_s == pytest.approx(0.8 * 100.0 + 0.2 * 101.01)
    assert ts.rtt_s == pytest.approx(0.02)
    ts.on_reply(tc1=1, ts1=1, wall_now=0.03, sim_now=200.03)   # not pending: ignored
    assert ts.rtt_s == pytest.approx(0.02)
    lock = telemetry.TimeSync(lockstep=True)
    lock.request(2, 0.0, 10.0)
    lock.on_reply(int(3e9), 2, 0.01, 10.01)
    assert lock.offset_s == 0.0 and lock.remote_ms(12.5) == 12500


def test_rx_health_counts_sequence_gaps():
    rx = RxHealth(target_system=1, window_s=5.0)
    mav = new_parser(1, 1)
    msgs = []
    for seq in (0, 1, 2, 5, 6):       # 3 and 4 lost
        mav.seq = seq
        m = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
        m.pack(mav)
        msgs.append(m)
    rx.note(msgs, now=1.0)
    f = rx.figures(now=1.5)
    assert rx.received == 5 and f["rx_lost"] == 2 and f["rx_loss_frac"] == round(2 / 7, 4)
    assert f["rx_max_gap_ms"] == pytest.approx(500.0)
