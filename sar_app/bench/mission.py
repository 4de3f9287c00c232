"""`sar bench mission`: the demo mission over seeds, one vehicle and a fleet, in lockstep."""
from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from sar_app.demo import demo_area, demo_config, run_mission


def cmd_bench_mission(args) -> int:
    fleets = [int(x) for x in args.fleets.split(",")]
    out: dict = {"vehicles": {}}
    # demo_config fills in speed and the demo's --set defaults on args: start each run from
    # what the user gave (a fleet must not inherit the single vehicle's speed)
    speed0, sets0 = args.speed, list(args.set or [])
    for n in fleets:
        runs = []
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            args.vehicles, args.seed = n, seed
            args.speed, args.set = speed0, list(sets0)
            cfg = demo_config(args)
            s = run_mission(cfg, Path(f"runs/bench-mission/v{n}-seed{seed}"), args.timeout,
                            quiet=True, say=lambda *_: None, area_m=demo_area(args))
            runs.append(s)
            print(f"vehicles {n} seed {seed}: found {s['found']}/{s['persons']}, "
                  f"fa {s['false_alarms']}, wall {s['wall_s']} s", file=sys.stderr)
        ttf = [p["time_to_find_s"] for s in runs for p in s["per_person"] if p["found"]]
        errs = [e for s in runs for e in s["geo_err_m"]]
        rmses = [s["rmse_m"] for s in runs if s["rmse_m"]]
        out["vehicles"][str(n)] = {
            "runs": len(runs),
            "found_frac": round(sum(s["found"] for s in runs) / max(1, sum(s["persons"] for s in runs)), 3),
            "time_to_find_s": {"median": round(statistics.median(ttf), 1) if ttf else None},
            "false_alarms": sum(s["false_alarms"] for s in runs),
            "geo_err_m": {"median": round(statistics.median(errs), 2) if errs else None},
            "coverage": round(statistics.mean(s["coverage_pct"] for s in runs) / 100, 3),
            "rmse_m": [round(statistics.mean(r[i] for r in rmses), 3) for i in range(3)] if rmses else None,
            "frames_per_mission": round(statistics.median(
                sum(d.get("frames_processed") or 0 for d in s["detector"].values()) for s in runs)),
            "frames_dropped": sum(d.get("frames_dropped_queue") or 0
                                  for s in runs for d in s["detector"].values()),
            "detector_cpu_s_per_mission": round(statistics.median(
                sum(d.get("cpu_s") or 0 for d in s["detector"].values()) for s in runs), 1),
            "lockstep_stalls": sum(d.get("lockstep_stalls") or 0
                                   for s in runs for d in s["lockstep"].values()),
            "wall_s": {"median": round(statistics.median(s["wall_s"] for s in runs), 1)},
            "per_seed": {str(s["seed"]): {"found": s["found"], "persons": s["persons"],
                                          "geo_err_m": s["geo_err_m"],
                                          "mission_time_s": s["mission_time_s"]}
                         for s in runs},
        }
    if len(fleets) > 1:
        a, b = out["vehicles"][str(fleets[0])], out["vehicles"][str(fleets[-1])]
        if a["time_to_find_s"]["median"] and b["time_to_find_s"]["median"]:
            out["fleet_speedup_time_to_find"] = round(
                a["time_to_find_s"]["median"] / b["time_to_find_s"]["median"], 2)
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    return 0


def add_commands(sub, bench) -> None:
    from sar_app.cli import add_common_run_args
    p = bench.add_parser("mission", help="demo missions over seeds, 1 and 3 vehicles")
    add_common_run_args(p)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--fleets", default="1,3", help="comma-separated fleet sizes")
    p.add_argument("--area", help="search area W,H in metres (default: the demo's 200,150)")
    p.add_argument("--realtime", action="store_true")
    p.add_argument("--timeout", type=float, default=900.0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_mission)
