"""`sar bench link`: a search over the field topology, the ground link cut mid-search, against
the same seed without the cut.

Each vehicle is a host of its own (a Linux network namespace, sar_app/bench/netns.py) with the
whole vehicle stack (sim with its camera and PX4-like autopilot, MAVLink gateway, SFTHOSMC
controller, detector, executor, downlink) on its own router; the ground host runs the
coordinator and the ground station. Each vehicle's veth link to the ground is rate-limited
(tc tbf, --rate) and, in the outage run, cut (ip link set down) for --outage s once every
vehicle searches with --cut-after-lanes lanes done (or --cut-at s after the start), or
(--ground-restart) the whole ground host is killed for --outage s and started again with an
empty store. --unlimited-baseline flies each seed a third time without the rate limit, so that
the control loop's figures with and without it come from one run. Wall clock at --speed (hosts
run on the wall clock).

Figures per run: persons found on board (the executors' events, and which of the world's
persons they are: the two runs are compared by those), persons at the ground
station (fraction of those found, delay after the link returned for the finds made during the
outage, delay after the find for the others, duplicates), coverage, mission
time, bytes/s per vehicle on the link (the vehicle end's veth counters), ground telemetry
staleness (the ground station's state age, sampled at 1 Hz while the link is up), and what the
control path noticed (gateway "controller silent", autopilot failsafes).
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import time
from pathlib import Path

from sar_app.bench.harness import comma_ints, progress, register

PORT = 7447


def _host_config(base, out: Path, role: str, epoch: float, args) -> str:
    cfg = base.model_copy(deep=True)
    cfg.run.clock, cfg.run.epoch = "wall", epoch
    cfg.run.speed = cfg.run.speed if cfg.run.speed > 0 else 1.0
    cfg.run.ground_link = args.ground_link
    cfg.run.log_dir = str(out / role)
    cfg.bus.connect = [f"tcp/127.0.0.1:{PORT}"]
    where = "0.0.0.0" if role.startswith("ground") else "127.0.0.1"   # the vehicles link in
    cfg.bus.router_listen = [f"tcp/{where}:{PORT}"]
    cfg.planner.preflight_timeout_s = 600.0
    cfg.planner.service.state_dir = str(out / role / "executor")
    gs = cfg.ground_station
    cfg.ground_station = gs.model_copy(update={"db_path": str(out / f"gs-{role}.sqlite3")})
    return cfg.model_dump_json()


def fly(args, cfg, seed: int, outage: bool, out: Path, say, rate: str | None = "") -> dict:
    """One flight of seed; rate: the links' tbf rate ("" for --rate, None for no limit)."""
    from sar_app.bench import netns
    from services.common import topics as tp
    out.mkdir(parents=True, exist_ok=True)
    from sar_app.demo import DEMO_DEFAULTS, area_world_sets
    from sar_app.config import load_config
    # the demo's world fitted to the area: its persons and distractors inside it
    # (the user's --set after them: theirs win)
    over = load_config(overrides=[*DEMO_DEFAULTS, *area_world_sets(*area_m(args)),
                                  *(args.set or [])], env={})
    base = cfg.model_copy(deep=True)
    base.sim = base.sim.model_copy(update={"world": over.sim.world.model_copy(
        update={"seed": seed})})
    base.run.seed = seed
    from services.shared.world import generate_world
    truth = [(p.x, p.y) for p in generate_world(base.sim.world).persons]
    epoch = time.time()
    vehicles = tp.vehicle_ids(cfg.run.vehicles)
    hosts = netns.Hosts()
    procs, probes = {}, []
    w, h = area_m(args)
    area = {"type": "Polygon", "frame": "enu",
            "coordinates": [[[0, 0], [w, 0], [w, h], [0, h], [0, 0]]]}
    rate = args.rate if rate == "" else rate
    fig: dict = {"seed": seed, "outage_s": args.outage if outage else 0.0, "rate": rate}
    try:
        links = {v: hosts.add_vehicle(v) for v in vehicles}
        for lk in links.values():
            if rate is not None:
                lk.rate_limit(rate)
        gcfg = _host_config(base, out, "ground", epoch, args)
        # a restarted ground host starts from an empty store (what it shows came back from
        # the vehicles' caches, not from its own disk)
        gcfg_empty = _host_config(base, out, "ground-restarted", epoch, args)
        for v, lk in links.items():
            vcfg = _host_config(base, out, f"vehicle-{v}", epoch, args)
            (out / f"vehicle-{v}").mkdir(exist_ok=True)
            procs[v] = hosts.popen(hosts.vehicles[v], [
                "-m", "sar_app.cli", "up", "--role", "vehicle", "--vehicle", v, "--ground",
                f"tcp/{lk.ground_ip}:{PORT}"], out / f"up-{v}.log", {"SAR_CONFIG_JSON": vcfg})
        (out / "ground").mkdir(exist_ok=True)

        def start_ground(tag: str):
            c = gcfg_empty if tag else gcfg
            if tag:
                (out / "ground-restarted").mkdir(exist_ok=True)
            procs["ground"] = hosts.popen(hosts.ground, ["-m", "sar_app.cli", "up", "--role",
                                                         "ground"], out / f"up-ground{tag}.log",
                                          {"SAR_CONFIG_JSON": c})
            gp = netns.Probe(hosts, hosts.ground, ["ground"], c, out / f"probe{tag}.log")
            probes.append(gp)
            gp.wait_ready(120)
            return gp
        gp = start_ground("")

        def status():
            return gp.ask(op="status") or {}

        def vehicles_api():
            r = gp.ask(op="http", method="GET", path="/api/v1/vehicles")
            return r.get("body") or [] if r.get("status") == 200 else []

        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and (len(status()) < len(vehicles) or gp.ask(
                op="http", method="GET", path="/api/v1/health").get("status") != 200):
            time.sleep(1)
        if len(status()) < len(vehicles):
            raise RuntimeError(f"the vehicles' statuses never reached the ground (logs in {out})")
        r = gp.ask(op="http", method="POST", path="/api/v1/missions",
                   json={"name": f"link-seed{seed}", "area": area, "altitude_m": 15.0,
                         "vehicles": vehicles})
        if r.get("status", 500) >= 300:
            raise RuntimeError(f"mission refused: {r}")
        mission_id = r["body"]["id"]
        gp.ask(op="http", method="POST", path=f"/api/v1/missions/{mission_id}/start")
        t_start = time.monotonic()
        tx0 = {v: lk.tx_bytes() for v, lk in links.items()}
        staleness: list[float] = []
        stream: dict[str, list] = {"setpoint_hz": [], "max_gap_ms": []}   # the gateways'
        seen_health: dict[str, float] = {}
        cut_at = back_at = None
        cut_unix = back_unix = None
        while True:
            time.sleep(1.0)
            ground_down = args.ground_restart and cut_at is not None and back_at is None
            st = {} if ground_down else status()      # nobody on the ground to ask
            now = time.monotonic()
            if cut_at is None or back_at is not None:
                for item in vehicles_api():
                    age = (item.get("telemetry") or {}).get("age_s")
                    if age is not None:
                        staleness.append(float(age))
                health = gp.ask(op="health") or {}
                for v in vehicles:
                    gw = health.get(f"{v}/mavlink_gateway") or {}
                    key = json.dumps(gw, sort_keys=True)
                    # each health report once (1 Hz), and only while it streams setpoints
                    if gw.get("streaming") and seen_health.get(v) != key:
                        seen_health[v] = key
                        for k in stream:
                            if isinstance(gw.get(k), (int, float)):
                                stream[k].append(float(gw[k]))
            if outage and cut_at is None and (
                    now - t_start >= args.cut_at if args.cut_at is not None else all(
                        (st.get(v) or {}).get("state") == "SEARCH"
                        and (st.get(v) or {}).get("lanes_done", 0) >= args.cut_after_lanes
                        for v in vehicles)):
                cut_at, cut_unix = now, time.time()
                if args.ground_restart:
                    say(f"seed {seed}: ground host killed for {args.outage:g} s")
                    for p in probes:
                        p.close()
                    netns.stop_in(hosts.ground)
                else:
                    say(f"seed {seed}: ground link cut for {args.outage:g} s")
                    for lk in links.values():
                        lk.set_up(False)
            if cut_at is not None and back_at is None and now - cut_at >= args.outage:
                back_at, back_unix = now, time.time()
                if args.ground_restart:
                    gp = start_ground("-restarted")
                else:
                    for lk in links.values():
                        lk.set_up(True)
                say(f"seed {seed}: ground back")
            finished = all((st.get(v) or {}).get("finished") for v in vehicles) and len(st) \
                >= len(vehicles)
            if finished and (not outage or back_at is not None):
                break
            if now - t_start > args.timeout:
                raise RuntimeError(f"seed {seed}: the mission did not end in {args.timeout:g} s "
                                   f"(logs in {out})")
        t_end = time.monotonic()
        # what reached the ground: give the durable topics' recovery its time
        persons_gs: list = []
        limit = time.monotonic() + 60
        while time.monotonic() < limit:
            persons_gs = gp.ask(op="http", method="GET", path="/api/v1/persons").get("body") \
                or []
            if len(persons_gs) >= _count_found(out):
                break
            time.sleep(1.0)
        events = gp.ask(op="http", method="GET", path="/api/v1/events?limit=5000").get("body") \
            or []
        fleet = gp.ask(op="fleet") or {}
        health = gp.ask(op="health") or {}
        dur = t_end - t_start
        fig.update({
            "mission_wall_s": round(dur, 1),
            "coverage": round(float(fleet.get("coverage", 0.0)), 4),
            "bytes_per_s_per_vehicle": {v: round((lk.tx_bytes() - tx0[v]) / dur)
                                        for v, lk in links.items()},
            "telemetry_staleness_s": _spread(staleness),
            # the control path: each gateway's setpoint rate and largest gap per health window
            # (while the link was up to tell it)
            "setpoint_hz": _spread(stream["setpoint_hz"]),
            "setpoint_max_gap_ms": _spread(stream["max_gap_ms"]),
            # what each detector did (its last health report that reached the ground)
            "detector": {v: {k: (health.get(f"{v}/detector") or {}).get(k)
                             for k in ("frames_processed", "frames_dropped", "fps")}
                         for v in vehicles},
        })
    finally:
        for p in probes:
            p.close()
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(20)
            except Exception:
                p.kill()
        hosts.close()
    found = _found_on_board(out)
    gs_ids = [f"{p['vehicle']}/{p['person_id']}" for p in persons_gs]
    at_gs = [k for k in found if k in gs_ids or any(k in (p.get("merged") or []) for p in
                                                    persons_gs)]
    # each find the ground stored: when it was made on board (its stamp on the run's wall
    # clock) and when the ground station stored it
    speed = cfg.run.speed if cfg.run.speed > 0 else 1.0
    finds = {e["text"].split(" found at ")[0]: (epoch + float(e["stamp"]) / speed, e["wall"])
             for e in events
             if " found at " in e.get("text", "") and e.get("source") == "executor"}
    # a find made while the ground was away: stored once the link was back, this long after;
    # any other: stored this long after it was made
    def during(made: float) -> bool:
        return cut_unix is not None and cut_unix <= made <= back_unix

    delays = [stored - back_unix for made, stored in finds.values() if during(made)]
    live = [stored - made for made, stored in finds.values() if not during(made)]
    fig.update({
        "persons_found": sorted(found),
        "truth": truth_found(truth, found),
        "persons_at_ground": len(at_gs), "persons_at_ground_frac":
            round(len(at_gs) / len(found), 3) if found else 1.0,
        "ground_duplicates": len(gs_ids) - len(set(gs_ids)),
        "found_events_at_ground": len(finds),
        "finds_during_outage": len(delays),
        "delivery_after_return_s": _spread(delays),
        "delivery_outside_outage_s": _spread(live),
        "controller_silent": _count(out, "mavlink_gateway", "controller silent"),
        "failsafes": _count(out, "sim", "Failsafe"),
        "link_lost_reported": any("ground link lost" in e.get("text", "") for e in events),
        "link_back_reported": any("ground link back" in e.get("text", "") for e in events),
    })
    return fig


def _logs(out: Path, service: str) -> list[str]:
    return [p.read_text(errors="replace") for p in out.rglob(f"{service}-v*.log")]


def _count(out: Path, service: str, text: str) -> int:
    return sum(t.count(text) for t in _logs(out, service))


_FOUND = re.compile(r"(v\w+): person (\S+) found at ENU \((-?[\d.]+), (-?[\d.]+)\)")


def found_reports(log_texts: list[str]) -> dict[str, tuple[float, float]]:
    """vehicle/person_id -> ENU (x, y) of every person an executor reported found."""
    out = {}
    for text in log_texts:
        for m in _FOUND.finditer(text):
            out[f"{m.group(1)}/{m.group(2)}"] = (float(m.group(3)), float(m.group(4)))
    return dict(sorted(out.items()))


def _found_on_board(out: Path) -> dict[str, tuple[float, float]]:
    return found_reports([p.read_text(errors="replace") for p in out.rglob("executor-v*.log")])


def _count_found(out: Path) -> int:
    return len(_found_on_board(out))


def truth_found(truth: list[tuple[float, float]], found: dict[str, tuple[float, float]]
                ) -> dict:
    """Which of the world's persons the fleet found (the demo's one-to-one matching within
    its radius): person ids carry the time of their confirmation, so two runs are compared by
    the true persons they found, never by ids."""
    from sar_app.demo_scoring import match_persons
    matches, false_alarms = match_persons(truth, list(found.values()))
    return {"persons": len(truth), "found": sorted(i for i, _, _ in matches),
            "false_alarms": len(false_alarms)}


def _spread(xs: list[float]) -> dict:
    if not xs:
        return {"median": None, "p99": None, "n": 0}
    s = sorted(xs)
    return {"median": round(statistics.median(s), 2),
            "p99": round(s[min(len(s) - 1, int(0.99 * len(s)))], 2), "n": len(s)}


def run_link(args, cfg) -> dict:
    from sar_app.bench import netns
    if args.outage <= 0:
        raise ValueError("--outage must be > 0 s")
    root = Path(args.out or f"runs/bench-link-{time.strftime('%Y%m%d-%H%M%S')}")
    # a flight's stores (ground station, executors) live under its folder: an earlier run's
    # would be taken over and its persons counted as this run's
    used = sorted(str(d) for seed in args.seeds_list for d in root.glob(f"seed{seed}-*")
                  if d.is_dir() and any(d.iterdir()))
    if used:
        raise ValueError(f"--out {root} holds an earlier run ({', '.join(used)}): give an empty "
                         "or new folder")
    why = netns.unavailable()
    if why:
        raise RuntimeError(f"cannot make the test hosts: {why}")
    say = progress(args)
    runs = []
    for seed in args.seeds_list:
        base = fly(args, cfg, seed, False, root / f"seed{seed}-baseline", say)
        cut = fly(args, cfg, seed, True, root / f"seed{seed}-outage", say)
        same = base["truth"]["found"] == cut["truth"]["found"]
        runs.append({"seed": seed, "baseline": base, "outage": cut,
                     "same_persons": same})
        if args.unlimited_baseline:
            # the control loop with and without the rate limit, flown side by side
            free = fly(args, cfg, seed, False, root / f"seed{seed}-unlimited", say, rate=None)
            runs[-1]["unlimited"] = free
            runs[-1]["setpoint_max_gap_p99_ms"] = {
                k: r["setpoint_max_gap_ms"]["p99"] for k, r in
                (("unlimited", free), ("limited", base), ("limited_outage", cut))}
            say(f"seed {seed}: setpoint gap p99 [ms] {runs[-1]['setpoint_max_gap_p99_ms']}")
        say(f"seed {seed}: true persons found: baseline {base['truth']['found']}, outage "
            f"{cut['truth']['found']} ({'same' if same else 'different'}); at the "
            f"ground {cut['persons_at_ground']}/{len(cut['persons_found'])}")
    return {"vehicles": cfg.run.vehicles, "outage_s": args.outage, "rate": args.rate,
            "ground_restart": args.ground_restart, "ground_link": args.ground_link,
            "area_m": list(area_m(args)), "speed": cfg.run.speed or 1.0, "logs": str(root),
            "runs": runs}


def format_link(fig: dict) -> str:
    what = "ground host restarted" if fig["ground_restart"] else "link cut"
    lines = [f"{fig['vehicles']} vehicle(s), {what} {fig['outage_s']:g} s, {fig['rate']}, "
             f"ground link {fig['ground_link']}"]
    for r in fig["runs"]:
        b, c = r["baseline"], r["outage"]
        lines.append(
            f"seed {r['seed']}: true persons found {b['truth']['found']} / "
            f"{c['truth']['found']} of {c['truth']['persons']} (same: {r['same_persons']}; "
            f"reports {len(b['persons_found'])} / {len(c['persons_found'])}); at the ground {c['persons_at_ground']} "
            f"(dup {c['ground_duplicates']}); silent {c['controller_silent']}, failsafes "
            f"{c['failsafes']}; B/s per vehicle {c['bytes_per_s_per_vehicle']}; telemetry age "
            f"median {c['telemetry_staleness_s']['median']} s")
        if "setpoint_max_gap_p99_ms" in r:
            lines.append(f"  setpoint gap p99 [ms]: {r['setpoint_max_gap_p99_ms']}")
    return "\n".join(lines)


def _area(text: str) -> str:
    """W,H in metres, kept as typed (the record's command line repeats it)."""
    try:
        w, h = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--area is W,H in metres, not {text!r}") from None
    if not (w > 0 and h > 0):
        raise argparse.ArgumentTypeError("--area needs a positive width and height")
    return text


def area_m(args) -> tuple[float, float]:
    w, h = (float(x) for x in args.area.split(","))
    return w, h


def add_commands(sub, bench) -> None:
    p = register(bench, "link", run_link, text=format_link,
                 help="a search over the field topology with the ground link cut mid-search, "
                 "against the same seed without the cut",
                 seeds=lambda args, cfg: list(args.seeds_list),
                 headline={"persons at the ground after the outage, seed 1":
                           "runs.0.outage.persons_at_ground_frac"})
    p.add_argument("--outage", type=float, default=60.0, help="link cut [wall s]")
    p.add_argument("--rate", default="1mbit", help="tc tbf rate per vehicle link")
    p.add_argument("--seeds", dest="seeds_list", type=comma_ints, default=[1],
                   help="comma-separated seeds")
    p.add_argument("--area", type=_area, default="60,40", help="W,H of the search area [m]")
    p.add_argument("--cut-at", type=float, default=None, metavar="S",
                   help="cut S wall seconds after the mission's start instead (finds inside "
                        "the outage)")
    p.add_argument("--cut-after-lanes", type=int, default=1,
                   help="cut once every vehicle searches with this many lanes done (0: as "
                        "soon as they all search, so that finds fall inside the outage)")
    p.add_argument("--ground-link", choices=("field", "full"), default="field")
    p.add_argument("--ground-restart", action="store_true",
                   help="kill the whole ground host for --outage s instead of cutting links")
    p.add_argument("--unlimited-baseline", action="store_true",
                   help="also fly each seed without the rate limit (the control loop's setpoint "
                        "figures with and without --rate, side by side)")
    p.add_argument("--timeout", type=float, default=1800.0, help="per run [wall s]")
    p.add_argument("--out", default="", help="where the runs' logs go")
