"""`sar bench coverage`: coverage, length, turns, time and energy of each pattern on the sample
areas (a rectangle, an L-shape, a no-fly hole, the meadow) and the fleet makespan."""
from __future__ import annotations

import json
import sys
import time

from sar_app.commands.planner import AREAS_DIR, _cfg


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
    from services.planner.fleet import partition_area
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


def cmd_bench_coverage(args) -> int:
    cfg = _cfg(args)
    t0 = time.perf_counter()
    out = bench_coverage(cfg)
    if args.json:
        print(json.dumps(out))
    else:
        for name, res in out["areas"].items():
            for pat, r in res.items():
                print(f"{name:18s} {pat:17s} coverage {100 * r['coverage']:6.2f} %  length x"
                      f"{r['length_ratio']:.3f}  turns {r['turns']:3d}  {r['time_s']:7.1f} s  "
                      f"{r['energy_wh']:6.2f} Wh")
        for n, r in out["fleet"].items():
            print(f"fleet N={n}: makespan {r['makespan_s']:.1f} s")
        print(f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def add_commands(sub, bench) -> None:
    from sar_app.cli import add_common_run_args
    b = bench.add_parser("coverage", help="coverage / length / turns / time / energy per pattern")
    b.add_argument("--json", action="store_true")
    add_common_run_args(b)
    b.set_defaults(func=cmd_bench_coverage)
