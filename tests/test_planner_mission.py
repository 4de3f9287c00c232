"""Mission state machine: every transition, every command in every state, driven by a vehicle that
tracks the reference perfectly (attitude from the reference's acceleration)."""
from __future__ import annotations

import copy
import functools

import numpy as np
import pytest

from services.common.flight import VehicleState
from services.shared.planning.areas import SearchArea
from services.shared.planning.config import PlannerConfig
from services.planner.mission import MissionManager
from services.planner.mission_types import COMMANDS, MissionInputs, State
from services.shared.planning.plan import build_plan
from services.shared.planning.trajectory import attitude_from_reference

DT = 0.1
READY = MissionInputs(autopilot_ready=True, services_ready=True)
PERSON = (30.0, 20.0)


@functools.lru_cache(maxsize=None)
def small_plan(continue_after_find=True):
    cfg = PlannerConfig(continue_after_find=continue_after_find, inspect_hover_s=3.0)
    area = SearchArea.from_enu([(0, 0), (60, 0), (60, 40), (0, 40)], name="small")
    return build_plan(area, cfg, home_xy=(-5.0, -5.0))


class Sim:
    def __init__(self, plan):
        self.m = MissionManager(plan)
        self.t = 0.0
        self.v = VehicleState()
        self.log = []
        self.reports = []

    def step(self, inputs=None):
        out = self.m.tick(self.t, self.v, inputs)
        self.log += out.transitions
        self.reports += out.reports
        if out.reference is not None:
            r = out.reference
            self.v = VehicleState(t=self.t, pos=r.pos.copy(), vel=r.vel.copy(),
                                  q=attitude_from_reference(r.acc, r.yaw))
        self.t += DT
        return out

    def run_until(self, pred, limit_s=400.0, inputs_fn=None):
        t_end = self.t + limit_s
        while self.t < t_end:
            if pred(self):
                return self
            self.step(inputs_fn(self) if inputs_fn else None)
        raise AssertionError(f"condition not reached; state {self.m.state}, log {self.log}")

    def cmd(self, name):
        out = self.step(MissionInputs(commands=[name]))
        return out.command_results[0]


def _in(state):
    return lambda s: s.m.state == state


def reach(state: State) -> Sim:
    return copy.deepcopy(_reach(state))


@functools.lru_cache(maxsize=None)
def _reach(state: State) -> Sim:
    s = Sim(small_plan())
    if state == State.IDLE:
        return s
    s.cmd("start")
    if state == State.PREFLIGHT:
        return s
    s.step(READY)
    if state == State.TAKEOFF:
        s.step()
        return s
    if state == State.TRANSIT:
        return s.run_until(_in(State.TRANSIT))
    s.run_until(lambda x: x.m.state == State.SEARCH and len(x.m.lanes_done) >= 1)
    if state == State.SEARCH:
        return s
    if state == State.HOLD:
        assert s.cmd("pause").accepted
        return s
    if state == State.RTL:
        assert s.cmd("rtl").accepted
        return s
    if state == State.LAND:
        assert s.cmd("land").accepted
        return s
    s.step(MissionInputs(person_xy=PERSON))
    if state == State.INSPECT:
        return s
    s.run_until(_in(State.RESUME))
    if state == State.RESUME:
        return s
    if state == State.DONE:
        return s.run_until(_in(State.DONE), 600)
    raise ValueError(state)


# Expected outcome of each command in each state: the state after it, or None = rejected.
AIR = [State.TAKEOFF, State.TRANSIT, State.SEARCH, State.INSPECT, State.RESUME]
EXPECTED = {
    "start": {State.IDLE: State.PREFLIGHT, State.DONE: State.PREFLIGHT},
    "pause": {**{s: State.HOLD for s in AIR}, State.RTL: State.HOLD},
    "resume": {State.HOLD: State.RESUME, State.RTL: State.RESUME},
    "abort": {State.PREFLIGHT: State.IDLE, **{s: State.RTL for s in AIR}, State.HOLD: State.RTL},
    "rtl": {**{s: State.RTL for s in AIR}, State.HOLD: State.RTL},
    "land": {**{s: State.LAND for s in AIR}, State.HOLD: State.LAND, State.RTL: State.LAND},
}
ALL_STATES = [State.IDLE, State.PREFLIGHT, State.TAKEOFF, State.TRANSIT, State.SEARCH,
              State.INSPECT, State.RESUME, State.RTL, State.LAND, State.HOLD, State.DONE]


@pytest.mark.parametrize("state", ALL_STATES, ids=lambda s: s.value)
@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_in_every_state(state, command):
    s = reach(state)
    assert s.m.state == state
    res = s.m.command(command)
    want = EXPECTED[command].get(state)
    if want is None:
        assert not res.accepted and res.reason and s.m.state == state, res
    else:
        assert res.accepted, res
        assert s.m.state == want
        z = float(s.v.pos[2])
        out = s.step()
        if want == State.LAND and z <= s.m.cfg.land_handover_altitude_m:
            # already under the hand-over height: the autopilot's landing takes it at once
            assert out.state == State.DONE and out.reference is None, out
        elif state not in (State.IDLE, State.DONE) and want not in (State.IDLE, State.PREFLIGHT):
            assert out.reference is not None and np.all(np.isfinite(out.reference.pos))


def test_unknown_command_rejected():
    s = reach(State.SEARCH)
    res = s.m.command("fly-to-the-moon")
    assert not res.accepted and "unknown command" in res.reason


def test_nominal_mission_with_inspection_and_resume():
    s = reach(State.IDLE)
    s.cmd("start")
    s.step(READY)
    sent = []

    def person(x):
        if x.m.state == State.SEARCH and len(x.m.lanes_done) >= 1 and not sent:
            sent.append(1)
            return MissionInputs(person_xy=PERSON)
        return None
    s.run_until(_in(State.DONE), 600, person)
    chain = [(a.value, b.value) for a, b, _ in s.log]
    assert chain == [("IDLE", "PREFLIGHT"), ("PREFLIGHT", "TAKEOFF"), ("TAKEOFF", "TRANSIT"),
                     ("TRANSIT", "SEARCH"), ("SEARCH", "INSPECT"), ("INSPECT", "RESUME"),
                     ("RESUME", "SEARCH"), ("SEARCH", "RTL"), ("RTL", "LAND"), ("LAND", "DONE")]
    assert len(s.reports) == 1
    rep = s.reports[0]
    assert np.allclose(rep["vehicle_pos"][:2], PERSON, atol=0.5)
    assert rep["altitude_m"] == pytest.approx(s.m.cfg.inspect_altitude_m, abs=0.3)
    p = s.m.progress()
    assert p.lanes_done == p.lanes_total and p.area_covered >= 0.99
    assert 0 < p.energy_used_wh < s.m.plan.energy.budget_wh
    # DONE over home at the hand-over height: the autopilot's landing does the touchdown
    assert abs(s.v.pos[0] + 5) < 0.1 and abs(s.v.pos[1] + 5) < 0.1
    assert s.v.pos[2] <= s.m.cfg.land_handover_altitude_m + 0.05
    assert s.log[-1][2] == "touchdown handed to the autopilot", s.log[-1]


def test_inspection_looks_obliquely_from_around_the_candidate():
    # inspect_views stops inspect_offset_m around the person at the inspection altitude, yaw
    # held (so the offsets lie along the camera's axes and the person stays in frame), and the
    # inspection ends over the person
    s = reach(State.SEARCH)
    cfg = s.m.cfg
    s.step(MissionInputs(person_xy=PERSON))
    assert s.m.state == State.INSPECT
    track = []
    s.run_until(lambda x: x.m.state != State.INSPECT or track.append(
        (x.t, x.v.pos.copy(), float(np.linalg.norm(x.v.vel)), x.m.last_ref.yaw)) and False, 200)
    low = [(t, p, v, y) for t, p, v, y in track if abs(p[2] - cfg.inspect_altitude_m) < 0.05]
    assert low, "never reached the inspection altitude"
    yaws = {round(y, 6) for _, _, _, y in track}
    assert len(yaws) == 1
    stopped = [p for _, p, v, _ in low if v < 0.01]
    d = [float(np.hypot(p[0] - PERSON[0], p[1] - PERSON[1])) for p in stopped]
    near = [x for x in d if abs(x - cfg.inspect_offset_m) < 0.1]
    over = [x for x in d if x < 0.1]
    assert over and near
    # the stops around: inspect_views distinct bearings
    bearings = {round(float(np.degrees(np.arctan2(p[1] - PERSON[1], p[0] - PERSON[0]))) / 10)
                for p, x in zip(stopped, d) if abs(x - cfg.inspect_offset_m) < 0.1}
    assert len(bearings) == cfg.inspect_views
    assert np.allclose(s.reports[-1]["vehicle_pos"][:2], PERSON, atol=0.5)
    # a view offset that would leave the frame is refused
    assert cfg.inspect_offset_m == pytest.approx(3.0, abs=0.01)
    with pytest.raises(ValueError, match="inspect_view_angle_deg"):
        PlannerConfig(inspect_view_angle_deg=17.0)


def test_inspect_then_rtl_when_not_continuing():
    s = Sim(small_plan(continue_after_find=False))
    s.cmd("start")
    s.step(READY)
    s.run_until(lambda x: x.m.state == State.SEARCH and len(x.m.lanes_done) >= 1)
    s.step(MissionInputs(person_xy=PERSON))
    assert s.m.state == State.INSPECT
    s.run_until(_in(State.RTL))
    assert s.log[-1][2] == "person reported" and len(s.reports) == 1
    res = s.m.command("resume")  # the search was left unfinished but the config says RTL
    assert res.accepted and s.m.state == State.RESUME


def test_same_person_not_inspected_twice_and_person_ignored_outside_search():
    s = reach(State.TRANSIT)
    s.step(MissionInputs(person_xy=PERSON))
    assert s.m.state == State.TRANSIT
    s = reach(State.RESUME)
    s.run_until(_in(State.SEARCH))
    s.step(MissionInputs(person_xy=(PERSON[0] + 3, PERSON[1])))
    assert s.m.state == State.SEARCH


def test_preflight_waits_then_times_out():
    s = reach(State.PREFLIGHT)
    s.step(MissionInputs(autopilot_ready=True))  # services not ready yet
    assert s.m.state == State.PREFLIGHT
    s.run_until(_in(State.IDLE), s.m.cfg.preflight_timeout_s + 5)
    assert "timeout" in s.log[-1][2]


def test_energy_reserve_triggers_rtl():
    """The reserve is checked every ENERGY_CHECK_S of sim time: RTL within that of the low
    reading."""
    from services.planner.mission import ENERGY_CHECK_S
    s = reach(State.SEARCH)
    low = MissionInputs(battery_remaining_wh=s.m.plan.energy.reserve_wh + 0.05)
    t0 = s.t
    s.run_until(lambda x: x.m.state == State.RTL, ENERGY_CHECK_S + 2 * DT, lambda x: low)
    assert s.t - t0 <= ENERGY_CHECK_S + DT and s.log[-1][2] == "energy reserve reached"


def test_pause_resume_continues_the_search_where_it_stopped():
    s = reach(State.SEARCH)
    done_before = set(s.m.lanes_done)
    assert s.cmd("pause").accepted
    s.run_until(lambda x: np.linalg.norm(x.v.vel) < 1e-6, 30)
    held = s.v.pos.copy()
    for _ in range(20):
        s.step()
    assert np.allclose(s.v.pos, held, atol=1e-6)  # hovering in place
    assert s.cmd("resume").accepted and s.m.state == State.RESUME
    s.run_until(_in(State.DONE), 600)
    assert done_before <= s.m.lanes_done and len(s.m.lanes_done) == s.m.lanes_total


def test_resume_rejected_after_abort_and_after_complete_search():
    s = reach(State.SEARCH)
    assert s.cmd("abort").accepted and s.m.state == State.RTL
    r = s.m.command("resume")
    assert not r.accepted and "aborted" in r.reason
    s = reach(State.RESUME)
    s.run_until(_in(State.RTL), 600)  # search completed on its own
    r = s.m.command("resume")
    assert not r.accepted and "complete" in r.reason


def test_hold_resumes_the_paused_state():
    for state, want in ((State.INSPECT, State.INSPECT), (State.RTL, State.RTL),
                        (State.TRANSIT, State.TRANSIT)):
        s = reach(state)
        assert s.cmd("pause").accepted and s.m.state == State.HOLD
        assert s.cmd("resume").accepted and s.m.state == want


def test_done_can_start_again_and_bad_tick_time():
    s = reach(State.DONE)
    assert s.cmd("start").accepted and s.m.state == State.PREFLIGHT
    assert s.m.progress().lanes_done == 0
    with pytest.raises(ValueError, match="finite"):
        s.m.tick(float("nan"), s.v)
