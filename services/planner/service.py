"""The planner service: one fleet-level process that turns mission commands into flown searches.

    sar/fleet/mission/command --load/start--> plan (service_mission) -> one MissionManager per
    vehicle, ticked at planner.service.tick_hz sim time, fed with the vehicle's state,
    autopilot status, liveliness and confirmed persons; out: reference (per vehicle),
    mission/plan, mission/status (2 Hz), autopilot/command, events (sar/fleet/events).

Every command is answered by an Event with its command_id (accepted, or refused with the
reason). Autopilot sequencing (stream -> OFFBOARD -> arm; land -> disarm) is in
service_autopilot; mission args parsing and the fleet split in service_mission. When a vehicle
is lost (its liveliness tokens gone, or its autopilot disconnected, for loss_timeout_wall_s) or
ends its flight early with lanes left, its unflown lanes go to the vehicles still searching
(fleet.reassign_lanes) and they get new plans. State is kept in memory only: a restarted
planner starts with no mission. The contract is in services/planner/README.md.

Frames: everything on the bus (state, reference, mission/plan) is in the run's world ENU frame,
whose origin is [sim.px4] home_lat/home_lon/home_alt_m (the sim's and the gateway's origin).
Internally a mission is planned in ENU around its own home (args.home, else the area's home
point, else the world origin); the two differ by a fixed offset (zero for an ENU area without a
home: its metres are world-frame metres).
"""
from __future__ import annotations

import collections
import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from services.common import topics as tp
from services.common.flight import VehicleState
from services.common.frames import quat_to_yaw
from services.common.messages import (AutopilotCommandMsg, AutopilotStatusMsg, CommandAckMsg,
                                      ConfirmedPersonMsg, EventMsg, LockstepAckMsg,
                                      MissionCommandMsg,
                                      MissionPlanMsg, MissionStatusMsg, ReferenceMsg,
                                      VehicleStateMsg)
from services.common.service import ServiceContext
from services.shared.planning.areas import GeoPoint
from services.shared.planning.camera import Camera
from services.planner.coverage import CoverageGrid
from services.planner.fleet import reassign_lanes
from services.planner.mission import COMMANDS, GROUND, MissionInputs, MissionManager, State
from services.shared.planning.patterns import NoFlyRouter, SearchPath
from services.shared.planning.plan import MissionPlan
from services.planner.service_autopilot import ArmSequence, LandSequence, Request
from services.planner.service_mission import (ParsedMission, geodetic_offset, parse_mission,
                                              plan_vehicles)


NAME = "planner"
FLEET_LEVEL = True   # one process for the whole fleet

SERVICE_COMMANDS = ("load", *COMMANDS)
# lockstep: how long (wall s) time stands for one unanswered autopilot command at most
PENDING_HOLD_WALL_S = 3.0
# lockstep: how long (wall s) a tick waits for a vehicle's state of the sim tick before it. It
# is on its way (sent before the clock moved); a loaded machine can delay it by tens of ms, and
# a tick that went on without it would make the run depend on the machine. After one such wait
# ran out the vehicle is not waited for again until its next state comes.
STATE_WAIT_WALL_S = 2.0
ALIASES = {"hold": "pause"}
# States in which a vehicle can take over another's lanes.
TAKERS = {State.TAKEOFF, State.TRANSIT, State.SEARCH, State.RESUME, State.INSPECT, State.HOLD}


@dataclass
class Slot:
    """One vehicle's part of the current mission."""
    vehicle: str
    plan: MissionPlan
    mm: MissionManager
    offset: np.ndarray                      # mission frame = vehicle frame + offset (x, y)
    arm: ArmSequence | None = None
    land: LandSequence | None = None
    started: bool = False
    finished: bool = False
    dropped: bool = False                   # its unflown lanes were handed over
    lost: bool = False
    seen_alive: bool = False
    seen_connected: bool = False
    back_noted: bool = False
    pending_persons: list = field(default_factory=list)
    persons_found: int = 0
    last_mode: str = ""
    frozen_at: float | None = None          # sim time its mission clock stopped (stalled)
    disarmed_since: float | None = None     # wall time it was seen disarmed in flight
    failsafe_hold: bool = False             # held because the autopilot's failsafe took over
    rearm: ArmSequence | None = None        # re-arming after a failsafe landing
    offboard_retry_wall: float = -math.inf  # next OFFBOARD request after a failsafe
    camera_sent: tuple | None = None        # the camera trigger last commanded
    detail: str = ""


@dataclass
class ReportedPerson:
    xy: np.ndarray            # ENU, mission frame
    vehicle: str              # who reported it first
    person_id: str
    verified: bool
    best_score: float


@dataclass
class Mission:
    mission_id: str
    spec: ParsedMission
    slots: dict[str, Slot]
    coverage: CoverageGrid
    router: NoFlyRouter
    fleet_recalled: bool = False
    complete: bool = False
    # confirmed reports, one per person (merged by same_person_radius_m); a candidate (not
    # verified) is inspected, counted as found only once the detector verifies it
    persons: list["ReportedPerson"] = field(default_factory=list)

    @property
    def vehicles(self) -> list[str]:
        return list(self.slots)

    @property
    def active(self) -> bool:
        return any(s.started and not s.finished and not s.lost for s in self.slots.values())


class PlannerService:
    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.bus = ctx.bus
        self.cfg = ctx.cfg.planner
        self.s = self.cfg.service
        self.log = ctx.log
        self.run_vehicles = tp.vehicle_ids(ctx.cfg.run.vehicles)
        px4 = ctx.cfg.sim.px4
        self.world_origin = GeoPoint(px4.home_lat, px4.home_lon, px4.home_alt_m)
        self.lock = threading.Lock()
        self.state_cv = threading.Condition(self.lock)
        self.states: dict[str, tuple[VehicleStateMsg, float]] = {}
        # lockstep: the last few states per vehicle, so a tick at T reads the state of the tick
        # before T whether or not the state of T itself has arrived yet (a race otherwise)
        self.states_late: set[str] = set()   # lockstep: a state wait ran out (see STATE_WAIT_WALL_S)
        self.state_history: dict[str, collections.deque] = collections.defaultdict(
            lambda: collections.deque(maxlen=8))
        self.lockstep = bool(ctx.clock.lockstep)
        self.sim_dt = 1.0 / ctx.cfg.sim.control_hz
        self._t_tick = math.inf
        # lockstep: persons are taken at report stamp + detection_latency_s of sim time (the
        # sim has the detector finish each frame by then), wherever the wall clock stands
        self.held_persons: list[tuple[float, str, ConfirmedPersonMsg]] = []
        self.latency_s = ctx.cfg.sim.lockstep.detection_latency_s
        # lockstep: autopilot commands sent and not answered yet (the sim holds time for them,
        # so a command takes effect at the tick it was sent; one still unanswered after
        # PENDING_HOLD_WALL_S no longer holds it)
        self.pending_cmds: dict[str, float] = {}
        self.pending_changed = threading.Event()
        self.status: dict[str, tuple[AutopilotStatusMsg, float]] = {}
        self.alive: dict[str, set[str]] = collections.defaultdict(set)
        self.gone_since: dict[str, float] = {}
        self.disconnected_since: dict[str, float] = {}
        self.commands: queue.Queue = queue.Queue()
        self.acks: queue.Queue = queue.Queue()
        self.persons_in: queue.Queue = queue.Queue()
        self.mission: Mission | None = None
        # The planner's own link to the bus (see _watch_bus): when it is down, every vehicle's
        # tokens and statuses are gone at once, which says nothing about the vehicles.
        self._bus_seen_up = False
        self._bus_checked = -math.inf
        self._info_wall = -math.inf
        self.bus_down_since: float | None = None
        self.bus_back_at = -math.inf
        self._subscribe()

    # ------------------------------------------------------------------ inputs (zenoh threads)
    def _subscribe(self) -> None:
        b = self.bus
        b.subscribe_topic("mission/command", lambda k, m: self.commands.put(m))
        b.subscribe_topic("state", self._on_state)
        b.subscribe_topic("autopilot/status", self._on_status)
        b.subscribe_topic("autopilot/ack", self._on_ack)
        b.subscribe_topic("persons", lambda k, m: self.persons_in.put((_vehicle_of(k), m)))
        self._live_sub = b.session.liveliness().declare_subscriber(
            tp.ALIVE_WILDCARD, self._on_alive, history=True)

    def _on_state(self, key: str, msg: VehicleStateMsg) -> None:
        v = _vehicle_of(key)
        with self.lock:
            self.states[v] = (msg, time.monotonic())
            if self.lockstep:
                self.state_history[v].append((msg, time.monotonic()))
                self.states_late.discard(v)
                self.state_cv.notify_all()

    def _await_states(self, t: float) -> None:
        """Lockstep: before the tick at t, the state of the sim tick before t from every
        vehicle that streams. It was sent before the clock reached t, but the bus may hand
        the clock and the state to their callbacks in either order (briefly waited for: a
        vehicle that stopped streaming is not)."""
        need = t - self.sim_dt - 1e-6
        deadline = time.monotonic() + STATE_WAIT_WALL_S
        with self.lock:
            for v, hist in self.state_history.items():
                if not hist or t - hist[-1][0].stamp > 1.0 or v in self.states_late:
                    continue
                while hist[-1][0].stamp < need:
                    left = deadline - time.monotonic()
                    if left <= 0 or not self.state_cv.wait(left):
                        if hist[-1][0].stamp < need:
                            self.states_late.add(v)
                        break

    def _on_ack(self, key: str, msg: CommandAckMsg) -> None:
        self.acks.put((_vehicle_of(key), msg))
        with self.lock:
            if self.pending_cmds.pop(msg.command_id, None) is not None:
                self.pending_changed.set()

    def _state_age(self, v: str, t: float, wall: float) -> float:
        """How old the vehicle's newest state is: sim seconds in lockstep (time stands while
        the sim waits for anyone, so a wall age would call a waiting vehicle stalled), wall
        seconds on a wall clock."""
        with self.lock:
            item = self.states.get(v)
        if item is None:
            return math.inf
        if self.lockstep:
            item = self._state_item(v)
            return max(0.0, t - item[0].stamp) if item else math.inf
        return wall - item[1]

    def _on_status(self, key: str, msg: AutopilotStatusMsg) -> None:
        v = _vehicle_of(key)
        now = time.monotonic()
        with self.lock:
            self.status[v] = (msg, now)
            if msg.connected:
                self.disconnected_since.pop(v, None)
            else:
                self.disconnected_since.setdefault(v, now)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4 or parts[1] == tp.FLEET:
            return
        v, svc = parts[1], parts[3]
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.alive[v].discard(svc)
            else:
                self.alive[v].add(svc)
            if any(x in self.alive[v] for x in self.s.vehicle_services):
                self.gone_since.pop(v, None)
            else:
                self.gone_since.setdefault(v, time.monotonic())

    # ------------------------------------------------------------------ helpers
    def event(self, text: str, level: str = "info", command_id: str = "",
              accepted: bool = True) -> None:
        getattr(self.log, {"warning": "warning", "error": "error", "alert": "warning"}.get(
            level, "info"))("%s%s", text, f" [{command_id}]" if command_id else "")
        self.bus.publish("events", EventMsg(stamp=self.ctx.clock.now(), level=level,
                                            source="planner", text=text, command_id=command_id,
                                            accepted=accepted))

    def _watch_bus(self, wall: float) -> None:
        """Notice the planner's own bus outage (its router killed or restarted: the session has
        no router and no peer). Without this every vehicle looked lost loss_timeout_wall_s into
        a router outage and, once back, was flown home with its search dropped, or not, by a
        race between the reconnection and that timeout. A vehicle cannot be judged over a
        link the planner does not have: while it is down, and for bus_back_grace_wall_s after
        it is back (each client reconnects on its own retry schedule), nobody counts as lost;
        the autopilot's own failsafe keeps the vehicles safe meanwhile, and the failsafe
        recovery takes them back to the search."""
        if wall - self._bus_checked < 0.2:
            return   # a zenoh query: a few times a second is plenty
        self._bus_checked = wall
        info = self.bus.session.info
        up = bool(info.routers_zid()) or bool(info.peers_zid())
        if up:
            if self.bus_down_since is not None:
                self.log.warning("bus link back after %.1f s: vehicles have %.0f s to reconnect",
                                 wall - self.bus_down_since, self.s.bus_back_grace_wall_s)
                self.bus_back_at = wall
                self.bus_down_since = None
            self._bus_seen_up = True
        elif self._bus_seen_up and self.bus_down_since is None:
            self.bus_down_since = wall
            self.log.warning("bus link lost (no router, no peer): no vehicle counts as lost "
                             "until it is back")

    def _bus_outage(self, wall: float) -> bool:
        """The planner's own bus link is down, or came back less than the grace ago."""
        return self.bus_down_since is not None or \
            wall - self.bus_back_at < self.s.bus_back_grace_wall_s

    def _vehicle_alive(self, v: str) -> bool:
        with self.lock:
            return any(x in self.alive[v] for x in self.s.vehicle_services)

    def _services_ok(self, v: str) -> bool:
        with self.lock:
            up = set(self.alive[v])
        return any(x in up for x in self.s.vehicle_services) and \
            all(x in up for x in self.s.required_services)

    def _status(self, v: str) -> AutopilotStatusMsg | None:
        with self.lock:
            item = self.status.get(v)
        if item is None or time.monotonic() - item[1] > self.s.status_timeout_wall_s:
            return None
        return item[0]

    def _state_item(self, v: str) -> tuple[VehicleStateMsg, float] | None:
        with self.lock:
            if self.lockstep:
                hist = self.state_history.get(v)
                older = [it for it in hist if it[0].stamp < self._t_tick - 1e-6] if hist else []
                return older[-1] if older else (hist[0] if hist else None)
            return self.states.get(v)

    def _state(self, v: str) -> VehicleStateMsg | None:
        item = self._state_item(v)
        return item[0] if item else None

    def send_autopilot(self, v: str, req: Request) -> None:
        if self.lockstep:
            with self.lock:
                self.pending_cmds[req.command_id] = time.monotonic()
        self.bus.publish("autopilot/command", AutopilotCommandMsg(
            stamp=self.ctx.clock.now(), command=req.command, command_id=req.command_id,
            issued_by="planner", params=[float(x) for x in req.params]), vehicle=v)

    def _camera(self, slot: Slot, mode: tuple[str, float]) -> None:
        """Command the autopilot's camera trigger when the mission wants another one."""
        if mode == slot.camera_sent:
            return
        from services.planner.service_autopilot import new_command_id
        slot.camera_sent = mode
        params = (mode[1], 0.0) if mode[0] == "distance" else \
            (0.0, mode[1]) if mode[0] == "interval" else (0.0, 0.0)
        self.send_autopilot(slot.vehicle, Request("camera_trigger", new_command_id(
            slot.vehicle, "camera"), params))

    # ------------------------------------------------------------------ commands
    def handle_command(self, cmd: MissionCommandMsg) -> None:
        name = ALIASES.get(cmd.command.strip().lower(), cmd.command.strip().lower())
        cid = cmd.command_id
        try:
            if name not in SERVICE_COMMANDS:
                raise ValueError(f"unknown command {cmd.command!r} (one of "
                                 f"{', '.join(SERVICE_COMMANDS)})")
            if cmd.vehicle and cmd.vehicle != tp.FLEET:
                tp.check_vehicle_id(cmd.vehicle)
            if name == "load":
                text = self.cmd_load(cmd)
            elif name == "start":
                text = self.cmd_start(cmd)
            else:
                text = self.cmd_flight(name, cmd)
        except ValueError as exc:
            self.event(f"{cmd.command or '(empty)'} refused: {exc}", "warning", cid, False)
            return
        except Exception as exc:  # a planner bug must not take the service down
            self.log.exception("command %s failed", name)
            self.event(f"{name} refused: internal error ({exc.__class__.__name__}: {exc})",
                       "error", cid, False)
            return
        self.event(text, "info", cid, True)

    def _targets(self, cmd: MissionCommandMsg) -> list[str]:
        if cmd.vehicle and cmd.vehicle != tp.FLEET:
            return [cmd.vehicle]
        return []

    def cmd_load(self, cmd: MissionCommandMsg, starting: bool = False) -> str:
        m = self.mission
        if m is not None and m.active:
            raise ValueError(f"mission {m.mission_id!r} is running ("
                             + ", ".join(f"{v} {s.mm.state.value}" for v, s in m.slots.items())
                             + "); abort it first")
        if not cmd.args:
            raise ValueError("load needs the mission definition in args (area, ...)")
        targets = self._targets(cmd)
        # A lat/lon area without a home of its own is planned around the world origin.
        spec = parse_mission(cmd.args, self.cfg, fallback_home=self.world_origin)
        vehicles = spec.vehicles or targets or self._auto_vehicles()
        mission_id = cmd.mission_id or str(cmd.args.get("mission_id") or "") or \
            f"mission-{int(time.time())}"
        self.mission = self._make_mission(mission_id, spec, vehicles)
        self.publish_plans()
        m = self.mission
        lanes = sum(s.plan.search.lane_count for s in m.slots.values())
        e = max(s.plan.energy_wh for s in m.slots.values())
        return (f"mission {mission_id!r} {'planned' if starting else 'loaded'}: "
                f"{spec.area.name}, {spec.area.region.area:.0f} m2, {len(m.slots)} vehicle(s) "
                f"({', '.join(m.vehicles)}), {lanes} lanes, {spec.cfg.pattern}, "
                f"{m.slots[m.vehicles[0]].plan.altitude_m:g} m, max {e:.1f} Wh per vehicle")

    def _auto_vehicles(self) -> list[str]:
        alive = [v for v in self.run_vehicles if self._vehicle_alive(v)]
        return alive or list(self.run_vehicles)

    def _make_mission(self, mission_id: str, spec: ParsedMission, vehicles: list[str]) -> Mission:
        offsets, starts = {}, {}
        for v in vehicles:
            # mission frame = world frame + offset (an ENU area without home: world metres)
            offsets[v] = geodetic_offset(self.world_origin, spec.area.home)
            st = self._state(v)
            if st is not None:
                starts[v] = np.asarray(st.pos[:2], float) + offsets[v]
            elif np.any(offsets[v]):
                starts[v] = offsets[v]
        plans = plan_vehicles(spec, vehicles, starts)
        slots = {v: Slot(v, p, MissionManager(p), offsets[v]) for v, p in plans.items()}
        grid = CoverageGrid(spec.area.region, Camera.from_settings(spec.cfg.camera),
                            spec.cfg.max_gsd_cm, max(spec.cfg.coverage_cell_m, 0.5))
        router = NoFlyRouter(spec.area.no_fly_zones, spec.cfg.no_fly_margin_m)
        return Mission(mission_id, spec, slots, grid, router)

    def cmd_start(self, cmd: MissionCommandMsg) -> str:
        m = self.mission
        head = ""
        if cmd.args:
            head = self.cmd_load(cmd, starting=True) + "; "
            m = self.mission
        elif m is None:
            raise ValueError("no mission loaded: send load first, or start with the mission "
                             "definition in args")
        elif cmd.mission_id and cmd.mission_id != m.mission_id:
            raise ValueError(f"mission {cmd.mission_id!r} is not loaded (loaded: "
                             f"{m.mission_id!r})")
        elif m.active:
            raise ValueError(f"mission {m.mission_id!r} is already running")
        else:
            # Re-plan from where the vehicles stand now (and restart a finished mission).
            m = self.mission = self._make_mission(m.mission_id, m.spec, m.vehicles)
            self.publish_plans()
        targets = self._targets(cmd) or m.vehicles
        for v in targets:
            if v not in m.slots:
                raise ValueError(f"{v} is not in mission {m.mission_id!r} ({', '.join(m.vehicles)})")
        out = []
        for v in targets:
            slot = m.slots[v]
            res = slot.mm.command("start")
            if res.accepted:
                slot.started = True
                slot.arm = ArmSequence(v, self.s, self.s.start_grid_s if self.lockstep else 0.0)
            out.append(f"{v}: {res.reason}" if res.accepted else f"{v}: refused ({res.reason})")
        return head + f"mission {m.mission_id!r} started: " + "; ".join(out)

    def cmd_flight(self, name: str, cmd: MissionCommandMsg) -> str:
        m = self.mission
        if m is None:
            raise ValueError(f"no mission loaded: nothing to {name}")
        if cmd.mission_id and cmd.mission_id != m.mission_id:
            raise ValueError(f"mission {cmd.mission_id!r} is not the current one "
                             f"({m.mission_id!r})")
        targets = self._targets(cmd) or m.vehicles
        for v in targets:
            if v not in m.slots:
                raise ValueError(f"{v} is not in mission {m.mission_id!r} ({', '.join(m.vehicles)})")
        results, any_ok = [], False
        for v in targets:
            slot = m.slots[v]
            if slot.lost:
                results.append(f"{v}: lost")
                continue
            res = slot.mm.command(name)
            any_ok |= res.accepted
            results.append(f"{v}: {res.reason}")
            if res.accepted:
                self._after_operator_command(slot, name)
        if not any_ok:
            raise ValueError("; ".join(results))
        fleet_wide = not self._targets(cmd)
        if fleet_wide and name in ("rtl", "abort", "land"):
            m.fleet_recalled = True
        elif fleet_wide and name == "resume":
            m.fleet_recalled = False
        return f"{name}: " + "; ".join(results)

    def _after_operator_command(self, slot: Slot, name: str) -> None:
        """The operator resumed an airborne vehicle: if the pilot, a failsafe or the gateway
        (rtl/land/hold go to the autopilot too) took it out of OFFBOARD, ask for OFFBOARD again,
        only now, on the operator's word. Never after rtl/land/pause: those the autopilot may
        be flying itself, and the planner follows instead of fighting it."""
        if name != "resume" or slot.mm.state in GROUND or slot.arm is None or \
                not slot.arm.ready:
            return
        st = self._status(slot.vehicle)
        if st is not None and st.mode and "OFFBOARD" not in st.mode.upper():
            from services.planner.service_autopilot import new_command_id
            self.send_autopilot(slot.vehicle, Request("offboard",
                                                      new_command_id(slot.vehicle, "offboard")))

    # ------------------------------------------------------------------ plans
    def publish_plans(self, only: list[str] | None = None) -> None:
        m = self.mission
        if m is None:
            return
        home = self.world_origin
        for v, slot in m.slots.items():
            if only is not None and v not in only:
                continue
            p = slot.plan
            pts = slot.mm.traj.points if (slot.mm.traj is not None and slot.mm.state not in GROUND) \
                else p.points
            ox, oy = (float(c) for c in slot.offset)  # mission frame -> world frame
            msg = MissionPlanMsg(
                stamp=self.ctx.clock.now(), mission_id=m.mission_id, altitude_m=p.altitude_m,
                spacing_m=p.spacing_m, speed_mps=p.config.limits.search_speed_mps,
                trigger_distance_m=p.trigger_distance_m,
                path=[[float(q[0]) - ox, float(q[1]) - oy, float(q[2])] for q in np.asarray(pts)],
                area=[[float(x) - ox, float(y) - oy] for x, y in p.area.polygon.exterior.coords],
                no_fly=[[[float(x) - ox, float(y) - oy] for x, y in z.exterior.coords]
                        for z in p.area.no_fly_zones],
                home_lat=home.lat, home_lon=home.lon, lanes=slot.mm.lanes_total)
            self.bus.publish("mission/plan", msg, vehicle=v)

    # ------------------------------------------------------------------ tick
    def tick(self, t: float | None = None) -> None:
        m = self.mission
        t = self.ctx.clock.now() if t is None else t
        self._t_tick = t if self.lockstep else math.inf
        wall = time.monotonic()
        self._watch_bus(wall)
        self._drain_acks(m, t)
        self._drain_persons(m, t)
        if m is None:
            return
        for v, slot in m.slots.items():
            try:
                self._tick_vehicle(m, slot, t, wall)
            except Exception:
                self.log.exception("tick of %s failed", v)
        if m.active is False and not m.complete and any(s.started for s in m.slots.values()):
            m.complete = True
            lanes = {v: f"{len(s.mm.lanes_done)}/{s.mm.lanes_total}" for v, s in m.slots.items()}
            found = sum(1 for q in m.persons if q.verified)
            unverified = [q for q in m.persons if not q.verified]
            self.event(f"mission {m.mission_id!r} complete: coverage {m.coverage.fraction:.1%}, "
                       f"{found} person(s) found, lanes {lanes}"
                       + "".join(f", {v} lost" for v, s in m.slots.items() if s.lost)
                       + (f"; {len(unverified)} candidate(s) not verified by inspection: "
                          + ", ".join(f"ENU ({q.xy[0]:.1f}, {q.xy[1]:.1f}) best score "
                                      f"{q.best_score:.2f}" for q in unverified)
                          if unverified else ""))
        if wall - self._info_wall >= 1.0:   # health goes out once a second anyway
            self._info_wall = wall
            self.bus.info = {"mission_id": m.mission_id,
                             "coverage": round(m.coverage.fraction, 4),
                             "states": {v: self.display_state(s) for v, s in m.slots.items()}}

    def _drain_acks(self, m: Mission | None, t: float) -> None:
        while True:
            try:
                v, ack = self.acks.get_nowait()
            except queue.Empty:
                return
            slot = m.slots.get(v) if m is not None else None
            if slot is None:
                continue
            for seq in (slot.arm, slot.land, slot.rearm):
                if seq is not None:
                    seq.on_ack(ack.command_id, ack.accepted, ack.result, t)
            if not ack.accepted and ack.command_id.startswith("planner-"):
                self.log.info("%s: %s refused: %s", v, ack.command, ack.result)
                if ack.command == "camera_trigger":
                    self.event(f"{v}: camera trigger refused ({ack.result}): frames as the "
                               "autopilot's own trigger takes them", "warning")

    def _persons_due(self, t: float) -> list:
        """Reports to take now: all of them on a wall clock; in lockstep those whose stamp +
        detection_latency_s has come, in stamp order (the same tick whatever the machine)."""
        while True:
            try:
                v, p = self.persons_in.get_nowait()
            except queue.Empty:
                break
            if not self.lockstep:
                self.held_persons.append((-math.inf, v, p))
            else:
                self.held_persons.append((p.stamp + self.latency_s, v, p))
        due = sorted((h for h in self.held_persons if h[0] <= t + 1e-6),
                     key=lambda h: (h[0], h[1], h[2].person_id))
        self.held_persons = [h for h in self.held_persons if h[0] > t + 1e-6]
        return [(v, p) for _, v, p in due]

    def _drain_persons(self, m: Mission | None, t: float) -> None:
        for v, p in self._persons_due(t):
            slot = m.slots.get(v) if m is not None else None
            if slot is None or not all(math.isfinite(c) for c in p.world_pos[:2]):
                continue
            xy = np.asarray(p.world_pos[:2], float) + slot.offset
            r = m.spec.cfg.same_person_radius_m
            known = next((q for q in m.persons if np.linalg.norm(xy - q.xy) <= r), None)
            if known is not None:
                # the same person, already reported (by this or another vehicle); its update
                # (a closer look, the next lane) may verify a candidate
                known.best_score = max(known.best_score, float(p.score))
                if p.verified and not known.verified:
                    known.verified = True
                    self._found(m.slots.get(known.vehicle, slot), known.person_id or p.person_id,
                                known.xy, p, v)
                continue
            m.persons.append(ReportedPerson(xy, v, p.person_id, bool(p.verified), float(p.score)))
            if p.verified:
                self._found(slot, p.person_id, xy, p, v)
            else:
                self.event(f"candidate person {p.person_id or '?'} by {v} at ENU ({xy[0]:.1f}, "
                           f"{xy[1]:.1f}) m, best score {p.score:.2f}: inspecting to verify",
                           "info")
            if not slot.lost and slot.mm.state not in GROUND:
                slot.pending_persons.append(xy)

    def _found(self, slot: Slot, person_id: str, xy, p, v: str) -> None:
        slot.persons_found += 1
        where = f" ({p.lat:.6f}, {p.lon:.6f})" if math.isfinite(p.lat) else ""
        self.event(f"person {person_id or '?'} found by {v} at ENU ({xy[0]:.1f}, "
                   f"{xy[1]:.1f}) m{where}, {p.n_detections} detections in {p.n_frames} "
                   f"frames, score {p.score:.2f}", "alert")

    def _check_lost(self, m: Mission, slot: Slot, wall: float) -> None:
        v = slot.vehicle
        with self.lock:
            gone = self.gone_since.get(v)
            disc = self.disconnected_since.get(v)
            alive = any(x in self.alive[v] for x in self.s.vehicle_services)
        st = self._status(v)
        if alive:
            slot.seen_alive = True
        if st is not None and st.connected:
            slot.seen_connected = True
        if slot.lost:
            if alive and st is not None and st.connected and not slot.back_noted:
                slot.back_noted = True
                self._recover(slot, st)
            return
        if not slot.started or slot.finished:
            return
        # Disarmed under a flying mission (autopilot restarted, crash, pilot kill switch);
        # RTL and LAND excluded: the autopilot may land and disarm before the plan's clock.
        vs = self._state(v)
        flying = slot.arm is not None and slot.arm.ready and slot.mm.state in TAKERS \
            and not slot.failsafe_hold   # a failsafe landing is recovered, not lost
        if flying and vs is not None and not vs.armed and (st is None or not st.armed):
            slot.disarmed_since = slot.disarmed_since or wall
        else:
            slot.disarmed_since = None
        why = None
        if slot.seen_alive and not alive and gone is not None \
                and wall - gone > self.s.loss_timeout_wall_s:
            why = f"liveliness gone for {wall - gone:.1f} s"
        elif slot.seen_connected and disc is not None and \
                wall - disc > self.s.loss_timeout_wall_s:
            why = f"autopilot disconnected for {wall - disc:.1f} s"
        elif slot.disarmed_since is not None and \
                wall - slot.disarmed_since > self.s.loss_timeout_wall_s:
            why = f"disarmed in flight for {wall - slot.disarmed_since:.1f} s"
        if why is None or self._bus_outage(wall):
            return
        slot.lost = True
        slot.detail = f"lost: {why}"
        self.event(f"{v} lost ({why}) in {slot.mm.state.value}", "warning")
        self._drop_out(m, slot, "was lost")

    def _recover(self, slot: Slot, st: AutopilotStatusMsg) -> None:
        """A lost vehicle is back: its lanes went to others, so bring it home from where it
        is (its old reference is stale), or leave it if it is already on the ground."""
        v = slot.vehicle
        vs = self._state(v)
        if st.landed and not st.armed or vs is None:
            self.event(f"{v} is back, on the ground; it stays out of this mission", "warning")
            slot.finished = True
            return
        pos = np.array([vs.pos[0] + slot.offset[0], vs.pos[1] + slot.offset[1], vs.pos[2]])
        if slot.mm.return_from(pos, "back after being lost"):
            slot.lost = False
            slot.frozen_at = None  # the new return starts now, not after the lost time
            self.event(f"{v} is back; its lanes were reassigned: returning home", "warning")
        else:
            slot.finished = True

    def _drop_out(self, m: Mission, slot: Slot, why: str) -> None:
        """Hand this vehicle's unflown lanes to the vehicles still searching."""
        slot.dropped = True
        v = slot.vehicle
        orphan = slot.mm.remaining_search()
        if orphan is None:
            return
        n_orphan = len({ln for ln in orphan.lane_of_leg if ln >= 0} - slot.mm.lanes_done)
        takers = [u for u, s in m.slots.items() if u != v and not s.dropped and not s.lost
                  and s.started and not s.mm.aborted and
                  (s.mm.state in TAKERS or (s.mm.state == State.RTL and s.mm.search_rem is None))]
        if not takers or m.fleet_recalled:
            slot.mm.replace_search(None, f"{v} {why}")
            self.event(f"{v} {why} with {n_orphan} lane(s) unflown: no vehicle can take them",
                       "warning")
            return
        order = m.vehicles
        idx = {u: order.index(u) for u in [v, *takers]}
        searches, done, positions = {}, {}, {}
        for u in takers:
            su = m.slots[u]
            here = self._mission_pos(su)
            positions[idx[u]] = here[:2]
            searches[idx[u]] = su.mm.remaining_search() or SearchPath(
                su.plan.search.pattern, np.atleast_2d(here[:2]), [], su.plan.spacing_m)
            done[idx[u]] = set(su.mm.lanes_done)
        searches[idx[v]] = orphan
        done[idx[v]] = set(slot.mm.lanes_done)
        positions[idx[v]] = self._mission_pos(slot)[:2]
        new = reassign_lanes(searches, done, idx[v], positions, m.router)
        base = 1000 * (idx[v] + 1)
        orphan_ids = {ln for ln in orphan.lane_of_leg if ln >= 0}
        given = []
        for u in takers:
            path = new.get(idx[u])
            if path is None:
                continue
            taken = sorted(ln - base for ln in path.lane_of_leg if ln >= base and
                           (ln - base) in orphan_ids)
            if not taken:
                continue
            if m.slots[u].mm.replace_search(path, f"took over {v}'s lanes"):
                given.append(f"{u} takes {len(taken)} lane(s) {taken}")
        slot.mm.replace_search(None, f"{v} {why}")
        if given:
            self.publish_plans([u for u in takers])
            self.event(f"{v} {why}: its {n_orphan} unflown lane(s) reassigned: "
                       + "; ".join(given), "warning")
        else:
            self.event(f"{v} {why} with {n_orphan} lane(s) unflown: no vehicle could take them",
                       "warning")

    def _mission_pos(self, slot: Slot) -> np.ndarray:
        if slot.mm.last_ref is not None and slot.mm.state not in GROUND:
            return np.asarray(slot.mm.last_ref.pos, float)
        vs = self._state(slot.vehicle)
        if vs is not None:
            return np.array([vs.pos[0] + slot.offset[0], vs.pos[1] + slot.offset[1], vs.pos[2]])
        return np.array([*slot.plan.home_xy, 0.0])

    def _tick_vehicle(self, m: Mission, slot: Slot, t: float, wall: float) -> None:
        v, mm = slot.vehicle, slot.mm
        self._check_lost(m, slot, wall)
        if slot.lost or slot.finished or not slot.started:
            return
        vs_msg = self._state(v)
        st = self._status(v)
        # A stalled vehicle (state silent, or its tokens gone) stops its mission clock: lanes
        # are counted from the reference's time, and must not be while nobody flies them.
        age = self._state_age(v, t, wall)
        if mm.state not in GROUND and (age > self.s.state_stale_wall_s
                                       or not self._vehicle_alive(v)):
            if slot.frozen_at is None:
                slot.frozen_at = t
                self.log.info("%s stalled (state %.2f s old): mission clock stopped", v, age)
            return
        if slot.frozen_at is not None:
            mm.delay(t - slot.frozen_at)
            self.log.info("%s moving again after %.1f s sim", v, t - slot.frozen_at)
            slot.frozen_at = None
        connected = st is not None and st.connected
        armed = vs_msg.armed if vs_msg is not None else (st.armed if st else None)
        if st is not None:
            armed = st.armed if vs_msg is None else (vs_msg.armed or st.armed)
        if vs_msg is not None:
            off = slot.offset
            vs = VehicleState(t=t, pos=np.array([vs_msg.pos[0] + off[0], vs_msg.pos[1] + off[1],
                                                 vs_msg.pos[2]]),
                              vel=np.asarray(vs_msg.vel, float), q=np.asarray(vs_msg.q, float))
        else:
            vs = VehicleState(t=t, pos=np.array([*slot.plan.home_xy, 0.0]))
        inputs = MissionInputs(services_ready=self._services_ok(v))
        if st is not None and self.s.use_battery_reading and math.isfinite(st.battery_frac):
            inputs.battery_remaining_wh = float(st.battery_frac) * slot.plan.energy.usable_wh
        # PREFLIGHT: stream, OFFBOARD, arm (service_autopilot).
        if mm.state == State.PREFLIGHT and slot.arm is not None:
            req = slot.arm.step(t, wall, connected=connected,
                                services_ok=bool(inputs.services_ready),
                                mode=st.mode if st else "", armed=bool(armed))
            if req:
                self.send_autopilot(v, req)
            slot.detail = slot.arm.describe()
            if slot.arm.failed:
                mm.command("abort")
            inputs.autopilot_ready = slot.arm.ready
        # Autopilot left OFFBOARD under an airborne mission: hold. The pilot's or operator's
        # hold waits for resume; the failsafe's (setpoints stopped) resumes by itself once the
        # controller streams again (_recover_failsafe).
        mode = st.mode if st else slot.last_mode
        if mm.state not in GROUND and slot.arm is not None and slot.arm.ready and mode:
            if "OFFBOARD" in slot.last_mode.upper() and "OFFBOARD" not in mode.upper():
                by_failsafe = bool(st and st.failsafe)   # the autopilot's own flag
                if by_failsafe and mm.state not in (State.HOLD, State.LAND, State.RTL):
                    self.event(f"{v}: autopilot left OFFBOARD (now {mode}, failsafe "
                               f"{st.failsafe}); "
                               "holding until the controller streams again", "warning")
                    mm.command("pause")
                    slot.failsafe_hold = True
                else:
                    self.event(f"{v}: autopilot left OFFBOARD (now {mode}"
                               f"{', failsafe ' + st.failsafe if st and st.failsafe else ''}); "
                               "the mission holds until resumed", "warning")
                    if mm.state not in (State.HOLD, State.LAND, State.RTL):
                        mm.command("pause")
        if mode:
            slot.last_mode = mode
        if slot.failsafe_hold:
            self._recover_failsafe(slot, st, vs_msg, t, wall, bool(armed), connected,
                                   bool(inputs.services_ready))
        if slot.pending_persons and mm.state == State.SEARCH:
            inputs.person_xy = tuple(slot.pending_persons.pop(0))
        out = mm.tick(t, vs, inputs)
        for a, b, reason in out.transitions:
            self.event(f"{v}: {a.value} -> {b.value} ({reason})",
                       "warning" if b == State.RTL and "energy" in reason else "info")
            if b in (State.TAKEOFF,):
                slot.detail = ""
        if slot.arm is not None and slot.arm.notes:
            for note in slot.arm.notes:
                self.event(f"{v}: {note}", "error" if slot.arm.failed else "info")
            slot.arm.notes.clear()
        for rep in out.reports:
            self.event(f"{v}: person at ENU ({rep['person_xy'][0]:.1f}, {rep['person_xy'][1]:.1f})"
                       f" m inspected from {rep['altitude_m']:.1f} m", "alert")
        # Reference out (vehicle frame).
        off = slot.offset
        if out.reference is not None:
            r = out.reference
            self._publish_ref(v, [r.pos[0] - off[0], r.pos[1] - off[1], r.pos[2]], r.vel, r.acc,
                              r.yaw, r.yaw_rate, "hold" if mm.state == State.HOLD else "track", t)
        elif (mm.state == State.PREFLIGHT and slot.arm is not None and slot.arm.streaming) or \
                (mm.state == State.DONE and not (slot.land and slot.land.disarmed)):
            p = vs_msg.pos if vs_msg is not None else [*(slot.plan.home_xy - off), 0.0]
            yaw = quat_to_yaw(vs_msg.q) if vs_msg is not None else 0.0
            self._publish_ref(v, [p[0], p[1], min(p[2], 0.0) if mm.state == State.DONE else p[2]],
                              [0.0] * 3, [0.0] * 3, yaw, 0.0, "idle", t)
        # The camera trigger the mission state wants, and fleet coverage from its shots.
        self._camera(slot, out.camera)
        if out.shot:
            m.coverage.add_pose(vs.pos, vs.q)
        # Landing finished: PX4 land + disarm.
        if mm.state == State.DONE:
            if slot.land is None:
                slot.land = LandSequence(v, self.s, t)
            req = slot.land.step(t, wall, armed=armed)
            if req:
                self.send_autopilot(v, req)
            if slot.land.disarmed:
                slot.finished = True
                slot.detail = "landed and disarmed"
                self.event(f"{v}: landed and disarmed; mission done for this vehicle")
            elif slot.land.failed:
                slot.detail = "landed, disarm refused"
        elif mm.state == State.IDLE:
            slot.finished = True  # preflight failed / aborted / timed out
        # Returned early (energy, operator rtl/land/abort of this vehicle, preflight failure)
        # with lanes left: the others take them.
        if not slot.dropped and not m.fleet_recalled and \
                (mm.state in (State.RTL, State.LAND, State.DONE, State.IDLE)) and \
                mm.remaining_search() is not None:
            self._drop_out(m, slot, f"ended its search early ({mm.state.value})")

    def _controller_streaming(self, v: str, st: AutopilotStatusMsg | None) -> bool:
        """The controller's token is up and the gateway is sending its setpoints."""
        with self.lock:
            up = "controller" in self.alive[v]
        return up and st is not None and st.connected and st.setpoint_hz > 0.0

    def _recover_failsafe(self, slot: Slot, st, vs_msg, t: float, wall: float, armed: bool,
                          connected: bool, services_ok: bool) -> None:
        """After the autopilot's offboard-loss failsafe: once the controller streams again, back
        to OFFBOARD (re-arm first if the failsafe landed and disarmed) and resume the search."""
        v, mm = slot.vehicle, slot.mm
        if mm.state != State.HOLD:        # the operator took over (rtl, land, resume)
            slot.failsafe_hold, slot.rearm = False, None
            return
        if slot.rearm is None and not armed and st is not None and st.landed:
            # Landed and disarmed by the failsafe: hold on the ground, take off again later.
            if vs_msg is not None:
                mm.hold_at([vs_msg.pos[0] + slot.offset[0], vs_msg.pos[1] + slot.offset[1],
                            vs_msg.pos[2]])
            slot.rearm = ArmSequence(v, self.s)
            self.event(f"{v}: landed and disarmed by the failsafe; re-arming when the "
                       "controller streams again", "warning")
        if slot.rearm is not None:
            req = slot.rearm.step(t, wall, connected=connected, services_ok=services_ok,
                                  mode=st.mode if st else "", armed=armed)
            if req:
                self.send_autopilot(v, req)
            slot.detail = "failsafe recovery: " + slot.rearm.describe()
            if slot.rearm.failed:
                self.event(f"{v}: re-arming after the failsafe failed ({slot.rearm.failure}); "
                           "the mission holds until resumed", "error")
                slot.failsafe_hold, slot.rearm = False, None
                return
            if not slot.rearm.ready:
                return
        elif not self._controller_streaming(v, st):
            return
        elif "OFFBOARD" not in (st.mode or "").upper():
            if wall >= slot.offboard_retry_wall:
                from services.planner.service_autopilot import new_command_id
                slot.offboard_retry_wall = wall + self.s.command_retry_min_wall_s
                self.send_autopilot(v, Request("offboard", new_command_id(v, "offboard")))
            return
        if vs_msg is not None:   # resume from where the failsafe left it (held, descended)
            mm.hold_at([vs_msg.pos[0] + slot.offset[0], vs_msg.pos[1] + slot.offset[1],
                        vs_msg.pos[2]])
        res = mm.command("resume")
        slot.failsafe_hold, slot.rearm = False, None
        slot.detail = ""
        self.event(f"{v}: controller streaming again, autopilot in OFFBOARD: "
                   f"{res.reason}", "info" if res.accepted else "warning")

    def _publish_ref(self, v, pos, vel, acc, yaw, yaw_rate, mode, t) -> None:
        self.bus.publish("reference", ReferenceMsg(
            stamp=t, pos=[float(x) for x in pos], vel=[float(x) for x in vel],
            acc=[float(x) for x in acc], yaw=float(yaw), yaw_rate=float(yaw_rate), mode=mode),
            vehicle=v)

    # ------------------------------------------------------------------ status
    def display_state(self, slot: Slot) -> str:
        if slot.lost:
            return "LOST"
        if slot.mm.state == State.DONE and not slot.finished:
            return State.LAND.value  # touched down, not yet disarmed
        if slot.finished and slot.dropped and slot.mm.state not in (State.IDLE, State.DONE):
            return State.DONE.value  # back on the ground after being lost
        return slot.mm.state.value

    def publish_status(self) -> None:
        m = self.mission
        t = self.ctx.clock.now()
        if m is None:
            for v in self.run_vehicles:
                self.bus.publish("mission/status", MissionStatusMsg(
                    stamp=t, state=State.IDLE.value, detail="no mission loaded"), vehicle=v)
            return
        for v, slot in m.slots.items():
            p = slot.mm.progress()
            detail = slot.detail
            if slot.dropped and not slot.lost:
                detail = (detail + "; " if detail else "") + "lanes handed over"
            self.bus.publish("mission/status", MissionStatusMsg(
                stamp=t, mission_id=m.mission_id, state=self.display_state(slot),
                lanes_done=p.lanes_done, lanes_total=p.lanes_total,
                coverage=float(m.coverage.fraction), time_left_s=float(p.time_left_s),
                energy_left_wh=float(p.energy_left_wh), persons_found=slot.persons_found,
                detail=detail), vehicle=v)

    # ------------------------------------------------------------------ loop
    def _drain_commands(self) -> None:
        while True:
            try:
                cmd = self.commands.get_nowait()
            except queue.Empty:
                return
            self.handle_command(cmd)

    def run(self) -> None:
        try:
            if self.ctx.clock.lockstep:
                self._run_lockstep()
            else:
                self._run_wall()
        finally:
            try:
                self._live_sub.undeclare()
            except Exception:
                pass

    def _run_wall(self) -> None:
        speed = self.ctx.clock.speed
        tick_dt = max(1.0 / (self.s.tick_hz * speed), 1.0 / self.s.max_tick_wall_hz)
        status_dt = max(1.0 / (self.s.status_hz * speed), 1.0 / self.s.max_status_wall_hz)
        next_status = time.monotonic()
        self.log.info("planner up: vehicles %s, tick every %.1f ms wall (%.1f Hz sim)",
                      ", ".join(self.run_vehicles), tick_dt * 1e3, 1.0 / (tick_dt * speed))
        while not self.ctx.stopping.is_set():
            t0 = time.monotonic()
            self._drain_commands()
            self.tick()
            if t0 >= next_status:
                self.publish_status()
                next_status = t0 + status_dt
            self.ctx.stopping.wait(max(0.0, tick_dt - (time.monotonic() - t0)))

    def _run_lockstep(self) -> None:
        """A tick at every 1/tick_hz of sim time, reported on `lockstep/ack` for each vehicle:
        the sim does not move past a tick time before this planner has done it, nor while a
        command it sent is unanswered (so it takes effect at the tick it was sent)."""
        clock = self.ctx.clock
        dt = 1.0 / self.s.tick_hz
        acks = {v: self.bus.publisher("lockstep/ack", v) for v in self.run_vehicles}
        status_dt = 1.0 / self.s.status_hz
        k_next = math.ceil(clock.now() / dt - 1e-6)       # tick k at sim time k * dt
        t_next = k_next * dt
        next_status = t_next
        last_ack = -math.inf
        t_done = -math.inf
        self.log.info("planner up: vehicles %s, lockstep ticks every %.0f ms sim",
                      ", ".join(self.run_vehicles), dt * 1e3)

        def ack(t: float) -> None:
            nonlocal last_ack
            with self.lock:
                # unanswered for this long (the gateway busy with another command, say): time
                # must not stand for it any longer
                stale = [c for c, w in self.pending_cmds.items()
                         if time.monotonic() - w > PENDING_HOLD_WALL_S]
                for c in stale:
                    del self.pending_cmds[c]
                pending = len(self.pending_cmds)
            for pub in acks.values():
                pub.put(LockstepAckMsg(service="planner", period_s=dt, pending=pending),
                        stamp=t)
            last_ack = time.monotonic()

        while not self.ctx.stopping.is_set():
            if not clock.wait_until(t_next - 1e-9, self.ctx.stopping, 0.02):
                self._drain_commands()    # commands are taken while time stands still too
                self._watch_bus(time.monotonic())   # (time stands when the bus is down)
                changed = self.pending_changed.is_set()
                self.pending_changed.clear()
                if t_done > -math.inf and (changed or time.monotonic() - last_ack > 0.2):
                    ack(t_done)           # an answered command, or a lost ack: say so again
                continue
            self._drain_commands()
            self._await_states(t_next)
            self.tick(t_next)
            if t_next >= next_status - 1e-9:
                self.publish_status()
                next_status = t_next + status_dt
            t_done = t_next
            self.pending_changed.clear()
            ack(t_done)
            # the clock cannot pass an unacknowledged tick, but it may have started ahead of us
            k_next = max(k_next + 1, math.ceil(clock.now() / dt - 1e-6))
            t_next = k_next * dt


def _vehicle_of(key: str) -> str:
    parts = key.split("/")
    return parts[1] if len(parts) > 1 else ""


def run(ctx: ServiceContext) -> None:
    PlannerService(ctx).run()
