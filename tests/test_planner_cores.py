"""The planner's two pure cores without processes: the fleet coordinator (ground) and one
mission executor per vehicle (on board), wired in memory with point-mass vehicles
(tests/support/planner_fleet.py), the way tests/test_controller_* drive ControlCore. The
adapters' process tests (tests/test_planner_service_*.py, tests/test_field_link.py) check them
over real routers."""
from __future__ import annotations

import numpy as np
import pytest

from services.common.messages import CommandAckMsg, ConfirmedPersonMsg, MissionCommandMsg
from services.planner.actions import TickInputs
from services.planner.coordinator import FleetCoordinator
from services.planner.executor import VehicleExecutor
from services.planner.flight import BusLinkWatch
from tests.support.planner_fleet import AREA, DT, ORIGIN, WIDE, Fleet


def test_commands_are_answered_with_reasons():
    f = Fleet()
    ans = f.command("resume")
    assert not ans.accepted and "no mission loaded" in ans.text
    ans = f.command("fly-away")
    assert not ans.accepted and "unknown command 'fly-away'" in ans.text
    ans = f.command("load")
    assert not ans.accepted and "mission definition in args" in ans.text
    ans = f.command("load", area=AREA, crs_enu=True, overlap=0.3)
    assert not ans.accepted and "overlap" in ans.text and "unknown field" in ans.text
    ans = f.command("start", vehicle="v7")
    assert not ans.accepted and "no mission loaded" in ans.text
    ans = f.command("load", area=AREA, crs_enu=True, altitude_m=15.0)
    assert ans.accepted and "4 lanes" in ans.text and "mission 'm-1' loaded" in ans.text
    assert [p.vehicle for p in f.plans] == ["v0"] and f.plans[0].msg.lanes == 4
    assert not f.has("derived another plan")      # the executor's plan is the coordinator's
    ans = f.command("start", vehicle="v7")
    assert not ans.accepted and "v7 is not in mission" in ans.text or "not loaded" in ans.text
    ans = f.command("start")
    assert ans.accepted and "v0:" in ans.text and "preflight checks" in ans.text
    f.tick()
    ans = f.command("start")
    assert not ans.accepted and "already running" in ans.text
    ans = f.command("load", area=AREA, crs_enu=True)
    assert not ans.accepted and "is running" in ans.text and "abort it first" in ans.text
    ans = f.command("abort")
    assert ans.accepted


def test_the_same_start_again_is_taken_once_and_another_still_refused():
    """The ground station sends a start again when it heard no mission while the first one
    was on its way: the repeat is a no-op, not a refusal."""
    f = Fleet()
    definition = dict(area=AREA, crs_enu=True, altitude_m=15.0)
    assert f.command("start", mission_id="m-gs", **definition).accepted
    f.run_until(lambda: False, 1.0)
    plans = len(f.plans)
    again = f.command("start", mission_id="m-gs", **definition)
    assert again.accepted and "already taken" in again.text
    assert len(f.plans) == plans                   # nothing re-planned
    other = f.command("start", mission_id="m-gs", **{**definition, "altitude_m": 20.0})
    assert not other.accepted and "abort it first" in other.text


def test_one_vehicle_flies_preflight_to_done_and_inspects_a_person():
    f = Fleet()
    pm = f.vehicles["v0"]
    assert f.command("start", area=AREA, crs_enu=True, altitude_m=15.0).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120), f.texts()
    # PX4's order: the ground reference streams before OFFBOARD is asked for, then arm.
    assert [c for c in pm.commands if c != "camera_trigger"][:2] == ["offboard", "arm"]
    assert f.has("streaming the ground reference") and f.has("in OFFBOARD and armed")
    f.persons.append(("v0", ConfirmedPersonMsg(person_id="p1", world_pos=[30.0, 20.0, 0.0],
                                               n_detections=4, n_frames=3, score=0.75)))
    assert f.run_until(lambda: f.state() == "INSPECT", 20), f.texts()
    assert f.has("v0: candidate person p1") and not f.has("person p1 found")
    f.persons.append(("v0", ConfirmedPersonMsg(person_id="p1", world_pos=[30.2, 20.1, 0.0],
                                               n_detections=9, n_frames=6, score=0.93,
                                               verified=True)))
    f.tick()
    assert f.has("v0: person p1 found")
    assert f.run_until(lambda: f.complete, 600), f.texts()
    assert f.has("landed and disarmed") and not pm.armed
    done = next(t for t in f.texts() if "mission 'm-1' complete" in t)
    assert "1 person(s) found" in done, done
    assert sum("person p1 found" in t for t in f.texts()) == 1
    st = f.execs["v0"].status(f.t)
    assert st.lanes_done == st.lanes_total == 4 and st.persons_found == 1 and st.finished
    assert st.coverage >= 0.95, st
    assert f.coord.fleet_status(f.t, f.t).coverage >= 0.95
    assert "land" in pm.commands
    # camera: by distance while searching, by interval while inspecting
    assert any(d > 0 for d, _ in pm.camera) and any(d == 0 and i > 0 for d, i in pm.camera)


def test_a_lost_vehicle_hands_its_lanes_to_the_other():
    f = Fleet(2)
    assert f.command("start", area=WIDE, crs_enu=True).accepted
    assert f.run_until(lambda: f.state("v0") == f.state("v1") == "SEARCH", 200), f.texts()
    n_plans = len(f.plans)
    # v1's own tokens go (on board); the loss counts only after loss_timeout_wall_s ...
    f.vehicles["v1"].services = frozenset()
    f.gone["v1"] = f.t
    f.run_until(lambda: False, 1.5)
    assert not f.has("v1: lost")
    # ... and not at all while the executor's own bus link is down
    f.bus_outage.add("v1")
    f.run_until(lambda: False, 3.0)
    assert not f.has("v1: lost") and f.state("v1") != "LOST"
    f.bus_outage.clear()
    f.tick()
    assert f.has("v1: lost (liveliness gone") and f.state("v1") == "LOST"
    assert f.run_until(lambda: f.has("unflown lane(s) handed out"), 5), f.texts()
    handed = next(t for t in f.texts() if "unflown lane(s) handed out" in t)
    assert "v0 takes" in handed, handed
    assert [p.vehicle for p in f.plans[n_plans:]] == ["v0"]
    assert f.run_until(lambda: f.complete, 900), f.texts()
    done = next(t for t in f.texts() if "mission 'm-1' complete" in t)
    assert "v1 lost" in done, done
    assert f.coord.fleet_status(f.t, f.t).coverage >= 0.95


def test_failsafe_hold_resumes_once_the_controller_streams_again():
    f = Fleet()
    pm = f.vehicles["v0"]
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120), f.texts()
    pm.mode, pm.failsafe = "AUTO.LOITER", "offboard_loss"
    pm.services = frozenset({"mavlink_gateway", "sim"})
    f.tick()
    assert f.state() == "HOLD" and f.has("holding until the controller streams again")
    n_cmd = len(pm.commands)
    f.run_until(lambda: False, 3.0)
    assert "offboard" not in pm.commands[n_cmd:]   # no OFFBOARD without a controller
    pm.failsafe, pm.services = "", frozenset({"mavlink_gateway", "sim", "controller"})
    assert f.run_until(lambda: f.state() == "SEARCH", 10), f.texts()
    assert "offboard" in pm.commands[n_cmd:] and pm.mode == "OFFBOARD"
    assert f.has("controller streaming again, autopilot in OFFBOARD")


def test_operator_hold_waits_for_resume():
    f = Fleet()
    pm = f.vehicles["v0"]
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120)
    pm.mode = "AUTO.LOITER"   # the ground station's hold went to the autopilot
    assert f.command("hold").accepted
    f.run_until(lambda: False, 5.0)
    assert f.state() == "HOLD" and f.has("the mission holds until resumed")
    n_cmd = len(pm.commands)
    assert f.command("resume").accepted
    assert pm.commands[n_cmd:n_cmd + 1] == ["offboard"]   # on the operator's word only
    assert f.run_until(lambda: f.state() == "SEARCH", 10)


def test_refused_arm_is_retried_then_fails_preflight():
    f = Fleet(preflight_timeout_s=600.0)
    pm = f.vehicles["v0"]

    def refuse(cmd):
        pm.commands.append(cmd.request.command)
        ok = cmd.request.command != "arm"
        if cmd.request.command == "offboard":
            pm.mode = "OFFBOARD"
        pm.acks.append(CommandAckMsg(command_id=cmd.request.command_id,
                                     command=cmd.request.command, accepted=ok,
                                     result="ACCEPTED" if ok else "DENIED"))
    pm.command = refuse
    assert f.command("start", area=AREA, crs_enu=True).accepted
    s = f.cfg.service
    assert f.run_until(lambda: f.state() == "IDLE", 60), f.texts()
    assert pm.commands.count("arm") == s.max_command_attempts
    assert f.has("arm refused (DENIED); retrying")
    assert f.has(f"arm refused {s.max_command_attempts} times")


def test_own_bus_outage_is_not_a_vehicle_loss():
    w = BusLinkWatch(grace_s=10.0)

    def at(up, wall):
        w.update(up, wall)
        return w.outage(wall)

    assert not at(False, 0.0)               # never connected yet: no outage to speak of
    assert not at(True, 1.0)
    assert at(False, 2.0) and at(False, 30.0)   # the router is killed: down, however long
    assert at(True, 31.0) and at(True, 40.9)    # restarted: the grace runs from its return
    assert not at(True, 41.1)


@pytest.mark.parametrize("lockstep, grid", [(False, 0.0), (True, 2.0)])
def test_lockstep_start_streams_on_the_start_grid(lockstep, grid):
    f = Fleet()
    f.execs["v0"].lockstep = lockstep
    f.run_until(lambda: False, 0.75)
    assert f.command("start", area=AREA, crs_enu=True).accepted
    f.run_until(lambda: f.vehicles["v0"].ref is not None, 10)
    first = f.vehicles["v0"].ref.stamp
    assert first == pytest.approx(grid if lockstep else 0.8, abs=1e-6)


def _fly_home(f: Fleet) -> None:
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120), f.texts()
    assert f.command("rtl").accepted


def test_offboard_descent_that_stalls_above_ground_is_handed_to_the_autopilot():
    f = Fleet()
    pm = f.vehicles["v0"]
    step = pm.step

    def floor_in_offboard(dt):   # offboard cannot bring it below 1.3 m
        step(dt)
        if pm.mode == "OFFBOARD":
            pm.pos[2] = max(pm.pos[2], 1.3)
    pm.step = floor_in_offboard
    _fly_home(f)
    assert f.run_until(lambda: f.state() == "LAND", 200), f.texts()
    t_home = f.t
    assert f.run_until(lambda: f.complete, 120), f.texts()
    assert f.has("descent stopped at 1.30 m for 3 s: touchdown handed to the autopilot")
    assert "land" in pm.commands and not pm.armed and pm.landed
    assert f.t - t_home <= 60.0, f.t - t_home


@pytest.mark.parametrize("refuse", ["land", "never_disarms"])
def test_a_landing_that_cannot_complete_is_reported_once(refuse):
    f = Fleet()
    pm = f.vehicles["v0"]
    base = pm.command

    def autopilot(cmd):
        if refuse == "land" and cmd.request.command == "land":
            pm.commands.append("land")
            pm.acks.append(CommandAckMsg(command_id=cmd.request.command_id, command="land",
                                         accepted=False, result="DENIED"))
            return
        base(cmd)
        if refuse == "never_disarms" and cmd.request.command == "land":
            pm.mode = "AUTO.LOITER"
    pm.command = autopilot
    _fly_home(f)
    assert f.run_until(lambda: f.has("landing not complete"), 400), f.texts()
    why = {"land": "land refused 5 times (last: DENIED)",
           "never_disarms": "disarm refused 5 times (last: DENIED)"}[refuse]
    ev = next(e for e in f.events if "landing not complete" in e.text)
    assert ev.level == "error" and why in ev.text, ev
    st = f.execs["v0"].status(f.t)
    assert st.state == "LAND" and st.detail.startswith("landing not complete"), st
    f.run_until(lambda: False, 30)
    assert sum("landing not complete" in t for t in f.texts()) == 1


def test_a_camera_trigger_refusal_is_reported_once_and_the_command_still_goes_out():
    f = Fleet()
    pm = f.vehicles["v0"]
    base = pm.command

    def no_camera(cmd):
        if cmd.request.command == "camera_trigger":
            pm.commands.append("camera_trigger")
            pm.acks.append(CommandAckMsg(command_id=cmd.request.command_id,
                                         command="camera_trigger", accepted=False,
                                         result="TIMEOUT"))
            return
        base(cmd)
    pm.command = no_camera
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: f.complete, 600), f.texts()
    assert pm.commands.count("camera_trigger") >= 3
    assert sum("camera trigger refused by the autopilot (TIMEOUT)" in t
               for t in f.texts()) == 1


def test_operator_verdicts_on_persons_steer_the_inspections():
    f = Fleet()
    assert f.command("start", area=WIDE, crs_enu=True, altitude_m=15.0).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120), f.texts()
    f.persons += [("v0", ConfirmedPersonMsg(person_id="p1", world_pos=[30.0, 20.0, 0.0],
                                            n_detections=4, n_frames=3, score=0.7)),
                  ("v0", ConfirmedPersonMsg(person_id="p2", world_pos=[90.0, 40.0, 0.0],
                                            n_detections=4, n_frames=3, score=0.65))]
    assert f.run_until(lambda: f.state() == "INSPECT", 20), f.texts()
    flight = f.execs["v0"].flight
    assert len(flight.pending_persons) == 1          # p2 waits for p1's inspection
    ans = f.command("review", verdict="rejected", person_id="p2", world_pos=[90.0, 40.0, 0.0])
    assert not ans.accepted and "args.vehicle" in ans.text     # no vehicle named
    ans = f.command("review", vehicle="v0", verdict="rejected", person_id="p2",
                    world_pos=[90.0, 40.0, 0.0])
    assert ans.accepted and "not inspected again" in ans.text
    assert flight.pending_persons == []
    f.persons.append(("v0", ConfirmedPersonMsg(person_id="p2", world_pos=[90.1, 40.0, 0.0],
                                               n_detections=9, n_frames=6, score=0.9,
                                               verified=True)))
    ans = f.command("review", vehicle="v0", verdict="confirmed", person_id="p9",
                    world_pos=[100.0, 10.0, 0.0])
    assert ans.accepted and f.has("v0: person p9 at ENU (100.0, 10.0) m confirmed by alice")
    bad = f.command("review", vehicle="v0", verdict="maybe")
    assert not bad.accepted and "confirmed, rejected or unreviewed" in bad.text
    assert f.run_until(lambda: f.complete, 900), f.texts()
    inspected = [tuple(np.round(p, 1)) for p in flight.mm.persons]
    assert (30.0, 20.0) in inspected and (100.0, 10.0) in inspected
    assert (90.0, 40.0) not in inspected
    assert not f.has("person p2 found")


# ------------------------------------------------------------------ the field link
def test_a_ground_link_outage_mid_search_changes_nothing_on_board():
    """The link cut mid-search (policy continue): the vehicle flies on, its lanes are counted
    and it lands; the coordinator reports the link lost and back; an order sent during the
    outage is carried out after it, once (resent, and idempotent by command_id)."""
    f = Fleet()
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120), f.texts()
    f.cut.add("v0")
    assert f.run_until(lambda: f.has("v0: ground link lost (no status"), 5), f.texts()
    link = f.coord.fleet_status(f.t, f.t).vehicles["v0"]
    assert link["link"] == "lost"
    f.run_until(lambda: False, f.cfg.service.ground_link_timeout_wall_s + 1)
    assert f.has("v0: ground link lost: continue the search on board")
    assert f.command("hold") is None            # pending: the order cannot reach v0
    assert f.coord.fleet_status(f.t, f.t).orders_pending == 1
    f.run_until(lambda: False, 5.0)
    assert f.state() == "SEARCH"
    f.cut.clear()
    assert f.run_until(lambda: f.state() == "HOLD", 5), f.texts()
    assert f.has("v0: ground link back after") and f.has("ground link back after")
    held = [e for e in f.events if e.command_id and e.text.startswith("pause:")]
    assert len(held) == 1 and held[0].accepted, held
    sent = [m for v, m in f.orders_seen if m.command == "pause"]
    assert len(sent) > 1 and len({m.command_id for m in sent}) == 1     # resent, one id
    acks = [a for v, a in f.acks_seen if a.command == "pause"]
    assert all(a.accepted and a.result == acks[0].result for a in acks)   # answered, not redone
    assert f.command("resume").accepted
    assert f.run_until(lambda: f.complete, 600), f.texts()
    assert f.execs["v0"].status(f.t).lanes_done == 4
    # the cells imaged while the statuses were lost reach the ground with a later status
    assert f.coord.fleet_status(f.t, f.t).coverage >= 0.95


def test_an_order_the_vehicle_never_hears_expires():
    f = Fleet(service={"order_expiry_wall_s": 5.0})
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120)
    f.cut.add("v0")
    assert f.command("rtl") is None
    assert f.run_until(lambda: any(e.text.startswith("rtl refused") for e in f.events), 10)
    ans = next(e for e in f.events if e.text.startswith("rtl refused"))
    assert "expired: no answer from v0 in 5 s" in ans.text and not ans.accepted
    f.cut.clear()
    f.run_until(lambda: False, 5.0)
    assert f.state() == "SEARCH"              # never carried out


@pytest.mark.parametrize("action, state", [("rtl", "RTL"), ("hold", "HOLD")])
def test_the_lost_link_policy_acts_after_its_time(action, state):
    f = Fleet()
    assert f.command("start", area=WIDE, crs_enu=True,
                     lost_link={"action": action, "after_s": 4.0}).accepted
    assert f.run_until(lambda: f.state() == "SEARCH", 120)
    f.cut.add("v0")
    t_cut = f.t
    assert f.run_until(lambda: f.state() == state, 30), f.texts()
    # (the adapter declares the link lost after ground_link_timeout_wall_s without a heartbeat;
    # here the cut is seen at once)
    assert f.t - t_cut >= 4.0 - 2 * DT
    assert f.has("ground link lost for") and f.has(f": {action} (")


def test_a_silent_vehicle_is_waited_for_by_default_and_its_lanes_reassigned_if_asked():
    for policy in ("wait", "reassign"):
        f = Fleet(2)
        args = dict(area=WIDE, crs_enu=True)
        if policy == "reassign":
            args["silent_vehicle"] = {"action": "reassign", "after_s": 5.0}
        assert f.command("start", **args).accepted
        assert f.run_until(lambda: f.state("v0") == f.state("v1") == "SEARCH", 200)
        f.cut.add("v1")
        f.run_until(lambda: False, 10.0)
        handed = f.has("v1 silent for")
        assert handed == (policy == "reassign"), (policy, f.texts())
        f.cut.clear()
        assert f.run_until(lambda: f.complete, 900), f.texts()
        if policy == "reassign":
            assert f.has("v1: its lanes went to others: returning home") or \
                f.has("handed_over") or f.execs["v1"].flight.dropped
        else:
            st = f.execs["v1"].status(f.t)
            assert st.lanes_done == st.lanes_total


def test_the_executor_restarted_in_flight_takes_its_flight_over():
    f = Fleet()
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: len(f.execs["v0"].flight.mm.lanes_done) >= 2, 300), f.texts()
    snap = f.execs["v0"].snapshot()
    done_before = set(snap["lanes_done"])
    covered_before = f.execs["v0"].flight.coverage.fraction
    assert covered_before > 0
    # the process dies; the autopilot's offboard-loss failsafe holds the vehicle meanwhile
    pm = f.vehicles["v0"]
    pm.mode, pm.failsafe = "AUTO.LOITER", "offboard_loss"
    fresh = VehicleExecutor(f.cfg, ORIGIN, "v0")
    f._take(fresh.restore(snap, f.t, pm.view(f.t)))
    assert fresh.flight is not None and fresh.flight.failsafe_hold   # held until OFFBOARD
    assert fresh.flight.coverage.fraction == covered_before   # what it reports keeps it
    f.execs["v0"] = fresh
    pm.failsafe = ""
    assert f.run_until(lambda: f.complete, 600), f.texts()
    assert f.has("executor restarted in flight: took over mission 'm-1' (2/4")
    st = fresh.status(f.t)
    assert st.lanes_done == st.lanes_total == 4 and done_before <= set(st.lanes_flown)
    # a saved flight that ended, or a vehicle on the ground, is never taken over
    late = VehicleExecutor(f.cfg, ORIGIN, "v0")
    assert not late.restore(snap, f.t, pm.view(f.t)).items and late.flight is None
    assert "not in the air" in late._not_restorable(snap, pm.view(f.t))
    assert "had ended" in late._not_restorable(fresh.snapshot(), pm.view(f.t))


def test_a_restarted_coordinator_takes_over_the_mission_its_vehicles_fly():
    """The ground host restarted mid-search: the new coordinator holds no mission. The durable
    persons and plans reach it (persons first, as history may), then the statuses: it takes
    the mission over from the vehicles' assignments, counts the persons and the coverage, and
    answers the operator for it."""
    f = Fleet(2)
    assert f.command("start", area=WIDE, crs_enu=True).accepted
    assert f.run_until(lambda: all(len(ex.flight.mm.lanes_done) >= 1
                                   for ex in f.execs.values()), 400), f.texts()
    p7 = ConfirmedPersonMsg(person_id="p7", world_pos=[90.0, 30.0, 0.0], n_detections=9,
                            n_frames=6, score=0.9, verified=True)
    f.persons.append(("v1", p7))
    f.tick()
    assert f.coord.mission.persons and f.coord.mission.coverage.fraction > 0
    mission_id = f.coord.mission.mission_id
    found = [(p.person_id, p.vehicle) for p in f.coord.mission.persons]
    coord = FleetCoordinator(f.cfg, ORIGIN, list(f.vehicles))
    f.coord = coord
    coord.on_person("v1", p7)               # durable history, before the mission is known
    assert coord.mission is None
    for v, ex in f.execs.items():
        f._take(coord.on_plan(v, ex.plan_message(f.t).msg, f.t))
    assert coord.mission is None            # no status yet: what does the vehicle fly now?
    assert f.run_until(lambda: coord.mission is not None and
                       coord.mission.coverage.fraction > 0, 30), f.texts()
    m = coord.mission
    assert m.mission_id == mission_id and m.started
    assert m.vehicles == ["v0", "v1"] and f.has(f"mission {mission_id!r} taken over")
    assert [(p.person_id, p.vehicle) for p in m.persons] == found
    assert coord.fleet_status(f.t, f.t).state == "RUNNING"
    # an older plan of another mission (the durable history's) changes nothing
    old = f.execs["v0"].plan_message(0.0).msg
    old.mission_id, old.stamp = "m-old", 0.0
    coord.on_plan("v0", old, f.t)
    assert coord.assignments["v0"][0] == mission_id
    assert f.command("rtl").accepted       # the operator's command for the taken-over mission
    assert f.run_until(lambda: f.complete, 600), f.texts()   # completed by the new one


def test_a_coordinator_takes_over_nothing_from_a_plan_without_its_assignment():
    f = Fleet()
    assert f.command("start", area=AREA, crs_enu=True).accepted
    f.run_until(lambda: f.state() == "SEARCH", 120)
    coord = FleetCoordinator(f.cfg, ORIGIN, list(f.vehicles))
    plan = f.execs["v0"].plan_message(f.t).msg
    bad = plan.__class__(**{**plan.__dict__, "assignment": {"fleet": ["v0"]}})
    coord.on_plan("v0", bad, f.t)
    out = coord.on_status("v0", f.execs["v0"].status(f.t), f.t)
    assert coord.mission is None
    assert any("cannot be taken over" in e.text and "needs the mission definition" in e.text
               for e in out.events)


def test_executor_orders_are_idempotent_and_bad_ones_refused():
    ex = VehicleExecutor(Fleet().cfg, ORIGIN, "v0")
    bad = ex.order(MissionCommandMsg(command="assign", command_id="o1", mission_id="m",
                                     args={"fleet": ["v0"]}), 0.0)
    (ack,) = bad.acks
    assert not ack.msg.accepted and "args.mission" in ack.msg.result
    again = ex.order(MissionCommandMsg(command="assign", command_id="o1", mission_id="m",
                                       args={"mission": {"area": AREA, "crs_enu": True}}), 0.0)
    assert again.acks[0].msg == ack.msg           # the same id: the same answer, not redone
    ok = ex.order(MissionCommandMsg(command="assign", command_id="o2", mission_id="m",
                                    args={"mission": {"area": AREA, "crs_enu": True},
                                          "fleet": ["v0"]}), 0.0)
    assert ok.acks[0].msg.accepted and len(ok.plans) == 1
    ex.tick(0.1, TickInputs(wall=0.1))
    other = ex.order(MissionCommandMsg(command="take_lanes", command_id="o3", mission_id="m",
                                       args={"search": {"waypoints": [[0, 0]]}}), 0.2)
    assert not other.acks[0].msg.accepted and "bad search path" in other.acks[0].msg.result


def test_first_mission_hold_stands_time_until_the_first_mission_then_never_again():
    from services.planner.service_executor import FirstMissionHold
    h = FirstMissionHold(1.0)
    h.tick(0.0)
    assert not h.takes_commands(standing=False) and not h.takes_commands(standing=True)
    assert not h.ticked(0.98)                     # before the hold time: orders wait
    h.tick(1.0)
    assert not h.takes_commands(standing=False)   # not at the tick itself: while standing
    assert h.ticked(1.0) and h.holding and not h.ticked(1.0)
    assert h.takes_commands(standing=True)
    assert not h.release(False) and h.holding     # assigned, not started: still holds
    assert h.release(True) and not h.holding and h.done
    assert h.takes_commands(standing=False) and not h.ticked(5.0)
    late = FirstMissionHold(1.0)                  # an executor restarted mid-run never holds
    late.tick(300.0)
    assert late.takes_commands(standing=False) and not late.ticked(300.0) and not late.holding
    off = FirstMissionHold(0.0)
    off.tick(0.0)
    assert off.takes_commands(standing=False) and not off.ticked(0.0)


def test_a_coordinator_restarted_after_the_end_does_not_announce_it_again():
    """The ground host restarted after the mission ended: the new coordinator takes the ended
    mission over from the plans (the operator sees it, complete), but its end was announced
    before the restart and is not announced a second time."""
    f = Fleet()
    assert f.command("start", area=AREA, crs_enu=True).accepted
    assert f.run_until(lambda: f.complete, 900), f.texts()
    ended = sum(" complete: coverage" in t for t in f.texts())
    assert ended == 1
    coord = FleetCoordinator(f.cfg, ORIGIN, list(f.vehicles))
    f.coord = coord
    for v, ex in f.execs.items():
        f._take(coord.on_plan(v, ex.plan_message(f.t).msg, f.t))
    assert f.run_until(lambda: coord.mission is not None and coord.mission.complete, 30), \
        f.texts()
    assert coord.fleet_status(f.t, f.t).state == "COMPLETE"
    assert sum(" complete: coverage" in t for t in f.texts()) == ended, f.texts()
