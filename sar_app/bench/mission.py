"""`sar bench mission`: the demo mission over seeds, one vehicle and a fleet, in lockstep, at
one or more speed ceilings. With several ceilings (or fleet sizes) it says whether each seed's
mission result is the same at every one of them (the lockstep's promise, docs/ARCHITECTURE.md
"Time"): the same persons found, reported within AGREE_M of each other, the same coverage and
final states; and whether a fleet finds every person the single vehicle finds. With several
cameras (`--cameras commanded,10`: the mission's distance trigger against a fixed 10 Hz) it flies
each seed with each and reports what the trigger saves (frames, detector CPU) and whether P(find)
changes, person by person."""
from __future__ import annotations

import statistics
import sys
from pathlib import Path

from sar_app.bench.harness import register
from sar_app.demo import demo_area, demo_config, run_mission

AGREE_M = 0.05   # person reports of two runs of one seed within this of each other


def differences(a: dict, b: dict, same_fleet: bool = True) -> list[str]:
    """What differs between two missions of one seed (empty: the same result). A fleet of
    another size only has to find the same persons."""
    out = []
    for i, (pa, pb) in enumerate(zip(a["per_person"], b["per_person"])):
        if pa["found"] != pb["found"]:
            out.append(f"person {i} found {pa['found']} vs {pb['found']}")
        elif same_fleet and pa["found"] and max(
                abs(x - y) for x, y in zip(pa["reported_xy"], pb["reported_xy"])) > AGREE_M:
            out.append(f"person {i} reported at {pa['reported_xy']} vs {pb['reported_xy']}")
    if same_fleet:
        if abs(a["coverage_pct"] - b["coverage_pct"]) > 0.05:
            out.append(f"coverage {a['coverage_pct']} vs {b['coverage_pct']} %")
        if a["states"] != b["states"]:
            out.append(f"states {a['states']} vs {b['states']}")
        if a["false_alarms"] != b["false_alarms"]:
            out.append(f"false alarms {a['false_alarms']} vs {b['false_alarms']}")
    return out


def across_ceilings(runs: dict, n: int, seeds: list[int], speeds: list[float]) -> dict:
    """Every ceiling against the first, seed by seed: one entry per (seed, ceiling) pair.
    runs: (fleet size, ceiling, seed) -> mission summary."""
    return {f"seed {k}, x{sp:g} vs x{speeds[0]:g}":
            differences(runs[(n, speeds[0], k)], runs[(n, sp, k)]) or "same"
            for k in seeds for sp in speeds[1:]}


def camera_sets(camera: str) -> list[str]:
    """--set overrides for one --cameras entry: "commanded" (the mission's triggers: by distance
    along the lanes, by interval while inspecting) or a fixed rate in Hz (always on)."""
    if camera == "commanded":
        return ['sim.camera.trigger="commanded"']
    try:
        hz = float(camera)
    except ValueError:
        raise ValueError(f"--cameras: {camera!r} is neither 'commanded' nor a rate in Hz") from None
    if not 0 < hz <= 120:
        raise ValueError(f"--cameras: a fixed rate must be in (0, 120] Hz, got {camera}")
    return ['sim.camera.trigger="interval"', f"sim.camera.rate_hz={hz:g}"]


def across_cameras(runs: dict, seeds: list[int], cameras: list[str]) -> dict:
    """Every camera against the first over the same seeds. runs: (camera, seed) -> mission
    summary. P(find) and, seed by seed, which persons one camera found and the other did not;
    frames and detector CPU per mission (medians) and their ratio to the first camera's."""
    def p_find(cam):
        return round(sum(runs[(cam, k)]["found"] for k in seeds)
                     / max(1, sum(runs[(cam, k)]["persons"] for k in seeds)), 3)

    def med(cam, field):
        return statistics.median(sum(d.get(field) or 0 for d in runs[(cam, k)]["detector"].values())
                                 for k in seeds)

    first = cameras[0]
    out = {}
    for cam in cameras:
        entry = {"p_find": p_find(cam), "frames_per_mission": med(cam, "frames_processed"),
                 "detector_cpu_s_per_mission": round(med(cam, "cpu_s"), 1),
                 "coverage_pct": [runs[(cam, k)]["coverage_pct"] for k in seeds]}
        if cam != first:
            entry["persons_found_vs_first"] = {
                f"seed {k}": differences(runs[(first, k)], runs[(cam, k)], same_fleet=False)
                or "same" for k in seeds}
            for field, key in (("frames_processed", "frames"), ("cpu_s", "detector_cpu")):
                base = med(first, field)
                entry[f"{key}_ratio_to_first"] = round(med(cam, field) / base, 2) if base else None
        out[cam] = entry
    return out


def summarise(runs: list[dict]) -> dict:
    ttf = [p["time_to_find_s"] for s in runs for p in s["per_person"] if p["found"]]
    errs = [e for s in runs for e in s["geo_err_m"]]
    rmses = [s["rmse_m"] for s in runs if s["rmse_m"]]
    return {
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
        "controller_silent_events": sum(s["controller_silent_events"] for s in runs),
        "wall_s": {"median": round(statistics.median(s["wall_s"] for s in runs), 1)},
        "per_seed": {str(s["seed"]): {"found": s["found"], "persons": s["persons"],
                                      "geo_err_m": s["geo_err_m"],
                                      "mission_time_s": s["mission_time_s"],
                                      "wall_s": s["wall_s"]}
                     for s in runs},
    }


def _fly(args, vehicles: int, seed: int, speed: float | None, sets: list[str], tag: str,
         label: str) -> dict:
    """One mission of the bench (the demo's, with `sets` on top of the user's), its summary.
    demo_config fills in speed and the demo's --set defaults on args, so each run starts from
    what it is given (a fleet must not inherit the single vehicle's speed)."""
    args.vehicles, args.seed, args.speed, args.set = vehicles, seed, speed, list(sets)
    cfg = demo_config(args)
    s = run_mission(cfg, Path(f"runs/bench-mission/{tag}"), args.timeout, quiet=True,
                    say=lambda *_: None, area_m=demo_area(args))
    print(f"{label.format(speed=cfg.run.speed)}: found {s['found']}/{s['persons']}, fa "
          f"{s['false_alarms']}, wall {s['wall_s']} s", file=sys.stderr)
    return s


def run_mission_bench(args, _cfg) -> dict:
    fleets = [int(x) for x in args.fleets.split(",")]
    speeds = [float(x) for x in args.speeds.split(",")] if args.speeds else [args.speed]
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.cameras:
        return _bench_cameras(args, fleets, speeds, seeds)
    out: dict = {"vehicles": {}}
    sets0 = list(args.set or [])     # what the user gave: each run starts from it (_fly)
    runs: dict = {}      # (fleet, ceiling, seed) -> summary
    for n in fleets:
        for seed in seeds:
            for sp in speeds:
                tag = f"v{n}-seed{seed}" + (f"-x{sp:g}" if len(speeds) > 1 else "")
                runs[(n, sp, seed)] = _fly(args, n, seed, sp, sets0, tag,
                                           f"vehicles {n} seed {seed} ceiling x{{speed:g}}")
        if len(speeds) == 1:
            out["vehicles"][str(n)] = summarise([runs[(n, speeds[0], k)] for k in seeds])
        else:
            out["vehicles"][str(n)] = {
                "ceilings": {f"{sp:g}": summarise([runs[(n, sp, k)] for k in seeds])
                             for sp in speeds},
                "same_across_ceilings": across_ceilings(runs, n, seeds, speeds),
            }
    if len(fleets) > 1:
        out["fleets_find_what_one_finds"] = {
            f"{n} vehicles, seed {k}, x{sp:g}": differences(
                runs[(fleets[0], sp, k)], runs[(n, sp, k)], same_fleet=False) or "same"
            for n in fleets[1:] for k in seeds for sp in speeds}
        a = summarise([runs[(fleets[0], speeds[0], k)] for k in seeds])
        b = summarise([runs[(fleets[-1], speeds[0], k)] for k in seeds])
        if a["time_to_find_s"]["median"] and b["time_to_find_s"]["median"]:
            out["fleet_speedup_time_to_find"] = round(
                a["time_to_find_s"]["median"] / b["time_to_find_s"]["median"], 2)
    return out


def _bench_cameras(args, fleets: list[int], speeds: list[float], seeds: list[int]) -> dict:
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    overrides = {c: camera_sets(c) for c in cameras}
    if len(cameras) < 2 or len(fleets) != 1 or len(speeds) != 1:
        raise ValueError("--cameras compares two or more cameras on one fleet size and one "
                         "ceiling (give --fleets N and at most one --speeds)")
    sets0 = list(args.set or [])
    runs: dict = {}      # (camera, seed) -> summary
    for seed in seeds:
        for cam in cameras:
            runs[(cam, seed)] = _fly(args, fleets[0], seed, speeds[0], sets0 + overrides[cam],
                                     f"v{fleets[0]}-seed{seed}-camera-{cam}",
                                     f"seed {seed} camera {cam}")
    out = {"vehicles": fleets[0], "ceiling": speeds[0],
           "cameras": {c: summarise([runs[(c, k)] for k in seeds]) for c in cameras},
           "across_cameras": across_cameras(runs, seeds, cameras)}
    return out


def mission_seeds(args, _cfg) -> list[int]:
    return list(range(args.first_seed, args.first_seed + args.seeds))


def add_commands(sub, bench) -> None:
    p = register(bench, "mission", run_mission_bench, seeds=mission_seeds,
                 help="demo missions over seeds, 1 and 3 vehicles",
                 headline={"demo mission, one vehicle: persons found": "vehicles.1.found_frac",
                           "demo mission, 3 vehicles: persons found": "vehicles.3.found_frac"})
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--fleets", default="1,3", help="comma-separated fleet sizes")
    p.add_argument("--speeds", help="comma-separated speed ceilings, each seed flown at each "
                                    "(0 = no ceiling), e.g. 1,2.5,0; default: --speed")
    p.add_argument("--area", help="search area W,H in metres (default: the demo's 200,150)")
    p.add_argument("--cameras", help="comma-separated cameras, each seed flown with each: "
                                     "'commanded' (the mission's distance trigger, the default) "
                                     "or a fixed rate in Hz, e.g. commanded,10")
    p.add_argument("--realtime", action="store_true")
    p.add_argument("--timeout", type=float, default=900.0)
