"""The executor killed mid-search and started again (real processes, a real router, the
point-mass stand-in vehicle): the new process finds the flight it saved, the vehicle still in
the air, takes it over and flies the lanes that were left; nothing is flown twice from the
start and the mission completes. Then the coordinator (the ground's) is killed and started
empty: it takes the mission over from the vehicle's durable plan and reports it complete."""
from __future__ import annotations

import pytest

from conftest import wait_until
from support.planner_procs import (COORDINATOR, EXECUTOR, SMALL_AREA, VEHICLE, Observer, Proc, logs, planner,
                                   run_config)

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def test_a_restarted_executor_takes_its_flight_over(router, tmp_path):
    cfg = run_config(router)
    procs = [*planner(cfg, ["v0"], tmp_path),
             Proc(cfg, VEHICLE, "v0", tmp_path, "--start=-5,-5")]
    obs = Observer(cfg)
    try:
        assert wait_until(lambda: obs.last_status("v0") is not None and obs.fleet, 30), \
            logs(procs)
        ans = obs.answer(obs.send("start", area=SMALL_AREA, crs_enu=True, altitude_m=15.0))
        assert ans is not None and ans.accepted, obs.texts()
        assert wait_until(lambda: (s := obs.last_status("v0")) is not None
                          and s.state == "SEARCH" and s.lanes_done >= 2, 60), obs.texts()
        flown = set(obs.last_status("v0").lanes_flown)
        executor = procs[1]
        assert executor.log_path.name.startswith("service_executor")
        executor.kill()
        # the same saved-flight folder
        procs.append(Proc(cfg, EXECUTOR, "v0", tmp_path, tag="-restarted"))
        assert wait_until(lambda: obs.has_text("v0: executor restarted in flight: took over "
                                               "mission 'm1'", "autopilot in OFFBOARD"), 30), \
            (obs.texts(), logs(procs))
        coordinator = procs[0]
        assert coordinator.log_path.name.startswith("service_coordinator")
        coordinator.kill()
        procs.append(Proc(cfg, COORDINATOR, "fleet", tmp_path, tag="-restarted"))
        assert wait_until(lambda: obs.has_text("mission 'm1' taken over from v0's assignment"),
                          30), (obs.texts(), logs(procs))
        assert wait_until(lambda: obs.has_text("mission 'm1' complete"), 120), \
            (obs.texts(), logs(procs))
    finally:
        for p in procs:
            p.stop()
        obs.close()
    final = obs.last_status("v0")
    assert final.state == "DONE" and final.lanes_done == final.lanes_total == 4, final
    assert flown <= set(final.lanes_flown)
    # it went on from where it was: no second take-off, the search resumed
    moves = [t for t in obs.texts() if t.startswith("v0: ") and " -> " in t]
    assert sum("PREFLIGHT -> TAKEOFF" in t for t in moves) == 1, moves
    assert obs.fleet_coverage() >= 0.95
