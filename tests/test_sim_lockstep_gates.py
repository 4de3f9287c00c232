"""Lockstep time without processes: the clocks (services/common/clock.py), the sim's gates and
ceiling pacer (services/sim/lockstep_gates.py) and the camera trigger."""
from __future__ import annotations

import math
import threading

import pytest

from services.common.camera_trigger import CameraTrigger
from services.common.clock import LockstepClock, WallClock, make_clock
from sar_app.config import load_config
from services.sim.lockstep_gates import (CLOCK_REPEAT_S, RESEND_STATE_S, CeilingPacer,
                                         LockstepGates, TickWait)


# ------------------------------------------------------------------------------ clocks

def test_lockstep_clock_stands_until_advanced_and_never_goes_back():
    c = LockstepClock(2.5)
    assert c.lockstep and c.now() == 0.0 and c.speed == 2.5
    assert not c.wait_until(0.01, max_wall_s=0.05)       # nobody advanced it: time stands
    c.advance(0.5)
    c.advance(0.2)                                       # a stale tick is ignored
    assert c.now() == 0.5 and c.wait_until(0.5, max_wall_s=0.0)
    woke = []
    th = threading.Thread(target=lambda: woke.append(c.wait_until(1.0, max_wall_s=5.0)))
    th.start()
    c.advance(1.0)
    th.join(5.0)
    assert woke == [True]


def test_lockstep_wait_returns_when_stopped():
    c = LockstepClock()
    stop = threading.Event()
    stop.set()
    assert not c.wait_until(10.0, stop, max_wall_s=5.0)


def test_wall_clock_and_the_config_choice():
    w = WallClock(10.0, epoch=1.0)
    assert not w.lockstep and w.speed == 10.0 and w.now() > 0
    with pytest.raises(ValueError):
        WallClock(0.0)
    assert isinstance(make_clock(load_config(env={})), LockstepClock)
    assert isinstance(make_clock(load_config(env={}, overrides=["run.clock=\"wall\""])),
                      WallClock)
    with pytest.raises(ValueError, match="lockstep only"):
        load_config(env={}, overrides=["run.clock=\"wall\"", "run.speed=0"])
    with pytest.raises(ValueError, match="cannot be held in lockstep"):
        load_config(env={}, overrides=["sim.link=\"camera_only\""])
    with pytest.raises(ValueError, match="queue_len"):
        load_config(env={}, overrides=["detector.queue_len=2", "sim.lockstep.max_frames_in_flight=3"])


# ------------------------------------------------------------------------------ gates

def _gates(**kw) -> LockstepGates:
    return LockstepGates(max_frames_in_flight=kw.pop("frames", 2), controller_join_s=0.1,
                         detection_latency_s=kw.pop("latency", 1.0), **kw)


def test_controller_joins_when_it_answers_a_recent_state_then_every_state_waits():
    g = _gates()
    g.state_sent(0.0)
    assert g.blocker(0.0) is None                 # not in the lockstep yet: nobody waited for
    g.answered(0.0)
    assert g.controller_in_sync
    g.state_sent(0.01)
    assert g.blocker(0.01) == "controller"
    g.answered(0.01)
    assert g.blocker(0.01) is None
    # a stall: left out, reported, and back in once it answers a recent state again
    g.state_sent(0.02)
    s = g.stall("controller", 0.02, 2.0)
    assert s.who == "controller" and "t=0.02" in s.detail and not g.controller_in_sync
    assert g.blocker(0.02) is None
    g.state_sent(5.0)
    g.answered(0.02)                              # an answer to an old state: not back yet
    assert not g.controller_in_sync
    g.answered(4.95)
    assert g.controller_in_sync and g.joins[-1] == (4.95, "controller")



def test_a_slow_live_controller_is_waited_for_but_one_gone_from_the_bus_is_not():
    g = _gates()
    g.state_sent(0.0)
    g.answered(0.0)
    g.state_sent(0.01)
    assert g.blocker(0.01) == "controller"
    assert g.stall_limit("controller") == g.stall_s["controller"] >= 5.0   # a loaded machine
    g.chain_liveliness("mavlink_gateway", False)  # its token went: no answer can come
    assert g.blocker(0.01) == "controller" and g.stall_limit("controller") == 0.0
    s = g.stall("controller", 0.01, 0.0)
    assert "mavlink_gateway gone from the bus" in s.detail and not g.controller_in_sync
    g.chain_liveliness("mavlink_gateway", True)   # restarted: waited for again once it answers
    assert g.stall_limit("controller") == g.stall_s["controller"]
    g.state_sent(3.0)
    g.answered(3.0)
    assert g.controller_in_sync and g.joins[-1] == (3.0, "controller")

def test_tick_wait_resends_the_state_then_gives_a_stalled_controller_up():
    g = _gates(stall_s={"controller": 1.0})
    g.state_sent(0.0)
    g.answered(0.0)
    g.state_sent(0.01)
    w = TickWait(g, 0.01, now=100.0, owner=False)
    first = w.step("controller", 100.0)
    assert first.stall is None and not first.resend_state and not first.publish_clock
    assert not w.step("controller", 100.0 + RESEND_STATE_S / 2).resend_state
    assert w.step("controller", 100.0 + RESEND_STATE_S * 1.5).resend_state      # asked again
    assert not w.step("controller", 100.0 + RESEND_STATE_S * 1.6).resend_state  # not at once
    assert not w.step("controller", 100.5).publish_clock       # a follower tells no time
    gave_up = w.step("controller", 101.2)
    assert gave_up.stall is not None and gave_up.stall.who == "controller"
    assert gave_up.stall.waited_s == pytest.approx(1.2) and not g.controller_in_sync
    assert g.waited_s["controller"] == pytest.approx(1.2) and g.blocker(0.01) is None
    w.done(101.3)
    assert g.waited_s["controller"] == pytest.approx(1.2)      # counted once


def test_tick_wait_counts_each_blocker_and_the_owner_repeats_the_clock():
    g = _gates()
    w = TickWait(g, 2.0, now=10.0, owner=True)
    assert not w.step("executor", 10.0).publish_clock
    assert w.step("executor", 10.0 + CLOCK_REPEAT_S * 1.5).publish_clock
    assert not w.step("camera", 10.3).resend_state              # only the controller's state
    w.done(10.8)
    assert g.waited_s["executor"] == pytest.approx(0.3)
    assert g.waited_s["camera"] == pytest.approx(0.5)
    assert not g.stalls
    # a member holding time on purpose is never given up on
    g.ack("executor", 1.99, 0.01, holding=True, t_now=2.0)
    w = TickWait(g, 2.0, now=20.0, owner=False)
    assert w.step("executor", 20.0).stall is None
    assert w.step("executor", 1e6).stall is None


def test_controller_leaves_without_a_stall_while_the_autopilot_flies_an_auto_mode():
    """The planner's hand-over to AUTO.LAND: the controller may stop answering, nobody waits."""
    g = _gates()
    g.state_sent(1.0)
    g.answered(1.0)
    assert g.controller_in_sync
    g.state_sent(1.01)                            # (the sim's order: state out, then the mode)
    g.setpoints_wanted(False)
    assert g.blocker(1.01) is None and not g.stalls and g.leaves == [1.01]
    g.answered(1.01)                              # answers in AUTO modes do not join
    assert not g.controller_in_sync
    g.setpoints_wanted(True)
    g.state_sent(1.02)
    assert g.blocker(1.02) is None                # back by answering, not by the mode alone
    g.answered(1.02)
    assert g.controller_in_sync
    g.state_sent(1.03)
    assert g.blocker(1.03) == "controller"


def test_detector_frames_in_flight_and_the_detection_latency():
    g = _gates(frames=2, latency=1.0, tick_s=0.01)
    g.ack("detector", 0.0, frame_id=-1, t_now=0.0)     # a detector is here: its frames count
    for k, t in enumerate((1.0, 1.5, 2.0)):
        g.frame(k, t)
        g.rendered(k)
    assert g.blocker(2.0) == "detector"                 # 3 in flight > 2
    g.ack("detector", 1.0, frame_id=0, t_now=2.0)
    assert g.blocker(2.0) is None                       # 2 in flight, frame 1 due at 2.5
    assert g.blocker(2.48) is None
    # frame 1 must be done before time reaches 1.5 + 1.0: the planner takes its persons at the
    # tick of 2.5, whose clock goes out as soon as time is there
    assert g.blocker(2.49) == "detector"
    g.ack("detector", 1.5, frame_id=1, t_now=2.49)
    assert g.blocker(2.49) is None and g.blocker(2.98) is None and g.blocker(2.99) == "detector"
    g.gone("detector")                                  # its token went away: not waited for
    assert g.blocker(10.0) is None
    # back (a restart): the frames from before it came are not its to finish
    g.frame(3, 11.0)
    g.ack("detector", 11.0, frame_id=-1, t_now=11.0)
    assert g.blocker(11.5) is None


def test_camera_renders_every_shot_before_time_moves_on():
    g = _gates(frames=2)
    g.frame(0, 1.0)
    g.frame(1, 1.1)
    assert g.blocker(1.1) == "camera"                   # no detector: the renders alone
    g.rendered(0)
    assert g.blocker(1.1) is None


def test_periodic_member_is_due_at_its_next_tick_and_pending_commands_hold_time():
    g = _gates()
    g.ack("executor", 1.00, period_s=0.02, t_now=1.00)
    assert g.blocker(1.01) is None and g.due_at(1.02) and not g.due_at(1.01)
    assert g.blocker(1.02) == "executor"                 # the clock reached its tick: wait
    g.ack("executor", 1.02, period_s=0.02, pending=1, t_now=1.02)
    assert g.blocker(1.02) == "executor"                 # its command is not answered yet
    g.ack("executor", 1.02, period_s=0.02, pending=0, t_now=1.02)
    assert g.blocker(1.02) is None
    # a stalled planner is left out until its ticks catch up with the clock
    g.stall("executor", 1.04, 10.0)
    assert g.blocker(1.04) is None
    g.ack("executor", 1.04, period_s=0.02, t_now=3.00)
    assert g.members["executor"].stalled
    g.ack("executor", 2.98, period_s=0.02, t_now=3.00)
    assert not g.members["executor"].stalled


def test_a_member_holding_time_on_purpose_is_never_a_stall():
    """The planner holds time at first_mission_at_s until the first mission is started."""
    g = _gates()
    g.ack("executor", 2.00, period_s=0.02, t_now=2.00, holding=True)
    assert g.blocker(2.00) == "executor" and g.stall_limit("executor") == math.inf
    g.ack("executor", 2.00, period_s=0.02, t_now=2.00, holding=False)   # the mission came
    assert g.blocker(2.00) is None and g.stall_limit("executor") == g.stall_s["executor"]
    assert g.blocker(2.02) == "executor"                 # and its ticks pace time again


def test_owner_waits_for_every_other_sim_to_finish_the_tick():
    g = _gates()
    g.ack("sim/v1", 0.99, t_now=1.0)
    assert g.blocker(1.0) == "sim/v1"
    g.ack("sim/v1", 1.0, t_now=1.0)
    assert g.blocker(1.0) is None
    # and publishes the clock at every tick for it: a follower sim ticks only with the clock
    assert all(g.due_at(t) for t in (1.01, 1.02, 1.03))


def test_ceiling_pacer_holds_the_rate_and_never_bursts():
    now = [0.0]
    p = CeilingPacer(2.0, max_behind_s=0.25, clock=lambda: now[0])
    assert p.wait_s(0.0) == 0.0                         # the first tick starts the schedule
    assert p.wait_s(1.0) == pytest.approx(0.5)          # x2: 1 s of sim takes 0.5 s of wall
    now[0] = 0.6
    assert p.wait_s(1.0) == 0.0 and p.late_ticks == 1   # late: go at once
    now[0] = 5.0                                        # far behind (a slow machine)
    assert p.wait_s(2.0) == 0.0
    assert p.wait_s(2.5) == pytest.approx(0.25)         # the schedule restarted from now
    assert CeilingPacer(0.0).wait_s(100.0) == 0.0       # no ceiling


# ------------------------------------------------------------------------------ trigger

def test_distance_trigger_fires_at_once_then_every_distance_over_the_ground():
    trig = CameraTrigger()
    assert not trig.due(0.0, (0.0, 0.0))                # off
    trig.set_distance(2.5, (0.0, 0.0), 0.0)
    shots = [x for x in [i * 0.05 for i in range(201)] if trig.due(0.0, (x, 0.0))]
    assert shots[0] == 0.0 and len(shots) == 5          # at 0, 2.5, 5, 7.5, 10
    assert all(b - a == pytest.approx(2.5, abs=0.06) for a, b in zip(shots, shots[1:]))
    trig.set_distance(0.0, None, 1.0)                   # 0 m stops it, as PX4
    assert trig.mode == "off" and not trig.due(1.0, (50.0, 0.0))
    with pytest.raises(ValueError):
        trig.set_distance(math.nan, None, 0.0)


def test_interval_trigger_keeps_its_schedule():
    trig = CameraTrigger()
    trig.set_interval(0.5, 10.0)
    fired = [t for t in [10.0 + 0.01 * k for k in range(301)] if trig.due(t, (0, 0))]
    assert len(fired) == 7 and fired[0] == 10.0 and fired[-1] == pytest.approx(13.0)
    with pytest.raises(ValueError):
        trig.set_interval(0.0, 0.0)
    cfg = load_config(env={})
    assert CameraTrigger.from_config(cfg.sim.camera).mode == "off"      # "commanded"
    cfg = load_config(env={}, overrides=["sim.camera.trigger=\"interval\""])
    assert CameraTrigger.from_config(cfg.sim.camera).mode == "interval"


def test_a_fixed_interval_camera_refuses_the_missions_trigger_commands():
    """sim.camera.trigger = "interval" is PX4's TRIG_MODE 2 (always on): the baseline camera the
    distance trigger is measured against keeps its rate whatever the planner asks."""
    from services.sim.bus_messages import camera_trigger_command
    cfg = load_config(env={}, overrides=['sim.camera.trigger="interval"', "sim.camera.rate_hz=10"])
    trig = CameraTrigger.from_config(cfg.sim.camera)
    assert trig.fixed and trig.mode == "interval"
    why = camera_trigger_command(trig, [2.5, 0.0], 1.0, (0.0, 0.0))
    assert "fixed at 10 Hz" in why and trig.mode == "interval" and trig.interval_s == 0.1
    free = CameraTrigger.from_config(load_config(env={}).sim.camera)
    assert not free.fixed and free.mode == "off"
    assert camera_trigger_command(free, [2.5, 0.0], 1.0, (0.0, 0.0)) == "" and free.mode == "distance"
