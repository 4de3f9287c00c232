"""The fleet coordinator service (on the ground, one for the fleet): the bus adapter around
FleetCoordinator (services/planner/coordinator.py).

    in:  sar/fleet/mission/command (the ground station, the CLI), sar/*/mission/status and
         sar/*/executor/ack (the executors, over the ground link), sar/*/persons (durable: the
         finds made during an outage arrive once it is back), sar/*/mission/plan (durable:
         each vehicle's assignment, which a restarted coordinator takes the mission over from), sar/*/state or, over a radio
         link, sar/*/downlink/state (where each vehicle stands, for planning), the vehicles'
         liveliness (which are up)
    out: sar/<v>/executor/command (orders, resent once a wall second until acknowledged),
         sar/fleet/mission/fleet (FleetStatus, 1 Hz wall: the picture, and the executors'
         heartbeat of the ground link), events (source "coordinator")

Nothing here is in a vehicle's control path, and it holds no lockstep gate: the executors take
its orders whenever they come (in lockstep, while time stands for the first mission).
"""
from __future__ import annotations

import queue
import threading
import time

import numpy as np
import zenoh

from services.common import topics as tp
from services.common.service import ServiceContext
from services.planner.actions import Actions, EventOut, OrderOut
from services.planner.coordinator import FleetCoordinator
from services.shared.planning.areas import GeoPoint

NAME = "coordinator"
CONFIG_SECTIONS = ("planner",)
FLEET_LEVEL = True   # one process for the whole fleet
TICK_WALL_S = 0.1
FLEET_STATUS_WALL_S = 1.0


class CoordinatorService:
    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.bus = ctx.bus
        self.cfg = ctx.cfg.planner
        self.log = ctx.log
        self.run_vehicles = tp.vehicle_ids(ctx.cfg.run.vehicles)
        facts = ctx.cfg.shared
        self.core = FleetCoordinator(self.cfg, GeoPoint(facts.home_lat, facts.home_lon,
                                                        facts.home_alt_m),
                                     self.run_vehicles, log=self.log)
        self.lock = threading.Lock()
        self.positions: dict[str, np.ndarray] = {}
        self.alive: dict[str, set[str]] = {}
        self.inbox: queue.Queue = queue.Queue()    # (kind, vehicle, msg), one thread handles all
        b = self.bus
        b.subscribe_topic("mission/command", lambda k, m: self.inbox.put(("command", "", m)))
        b.subscribe_topic("mission/status", lambda k, m: self.inbox.put(("status", _v(k), m)))
        b.subscribe_topic("executor/ack", lambda k, m: self.inbox.put(("ack", _v(k), m)))
        b.subscribe_topic("persons", lambda k, m: self.inbox.put(("person", _v(k), m)))
        # durable: a restarted coordinator takes over the mission its vehicles fly
        b.subscribe_topic("mission/plan", lambda k, m: self.inbox.put(("plan", _v(k), m)))
        # where each vehicle stands, for planning: over a radio link its downlink's copy
        b.subscribe_topic("downlink/state" if ctx.cfg.run.ground_link == "field" else "state",
                          self._on_state)
        self._live_sub = b.session.liveliness().declare_subscriber(
            tp.ALIVE_WILDCARD, self._on_alive, history=True)

    def _on_state(self, key: str, msg) -> None:
        with self.lock:
            self.positions[_v(key)] = np.asarray(msg.pos[:2], float)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4 or parts[1] == tp.FLEET:
            return
        with self.lock:
            up = self.alive.setdefault(parts[1], set())
            (up.discard if sample.kind == zenoh.SampleKind.DELETE else up.add)(parts[3])

    def _alive_vehicles(self) -> list[str]:
        keep = set(self.cfg.service.vehicle_services)
        with self.lock:
            return [v for v, up in self.alive.items() if up & keep]

    def _apply(self, actions: Actions) -> None:
        for a in actions.items:
            if isinstance(a, EventOut):
                a.log_to(self.log)
                self.bus.publish("events", a.message(self.ctx.clock.now(), "coordinator"))
            elif isinstance(a, OrderOut):
                self.bus.publish("executor/command", a.msg, vehicle=a.vehicle)

    def handle(self, kind: str, v: str, msg, wall: float) -> None:
        c = self.core
        if kind == "command":
            with self.lock:
                positions = dict(self.positions)
            self._apply(c.command(msg, wall, positions, self._alive_vehicles()))
        elif kind == "status":
            self._apply(c.on_status(v, msg, wall))
        elif kind == "ack":
            self._apply(c.on_ack(v, msg, wall))
        elif kind == "person":
            c.on_person(v, msg)
        elif kind == "plan":
            self._apply(c.on_plan(v, msg, wall))

    def run(self) -> None:
        self.log.info("coordinator up: vehicles %s", ", ".join(self.run_vehicles))
        next_fleet = time.monotonic()
        try:
            while not self.ctx.stopping.is_set():
                deadline = time.monotonic() + TICK_WALL_S
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    try:
                        kind, v, msg = self.inbox.get(timeout=left)
                    except queue.Empty:
                        break
                    self.handle(kind, v, msg, time.monotonic())
                wall = time.monotonic()
                self._apply(self.core.tick(wall))
                if wall >= next_fleet:
                    next_fleet = wall + FLEET_STATUS_WALL_S
                    self.bus.publish("mission/fleet", self.core.fleet_status(
                        self.ctx.clock.now(), wall))
                    info = self.core.info()
                    if info is not None:
                        self.bus.info = info
        finally:
            try:
                self._live_sub.undeclare()
            except Exception:
                pass


def _v(key: str) -> str:
    parts = key.split("/")
    return parts[1] if len(parts) > 1 else ""


def run(ctx: ServiceContext) -> None:
    CoordinatorService(ctx).run()
