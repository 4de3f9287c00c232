"""The planner service over a real router, against the point-mass stand-in vehicle (real
processes): a whole mission with a confirmed person, and every kind of refused command."""
from __future__ import annotations

import math
import threading

import numpy as np
import pymap3d

from conftest import wait_until
from services.common.messages import AutopilotCommandMsg, ConfirmedPersonMsg, ServiceHealthMsg
from support.planner_procs import SMALL_AREA, VEHICLE, Observer, Proc, logs, planner, run_config
import pytest

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)



class Recorder:
    def __init__(self, obs: Observer, topic: str, vehicle: str):
        self.items, self.lock = [], threading.Lock()
        obs.bus.subscribe_topic(topic, self._add, vehicle=vehicle)

    def _add(self, key, msg):
        with self.lock:
            self.items.append(msg)

    def snapshot(self):
        with self.lock:
            return list(self.items)


def test_mission_flies_preflight_to_done_with_person_inspection(router, tmp_path):
    cfg = run_config(router)
    procs = [*planner(cfg, ["v0"], tmp_path),
             Proc(cfg, VEHICLE, "v0", tmp_path, "--refuse-arm", "1", "--start=-5,-5")]
    obs = Observer(cfg)
    refs = Recorder(obs, "reference", "v0")
    ap_cmds = Recorder(obs, "autopilot/command", "v0")
    states = Recorder(obs, "state", "v0")
    try:
        assert wait_until(lambda: obs.last_status("v0") is not None and states.snapshot()
                          and obs.fleet, 30), \
            logs(procs)
        cid = obs.send("start", area=SMALL_AREA, crs_enu=True, altitude_m=15.0)
        ans = obs.answer(cid)
        assert ans is not None and ans.accepted, obs.texts()
        assert "4 lanes" in ans.text
        assert obs.wait_state("v0", "SEARCH", 40), (obs.texts(), logs(procs))
        # A second start while flying is refused, with the reason.
        again = obs.answer(obs.send("start"))
        assert again is not None and not again.accepted and "already running" in again.text
        # The detector confirms a candidate (not yet verified): the vehicle inspects it; the
        # closer look verifies it (found, once), then the vehicle resumes.
        obs.bus.publish("persons", ConfirmedPersonMsg(
            person_id="p1", world_pos=[30.0, 20.0, 0.0], n_detections=4, n_frames=3,
            score=0.75), vehicle="v0")
        assert obs.wait_state("v0", "INSPECT", 10), obs.texts()
        assert obs.has_text("v0: candidate person p1"), obs.texts()
        assert not any("person p1 found" in t for t in obs.texts()), obs.texts()
        obs.bus.publish("persons", ConfirmedPersonMsg(
            person_id="p1", world_pos=[30.2, 20.1, 0.0], n_detections=9, n_frames=6,
            score=0.93, verified=True), vehicle="v0")
        assert wait_until(lambda: obs.has_text("v0: person p1 found"), 10), obs.texts()
        assert wait_until(lambda: obs.has_text("INSPECT -> RESUME"), 30), obs.texts()
        # a candidate the inspection never verifies: listed at the end, never found
        obs.bus.publish("persons", ConfirmedPersonMsg(
            person_id="r1", world_pos=[10.0, 30.0, 0.0], n_detections=3, n_frames=2,
            score=0.72), vehicle="v0")
        assert wait_until(lambda: obs.has_text("v0: candidate person r1"), 10), obs.texts()
        # The ground station's hold: to the autopilot (leaves OFFBOARD) and to the planner.
        obs.bus.publish("autopilot/command", AutopilotCommandMsg(
            command="hold", command_id="gs-hold", issued_by="test"), vehicle="v0")
        obs.send("hold")
        assert obs.wait_state("v0", "HOLD", 10), obs.texts()
        assert wait_until(lambda: obs.has_text("autopilot left OFFBOARD"), 10), obs.texts()
        res = obs.answer(obs.send("resume"))
        assert res is not None and res.accepted, obs.texts()
        assert obs.wait_state("v0", "DONE", 90), (obs.texts(), logs(procs))
        assert wait_until(lambda: obs.has_text("mission 'm1' complete"), 10), obs.texts()
        done = next(t for t in obs.texts() if "mission 'm1' complete" in t)
        assert "1 person(s) found" in done and "1 candidate(s) not verified" in done, done
        assert sum("person p1 found" in t for t in obs.texts()) == 1, obs.texts()
    finally:
        for p in procs:
            p.stop()
        obs.close()
    seen = obs.states_seen("v0")
    order = ["PREFLIGHT", "TAKEOFF", "TRANSIT", "SEARCH", "INSPECT", "RESUME", "HOLD", "LAND",
             "DONE"]
    texts = obs.texts()
    moves = [t.split(" -> ")[1].split()[0] for t in texts if t.startswith("v0: ") and " -> " in t]
    it = iter(moves)
    assert all(s in it for s in order), " ".join(moves)  # transitions in this order
    assert seen[-1] == "DONE" and "SEARCH" in seen and "HOLD" in seen, seen
    assert any("arm refused" in t and "retrying" in t for t in texts), texts
    assert any("v0: person p1 found" in t for t in texts), texts
    assert any("inspected from" in t for t in texts), texts
    assert any("INSPECT -> RESUME" in t for t in texts), texts
    assert any("landed and disarmed" in t for t in texts), texts
    final = obs.last_status("v0")
    assert final.lanes_done == final.lanes_total == 4
    assert final.persons_found == 1
    assert final.coverage >= 0.95, final
    assert obs.fleet_coverage() >= 0.95
    plan = obs.plans["v0"][0]
    assert plan.lanes == 4 and len(plan.path) > 8 and plan.altitude_m == 15.0
    # PX4 order: setpoints stream before OFFBOARD is asked for; arm after; land at the end.
    all_cmds = ap_cmds.snapshot()
    cmds = [c.command for c in all_cmds if c.command != "camera_trigger"]
    assert cmds[:3] == ["offboard", "arm", "arm"], cmds
    # the camera: by distance while searching, by interval while inspecting
    cam = [list(c.params) for c in all_cmds if c.command == "camera_trigger"]
    assert any(p[0] > 0 for p in cam) and any(p[0] == 0 and p[1] > 0 for p in cam), cam
    # resume after the autopilot's hold asks for OFFBOARD again (hold itself did not)
    i_hold = cmds.index("hold")
    assert cmds[i_hold + 1] == "offboard", cmds
    assert "land" in cmds[i_hold + 2:], cmds
    r = refs.snapshot()
    first_offboard_stamp = next(c.stamp for c in all_cmds if c.command == "offboard")
    assert r[0].stamp < first_offboard_stamp - 1.0 and r[0].mode == "idle"
    track = [m for m in r if m.mode == "track"]
    assert max(m.pos[2] for m in track) >= 14.5
    assert all(math.isfinite(c) for m in track for c in m.pos)
    span = track[-1].stamp - track[0].stamp
    print(f"reference: {len(track)} track samples over {span:.1f} s sim "
          f"({len(track) / span:.1f} Hz sim); states {seen}; coverage {final.coverage:.3f}")


def test_commands_refused_with_reasons(router, tmp_path):
    # No vehicle here: keep PREFLIGHT from timing out while the commands are sent.
    cfg = run_config(router, **{"planner.preflight_timeout_s": 1e5})
    procs = planner(cfg, ["v0"], tmp_path)
    obs = Observer(cfg)
    health = []
    obs.bus.subscribe("sar/fleet/health/coordinator", ServiceHealthMsg,
                      lambda k, m: health.append(m))
    try:
        assert wait_until(lambda: obs.last_status("v0") is not None and obs.fleet, 20), \
            logs(procs)
        # Garbage on the command key is dropped by the bus layer (counted), never answered.
        obs.bus.session.put("sar/fleet/mission/command", b"\x93not a command")

        def refused(command, *parts, **kw):
            e = obs.answer(obs.send(command, **kw))
            assert e is not None, (command, obs.texts())
            assert not e.accepted and all(p in e.text for p in parts), (command, e.text)
            return e.text

        refused("resume", "no mission loaded")
        refused("fly", "unknown command 'fly'")
        refused("load", "needs the mission definition")
        refused("load", "self-intersecting", crs_enu=True, area={
            "type": "Polygon", "coordinates": [[[0, 0], [50, 50], [50, 0], [0, 50], [0, 0]]]})
        refused("load", "altitude", "outside", area=SMALL_AREA, crs_enu=True, altitude_m=500.0)
        refused("load", "colour: unknown field", "colour", area=SMALL_AREA, crs_enu=True,
                colour="red")
        refused("load", "latitude", area={"type": "Polygon", "coordinates": [
            [[8.0, 95.0], [8.001, 95.0], [8.001, 95.001], [8.0, 95.0]]]})
        refused("load", "battery", crs_enu=True, area={"type": "Polygon", "coordinates": [
            [[0, 0], [3000, 0], [3000, 3000], [0, 3000], [0, 0]]]})
        # A lat/lon area with a home of its own: the plan comes back in the world frame
        # (origin sim.px4 home), whatever the mission's home.
        o = cfg.sim.px4
        corners = [(o.home_lat + 0.0009, o.home_lon + 0.0013), (o.home_lat + 0.0009, o.home_lon
                   + 0.0020), (o.home_lat + 0.0013, o.home_lon + 0.0020),
                   (o.home_lat + 0.0013, o.home_lon + 0.0013)]
        ring = [[lon, lat] for lat, lon in corners + corners[:1]]
        n_plans = len(obs.plans["v0"])
        ok = obs.answer(obs.send("load", mission_id="geo", area={"type": "Polygon",
                                 "coordinates": [ring]}, home=[o.home_lat + 0.0005,
                                                                o.home_lon + 0.0005]))
        assert ok is not None and ok.accepted, obs.texts()
        assert wait_until(lambda: len(obs.plans["v0"]) > n_plans, 5)
        got = np.array(obs.plans["v0"][-1].area)
        want = np.array([pymap3d.geodetic2enu(lat, lon, o.home_alt_m, o.home_lat, o.home_lon,
                                              o.home_alt_m)[:2] for lat, lon in corners])
        assert all(np.min(np.linalg.norm(got - w, axis=1)) < 0.5 for w in want), (got, want)
        assert obs.plans["v0"][-1].home_lat == o.home_lat
        ok = obs.answer(obs.send("load", area=SMALL_AREA, crs_enu=True))
        assert ok is not None and ok.accepted, obs.texts()
        refused("pause", "not flying")
        refused("start", "not loaded", mission_id="other")
        refused("rtl", "v7 is not in mission", vehicle="v7")
        st = obs.answer(obs.send("start"))
        assert st is not None and st.accepted, obs.texts()
        refused("land", "preflight")
        refused("load", "is running", area=SMALL_AREA, crs_enu=True)
        ab = obs.answer(obs.send("abort"))
        assert ab is not None and ab.accepted and "cancelled" in ab.text
        assert wait_until(lambda: any(h.drops.get("sar/fleet/mission/command") for h in health),
                          5), health[-1:] if health else "no health"
    finally:
        for p in procs:
            p.stop()
        obs.close()
    assert all(p.p.returncode == 0 for p in procs), logs(procs)
