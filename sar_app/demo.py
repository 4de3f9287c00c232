"""`sar demo` (what `make run` runs) and `sar bench mission`.

The demo starts the whole stack as processes (router, sim, mavlink_gateway, controller, detector,
executor, coordinator, ground_station: the paper's chain, through MAVLink), creates the default mission through
the ground station's HTTP API (a 200 x 150 m area; the sim's seeded world hides persons and
distractors in it), starts it, shows progress, and when every vehicle is DONE writes a mission
report (HTML + PNGs) and exits 0 only if every person was found within `match_radius_m`.

Scoring uses the sim's ground truth (`world/truth`, `truth`), which no service may see.
"""
from __future__ import annotations

import html
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.common import messages as m
from services.common import topics as tp
from sar_app.cli import add_common_run_args, config_from_args
from sar_app.config import SarConfig

MATCH_RADIUS_M = 3.0
DEMO_AREA_M = (200.0, 150.0)


def area_ring(w: float, h: float) -> list[list[float]]:
    """The mission area: a w x h m rectangle from the world origin (ENU)."""
    return [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h], [0.0, 0.0]]


def area_world_sets(w: float, h: float) -> list[str]:
    """A world fitted to a w x h m search area: 30 m margin, objects 5 m inside the edges."""
    return [f"sim.world.origin_m=[-30.0, -30.0]", f"sim.world.size_m=[{w + 60.0}, {h + 60.0}]",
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


@dataclass
class MissionRecord:
    """Everything the demo heard on the bus, for progress and the report."""
    status: dict[str, m.MissionStatusMsg] = field(default_factory=dict)
    fleet: m.FleetStatusMsg | None = None      # the coordinator's newest picture
    states_seen: dict[str, set] = field(default_factory=dict)
    truth: dict[str, list[tuple[float, float, float, float]]] = field(default_factory=dict)
    reference: dict[str, list[tuple[float, float, float, float, str]]] = field(default_factory=dict)
    persons: dict[str, m.ConfirmedPersonMsg] = field(default_factory=dict)
    plans: dict[str, m.MissionPlanMsg] = field(default_factory=dict)
    world: m.WorldTruthMsg | None = None
    events: list[m.EventMsg] = field(default_factory=list)
    n_detections: int = 0
    search_started: dict[str, float] = field(default_factory=dict)
    done_at: dict[str, float] = field(default_factory=dict)    # first DONE status, sim s
    coverage_t: list[tuple[float, float]] = field(default_factory=list)
    # per-frame detections (stamp, x, y, score), no crops: which persons the detector saw
    detection_points: list[tuple[float, float, float, float]] = field(default_factory=list)
    detector_info: dict[str, dict] = field(default_factory=dict)  # vehicle -> health info
    sim_info: dict[str, dict] = field(default_factory=dict)       # vehicle -> health info


class MissionMonitor:
    """Subscribes to what the report needs; thread-safe snapshot for the progress line."""

    def __init__(self, cfg: SarConfig):
        from services.common.bus import Bus
        self.bus = Bus(cfg, "demo", tp.FLEET, liveliness=False, health=False)
        self.rec = MissionRecord()
        self.lock = threading.Lock()
        self._last_truth: dict[str, float] = {}
        b = self.bus
        b.subscribe_topic("mission/status", self._on_status)
        b.subscribe_topic("mission/fleet", self._on_fleet)
        b.subscribe_topic("persons", self._on_person)
        b.subscribe_topic("truth", self._on_truth)
        b.subscribe_topic("reference", self._on_reference)
        b.subscribe_topic("mission/plan", self._on_plan)
        b.subscribe_topic("world/truth", self._on_world)
        b.subscribe_topic("events", lambda k, e: self._with(lambda r: r.events.append(e)))
        b.subscribe_topic("detections", self._on_detections)
        b.subscribe(tp.HEALTH_WILDCARD, m.ServiceHealthMsg, self._on_health)

    def _with(self, fn):
        with self.lock:
            fn(self.rec)

    @staticmethod
    def _vehicle(key: str) -> str:
        return key.split("/")[1]

    def _on_status(self, key, s: m.MissionStatusMsg):
        v = self._vehicle(key)
        with self.lock:
            self.rec.status[v] = s
            self.rec.states_seen.setdefault(v, set()).add(s.state)
            if s.state == "SEARCH" and v not in self.rec.search_started:
                self.rec.search_started[v] = s.stamp
            if s.state == "DONE" and v not in self.rec.done_at:
                self.rec.done_at[v] = s.stamp

    def _on_fleet(self, key, f: m.FleetStatusMsg):
        with self.lock:
            self.rec.fleet = f
            if f.mission_id:
                self.rec.coverage_t.append((f.stamp, f.coverage))

    def _on_person(self, key, p: m.ConfirmedPersonMsg):
        with self.lock:
            self.rec.persons[f"{self._vehicle(key)}/{p.person_id}"] = p

    def _on_truth(self, key, s: m.VehicleStateMsg):
        v = self._vehicle(key)
        if s.stamp - self._last_truth.get(v, -1e9) < 0.1:  # 10 Hz is plenty for the report
            return
        self._last_truth[v] = s.stamp
        with self.lock:
            self.rec.truth.setdefault(v, []).append((s.stamp, *s.pos))

    def _on_reference(self, key, r: m.ReferenceMsg):
        v = self._vehicle(key)
        with self.lock:
            self.rec.reference.setdefault(v, []).append((r.stamp, *r.pos, r.mode))

    def _on_plan(self, key, p: m.MissionPlanMsg):
        with self.lock:
            self.rec.plans[self._vehicle(key)] = p

    def _on_world(self, key, w: m.WorldTruthMsg):
        with self.lock:
            self.rec.world = w

    def _on_detections(self, key, d: m.DetectionBatchMsg):
        with self.lock:
            self.rec.n_detections += len(d.detections)
            self.rec.detection_points.extend((d.stamp, det.world_pos[0], det.world_pos[1],
                                              det.score) for det in d.detections)

    def _on_health(self, key: str, h: m.ServiceHealthMsg):
        if h.service == "sim":
            with self.lock:
                self.rec.sim_info[h.vehicle] = dict(h.info)
        if h.service == "detector":
            with self.lock:
                if "vehicles" in h.info:   # a shared-pool worker: its figures per vehicle
                    for v, info in h.info["vehicles"].items():
                        self.rec.detector_info[v] = dict(info)
                else:
                    self.rec.detector_info[h.vehicle] = dict(h.info)

    def request_world(self) -> None:
        """The sim answers a get on world/truth (it also publishes it once on start)."""
        try:
            for reply in self.bus.session.get(tp.TOPICS["world/truth"].key(), timeout=3.0):
                if reply.ok is not None:
                    self._on_world("", m.WorldTruthMsg.decode(reply.ok.payload.to_bytes()))
        except Exception:
            pass

    def close(self):
        self.bus.close()


# ---------------------------------------------------------------------------------- scoring
def score(rec: MissionRecord, radius_m: float = MATCH_RADIUS_M) -> dict:
    """Match confirmed persons to ground truth (greedy nearest, one-to-one, within radius)."""
    truth = [tuple(p[:2]) for p in (rec.world.persons if rec.world else [])]
    # what the stack reports as found: verified persons (a candidate the inspection did not
    # verify is listed apart, neither found nor a false alarm)
    found = [p for p in rec.persons.values() if p.verified]
    candidates = [p for p in rec.persons.values() if not p.verified]
    pairs = sorted(((math.dist(t, f.world_pos[:2]), i, j) for i, t in enumerate(truth)
                    for j, f in enumerate(found)), key=lambda x: x[0])
    used_t, used_f, matches = set(), set(), []
    for d, i, j in pairs:
        if d <= radius_m and i not in used_t and j not in used_f:
            used_t.add(i)
            used_f.add(j)
            matches.append((i, j, d))
    # a confirmed report near no person at all is a false alarm; a second report of a found
    # person is a duplicate, not a false alarm
    false_alarms = [f for j, f in enumerate(found) if j not in used_f and
                    all(math.dist(t, f.world_pos[:2]) > radius_m for t in truth)]
    t0 = min(rec.search_started.values()) if rec.search_started else 0.0
    per_person = []
    for i, t in enumerate(truth):
        match = next(((j, d) for ii, j, d in matches if ii == i), None)
        per_person.append({
            "truth_xy": [round(t[0], 2), round(t[1], 2)],
            "found": match is not None,
            "error_m": round(match[1], 2) if match else None,
            "time_to_find_s": round(found[match[0]].first_seen - t0, 1) if match else None,
            "reported_xy": [round(x, 2) for x in found[match[0]].world_pos[:2]] if match else None,
            # what the detector saw of this person frame by frame (found or not: says whether
            # a miss was the detector's or the confirmation's)
            "detections_within_radius": sum(1 for d in rec.detection_points
                                            if math.dist(t, d[1:3]) <= radius_m),
        })
    return {"persons": len(truth), "found": len(matches), "per_person": per_person,
            "false_alarms": len(false_alarms), "confirmed_reports": len(found),
            "unverified_candidates": [
                {"reported_xy": [round(x, 2) for x in c.world_pos[:2]],
                 "best_score": round(c.score, 2),
                 "near_a_person": any(math.dist(t, c.world_pos[:2]) <= radius_m for t in truth)}
                for c in candidates],
            "geo_err_m": [round(d, 2) for _, _, d in matches]}


def tracking_rmse(rec: MissionRecord) -> list[float] | None:
    """Per-axis RMSE of the true position against the reference while tracking (all vehicles)."""
    errs = []
    for v, tr in rec.truth.items():
        ref = [r for r in rec.reference.get(v, []) if r[4] == "track"]
        if len(ref) < 2 or not tr:
            continue
        rt = np.array([r[0] for r in ref])
        rp = np.array([r[1:4] for r in ref], dtype=float)
        for t, x, y, z in tr:
            k = np.searchsorted(rt, t)
            if 0 < k < len(rt) and rt[k] - rt[k - 1] < 0.5:  # inside a tracking stretch
                a = (t - rt[k - 1]) / max(rt[k] - rt[k - 1], 1e-9)
                errs.append(np.array([x, y, z]) - (rp[k - 1] + a * (rp[k] - rp[k - 1])))
    if not errs:
        return None
    e = np.array(errs)
    return [round(float(x), 3) for x in np.sqrt((e ** 2).mean(axis=0))]


# ---------------------------------------------------------------------------------- report
def write_report(rec: MissionRecord, summary: dict, out_dir: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    # every frame detection's ground point (stamp, x, y, score): what the detector saw
    (out_dir / "detections.json").write_text(json.dumps(
        [[round(v, 3) for v in d] for d in rec.detection_points]))
    # the mission's event log (sim time stamp, source, level, text)
    (out_dir / "events.json").write_text(json.dumps(
        [[round(e.stamp, 3), e.source, e.level, e.text] for e in rec.events]))
    # the flown path (truth at 10 Hz): stamp, x, y, z per vehicle
    (out_dir / "track.json").write_text(json.dumps(
        {v: [[round(c, 3) for c in row] for row in tr] for v, tr in rec.truth.items()}))
    fig, ax = plt.subplots(figsize=(8, 6.5))
    for v, plan in sorted(rec.plans.items()):
        if plan.area:
            a = np.array(plan.area)
            ax.fill(a[:, 0], a[:, 1], alpha=0.08, color="tab:blue")
            ax.plot(a[:, 0], a[:, 1], color="tab:blue", lw=1)
        if plan.path:
            p = np.array(plan.path)
            ax.plot(p[:, 0], p[:, 1], ":", lw=0.6, color="grey")
    for v, tr in sorted(rec.truth.items()):
        t = np.array(tr)
        ax.plot(t[:, 1], t[:, 2], lw=1.2, label=f"{v} flown")
    if rec.world:
        w = np.array(rec.world.persons or np.zeros((0, 3)))
        if len(w):
            ax.scatter(w[:, 0], w[:, 1], marker="*", s=160, c="red", label="person (truth)",
                       zorder=5)
            for x, y in w[:, :2]:
                ax.add_patch(plt.Circle((x, y), MATCH_RADIUS_M, fill=False, color="red", lw=0.6))
    if rec.persons:
        f = np.array([p.world_pos[:2] for p in rec.persons.values()])
        ax.scatter(f[:, 0], f[:, 1], marker="x", s=80, c="black", label="confirmed", zorder=6)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("flown path over the search area")
    fig.tight_layout()
    fig.savefig(out_dir / "path.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3))
    if rec.coverage_t:
        c = np.array(sorted(rec.coverage_t))
        ax.plot(c[:, 0], 100 * c[:, 1])
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("area covered [%]")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "coverage.png", dpi=110)
    plt.close(fig)

    crops = []
    for i, (pid, p) in enumerate(sorted(rec.persons.items())):
        if p.crop_jpeg:
            name = f"person_{i}.jpg"
            (out_dir / name).write_bytes(p.crop_jpeg)
            crops.append((pid, p, name))

    rows = "".join(
        f"<tr><td>{i}</td><td>{pp['truth_xy']}</td><td>{'yes' if pp['found'] else '<b>NO</b>'}</td>"
        f"<td>{pp['reported_xy'] or '-'}</td><td>{pp['error_m'] if pp['error_m'] is not None else '-'}</td>"
        f"<td>{pp['time_to_find_s'] if pp['time_to_find_s'] is not None else '-'}</td></tr>"
        for i, pp in enumerate(summary["per_person"]))
    crop_html = "".join(
        f"<figure><img src='{name}' height=120><figcaption>{html.escape(pid)}: "
        f"({p.world_pos[0]:.1f}, {p.world_pos[1]:.1f}) m, lat {p.lat:.6f} lon {p.lon:.6f}, "
        f"score {p.score:.2f}, {p.n_detections} detections / {p.n_frames} frames</figcaption></figure>"
        for pid, p, name in crops)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>SAR mission report</title>
<style>body{{font-family:sans-serif;max-width:960px;margin:2em auto}}td,th{{padding:2px 8px;border-bottom:1px solid #ddd}}
figure{{display:inline-block;margin:4px}}.ok{{color:green}}.bad{{color:#b00}}</style></head><body>
<h1>SAR mission report</h1>
<p class="{'ok' if summary['success'] else 'bad'}"><b>{summary['found']} of {summary['persons']} persons found
within {MATCH_RADIUS_M:g} m</b>; confirmed false alarms: {summary['false_alarms']};
candidates not verified by inspection: {len(summary.get('unverified_candidates', []))};
vehicles: {summary['vehicles']}; seed {summary['seed']}; speed x{summary['speed']:g};
mission sim time {summary['mission_time_s']} s, wall {summary['wall_s']} s.</p>
<p>Coverage {summary['coverage_pct']} %; tracking RMSE (x, y, z) {summary['rmse_m']} m
(true position against the reference while tracking); per-frame detections heard: {summary['detections']}.</p>
<h2>Persons</h2><table><tr><th>#</th><th>truth (E, N) m</th><th>found</th><th>reported</th>
<th>error m</th><th>time to find s</th></tr>{rows}</table>
<h2>Flown path</h2><img src="path.png" width=760>
<h2>Coverage</h2><img src="coverage.png" width=640>
<h2>Confirmed persons</h2>{crop_html or '<p>none</p>'}
<h2>Summary (JSON)</h2><pre>{html.escape(json.dumps(summary, indent=1))}</pre>
</body></html>"""
    path = out_dir / "report.html"
    path.write_text(page)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return path


# ---------------------------------------------------------------------------------- the run
def _sim_time(rec: MissionRecord) -> float:
    """The newest sim time any vehicle's mission status carried."""
    return max((s.stamp for s in rec.status.values()), default=0.0)


def _progress_line(rec: MissionRecord, vehicles: list[str], t0: float) -> str:
    parts = []
    for v in vehicles:
        s = rec.status.get(v)
        if s is None:
            parts.append(f"{v}: starting")
            continue
        n, total = s.lanes_done, max(s.lanes_total, 1)
        bar = "#" * int(20 * n / total) + "-" * (20 - int(20 * n / total))
        parts.append(f"{v} {s.state:8} [{bar}] {n}/{s.lanes_total} lanes {100 * s.coverage:5.1f}%")
    return (f"sim {_sim_time(rec):6.0f}s wall {time.monotonic() - t0:5.0f}s | " + " | ".join(parts)
            # the executors' count: verified persons, each once (not every report heard)
            + f" | persons found: {sum(s.persons_found for s in rec.status.values())}")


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


def _finished(rec: MissionRecord, v: str) -> bool:
    """The vehicle's mission is over: DONE (or aborted), or back to IDLE after it had started
    (a failed preflight: nothing more will happen, so the demo stops instead of waiting out its
    timeout)."""
    s = rec.status.get(v)
    if s is None:
        return False
    if s.state in ("DONE", "ABORTED", "FAILED"):
        return True
    return s.state == "IDLE" and len(rec.states_seen.get(v, set()) - {"IDLE"}) > 0


class MissionTimeLimit:
    """When a demo mission is given up. With the wall clock: timeout_s wall seconds. In
    lockstep the outcome does not depend on the machine, so neither may the limit: the mission
    gets the sim time it would have had in timeout_s at its speed ceiling (x10 with none), and
    a sim clock that stops advancing for STALL_S wall seconds ends it. A slow or loaded machine
    then flies the same mission to the end, only slower."""
    STALL_S = 120.0
    NO_CEILING_FACTOR = 10.0

    def __init__(self, cfg: SarConfig, timeout_s: float, wall0: float):
        self.lockstep = cfg.run.clock == "lockstep"
        pace = cfg.run.speed if cfg.run.speed > 0 else self.NO_CEILING_FACTOR
        self.sim_budget_s = timeout_s * pace
        self.deadline = wall0 + timeout_s
        self._sim_t = 0.0
        self._advanced_at = wall0
        self._sim_t0: float | None = None

    def sim_time(self, t: float, wall: float) -> None:
        if t > self._sim_t:
            self._sim_t, self._advanced_at = t, wall
            if self._sim_t0 is None:
                self._sim_t0 = t

    def reached(self, wall: float) -> bool:
        if not self.lockstep:
            return wall >= self.deadline
        used = self._sim_t - (self._sim_t0 if self._sim_t0 is not None else 0.0)
        return used >= self.sim_budget_s or wall - self._advanced_at >= self.STALL_S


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
                done = all(_finished(monitor.rec, v) for v in vehicles)
                line = _progress_line(monitor.rec, vehicles, wall0)
                limit.sim_time(_sim_time(monitor.rec), time.monotonic())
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
    summary = score(rec)
    final = list(rec.status.values())
    summary.update({
        "vehicles": cfg.run.vehicles, "seed": cfg.run.seed, "speed": cfg.run.speed,
        "timed_out": timed_out,
        "states": {v: s.state for v, s in rec.status.items()},
        # the fleet's (the coordinator adds every vehicle's imaged cells up)
        "coverage_pct": round(100 * (rec.fleet.coverage if rec.fleet and rec.fleet.mission_id
                                     else max((s.coverage for s in final), default=0.0)), 1),
        # from the first SEARCH to the last vehicle DONE (else the last status heard)
        "mission_time_s": round(max(rec.done_at.values(), default=max(
            (s.stamp for s in final), default=0.0))
                                - min(rec.search_started.values(), default=0.0), 1),
        "wall_s": round(time.monotonic() - wall0, 1),
        "detector": {v: {k: i.get(k) for k in ("frames_processed", "frames_dropped_queue",
                                                  "frames_rejected", "last_frame_ms", "fps",
                                                  "cpu_s")}
                     for v, i in rec.detector_info.items()},
        "lockstep": {v: {k: i.get(k) for k in ("clock", "lockstep_waited_s", "lockstep_stalls",
                                                 "frames_triggered", "late_ticks", "rtf")}
                     for v, i in rec.sim_info.items()},
        "rmse_m": tracking_rmse(rec), "detections": rec.n_detections,
        # the gateway stops streaming when the controller's setpoints stop: it must not happen
        "controller_silent_events": sum(1 for e in rec.events
                                        if e.text.startswith("controller silent")),
        "logs": str(launcher.log_dir),
        "cpu_s": cpu_s,
    })
    summary["success"] = (not timed_out and summary["persons"] > 0
                          and summary["found"] == summary["persons"])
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


def demo_config(args) -> SarConfig:
    area = demo_area(args)
    world = area_world_sets(*area) if area != DEMO_AREA_M else []
    args.set = DEMO_DEFAULTS + world + list(args.set or [])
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
                   "ceiling, and a sim clock stalled 120 s (sar_app/demo.py MissionTimeLimit)")
    p.add_argument("--out", help="report folder (default runs/demo-seed<S>-v<N>)")
    p.add_argument("--area", help="search area W,H in metres (default 200,150; the world is "
                                  "fitted around it)")
    p.set_defaults(func=cmd_demo)

