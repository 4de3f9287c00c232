"""`sar plan AREA` and `sar bench coverage`."""
from __future__ import annotations

import json
from pathlib import Path

AREAS_DIR = Path(__file__).resolve().parents[1] / "areas"  # sample search areas (GeoJSON)


def add_commands(sub, bench) -> None:
    from sar_app.cli import add_common_run_args
    p = sub.add_parser("plan", help="plan a search over an area (GeoJSON or QGC .plan)")
    p.add_argument("area", help="GeoJSON or QGroundControl .plan file, or a mission spec (JSON "
                   "with an \"area\": the ground station's and the planner's MissionSpec)")
    p.add_argument("--altitude", type=float, help="search altitude [m] (planner.altitude_m)")
    p.add_argument("--pattern", choices=("parallel", "spiral", "expanding_square"))
    p.add_argument("--vehicles-split", type=int, default=1, dest="fleet",
                   help="split over this many vehicles")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--out", help="directory for plan.geojson and plan.png")
    p.add_argument("--no-energy-check", action="store_true",
                   help="report the plan even if it exceeds the battery budget")
    add_common_run_args(p)
    p.set_defaults(func=cmd_plan)


def _cfg(args):
    from sar_app.cli import config_from_args
    return config_from_args(args).planner


def _mission_spec(path: str):
    """The MissionSpec in `path` when it holds one (a JSON object with an "area"), else None."""
    from services.shared.planning.mission_spec import parse_mission_spec
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or "area" not in data:
        return None
    return parse_mission_spec(data)


def cmd_plan(args) -> int:
    from services.shared.planning.areas import SearchArea
    from services.planner.coverage import trajectory_coverage
    from services.shared.planning.fleet import partition_area
    from services.shared.planning.plan import build_plan
    cfg = _cfg(args)
    spec = _mission_spec(args.area)
    if spec is not None:
        area, cfg = spec.search_area(), spec.planner_config(cfg)
    else:
        area = SearchArea.load(args.area)
    alt = args.altitude if args.altitude is not None else (area.altitude_hint_m or cfg.altitude_m)
    pattern = args.pattern or cfg.pattern
    if args.fleet > 1:
        fleet = partition_area(area, args.fleet, cfg, altitude_m=alt, pattern=pattern)
        plans = fleet.plans
    else:
        plans = [build_plan(area, cfg, pattern=pattern, altitude_m=alt,
                            check_energy=not args.no_energy_check)]
    summaries = []
    for plan in plans:
        grid = trajectory_coverage(plan.trajectory, plan.area.region, plan.camera, cfg.max_gsd_cm,
                                   frame_rate_hz=cfg.camera.frame_rate_hz,
                                   cell_m=cfg.coverage_cell_m)
        s = plan.summary()
        s["coverage"] = round(grid.fraction, 4)
        summaries.append(s)
    out = summaries[0] if len(summaries) == 1 else {"vehicles": summaries,
                                                    "makespan_s": round(fleet.makespan_s, 1)}
    if args.out:
        d = Path(args.out)
        d.mkdir(parents=True, exist_ok=True)
        gj = plans[0].to_geojson() if len(plans) == 1 else _fleet_geojson(area, plans)
        (d / "plan.geojson").write_text(json.dumps(gj, indent=1))
        write_png(area, plans, d / "plan.png")
        out = dict(out, files=[str(d / "plan.geojson"), str(d / "plan.png")])
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for s in summaries:
            print(f"{s['area']}: {s['pattern']} at {s['altitude_m']:g} m, GSD {s['gsd_cm']:.2f} "
                  f"cm/px, spacing {s['spacing_m']:.2f} m, {s['lanes']} lanes, {s['turns']} turns,"
                  f" search {s['search_length_m']:.0f} m (x{s['length_ratio']:.3f} of the lower "
                  f"bound), flight {s['flight_time_s']:.0f} s, {s['energy_wh']:.1f} of "
                  f"{s['budget_wh']:.1f} Wh, coverage {100 * s['coverage']:.1f} %")
        if "files" in out:
            print("wrote " + ", ".join(out["files"]))
    return 0


def _fleet_geojson(area, plans) -> dict:
    from shapely import LineString
    feats = [{"type": "Feature", "properties": {"role": "route", "vehicle": i,
                                                "altitude_m": p.altitude_m},
              "geometry": LineString(p.points[:, :2]).__geo_interface__}
             for i, p in enumerate(plans)]
    return area.to_geojson(extra_features=feats)


def write_png(area, plans, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from services.shared.planning.areas import as_polygons
    fig, ax = plt.subplots(figsize=(8, 7))
    for poly in as_polygons(area.polygon):
        x, y = poly.exterior.xy
        ax.fill(x, y, color="#d8ecd0", zorder=0)
        ax.plot(x, y, color="#3a7d2c", lw=1.5, label="search area")
    for i, z in enumerate(area.no_fly_zones):
        x, y = z.exterior.xy
        ax.fill(x, y, color="#f2b8b5", zorder=1, label="no-fly" if i == 0 else None)
    colours = ["#1f4e9c", "#c0392b", "#8e44ad", "#d35400", "#16a085", "#2c3e50"]
    for i, p in enumerate(plans):
        s = p.trajectory.sample_many(p.trajectory.times(0.5))
        ax.plot(s["pos"][:, 0], s["pos"][:, 1], color=colours[i % len(colours)], lw=1.0,
                label=f"vehicle {i} @ {p.altitude_m:g} m" if len(plans) > 1 else
                f"{p.search.pattern} @ {p.altitude_m:g} m")
        ax.plot(*p.home_xy, "k^", ms=8)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"{area.name}: {plans[0].search.pattern}")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

