"""`sar demo` (what `make run` runs) and `sar bench mission`.

The demo starts the whole stack as processes (router, sim, mavlink_gateway, controller, detector,
executor, coordinator, ground_station: the paper's chain, through MAVLink), creates the default mission through
the ground station's HTTP API (a 200 x 150 m area; the sim's seeded world hides persons and
distractors in it), starts it, shows progress, and when every vehicle is DONE writes a mission
report (HTML + PNGs) and exits 0 only if every person was found within `match_radius_m`.

Scoring uses the sim's ground truth (`world/truth`, `truth`), which no service may see.

Modules: demo_monitor.py (what the demo hears: the record, its monitor, the time limit),
demo_scoring.py (the score and the summary), demo_report.py (the HTML report); this one holds
the demo's config, the run and the CLI.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from sar_app.cli import add_common_run_args, config_from_args
from sar_app.config import SarConfig
from sar_app.demo_monitor import (MissionMonitor, MissionTimeLimit, finished, progress_line,
                                 sim_time)
from sar_app.demo_report import write_report
from sar_app.demo_scoring import MATCH_RADIUS_M, mission_summary
from services.common import topics as tp

DEMO_AREA_M = (200.0, 150.0)


def area_ring(w: float, h: float) -> list[list[float]]:
    """The mission area: a w x h m rectangle from the world origin (ENU)."""
    return [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h], [0.0, 0.0]]


def area_world_sets(w: float, h: float) -> list[str]:
    """A world fitted to a w x h m search area: 30 m margin, objects 5 m inside the edges."""
    return ["sim.world.origin_m=[-30.0, -30.0]", f"sim.world.size_m=[{w + 60.0}, {h + 60.0}]",
            f"sim.world.scatter_area_m=[5.0, 5.0, {w - 5.0}, {h - 5.0}]"]
DEMO_DEFAULTS = [
    # the demo's world: 3 hidden persons and distractors inside the 200 x 150 m area
    "sim.world.n_persons=3",
    "sim.world.n_distractors=12",
    # ground truth for the report at 10 Hz (the monitor keeps 10 Hz of it anyway)
    "sim.truth_pub_hz=10",
]
# The demo's speed is a ceiling (lockstep: "no faster than x"): the run goes as fast as the
# machine allows up to it and its result does not depend on how fast that is. x4 keeps a fast
# machine's run watchable; a 2-core machine is slower than that (README "Measured").
DEMO_SPEED = 4.0


def demo_speed(vehicles: int) -> float:
    """The same ceiling for any fleet: a larger fleet is slower on the same cores, never
    different (each vehicle's sim, controller and detector hold the shared clock)."""
    return DEMO_SPEED


def _wait_http(url: str, timeout_s: float) -> bool:
    import httpx
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url, timeout=1.0).status_code < 500:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    return False


def run_mission(cfg: SarConfig, out_dir: Path, timeout_s: float, quiet: bool = False,
                say=print, area_m: tuple[float, float] = DEMO_AREA_M,
                post_delay_s: float = 0.0) -> dict:
    """Start the stack, fly the default mission through the ground station's API, score it.
    post_delay_s: wall seconds between the ground station coming up and the mission being
    posted (a slower operator: in lockstep the flight must not change)."""
    import httpx

    from sar_app.launcher import Launcher

    wall0 = time.monotonic()
    console = (lambda s: None) if quiet else (lambda s: say(s))
    launcher = Launcher(cfg, console=console)
    vehicles = tp.vehicle_ids(cfg.run.vehicles)
    monitor = None
    try:
        launcher.start()
        monitor = MissionMonitor(cfg)
        gs = cfg.ground_station
        base = f"http://{gs.host}:{gs.port}"
        say(f"ground station: {base}/  (token for commands: dev-operator)")
        if not _wait_http(f"{base}/api/v1/health", 60):
            raise RuntimeError("the ground station did not come up within 60 s")
        time.sleep(post_delay_s)
        headers = {"Authorization": "Bearer dev-operator"}
        spec = {"name": f"demo-seed{cfg.run.seed}",
                "area": {"type": "Polygon", "coordinates": [area_ring(*area_m)], "frame": "enu"},
                "altitude_m": 15.0, "vehicles": vehicles}
        r = httpx.post(f"{base}/api/v1/missions", json=spec, headers=headers, timeout=30)
        if r.status_code >= 300:
            raise RuntimeError(f"mission creation refused: {r.status_code} {r.text[:300]}")
        body = r.json()
        mission_id = body.get("id") or body.get("mission_id")
        # each executor waits in PREFLIGHT for its vehicle's autopilot and services
        r = httpx.post(f"{base}/api/v1/missions/{mission_id}/start", headers=headers, timeout=30)
        if r.status_code >= 300:
            raise RuntimeError(f"mission start refused: {r.status_code} {r.text[:300]}")
        say(f"mission {mission_id} started: {len(vehicles)} vehicle(s), {area_m[0]:g} x "
            f"{area_m[1]:g} m at 15 m")
        tty = sys.stdout.isatty()
        last_print = 0.0
        limit = MissionTimeLimit(cfg, timeout_s, wall0)
        while not limit.reached(time.monotonic()):
            time.sleep(0.5)
            with monitor.lock:
                done = all(finished(monitor.rec, v) for v in vehicles)
                line = progress_line(monitor.rec, vehicles, wall0)
                limit.sim_time(sim_time(monitor.rec), time.monotonic())
            if not quiet and (tty or time.monotonic() - last_print > 10):
                print(("\r" + line[:200]) if tty else line, end="" if tty else "\n", flush=True)
                last_print = time.monotonic()
            launcher.poll()
            if done:
                break
        if not quiet and tty:
            print()
        timed_out = not done
        if monitor.rec.world is None:
            monitor.request_world()
    finally:
        if monitor is not None:
            monitor.close()
        cpu_s = launcher.cpu_seconds()
        launcher.stop()
    rec = monitor.rec
    summary = mission_summary(rec, cfg, timed_out, round(time.monotonic() - wall0, 1),
                              str(launcher.log_dir), cpu_s)
    summary["report"] = str(write_report(rec, summary, out_dir))
    return summary


def demo_area(args) -> tuple[float, float]:
    if not getattr(args, "area", None):
        return DEMO_AREA_M
    try:
        w, h = (float(x) for x in args.area.split(","))
    except ValueError:
        raise ValueError(f"--area takes W,H in metres, got {args.area!r}") from None
    if not (20.0 <= w <= 1000.0 and 20.0 <= h <= 1000.0):
        raise ValueError(f"--area W,H must be 20..1000 m each, got {args.area!r}")
    return w, h


def demo_world_sets(area: tuple[float, float]) -> list[str]:
    """The demo's world for a search area: its defaults, fitted to the area unless it is the
    default one (`sar demo --area`, and `sar bench compose` for its containers)."""
    return DEMO_DEFAULTS + (area_world_sets(*area) if area != DEMO_AREA_M else [])


def demo_config(args) -> SarConfig:
    args.set = demo_world_sets(demo_area(args)) + list(args.set or [])
    if args.realtime:
        args.speed = 1.0
    elif args.speed is None:
        args.speed = demo_speed(args.vehicles or 1)
    cfg = config_from_args(args)
    if args.seed is not None:
        cfg.sim.world.seed = cfg.run.seed
    return cfg


def cmd_demo(args) -> int:
    cfg = demo_config(args)
    out = Path(args.out or f"runs/demo-seed{cfg.run.seed}-v{cfg.run.vehicles}")
    print(f"sar demo: {cfg.run.vehicles} vehicle(s), seed {cfg.run.seed}, speed x{cfg.run.speed:g}"
          f" (--realtime for x1); report in {out}/", flush=True)
    try:
        s = run_mission(cfg, out, args.timeout, area_m=demo_area(args))
    except RuntimeError as exc:
        print(f"sar demo: {exc}", file=sys.stderr)
        return 1
    print(f"found {s['found']} of {s['persons']} persons within {MATCH_RADIUS_M:g} m "
          f"(errors {s['geo_err_m']} m), false alarms {s['false_alarms']}, coverage "
          f"{s['coverage_pct']} %, tracking RMSE {s['rmse_m']} m, wall {s['wall_s']} s")
    for i, p in enumerate(s["per_person"]):
        print(f"  person {i} at {p['truth_xy']}: " + (
            f"found at {p['reported_xy']} ({p['error_m']} m) after {p['time_to_find_s']} s"
            if p["found"] else "NOT FOUND")
            + f"; {p['detections_within_radius']} frame detections within {MATCH_RADIUS_M:g} m")
    for c in s.get("unverified_candidates", []):
        print(f"  candidate at {c['reported_xy']} not verified by inspection (best score "
              f"{c['best_score']}{', near a person' if c['near_a_person'] else ''})")
    for v, d in s.get("detector", {}).items():
        print(f"  detector {v}: {d['frames_processed']} frames processed, "
              f"{d['frames_dropped_queue']} dropped behind the camera, last {d['last_frame_ms']} ms"
              f", {d.get('cpu_s')} CPU s")
    print(f"  controller silent (setpoint stream stopped): {s['controller_silent_events']} times")
    for v, d in s.get("lockstep", {}).items():
        if d.get("clock") == "lockstep":
            print(f"  lockstep {v}: {d['frames_triggered']} frames triggered, stalls "
                  f"{d['lockstep_stalls']}, wall seconds waited for {d['lockstep_waited_s']}, "
                  f"ticks behind the x{s['speed']:g} ceiling {d['late_ticks']}")
    if s.get("cpu_s"):
        print("  CPU seconds by process: " + ", ".join(f"{k} {v:g}" for k, v in
                                                       s["cpu_s"].items())
              + f" (total {sum(s['cpu_s'].values()):.1f})")
    print(f"report: {s['report']}")
    return 0 if s["success"] else 1


def add_commands(sub, bench) -> None:
    p = sub.add_parser("demo", help="fly a full simulated SAR mission and write a report")
    add_common_run_args(p)
    p.add_argument("--realtime", action="store_true", help="fly at x1 and count the ticks behind it (default: --speed 4, a ceiling)")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="wall-clock limit [s]; in lockstep the sim time that buys at the speed "
                   "ceiling, and a sim clock stalled 120 s (sar_app/demo_monitor.py MissionTimeLimit)")
    p.add_argument("--out", help="report folder (default runs/demo-seed<S>-v<N>)")
    p.add_argument("--area", help="search area W,H in metres (default 200,150; the world is "
                                  "fitted around it)")
    p.set_defaults(func=cmd_demo)

