"""Bench-area figures the issue requires: parallel coverage >= 99 % everywhere, path length within
10 % of area / spacing on the rectangle, fleet makespan N=4 <= 0.3 x N=1; fleet reassignment;
the `sar plan` / `sar bench coverage` commands."""
from __future__ import annotations

import json

import numpy as np
import pytest
from shapely import LineString

from sar_app.cli import main
from sar_app.bench.coverage import bench_areas
from sar_app.commands.planner import AREAS_DIR
from services.shared.planning.config import PlannerConfig
from services.planner.coverage import trajectory_coverage
from services.shared.planning.fleet import partition_area, reassign_lanes
from services.shared.planning.plan import build_plan


CFG = PlannerConfig()
AREAS = bench_areas()


@pytest.mark.parametrize("name", list(AREAS))
def test_parallel_coverage_at_least_99_percent(name):
    area, home = AREAS[name]
    plan = build_plan(area, CFG, home_xy=home)
    grid = trajectory_coverage(plan.trajectory, area.region, plan.camera, CFG.max_gsd_cm,
                               frame_rate_hz=CFG.camera.frame_rate_hz, cell_m=CFG.coverage_cell_m)
    assert grid.fraction >= 0.99, (name, grid.fraction)
    if area.no_fly_zones:
        assert not LineString(plan.points[:, :2]).intersects(area.no_fly_union)


def test_coverage_counts_only_fine_enough_gsd():
    area, home = AREAS["rectangle_200x150"]
    plan = build_plan(area, CFG, home_xy=home)
    # Asking for a finer GSD than the altitude gives must report (almost) nothing imaged.
    grid = trajectory_coverage(plan.trajectory, area.region, plan.camera, 0.9 * plan.gsd_cm,
                               cell_m=2.0)
    assert grid.fraction < 0.01
    # A camera pitched 45 deg forward looks 15 m ahead at 15 m, with a coarser GSD there.
    from services.shared.planning.camera import Camera
    cam = Camera(mount_pitch_deg=45.0)
    centre = cam.footprint_polygon([0, 0, 15], [1, 0, 0, 0]).mean(axis=0)
    assert centre[0] > 15 and abs(centre[1]) < 1e-6
    g = cam.ground_gsd_cm([0, 0, 15], [1, 0, 0, 0], np.array([[15.0, 0.0], [0.0, 0.0]]))
    assert g[0] > plan.gsd_cm * 1.3 and np.isinf(g[1])


def test_rectangle_length_within_10_percent_of_lower_bound():
    area, home = AREAS["rectangle_200x150"]
    plan = build_plan(area, CFG, home_xy=home)
    assert plan.search.length_m <= 1.10 * area.region.area / plan.spacing_m


def test_fleet_makespan_scales():
    area, home = AREAS["rectangle_200x150"]
    one = partition_area(area, 1, CFG, home_xy=home)
    four = partition_area(area, 4, CFG, home_xy=home)
    assert four.makespan_s <= 0.3 * one.makespan_s, (four.makespan_s, one.makespan_s)
    alts = [p.altitude_m for p in four.plans]
    assert len(set(alts)) == 4 and min(np.diff(sorted(alts))) >= CFG.fleet_altitude_step_m
    # Parts are contiguous, disjoint and together the whole area.
    union = four.parts[0].polygon
    for part in four.parts[1:]:
        assert union.intersection(part.polygon).area < 1e-6
        union = union.union(part.polygon)
    assert union.symmetric_difference(area.polygon).area < 1e-3
    # Equal workload: search times within 25 % of each other.
    times = [p.search_window[1] - p.search_window[0] for p in four.plans]
    assert max(times) <= 1.25 * min(times)


def test_lost_vehicle_lanes_reassigned():
    area, home = AREAS["rectangle_200x150"]
    fleet = partition_area(area, 3, CFG, home_xy=home)
    searches = {i: p.search for i, p in enumerate(fleet.plans)}
    lanes = {i: sorted({ln for ln in s.lane_of_leg if ln >= 0}) for i, s in searches.items()}
    done = {0: set(lanes[0][:1]), 1: set(lanes[1][:2]), 2: set(lanes[2][:1])}
    pos = {i: np.array([p.search.waypoints[0][0], p.search.waypoints[0][1], 15.0])
           for i, p in enumerate(fleet.plans)}
    new = reassign_lanes(searches, done, lost=1, positions=pos, router=fleet.plans[0].router)
    assert set(new) == {0, 2}
    flown_ids = {ln for s in new.values() for ln in s.lane_of_leg if ln >= 0}
    orphan = {ln + 2000 for ln in lanes[1][2:]}  # offset 1000 * (lost + 1)
    assert orphan <= flown_ids
    for v in (0, 2):
        assert set(lanes[v]) - done[v] <= flown_ids
    with pytest.raises(ValueError):
        reassign_lanes({0: searches[0]}, {}, lost=0, positions=pos)


def test_sar_plan_command(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["plan", str(AREAS_DIR / "meadow.geojson"), "--altitude", "15", "--json",
               "--out", str(out)])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["pattern"] == "parallel" and s["coverage"] >= 0.99
    assert (out / "plan.png").stat().st_size > 10_000
    gj = json.loads((out / "plan.geojson").read_text())
    assert {f["properties"]["role"] for f in gj["features"]} >= {"search_area", "search_path",
                                                                  "route", "home"}
    rc = main(["plan", str(AREAS_DIR / "meadow.geojson"), "--altitude", "400"])
    assert rc == 2 and "altitude" in capsys.readouterr().err
    rc = main(["plan", str(tmp_path / "missing.geojson")])
    assert rc == 2 and "not found" in capsys.readouterr().err


@pytest.mark.processes   # starts OS processes (tests/conftest.py checks)
@pytest.mark.slow
def test_sar_bench_coverage_json_shape(capsys, tmp_path):
    assert main(["bench", "coverage", "--json", "--record-dir", str(tmp_path)]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["bench"] == "coverage" and record["command"] == "sar bench coverage"
    assert [json.loads(p.read_text()) for p in tmp_path.glob("coverage-*.json")] == [record]
    out = record["figures"]
    assert set(out["areas"]) == set(AREAS)
    for res in out["areas"].values():
        assert set(res) == {"parallel", "spiral", "expanding_square"}
        for r in res.values():
            assert set(r) == {"coverage", "length_ratio", "turns", "time_s", "energy_wh"}
    assert set(out["fleet"]) == {"1", "2", "4"}
