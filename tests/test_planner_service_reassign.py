"""The pieces the planner service uses for a fleet, without processes: two MissionManagers over
a partitioned area flown by perfect trackers; one vehicle leaves mid-search and its unflown
lanes are handed to the other (fleet.reassign_lanes + MissionManager.replace_search), which
flies them; the fleet covers the whole area. Also: an operator RTL mid-lane does not count the
lane as flown, a stalled vehicle's clock waits (delay), mission args are validated, and the
planner's own bus outage does not count as a vehicle loss."""
from __future__ import annotations

import numpy as np
import pytest

from services.common.flight import VehicleState
from services.shared.planning.config import PlannerConfig
from services.planner.coverage import CoverageGrid
from services.shared.planning.fleet import reassign_lanes
from services.planner.mission import MissionManager
from services.planner.mission_types import MissionInputs, State
from services.shared.planning.no_fly import NoFlyRouter
from services.shared.planning.mission_plans import parse_mission, plan_vehicles
from services.shared.planning.trajectory import attitude_from_reference

DT = 0.1
READY = MissionInputs(autopilot_ready=True, services_ready=True)
AREA = {"type": "Polygon", "coordinates": [[[0, 0], [80, 0], [80, 50], [0, 50], [0, 0]]]}


class Flyer:
    def __init__(self, mm: MissionManager):
        self.mm, self.v = mm, VehicleState(pos=np.array([*mm.plan.home_xy, 0.0]))

    def step(self, t, inputs=None, grid=None):
        out = self.mm.tick(t, self.v, inputs)
        if out.reference is not None:
            r = out.reference
            self.v = VehicleState(t=t, pos=r.pos.copy(), vel=r.vel.copy(),
                                  q=attitude_from_reference(r.acc, r.yaw))
            if grid is not None and r.pos[2] > 0.5:
                grid.add_pose(self.v.pos, self.v.q)
        return out

    def to_search(self) -> float:
        """Start, ready at once, fly until SEARCH; the sim time reached."""
        self.mm.command("start")
        self.step(0.0, READY)
        t = 0.0
        while self.mm.state != State.SEARCH:
            t += DT
            self.step(t)
        return t


def _fleet():
    spec = parse_mission({"area": AREA, "crs_enu": True}, PlannerConfig())
    plans = plan_vehicles(spec, ["v0", "v1"], {"v0": np.array([0.0, -5.0]),
                                               "v1": np.array([4.0, -5.0])})
    return spec, plans


def test_lanes_of_a_vehicle_that_leaves_are_flown_by_the_other():
    spec, plans = _fleet()
    assert plans["v1"].altitude_m > plans["v0"].altitude_m
    assert np.allclose(plans["v1"].home_xy, [4.0, -5.0])
    f = {v: Flyer(MissionManager(p)) for v, p in plans.items()}
    grid = CoverageGrid(spec.area.region, plans["v0"].camera, spec.cfg.max_gsd_cm, 0.5)
    t = 0.0
    for fl in f.values():
        fl.mm.command("start")
        fl.step(t, READY)
    total = {v: fl.mm.lanes_total for v, fl in f.items()}
    # Fly until v1 has one lane done, then call it home (it "returns early").
    while len(f["v1"].mm.lanes_done) < 1:
        t += DT
        for fl in f.values():
            fl.step(t, grid=grid)
    t += DT
    f["v1"].step(t, MissionInputs(commands=["rtl"]))
    orphan = f["v1"].mm.remaining_search()
    assert orphan is not None
    left = {ln for ln in orphan.lane_of_leg if ln >= 0} - f["v1"].mm.lanes_done
    assert len(left) == total["v1"] - 1
    m0 = f["v0"].mm
    new = reassign_lanes({0: m0.remaining_search(), 1: orphan},
                         {0: set(m0.lanes_done), 1: set(f["v1"].mm.lanes_done)}, 1,
                         {0: m0.last_ref.pos[:2], 1: f["v1"].mm.last_ref.pos[:2]},
                         NoFlyRouter([], 0.0))
    assert m0.replace_search(new[0], "took over v1's lanes")
    assert f["v1"].mm.replace_search(None, "left")
    assert m0.state in (State.RESUME, State.TRANSIT)
    assert m0.lanes_total == total["v0"] + len(left)
    while not all(fl.mm.state == State.DONE for fl in f.values()) and t < 2000:
        t += DT
        for fl in f.values():
            fl.step(t, grid=grid)
    assert m0.state == State.DONE and len(m0.lanes_done) == m0.lanes_total
    assert grid.fraction >= 0.99, grid.fraction
    # The lanes v0 took over are the ones v1 left (offset ids, 1000 * (1 + 1)).
    assert {ln - 2000 for ln in m0.lanes_done if ln >= 2000} == left


def test_rtl_mid_lane_does_not_count_the_lane():
    _, plans = _fleet()
    fl = Flyer(MissionManager(plans["v0"]))
    t = fl.to_search()
    for _ in range(20):  # 2 s into the first lane
        t += DT
        fl.step(t)
    fl.step(t + DT, MissionInputs(commands=["rtl"]))
    while fl.mm.state != State.DONE:
        t += DT
        fl.step(t)
    assert fl.mm.lanes_done == set()


def test_stalled_vehicle_clock_waits():
    _, plans = _fleet()
    fl = Flyer(MissionManager(plans["v0"]))
    fl.mm.command("start")
    fl.step(0.0, READY)
    out = fl.step(5.0)
    fl.mm.delay(30.0)  # stalled for 30 s: the reference goes on from where it was
    later = fl.step(35.0)
    assert np.allclose(later.reference.pos, out.reference.pos, atol=1e-6)


def test_return_from_a_stale_reference():
    _, plans = _fleet()
    fl = Flyer(MissionManager(plans["v0"]))
    t = fl.to_search()
    assert fl.mm.return_from([20.0, 30.0, 12.0], "back after being lost")
    out = fl.step(t + DT)
    assert fl.mm.state == State.RTL and np.linalg.norm(out.reference.pos - [20, 30, 12]) < 1.0
    assert fl.mm.command("resume").accepted is False  # its lanes went to others


@pytest.mark.parametrize("args, msg", [
    ({}, "area: Field required"),
    ({"area": AREA, "crs_enu": True, "speed": 3}, "speed: unknown field"),
    ({"area": AREA, "crs_enu": "yes"}, "crs_enu: Input should be a valid boolean"),
    ({"area": AREA, "crs_enu": True, "home": [91, 0]}, "home.lat: Input should be less than"),
    ({"area": AREA, "crs_enu": True, "altitude_m": "high"}, "altitude_m: Input should be a valid"),
    ({"area": AREA, "crs_enu": True, "side_overlap": 0.99}, "side_overlap: Input should be less"),
    ({"area": AREA, "crs_enu": True, "altitude_m": 200}, "mission settings invalid"),
    ({"area": AREA, "crs_enu": True, "vehicles": ["v0", "v0"]}, "twice"),
    ({"area": AREA, "crs_enu": True, "vehicles": ["Fleet"]}, "bad vehicle id"),
    ({"area": AREA, "crs_enu": True, "vehicles": 0}, "count must be 1..32"),
    ({"area": "square"}, "area: Input should be a valid dictionary"),
    ({"area": {"coordinates": []}}, "GeoJSON object"),
    ("square", "must be a map"),
])
def test_mission_args_rejected(args, msg):
    with pytest.raises(ValueError, match=msg):
        parse_mission(args, PlannerConfig())


def test_mission_args_applied_and_latlon_home():
    area = {"type": "Polygon", "coordinates": [[[8.5, 47.0], [8.5008, 47.0], [8.5008, 47.0005],
                                                [8.5, 47.0005], [8.5, 47.0]]]}
    spec = parse_mission({"area": area, "home": [46.9999, 8.4999], "altitude_m": 12,
                          "side_overlap": 0.4, "speed_mps": 4, "pattern": "spiral"}, PlannerConfig())
    assert spec.cfg.altitude_m == 12 and spec.cfg.side_overlap == 0.4
    assert spec.cfg.limits.search_speed_mps == 4 and spec.cfg.pattern == "spiral"
    assert spec.area.home.lat == 46.9999
    x0, y0, _, _ = spec.area.polygon.bounds
    assert 5 < x0 < 10 and 8 < y0 < 14  # 0.0001 deg east/north of home


def test_ground_station_args_form():
    """The ground station's form (ground_station/README.md): nulls mean the config's value,
    home as a map, side/front overlap, camera fields, [] vehicles = the fleet."""
    area = {"type": "Polygon", "coordinates": [[[8.5, 47.0], [8.5008, 47.0], [8.5008, 47.0005],
                                                [8.5, 47.0005], [8.5, 47.0]]]}
    base = PlannerConfig()
    spec = parse_mission({"mission_id": "m-1", "name": "meadow", "area": area,
                          "altitude_m": None, "side_overlap": 0.35, "front_overlap": None,
                          "speed_mps": 4.0, "pattern": None, "camera": {"focal_length_mm": 3.5},
                          "vehicles": [], "home": {"lat": 47.0, "lon": 8.5, "alt": 400.0}}, base)
    assert spec.cfg.altitude_m == base.altitude_m and spec.cfg.side_overlap == 0.35
    assert spec.cfg.front_overlap == base.front_overlap and spec.cfg.pattern == base.pattern
    assert spec.cfg.camera.focal_length_mm == 3.5 and spec.vehicles is None
    assert spec.area.home.alt == 400.0 and spec.area.name == "meadow"
    with pytest.raises(ValueError, match="camera.lens: unknown field"):
        parse_mission({"area": area, "camera": {"lens": 3}}, base)


def test_planner_only_settings_reach_the_plan():
    """grid_angle_deg, inspect_altitude_m, continue_after_find and a vehicle count: fields the
    ground station's API used to refuse, one model now."""
    spec = parse_mission({"area": AREA, "crs_enu": True, "grid_angle_deg": 30.0,
                          "inspect_altitude_m": 10.0, "continue_after_find": False,
                          "vehicles": 2}, PlannerConfig())
    assert spec.cfg.grid_angle_deg == 30.0 and spec.cfg.inspect_altitude_m == 10.0
    assert spec.cfg.continue_after_find is False and spec.vehicles == ["v0", "v1"]
    plan = plan_vehicles(spec, ["v0"])["v0"]
    assert plan.search.grid_angle_deg == pytest.approx(30.0)


