"""Kill the Zenoh router mid-search (real chain under the launcher): the services lose the bus,
the gateway's setpoint stream stops (controller silent), so the autopilot's offboard-loss
failsafe takes the vehicle (seen in the gateway's log, which does not need the bus); the
launcher restarts the router on the same endpoint, every client session reconnects by itself,
and the vehicle ends landed and disarmed. (The search itself does not resume: the planner
counts the vehicle lost during the outage and brings it home.)"""
from __future__ import annotations

import pytest

import time

from conftest import wait_until
from support.fault_stack import SIGKILL, Chain, chain_config


# slow (make test-all) for now: about 1 run in 3 of the fault tests failed on a quiet 2-core
# machine (timing of the real chain); a flaky test is a bug to fix, tracked in issue 8.
@pytest.mark.slow
def test_router_killed_mid_search_vehicle_safe_services_reconnect(tmp_path):
    cfg = chain_config(speed=3.0)
    with Chain(cfg, tmp_path) as ch:
        rec = ch.rec
        ch.start_mission()
        ch.wait_search(lanes_done=1)
        router = ch.launcher.child("router", "fleet")
        pid0 = router.proc.pid
        router.proc.send_signal(SIGKILL)
        t_kill = time.monotonic()
        assert wait_until(lambda: any("router exited (signal 9)" in c for c in ch.console), 5), \
            ch.console
        assert wait_until(lambda: router.proc.pid != pid0, 10), ch.console
        # the vehicle is kept safe by the autopilot while the bus is down
        assert wait_until(lambda: any("Failsafe: offboard lost" in c for c in ch.console), 20), \
            ch.console
        # every session comes back: fresh autopilot status and mission status reach the test
        assert wait_until(lambda: bool(rec.ap_since(t_kill + 1.0)), 30), ch.console
        assert wait_until(lambda: (s := rec.last_status("v0")) is not None
                          and s.stamp > 0 and rec.status["v0"][-1] is s, 10)
        # The planner counted v0 lost during the outage (tokens gone > loss_timeout_wall_s) and,
        # once it was back, flew it home: the vehicle ends on the ground, disarmed (safe). The
        # search does NOT go on after a router outage (a known gap, see the report).
        assert wait_until(lambda: (a := rec.last_ap()) is not None and a.landed
                          and not a.armed and a.stamp > 0, 120, 0.2), rec.last_ap()
