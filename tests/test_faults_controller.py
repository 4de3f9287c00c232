"""Fault injection on the controller, in the real chain (sim + its PX4-like autopilot <- MAVLink
/UDP -> gateway, controller, planner; processes under the launcher): the autopilot's offboard-loss
failsafe holds (and lands if it lasts), the launcher restarts a killed controller, and the planner
takes the vehicle back to OFFBOARD (re-arming and taking off after a failsafe landing) and flies
the unflown lanes to the end."""
from __future__ import annotations

import time

import pytest

from conftest import wait_until
from support.fault_stack import SIGCONT, SIGKILL, SIGSTOP, Chain, chain_config, wait_mode

# processes: starts OS processes (tests/conftest.py checks); serial: its faults are timed
# against leases and failsafe timeouts, so `make test` runs it after the others, one
# flight-chain test at a time (lane "chain", tests/conftest.py SERIAL_LANES)
pytestmark = [pytest.mark.processes, pytest.mark.serial("chain")]


def test_controller_sigkill_mid_search_holds_restarts_and_completes(tmp_path):
    # In lockstep the sim stops waiting for the controller's answer once its liveliness token
    # is gone (a live but silent one would be waited for controller_stall_s); a restart inside
    # that wait would never be seen by the autopilot. The restart comes 1.5 s (wall) after the
    # exit, and the hold (15 s sim, x3) is long enough for the restarted controller to be
    # streaming again before LAND.
    cfg = chain_config(speed=3.0, **{"sim.failsafe.hold_s": 15.0})
    cfg.launcher.restart_backoff_s = [1.5]
    with Chain(cfg, tmp_path) as ch:
        rec = ch.rec
        ch.start_mission()
        ch.wait_search(lanes_done=1)
        pid0 = ch.pid("controller")
        t_kill = time.monotonic()
        before_kill = rec.last_ap_before(t_kill)
        ch.signal("controller", SIGKILL)
        # The gateway stops the stream, the autopilot's failsafe holds. The status history, not
        # the latest one: the autopilot may be back in OFFBOARD by the time we look.
        assert wait_until(lambda: any(a.failsafe for a in rec.ap_since(t_kill)), 10), \
            rec.ap_since(t_kill)
        held = [a for a in rec.ap_since(t_kill) if a.failsafe]
        assert held[0].mode == "HOLD" and held[0].armed, held[:1]
        # not before COM_OF_LOSS_T (1 s sim) after the last setpoint, which was sent after the
        # last status before the kill; sim stamps, since lockstep may run above its ceiling
        assert held[0].stamp - before_kill.stamp >= 1.0, (before_kill, held[0])
        assert wait_until(lambda: rec.has_text("holding until the controller streams again"),
                          10), rec.texts()
        assert rec.has_text("controller gone from the bus"), rec.texts()   # not a 10 s wait
        # The launcher restarts it; the planner resumes once it streams and OFFBOARD is back.
        assert wait_until(lambda: ch.pid("controller") != pid0, 15), ch.console
        assert wait_until(lambda: rec.has_text("controller streaming again"), 30), rec.texts()
        final = ch.wait_complete()
        assert ch.launcher.child("controller", "v0").restarts >= 1
    assert final.state == "DONE" and final.lanes_done == final.lanes_total == 4, final
    assert final.coverage >= 0.95, final
    assert any("resuming" in t for t in rec.texts() if "streaming again" in t), rec.texts()


# slow (make test-all): the longer variant (two stops, a failsafe landing, a re-arm and a second
# take-off: ~60 s on 2 cores); make test has the SIGKILL case above.
@pytest.mark.slow
def test_controller_sigstop_hold_then_land_then_restart_rearms_and_completes(tmp_path):
    cfg = chain_config(speed=4.0)
    with Chain(cfg, tmp_path) as ch:
        rec = ch.rec
        ch.start_mission()
        # A short stop: hold, then the same process goes on and the mission resumes.
        ch.wait_search(lanes_done=1)
        ch.signal("controller", SIGSTOP)
        assert wait_mode(rec, lambda a: a.mode == "HOLD" and a.failsafe, 10), rec.last_ap()
        ch.signal("controller", SIGCONT)
        assert wait_until(lambda: rec.has_text("controller streaming again"), 30), rec.texts()
        n_resumed = sum("streaming again" in t for t in rec.texts())
        # A long stop: hold, land, disarm; then the stuck controller is killed and restarted.
        ch.wait_search(lanes_done=2, timeout=120)
        ch.signal("controller", SIGSTOP)
        assert wait_mode(rec, lambda a: a.mode == "LAND", 30), rec.last_ap()
        assert wait_mode(rec, lambda a: not a.armed and a.landed, 60), rec.last_ap()
        assert wait_until(lambda: rec.has_text("landed and disarmed by the failsafe"), 10), \
            rec.texts()
        ch.signal("controller", SIGKILL)   # a hung process: kill it, the launcher restarts it
        assert wait_until(lambda: sum("streaming again" in t for t in rec.texts()) > n_resumed,
                          90, 0.2), rec.texts()
        final = ch.wait_complete()
    assert final.state == "DONE" and final.lanes_done == final.lanes_total == 4, final
    assert not any("lost" in t for t in rec.texts() if t.startswith("v0 lost")), rec.texts()
