"""Kill the Zenoh router mid-search (real chain under the launcher): the services lose the bus,
the gateway's setpoint stream stops (controller silent), so the autopilot's offboard-loss
failsafe takes the vehicle (seen in the gateway's log, which does not need the bus); the
launcher restarts the router on the same endpoint, every client session reconnects by itself,
and the search goes on to the end: the executor does not count its vehicle lost over its own bus
outage (services/planner/service_executor.py _watch_bus), it recovers from the failsafe as after a
controller restart, and the vehicle ends landed and disarmed with every lane flown."""
from __future__ import annotations

import time

from conftest import wait_until
from support.fault_stack import SIGKILL, Chain, chain_config
import pytest

# processes: starts OS processes (tests/conftest.py checks); serial: its faults are timed
# against leases and failsafe timeouts, so `make test` runs it after the others, one
# flight-chain test at a time (lane "chain", tests/conftest.py SERIAL_LANES)
pytestmark = [pytest.mark.processes, pytest.mark.serial("chain")]


def test_router_killed_mid_search_vehicle_safe_services_reconnect(tmp_path):
    # The outage (the router's restart 3 s after its death) outlasts the lockstep's waits for
    # the members that cannot answer without the bus: the controller, then the planner.
    # The failsafe's hold (20 s sim, ~7 s wall at x3) outlasts the outage: the search resumes.
    cfg = chain_config(speed=3.0, **{"sim.lockstep.controller_stall_s": 0.5,
                                     "sim.lockstep.executor_stall_s": 1.0,
                                     "sim.failsafe.hold_s": 20.0})
    cfg.launcher.restart_backoff_s = [3.0]
    with Chain(cfg, tmp_path) as ch:
        rec = ch.rec
        ch.start_mission()
        ch.wait_search(lanes_done=1)
        router = ch.launcher.child("router", "fleet")
        pid0 = router.proc.pid
        router.proc.send_signal(SIGKILL)
        t_kill = time.monotonic()
        assert wait_until(lambda: any("router exited (signal 9)" in c for c in ch.console), 10), \
            ch.console
        assert wait_until(lambda: router.proc.pid != pid0, 10), ch.console
        # The vehicle is safe while the bus is down: in lockstep the sim holds time for the
        # controller's answer, which cannot come, and after controller_stall_s (wall) goes on
        # without it (the planner's wait as well), so the autopilot's offboard-loss failsafe
        # holds it
        assert wait_until(lambda: any("controller held" in c for c in ch.console), 20), \
            ch.console
        assert wait_until(lambda: any("Failsafe: offboard lost" in c for c in ch.console), 20), \
            ch.console
        # every session comes back: fresh autopilot status and mission status reach the test
        assert wait_until(lambda: bool(rec.ap_since(t_kill + 1.0)), 30), ch.console
        assert wait_until(lambda: (s := rec.last_status("v0")) is not None
                          and s.stamp > 0 and rec.status["v0"][-1] is s, 10)
        # Not lost (the outage was the planner's own, not the vehicle's): the search resumes
        # and completes. (Before the fix the planner counted v0 lost 2 s into the outage, or
        # not, by a race with the reconnection, and flew it home with 3 lanes unflown.)
        final = ch.wait_complete()
    assert final.state == "DONE" and final.lanes_done == final.lanes_total == 4, final
    # (the outage's length in sim time follows the router's restart, a wall-clock event: the
    # stretch of lane the failsafe held over is not flown again, 4-10 % of this small area)
    assert final.coverage >= 0.85, final
    # the planner's log too: an event sent while the bus was down never reached the test
    log = (ch.launcher.log_dir / "executor-v0.log").read_text()
    assert "v0: lost" not in log and "v0: lost" not in " ".join(rec.texts()), log
    assert "bus link back" in log, log
