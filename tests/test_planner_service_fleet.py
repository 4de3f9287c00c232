"""Two point-mass vehicles under one planner service (real processes, real router): the area is
split between them; SIGKILLing one mid-search hands its unflown lanes to the other, which
flies them, and the mission completes with the whole area covered."""
from __future__ import annotations

import pytest

import threading

from conftest import wait_until
from services.common.messages import VehicleStateMsg
from support.planner_procs import SMALL_AREA, VEHICLE, Observer, Proc, logs, planner, run_config

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)



def two_vehicles(router, tmp_path, *v1_args: str):
    """The planner and two point-mass vehicles, up and streaming; the observer on the bus."""
    cfg = run_config(router, vehicles=2)
    plan = planner(cfg, ["v0", "v1"], tmp_path)
    v0 = Proc(cfg, VEHICLE, "v0", tmp_path, "--start=0,-5")
    v1 = Proc(cfg, VEHICLE, "v1", tmp_path, "--start=4,-5", *v1_args)
    obs = Observer(cfg)
    seen, lock = set(), threading.Lock()

    def on_state(key, msg: VehicleStateMsg):
        with lock:
            seen.add(key.split("/")[1])
    obs.bus.subscribe_topic("state", on_state)
    assert wait_until(lambda: obs.last_status("v0") is not None and len(seen) == 2
                      and obs.fleet, 20), \
        logs(plan)
    return plan, v0, v1, obs


# 4 lanes a vehicle, each about 2 wall s at x10 (SMALL_AREA's 3 take 4 s in all): v0 must still
# be searching when v1's loss is noticed (2 wall s after the kill) even where v1 started late
BIG_AREA = {"type": "Polygon",
            "coordinates": [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]}


def test_lost_vehicle_lanes_are_reassigned_and_mission_completes(router, tmp_path):
    plan, v0, v1, obs = two_vehicles(router, tmp_path)
    try:
        # generous: beside a busy test run the start's answer has taken 9 s
        ans = obs.answer(obs.send("start", area=BIG_AREA, crs_enu=True), 60)
        assert ans is not None and ans.accepted and "2 vehicle(s) (v0, v1)" in ans.text, \
            obs.texts()
        plans = obs.first_plans(("v0", "v1"))
        assert plans["v1"].altitude_m > plans["v0"].altitude_m  # altitude separation
        total = plans["v0"].lanes + plans["v1"].lanes
        assert min(plans["v0"].lanes, plans["v1"].lanes) >= 4, \
            {v: p.lanes for v, p in plans.items()}
        # Kill v1 on its way through its lanes once it or v0 has flown one, so that v0 still
        # has lanes to fly when the loss is noticed (a taker: a vehicle gone home takes
        # nothing), however far apart their starts were.
        def v1_searching_and_one_lane_flown() -> bool:
            s1, s0 = obs.last_status("v1"), obs.last_status("v0")
            return s1 is not None and s0 is not None and s1.state in ("TRANSIT", "SEARCH") \
                and s1.lanes_done < s1.lanes_total and (s1.lanes_done >= 1 or s0.lanes_done >= 1)
        assert wait_until(v1_searching_and_one_lane_flown, 60), (obs.texts(), logs(plan))
        s0 = obs.last_status("v0")
        assert s0.state in ("TRANSIT", "SEARCH") and s0.lanes_done <= s0.lanes_total - 2, \
            (s0, obs.texts())
        v1_done = obs.last_status("v1").lanes_done
        v1.kill()
        assert wait_until(lambda: obs.has_text("v1: lost"), 10), obs.texts()
        assert wait_until(lambda: obs.has_text("handed out", "v0 takes"), 30), obs.texts()
        assert obs.wait_state("v0", "DONE", 90), (obs.texts(), logs(plan))
        assert wait_until(lambda: obs.has_text("mission 'm1' complete"), 10), obs.texts()
    finally:
        for p in (*plan, v0, v1):
            p.stop()
        obs.close()
    s0, s1 = obs.last_status("v0"), obs.last_status("v1")
    assert s1.state == "LOST" and s1.detail.startswith("lost: liveliness gone"), s1
    # v1's count stopped when it died (at most one lane finished between status and kill);
    # v0 flew its own lanes and every lane v1 had left.
    assert v1_done <= s1.lanes_done <= v1_done + 1, s1
    assert s0.lanes_total == total - s1.lanes_done and s0.lanes_done == s0.lanes_total, s0
    assert obs.fleet_coverage() >= 0.95, obs.fleet[-1:]
    assert len(obs.plans["v0"]) >= 2  # a new plan was published for v0
    done = [t for t in obs.texts() if "complete" in t][-1]
    assert "v1 lost" in done
    print(f"fleet: v1 killed after {v1_done} lane(s); v0 flew {s0.lanes_done} lanes; "
          f"coverage {obs.fleet_coverage():.3f}; {done}")


# slow (make test-all): a second fleet mission (~15 s); the reserve's rule is tested without
# processes in test_planner_mission.py, the lane hand-over by the lost-vehicle test here
@pytest.mark.slow
def test_energy_reserve_rtl_hands_lanes_over(router, tmp_path):
    """v1's battery drains fast: it returns at the reserve (RTL), lands, and v0 flies the lanes it
    left."""
    plan, v0, v1, obs = two_vehicles(router, tmp_path, "--battery-drain=0.025")
    try:
        ans = obs.answer(obs.send("start", area=SMALL_AREA, crs_enu=True))
        assert ans is not None and ans.accepted, obs.texts()
        total = sum(p.lanes for p in obs.first_plans(("v0", "v1")).values())
        assert wait_until(lambda: obs.has_text("v1: ", "-> RTL (energy reserve reached)"), 40), \
            obs.texts()
        assert wait_until(lambda: obs.has_text("v1 gave its lanes up", "handed out", "v0 takes"), 5), \
            obs.texts()
        assert wait_until(lambda: obs.has_text("mission 'm1' complete"), 90), \
            (obs.texts(), logs(plan))
    finally:
        for p in (*plan, v0, v1):
            p.stop()
        obs.close()
    s0, s1 = obs.last_status("v0"), obs.last_status("v1")
    assert s1.state == "DONE" and s1.lanes_done < 3, s1
    assert s0.lanes_done == s0.lanes_total == total - s1.lanes_done, s0
    assert obs.fleet_coverage() >= 0.95
    # It turned back when what was left above the reserve ran out (drain ~1.7 Wh per sim s,
    # statuses every 0.5 s sim): searching with energy above the reserve, returning without.
    hist = obs.status["v1"]
    i_rtl = next(i for i, m in enumerate(hist) if m.state == "RTL")
    before = [m for m in hist[:i_rtl] if m.state == "SEARCH"]
    assert before and before[-1].energy_left_wh > 0 > hist[i_rtl].energy_left_wh - 2.0, \
        (before[-1:], hist[i_rtl])
    print(f"energy: v1 turned back after {s1.lanes_done} lane(s) with "
          f"{hist[i_rtl].energy_left_wh:.2f} Wh above the reserve (last search status "
          f"{before[-1].energy_left_wh:.2f} Wh); v0 flew {s0.lanes_done}; coverage "
          f"{obs.fleet_coverage():.3f}")
