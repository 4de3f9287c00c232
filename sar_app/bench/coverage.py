"""`sar bench coverage`: coverage, length, turns, time and energy of each pattern on the sample
areas (a rectangle, an L-shape, a no-fly hole, the meadow) and the fleet makespan."""
from __future__ import annotations

from sar_app.bench.harness import register
from sar_app.commands.planner import AREAS_DIR


def bench_areas():
    """The fixed bench set: name -> (SearchArea, home_xy)."""
    from services.shared.planning.areas import SearchArea
    return {
        "rectangle_200x150": (SearchArea.from_enu(
            [(0, 0), (200, 0), (200, 150), (0, 150)], name="rectangle_200x150"), (-10.0, -10.0)),
        "l_shape": (SearchArea.from_enu(
            [(0, 0), (160, 0), (160, 60), (60, 60), (60, 140), (0, 140)], name="l_shape"),
            (-10.0, -10.0)),
        "no_fly_hole": (SearchArea.from_enu(
            [(0, 0), (180, 0), (180, 120), (0, 120)],
            holes=[[(70, 40), (110, 40), (110, 80), (70, 80)]], name="no_fly_hole"),
            (-10.0, -10.0)),
        "meadow": (SearchArea.from_geojson(AREAS_DIR / "meadow.geojson"), (0.0, 0.0)),
    }


def bench_coverage(cfg) -> dict:
    from services.planner.coverage import trajectory_coverage
    from services.shared.planning.fleet import partition_area
    from services.shared.planning.plan import build_plan
    out = {"areas": {}, "fleet": {}}
    for name, (area, home) in bench_areas().items():
        res = {}
        for pattern in ("parallel", "spiral", "expanding_square"):
            plan = build_plan(area, cfg, pattern=pattern, home_xy=home, check_energy=False)
            a, b = plan.search_window
            grid = trajectory_coverage(plan.trajectory, area.region, plan.camera, cfg.max_gsd_cm,
                                       frame_rate_hz=cfg.camera.frame_rate_hz,
                                       cell_m=cfg.coverage_cell_m)
            res[pattern] = {"coverage": round(grid.fraction, 4),
                            "length_ratio": round(plan.search.length_m / plan.lower_bound_m, 4),
                            "turns": plan.search.turns,
                            "time_s": round(plan.trajectory.duration, 1),
                            "energy_wh": round(plan.energy_wh, 2)}
        out["areas"][name] = res
    area, home = bench_areas()["rectangle_200x150"]
    for n in (1, 2, 4):
        out["fleet"][str(n)] = {"makespan_s": round(partition_area(area, n, cfg,
                                                                   home_xy=home).makespan_s, 1)}
    return out


def run_coverage(args, cfg) -> dict:
    return bench_coverage(cfg.planner)


def format_coverage(out: dict) -> str:
    lines = []
    for name, res in out["areas"].items():
        for pat, r in res.items():
            lines.append(f"{name:18s} {pat:17s} coverage {100 * r['coverage']:6.2f} %  length x"
                         f"{r['length_ratio']:.3f}  turns {r['turns']:3d}  {r['time_s']:7.1f} s  "
                         f"{r['energy_wh']:6.2f} Wh")
    for n, r in out["fleet"].items():
        lines.append(f"fleet N={n}: makespan {r['makespan_s']:.1f} s")
    return "\n".join(lines)


def add_commands(sub, bench) -> None:
    register(bench, "coverage", run_coverage, text=format_coverage,
             help="coverage / length / turns / time / energy per pattern",
             headline={"coverage, 200 x 150 m rectangle, parallel lanes":
                       "areas.rectangle_200x150.parallel.coverage",
                       "fleet makespan, 4 vehicles, 200 x 150 m [s]": "fleet.4.makespan_s"})
