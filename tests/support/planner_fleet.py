"""The planner's two pure cores wired together in memory: a FleetCoordinator, one
VehicleExecutor per vehicle, and point-mass vehicles that answer the executors' autopilot
commands the way PX4 does (OFFBOARD only while setpoints stream, disarm only on the ground,
auto-disarm on touchdown) and fly their references exactly. Each vehicle's ground link can be
cut (orders, acks and statuses are then lost, as over a dead radio link), so a test can stage a
situation (a lost vehicle, a failsafe, an outage) at the tick it wants."""
from __future__ import annotations

import itertools
import logging

import numpy as np

from services.common.messages import (AutopilotStatusMsg, CommandAckMsg, ConfirmedPersonMsg,
                                      MissionCommandMsg, VehicleStateMsg)
from services.planner.actions import (AutopilotRequest, OrderAck, OrderOut, PlanOut,
                                      ReferenceOut, TickInputs, VehicleView)
from services.planner.coordinator import FleetCoordinator
from services.planner.executor import VehicleExecutor
from services.shared.planning.areas import GeoPoint
from services.shared.planning.config import PlannerConfig

AREA = {"type": "Polygon", "coordinates": [[[0, 0], [60, 0], [60, 40], [0, 40], [0, 0]]]}
WIDE = {"type": "Polygon", "coordinates": [[[0, 0], [120, 0], [120, 60], [0, 60], [0, 0]]]}
DT = 0.1          # tick [s sim]; wall time runs with sim time here
ORIGIN = GeoPoint(47.0, 8.0, 400.0)
SERVICES = frozenset({"mavlink_gateway", "sim", "controller"})
STATUS_EVERY = 5   # ticks between two statuses (2 Hz)


class PointMass:
    """One vehicle: autopilot + perfect tracking. `services` are its liveliness tokens."""

    def __init__(self, start=(0.0, 0.0)):
        self.pos = np.array([*start, 0.0])
        self.vel = np.zeros(3)
        self.armed, self.mode, self.failsafe = False, "POSCTL", ""
        self.ref = None
        self.services = SERVICES
        self.acks: list[CommandAckMsg] = []
        self.commands: list[str] = []
        self.camera: list[tuple] = []    # camera_trigger params (distance m, interval s)
        self.connected = True

    @property
    def landed(self) -> bool:
        return self.pos[2] <= 0.05

    def command(self, cmd: AutopilotRequest) -> None:
        c = cmd.request.command
        self.commands.append(c)
        ok = True
        if c == "camera_trigger":
            self.camera.append(tuple(cmd.request.params))
        elif c == "offboard":
            ok = self.ref is not None
            self.mode = "OFFBOARD" if ok else self.mode
        elif c == "arm":
            self.armed = True
        elif c == "disarm":
            ok = self.landed
            self.armed = self.armed and not ok
        elif c == "land":
            self.mode = "AUTO.LAND"
        self.acks.append(CommandAckMsg(command_id=cmd.request.command_id, command=c,
                                       accepted=ok, result="ACCEPTED" if ok else "DENIED"))

    def step(self, dt: float) -> None:
        if self.mode == "OFFBOARD" and self.armed and self.ref is not None:
            new = np.asarray(self.ref.pos, float)
            self.vel = (new - self.pos) / dt
            self.pos = new
        elif self.mode == "AUTO.LAND" and self.armed:
            self.pos[2] = max(0.0, self.pos[2] - 1.5 * dt)
            if self.landed:
                self.armed = False

    def view(self, t: float, gone_since=None) -> VehicleView:
        state = VehicleStateMsg(stamp=t, pos=[float(x) for x in self.pos],
                                vel=[float(x) for x in self.vel], armed=self.armed,
                                landed=self.landed)
        status = AutopilotStatusMsg(stamp=t, connected=self.connected, armed=self.armed,
                                    mode=self.mode, failsafe=self.failsafe, landed=self.landed,
                                    setpoint_hz=50.0 if self.ref is not None else 0.0)
        return VehicleView(state=state, state_age=0.0, status=status, services=self.services,
                           gone_since=gone_since)


class Fleet:
    """A coordinator and its executors over in-memory links; keeps every action taken."""

    def __init__(self, n: int = 1, *, service: dict | None = None, **planner):
        cfg = PlannerConfig(**{"inspect_hover_s": 2.0, **planner})
        if service:
            cfg = cfg.model_copy(update={"service": cfg.service.model_copy(update=service)})
        self.cfg = cfg
        self.vehicles = {f"v{i}": PointMass((-5.0 + 3 * i, -5.0)) for i in range(n)}
        ids = itertools.count(1)
        log = logging.getLogger("test.planner")
        self.coord = FleetCoordinator(cfg, ORIGIN, list(self.vehicles), log=log,
                                      new_mission_id=lambda: f"m-{next(ids)}")
        self.execs = {v: VehicleExecutor(cfg, ORIGIN, v, log=log) for v in self.vehicles}
        self.t, self.events, self.plans = 0.0, [], []
        self.persons: list[tuple[str, ConfirmedPersonMsg]] = []
        self.gone: dict[str, float] = {}
        self.cut: set[str] = set()          # vehicles whose ground link is down
        self.bus_outage: set[str] = set()   # vehicles whose own bus link is down
        self.acks_seen: list[tuple[str, CommandAckMsg]] = []
        self.orders_seen: list[tuple[str, MissionCommandMsg]] = []
        self._n = 0

    # ------------------------------------------------------------------ wiring
    def views(self):
        return {v: pm.view(self.t, self.gone.get(v)) for v, pm in self.vehicles.items()}

    def _take(self, actions) -> None:
        for a in actions.items:
            if isinstance(a, AutopilotRequest):
                self.vehicles[a.vehicle].command(a)
            elif isinstance(a, ReferenceOut):
                self.vehicles[a.vehicle].ref = a.msg
            elif isinstance(a, PlanOut):
                self.plans.append(a)
            elif isinstance(a, OrderOut):
                self.orders_seen.append((a.vehicle, a.msg))
                if a.vehicle not in self.cut:
                    self._take(self.execs[a.vehicle].order(a.msg, self.t,
                                                           self.views()[a.vehicle]))
            elif isinstance(a, OrderAck):
                self.acks_seen.append((a.vehicle, a.msg))
                if a.vehicle not in self.cut:
                    self._take(self.coord.on_ack(a.vehicle, a.msg, self.t))
        self.events += actions.events

    def command(self, name: str, vehicle: str = "", mission_id: str = "", **args):
        """An operator's command to the coordinator; returns its one answer (the executors
        answer at once here, over links that are up)."""
        cid = f"c{len(self.events)}-{self._n}"
        self._n += 1
        pos = {v: pm.pos[:2].copy() for v, pm in self.vehicles.items() if v not in self.cut}
        out = self.coord.command(MissionCommandMsg(command=name, vehicle=vehicle,
                                                   mission_id=mission_id, command_id=cid,
                                                   issued_by="alice", args=args),
                                 self.t, pos, alive=list(self.vehicles))
        self._take(out)
        ans = [e for e in self.events if e.command_id == cid]
        assert len(ans) <= 1, ans
        return ans[0] if ans else None

    def tick(self) -> None:
        views = self.views()
        for v, ex in self.execs.items():
            pm = self.vehicles[v]
            acks, pm.acks = pm.acks, []
            persons = [p for u, p in self.persons if u == v]
            self._take(ex.tick(self.t, TickInputs(
                wall=self.t, view=views[v], acks=acks, persons=persons,
                ground_link_up=v not in self.cut, bus_outage=v in self.bus_outage)))
            if v not in self.cut:
                for u, p in self.persons:
                    if u == v:
                        self.coord.on_person(v, p)
        self.persons = []
        self._n += 1
        if self._n % STATUS_EVERY == 0:
            for v, ex in self.execs.items():
                if v not in self.cut:
                    self._take(self.coord.on_status(v, ex.status(self.t), self.t))
        self._take(self.coord.tick(self.t))
        for pm in self.vehicles.values():
            pm.step(DT)
        self.t += DT

    def run_until(self, cond, max_s: float = 600.0) -> bool:
        end = self.t + max_s
        while self.t < end:
            if cond():
                return True
            self.tick()
        return cond()

    # ------------------------------------------------------------------ reading
    def state(self, v: str = "v0") -> str:
        return self.execs[v].display_state()

    def texts(self) -> list[str]:
        return [e.text for e in self.events]

    def has(self, text: str) -> bool:
        return any(text in e for e in self.texts())

    @property
    def complete(self) -> bool:
        return self.coord.mission is not None and self.coord.mission.complete
