"""What the demo hears on the bus during a mission (MissionObservations) and the monitor that records it
(MissionMonitor: its own bus session, outside the stack; thread-safe through `lock`), with the
pure readings of a record the demo's loop makes: sim time, the progress line, whether a
vehicle's mission is over, and when the mission is given up (MissionTimeLimit).

The record holds the sim's ground truth (`world/truth`, `truth`), which no service may see.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from sar_app.config import SarConfig
from services.common import messages as m
from services.common import topics as tp


@dataclass
class MissionObservations:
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
        self.rec = MissionObservations()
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


def sim_time(rec: MissionObservations) -> float:
    """The newest sim time any vehicle's mission status carried."""
    return max((s.stamp for s in rec.status.values()), default=0.0)


def progress_line(rec: MissionObservations, vehicles: list[str], t0: float) -> str:
    parts = []
    for v in vehicles:
        s = rec.status.get(v)
        if s is None:
            parts.append(f"{v}: starting")
            continue
        n, total = s.lanes_done, max(s.lanes_total, 1)
        bar = "#" * int(20 * n / total) + "-" * (20 - int(20 * n / total))
        parts.append(f"{v} {s.state:8} [{bar}] {n}/{s.lanes_total} lanes {100 * s.coverage:5.1f}%")
    return (f"sim {sim_time(rec):6.0f}s wall {time.monotonic() - t0:5.0f}s | " + " | ".join(parts)
            # the executors' count: verified persons, each once (not every report heard)
            + f" | persons found: {sum(s.persons_found for s in rec.status.values())}")


def finished(rec: MissionObservations, v: str) -> bool:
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
