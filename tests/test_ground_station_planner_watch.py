"""A mission start the planner never got (it was not up yet, or crashed and was restarted) is
sent again by the ground station while the vehicles are on the ground: the rules
(ground_station/planner_watch.py), then real processes (router, ground station with its HTTP
API, point-mass vehicle, and a planner started only after the mission was)."""
from __future__ import annotations

import httpx
import pytest

from conftest import free_port, wait_until
from ground_station.planner_watch import PlannerMissionWatch, Resend
from support.planner_procs import SMALL_AREA, Observer, Proc, logs, planner, run_config

HEADERS = {"Authorization": "Bearer dev-operator"}


def station_config(router, tmp_path, **sets):
    """A run with a ground station on its own port: (config, API base URL)."""
    port = free_port()
    cfg = run_config(router, **{"ground_station.port": port,
                                "ground_station.db_path": str(tmp_path / "gs.sqlite3"),
                                "ground_station.mission_resend_after_s": 2.0,
                                "ground_station.mosaic.enabled": False, **sets})
    return cfg, f"http://127.0.0.1:{port}/api/v1"


def http_up(base: str) -> bool:
    try:
        return httpx.get(f"{base}/health", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def post_and_start(base: str, name: str) -> str:
    """Create a mission over SMALL_AREA for v0 through the API and start it; its id."""
    r = httpx.post(f"{base}/missions", headers=HEADERS, timeout=30, json={
        "name": name, "area": {**SMALL_AREA, "frame": "enu"}, "altitude_m": 15.0,
        "vehicles": ["v0"]})
    assert r.status_code < 300, r.text
    mission_id = r.json()["id"]
    r = httpx.post(f"{base}/missions/{mission_id}/start", headers=HEADERS, timeout=30)
    assert r.status_code < 300, r.text
    return mission_id


def event_texts(base: str) -> list[str]:
    return [e.get("text", "") for e in
            httpx.get(f"{base}/events", headers=HEADERS, timeout=10).json()]


def test_the_watch_resends_a_start_the_planner_does_not_hold():
    w = PlannerMissionWatch(resend_after_s=5.0, max_resends=2)
    assert w.planner_idle(100.0) is None                  # nothing sent: nothing to watch
    w.sent("m1", "start", "", {"area": 1}, wall=100.0)
    assert w.planner_idle(103.0) is None                  # the planner may still be taking it
    r = w.planner_idle(105.5)
    assert isinstance(r, Resend) and r.n == 1 and r.command.args == {"area": 1}
    w.sent("m1", "start", "", {"area": 1}, wall=105.5)    # the station sends it: the count stays
    assert w.planner_idle(108.0) is None
    assert w.planner_idle(111.0).n == 2
    w.sent("m1", "start", "", {"area": 1}, wall=111.0)
    text = w.planner_idle(117.0)                          # out of resends: said once
    assert isinstance(text, str) and "after 2 resends" in text
    assert w.planner_idle(130.0) is None


def test_the_watch_never_resends_into_a_flight_and_says_so_once():
    w = PlannerMissionWatch(resend_after_s=5.0)
    w.sent("m1", "start", "", {}, wall=0.0)
    w.status("m1", "PREFLIGHT")
    assert isinstance(w.planner_idle(10.0), Resend)       # lost on the ground: sent again
    w.sent("m1", "start", "", {}, wall=10.0)
    w.status("m1", "TAKEOFF")
    text = w.planner_idle(20.0)                           # lost in the air: reported
    assert isinstance(text, str) and "in flight" in text
    assert w.planner_idle(30.0) is None


def test_a_mission_that_ended_is_neither_resent_nor_reported_lost():
    w = PlannerMissionWatch(resend_after_s=1.0)
    w.sent("m1", "start", "", {}, wall=0.0)
    w.status("m1", "SEARCH")
    w.ended("m1")                      # every vehicle DONE; then the planner restarts
    assert w.planner_idle(10.0) is None


def test_pause_or_abort_ends_the_watch_and_a_new_mission_replaces_it():
    w = PlannerMissionWatch(resend_after_s=1.0)
    w.sent("m1", "start", "", {}, wall=0.0)
    w.sent("m1", "abort", "", {}, wall=0.5)
    assert w.planner_idle(10.0) is None
    w.sent("m2", "load", "", {"x": 2}, wall=20.0)
    r = w.planner_idle(22.0)
    assert r.command.mission_id == "m2" and r.command.command == "load"


@pytest.mark.processes
def test_a_planner_started_after_the_mission_still_flies_it(router, tmp_path):
    cfg, base = station_config(router, tmp_path)
    procs = [Proc(cfg, "ground_station.service", "fleet", tmp_path),
             Proc(cfg, "tests.support.service_pointmass", "v0", tmp_path, "--start=-5,-5")]
    obs = Observer(cfg)
    try:
        assert wait_until(lambda: http_up(base), 60), procs[0].log()
        mission_id = post_and_start(base, "late planner")
        # the start went out to nobody; now the planner comes up
        procs += planner(cfg, ["v0"], tmp_path)
        assert wait_until(lambda: (s := obs.last_status("v0")) is not None
                          and s.mission_id == mission_id and s.state not in ("IDLE",), 90), (
            obs.texts(), logs(procs))
        assert obs.wait_state("v0", "SEARCH", 60), (obs.texts(), logs(procs))
        assert any("resend 1" in t for t in event_texts(base)), event_texts(base)
    finally:
        obs.close()
        for p in reversed(procs):
            p.stop()


@pytest.mark.processes
def test_lockstep_a_start_resent_while_time_stands_is_taken_once(router, tmp_path):
    """In lockstep the planner takes the first mission only at first_mission_at_s; while sim
    time stands before it, the start waits in the planner's queue, the planner still reports
    "no mission" once a wall second, and the ground station sends the start again. When time
    reaches the hold both are taken: the first starts the mission, the second is a no-op."""
    from services.common.messages import ClockMsg
    cfg, base = station_config(router, tmp_path, **{"run.clock": "lockstep", "run.speed": 0.0})
    procs = [Proc(cfg, "ground_station.service", "fleet", tmp_path),
             *planner(cfg, ["v0"], tmp_path)]
    obs = Observer(cfg)
    try:
        assert wait_until(lambda: http_up(base), 60), procs[0].log()
        assert wait_until(lambda: obs.last_status("v0") is not None, 60), logs(procs)
        n0 = len(obs.status["v0"])
        mission_id = post_and_start(base, "lockstep")
        # time stands at 0 s: statuses still come, say "no mission", and the start goes again
        assert wait_until(lambda: any("resend 1" in t for t in event_texts(base)), 30), (
            event_texts(base), logs(procs))
        assert len(obs.status["v0"]) > n0 and obs.last_status("v0").mission_id == ""
        obs.bus.publish("clock", ClockMsg(stamp=1.0, tick_s=0.02))   # time reaches the hold
        # the resend is answered by the coordinator at once; the first start once the
        # executor took it, at the hold
        assert wait_until(lambda: obs.has_text("already taken") and obs.has_text("planned"),
                          30), (obs.texts(), logs(procs))
        starts = [e for e in obs.texts_events() if "mission" in e.text and e.command_id]
        assert sum(1 for e in starts if e.accepted and "planned" in e.text) == 1, obs.texts()
        assert not any(not e.accepted for e in obs.texts_events() if e.command_id), obs.texts()
        assert wait_until(lambda: obs.last_status("v0").mission_id == mission_id, 10)
    finally:
        obs.close()
        for p in reversed(procs):
            p.stop()
