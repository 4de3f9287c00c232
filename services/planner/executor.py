"""The mission executor: one vehicle's mission, flown on board, as a pure core.

    order(cmd, t, view)   -> Actions  (assign / start / pause / resume / abort / rtl / land /
                                       review / take_lanes / handed_over, from the coordinator;
                                       each answered by exactly one OrderAck, idempotent by
                                       command_id)
    tick(t, TickInputs)   -> Actions  (one MissionManager tick, and what sequences it: arming,
                                       landing, loss of its own autopilot, failsafe recovery,
                                       inspections of its own finds, the lost-ground-link policy)
    status(t)             -> its MissionStatusMsg (lanes flown by id, the covered cells, the
                                       lanes it gives up for the coordinator to hand out)
    snapshot() / restore(snap, t, view): its state, saved so that a restarted executor takes
                                       over a flight in progress

Nothing here needs the ground: the plan is derived on board from the assignment (the mission
definition, the fleet and each vehicle's start: the same code the coordinator plans with), the
50 Hz reference never leaves the vehicle, and with the ground link lost the vehicle flies on
under the mission's lost-link policy (PX4's COM_DL_LOSS_T / NAV_DLL_ACT: continue, rtl, hold).

Times: `t` is sim time; `TickInputs.wall` and the view's *_since are the adapter's monotonic
wall clock (loss timeouts, command retries, the ground link).

Frames: a mission is planned in ENU around its own home; `offset` takes the vehicle's
world-frame (bus) position into the mission frame (mission = world + offset, x and y).
"""
from __future__ import annotations

import collections
import hashlib
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from services.common.flight import VehicleState
from services.common.frames import quat_to_yaw
from services.common.messages import (CommandAckMsg, ConfirmedPersonMsg, MissionCommandMsg,
                                      MissionPlanMsg, MissionStatusMsg, ReferenceMsg)
from services.planner.actions import (Actions, AutopilotRequest, EventOut, NO_VIEW, OrderAck,
                                      PlanOut, ReferenceOut, TickInputs, VehicleView)
from services.planner.autopilot import ArmSequence, LandSequence, Request, new_command_id
from services.planner.coverage import CoverageGrid
from services.shared.planning.fleet import join_paths
from services.planner.mission import COMMANDS, GROUND, MissionInputs, MissionManager, State
from services.shared.planning.mission_plans import (ParsedMission, geodetic_offset, parse_mission,
                                              plan_vehicles)
from services.shared.planning.areas import GeoPoint
from services.shared.planning.camera import Camera
from services.shared.planning.config import PlannerConfig
from services.shared.planning.patterns import NoFlyRouter, SearchPath

ORDERS = ("assign", "start", "review", "take_lanes", "handed_over", *COMMANDS)
ALIASES = {"hold": "pause", "load": "assign"}
# States in which a vehicle can take over another's lanes.
TAKERS = {State.TAKEOFF, State.TRANSIT, State.SEARCH, State.RESUME, State.INSPECT, State.HOLD}
ANSWERS_KEPT = 512        # order ids remembered for idempotency
# sim s between two reports of the covered cells: sent whether or not they changed, so that
# cells whose status was lost on the ground link (an outage) reach the ground with a later one
CELLS_EVERY_S = 4.0


@dataclass
class ReportedPerson:
    xy: np.ndarray            # ENU, mission frame
    person_id: str
    verified: bool
    best_score: float
    verdict: str = "unreviewed"   # the operator's: confirmed | rejected | unreviewed

    @property
    def found(self) -> bool:
        """Verified by inspection or confirmed by the operator, and not rejected by them."""
        return self.verdict == "confirmed" or (self.verified and self.verdict != "rejected")


@dataclass
class Flight:
    """The vehicle's part of the current mission."""
    mission_id: str
    spec: ParsedMission
    args: dict                              # the assignment it was made from
    mm: MissionManager
    offset: np.ndarray                      # mission frame = vehicle frame + offset (x, y)
    coverage: CoverageGrid                  # the whole mission area, from this vehicle's shots
    router: NoFlyRouter
    arm: ArmSequence | None = None
    land: LandSequence | None = None
    started: bool = False
    finished: bool = False
    dropped: bool = False                   # its unflown lanes were given up
    lost: bool = False                      # its own autopilot / vehicle services are gone
    fleet_recalled: bool = False            # a fleet-wide rtl/abort/land: nothing handed over
    seen_alive: bool = False
    seen_connected: bool = False
    back_noted: bool = False
    pending_persons: list = field(default_factory=list)
    persons: list[ReportedPerson] = field(default_factory=list)
    persons_found: int = 0
    last_mode: str = ""
    frozen_at: float | None = None          # sim time its mission clock stopped (stalled)
    disarmed_since: float | None = None     # wall time it was seen disarmed in flight
    failsafe_hold: bool = False             # held because the autopilot's failsafe took over
    rearm: ArmSequence | None = None        # re-arming after a failsafe landing
    offboard_retry_wall: float = -math.inf  # next OFFBOARD request after a failsafe
    camera_sent: tuple | None = None        # the camera trigger last commanded
    camera_refused: bool = False
    land_reported: bool = False
    handover: dict = field(default_factory=dict)   # the search given up (SearchPath.to_dict)
    handover_seq: int = 0
    detail: str = ""

    @property
    def fleet(self) -> list[str]:
        return list(self.args.get("fleet") or [])

    @property
    def active(self) -> bool:
        return self.started and not self.finished and not self.lost


class GroundLink:
    """The ground link as the executor sees it (the coordinator's heartbeat heard lately), and
    the mission's policy once it has been lost for `after_s`: fired once per outage."""

    def __init__(self):
        self.was_up = False
        self.lost_since: float | None = None
        self.fired = False

    def update(self, up: bool | None, wall: float) -> tuple[str, float] | None:
        """('lost', 0) | ('back', outage s) | ('policy', outage s) | None."""
        if up is None:
            return None
        if up:
            self.was_up = True
            if self.lost_since is not None:
                dt, self.lost_since, self.fired = wall - self.lost_since, None, False
                return "back", dt
            return None
        if not self.was_up:
            return None
        if self.lost_since is None:
            self.lost_since = wall
            return "lost", 0.0
        return "policy", wall - self.lost_since


class BusLinkWatch:
    """The executor's own bus link (its router killed or restarted: no router, no peer). While
    it is down every token and status of its vehicle is gone at once, which says nothing about
    the vehicle: it is not lost then, nor for `grace_s` after the link is back (each client
    reconnects on its own retry schedule); the autopilot's failsafe keeps it safe meanwhile,
    and the failsafe recovery takes it back to the search."""

    def __init__(self, grace_s: float, log: logging.Logger | None = None):
        self.grace_s = grace_s
        self.log = log or logging.getLogger(__name__)
        self.seen_up = False
        self.down_since: float | None = None
        self.back_at = -math.inf

    def update(self, up: bool, wall: float) -> None:
        if up:
            if self.down_since is not None:
                self.log.warning("bus link back after %.1f s: the vehicle has %.0f s to "
                                 "reconnect", wall - self.down_since, self.grace_s)
                self.back_at = wall
                self.down_since = None
            self.seen_up = True
        elif self.seen_up and self.down_since is None:
            self.down_since = wall
            self.log.warning("bus link lost (no router, no peer): the vehicle is not lost "
                             "until it is back")

    def outage(self, wall: float) -> bool:
        """Down, or back less than the grace ago."""
        return self.down_since is not None or wall - self.back_at < self.grace_s


def plan_digest(path) -> str:
    """A short digest of a plan's path (mm), echoed in the assignment's ack so that the
    coordinator sees the vehicle derived the same plan it did."""
    q = np.round(np.asarray(path, float) * 1000.0).astype(np.int64)
    return hashlib.sha256(q.tobytes()).hexdigest()[:12]


def assignment_starts(args: dict) -> dict[str, np.ndarray]:
    out = {}
    for v, xy in (args.get("starts") or {}).items():
        if isinstance(xy, (list, tuple)) and len(xy) >= 2:
            out[str(v)] = np.asarray(xy[:2], float)
    return out


class VehicleExecutor:
    def __init__(self, cfg: PlannerConfig, world_origin: GeoPoint, vehicle: str, *,
                 lockstep: bool = False, log: logging.Logger | None = None):
        self.cfg = cfg
        self.s = cfg.service
        self.world_origin = world_origin
        self.vehicle = vehicle
        self.lockstep = lockstep
        self.log = log or logging.getLogger(__name__)
        self.flight: Flight | None = None
        self.link = GroundLink()
        self.answers: collections.OrderedDict[str, CommandAckMsg] = collections.OrderedDict()
        self._out = Actions()
        self._view: VehicleView = NO_VIEW
        self._t = 0.0
        self._cells_t = -math.inf
        self._cells_poses = -1
        self._bus_outage = False

    # ------------------------------------------------------------------ plumbing
    def _begin(self, view: VehicleView | None) -> Actions:
        self._out = Actions()
        self._view = view or NO_VIEW
        return self._out

    def _alive(self) -> bool:
        return any(x in self._view.services for x in self.s.vehicle_services)

    def _services_ok(self) -> bool:
        up = self._view.services
        return self._alive() and all(x in up for x in self.s.required_services)

    def _controller_streaming(self, st) -> bool:
        return "controller" in self._view.services and st is not None and st.connected \
            and st.setpoint_hz > 0.0

    def event(self, text: str, level: str = "info") -> None:
        self._out.items.append(EventOut(f"{self.vehicle}: {text}", level))

    def request(self, req: Request) -> None:
        self._out.items.append(AutopilotRequest(self.vehicle, req))

    def _camera(self, f: Flight, mode: tuple[str, float]) -> None:
        """Command the autopilot's camera trigger when the mission wants another one."""
        if mode == f.camera_sent:
            return
        f.camera_sent = mode
        params = (mode[1], 0.0) if mode[0] == "distance" else \
            (0.0, mode[1]) if mode[0] == "interval" else (0.0, 0.0)
        self.request(Request("camera_trigger", new_command_id(self.vehicle, "camera"), params))

    # ------------------------------------------------------------------ orders
    def order(self, cmd: MissionCommandMsg, t: float, view: VehicleView | None = None) -> Actions:
        """Carry out one order; its answer is one OrderAck with its command_id. An order seen
        before (the coordinator resends until it hears the ack) is answered again, not redone."""
        out = self._begin(view)
        self._t = t
        name = ALIASES.get(cmd.command.strip().lower(), cmd.command.strip().lower())
        cid = cmd.command_id
        if cid and cid in self.answers:
            out.items.append(OrderAck(self.vehicle, self.answers[cid]))
            return out
        try:
            if name not in ORDERS:
                raise ValueError(f"unknown order {cmd.command!r} (one of {', '.join(ORDERS)})")
            if self._taken_already(name, cmd):
                text = f"{name} of mission {cmd.mission_id!r} again: already taken"
            elif name == "assign":
                text = self.assign(cmd)
            elif name == "start":
                text = self.start(cmd)
            elif name == "review":
                text = self.review(cmd)
            elif name == "take_lanes":
                text = self.take_lanes(cmd)
            elif name == "handed_over":
                text = self.handed_over(cmd)
            else:
                text = self.flight_command(name, cmd)
            ok = True
        except ValueError as exc:
            text, ok = f"{cmd.command or '(empty)'} refused: {exc}", False
        except Exception as exc:  # an executor bug must not take the service down
            self.log.exception("order %s failed", name)
            text, ok = f"{name} refused: internal error ({exc.__class__.__name__}: {exc})", False
        ack = CommandAckMsg(stamp=t, command_id=cid, command=name, accepted=ok, result=text)
        if cid:
            self.answers[cid] = ack
            while len(self.answers) > ANSWERS_KEPT:
                self.answers.popitem(last=False)
        out.items.append(OrderAck(self.vehicle, ack))
        return out

    def _taken_already(self, name: str, cmd: MissionCommandMsg) -> bool:
        """The same assignment (or start) of the current mission again under a new id (the
        ground resent it): idempotent."""
        f = self.flight
        return (name in ("assign", "start") and f is not None and bool(cmd.args)
                and cmd.mission_id == f.mission_id and cmd.args == f.args
                and (f.active if name == "start" else not f.active))

    def assign(self, cmd: MissionCommandMsg, starting: bool = False) -> str:
        f = self.flight
        if f is not None and f.active:
            raise ValueError(f"mission {f.mission_id!r} is running ({f.mm.state.value}); "
                             "abort it first")
        a = cmd.args or {}
        if not isinstance(a.get("mission"), dict):
            raise ValueError("an assignment needs the mission definition in args.mission")
        fleet = [str(v) for v in (a.get("fleet") or [self.vehicle])]
        if self.vehicle not in fleet:
            raise ValueError(f"{self.vehicle} is not in the assignment's fleet {fleet}")
        if not cmd.mission_id:
            raise ValueError("an assignment needs a mission_id")
        spec = parse_mission(a["mission"], self.cfg, fallback_home=self.world_origin)
        offset = geodetic_offset(self.world_origin, spec.area.home)
        starts = assignment_starts(a)
        if self.vehicle not in starts and self._view.state is not None:
            starts[self.vehicle] = np.asarray(self._view.state.pos[:2], float) + offset
        plan = plan_vehicles(spec, fleet, starts)[self.vehicle]
        grid = CoverageGrid(spec.area.region, Camera.from_settings(spec.cfg.camera),
                            spec.cfg.max_gsd_cm, max(spec.cfg.coverage_cell_m, 0.5))
        router = NoFlyRouter(spec.area.no_fly_zones, spec.cfg.no_fly_margin_m)
        self.flight = Flight(cmd.mission_id, spec, dict(a), MissionManager(plan), offset, grid,
                             router)
        self._cells_poses = -1
        self._plan()
        return (f"mission {cmd.mission_id!r} {'planned' if starting else 'loaded'}: "
                f"{plan.search.lane_count} lanes, {plan.altitude_m:g} m, "
                f"{plan.energy_wh:.1f} Wh, plan {plan_digest(plan.points)}")

    def start(self, cmd: MissionCommandMsg) -> str:
        head = ""
        if cmd.args:
            head = self.assign(cmd, starting=True) + "; "
        f = self.flight
        if f is None:
            raise ValueError("no mission assigned: start needs the assignment in args")
        if cmd.mission_id and cmd.mission_id != f.mission_id:
            raise ValueError(f"mission {cmd.mission_id!r} is not assigned ({f.mission_id!r})")
        if f.active:
            raise ValueError(f"mission {f.mission_id!r} is already running")
        if f.started:   # finished: fly it again, planned from where the vehicle stands now
            args = dict(f.args)
            args.pop("starts", None)
            self.assign(MissionCommandMsg(mission_id=f.mission_id, args=args), starting=True)
            f = self.flight
        res = f.mm.command("start")
        if not res.accepted:
            raise ValueError(res.reason)
        f.started = True
        f.arm = ArmSequence(self.vehicle, self.s, self.s.start_grid_s if self.lockstep else 0.0)
        return head + f"mission {f.mission_id!r} started: {res.reason}"

    def flight_command(self, name: str, cmd: MissionCommandMsg) -> str:
        f = self._current(cmd, name)
        if f.lost:
            raise ValueError("lost")
        res = f.mm.command(name)
        if not res.accepted:
            raise ValueError(res.reason)
        if (cmd.args or {}).get("fleet_wide") and name in ("rtl", "abort", "land"):
            f.fleet_recalled = True
        elif (cmd.args or {}).get("fleet_wide") and name == "resume":
            f.fleet_recalled = False
        self._after_operator_command(f, name)
        return res.reason

    def _current(self, cmd: MissionCommandMsg, what: str) -> Flight:
        f = self.flight
        if f is None:
            raise ValueError(f"no mission assigned: nothing to {what}")
        if cmd.mission_id and cmd.mission_id != f.mission_id:
            raise ValueError(f"mission {cmd.mission_id!r} is not the current one "
                             f"({f.mission_id!r})")
        return f

    def _after_operator_command(self, f: Flight, name: str) -> None:
        """The operator resumed an airborne vehicle that the pilot, a failsafe or the gateway
        took out of OFFBOARD: ask for OFFBOARD again, only now, on the operator's word."""
        if name != "resume" or f.mm.state in GROUND or f.arm is None or not f.arm.ready:
            return
        st = self._view.status
        if st is not None and st.mode and "OFFBOARD" not in st.mode.upper():
            self.request(Request("offboard", new_command_id(self.vehicle, "offboard")))

    def review(self, cmd: MissionCommandMsg) -> str:
        """The operator's verdict on a person this vehicle reported: a rejected candidate is
        not inspected (again); a confirmed one counts as found and is inspected if not yet."""
        f = self._current(cmd, "review")
        a = cmd.args or {}
        verdict = str(a.get("verdict", ""))
        if verdict not in ("confirmed", "rejected", "unreviewed"):
            raise ValueError(f"review verdict must be confirmed, rejected or unreviewed, not "
                             f"{verdict!r}")
        pid = str(a.get("person_id", ""))
        pos = a.get("world_pos")
        xy = None
        if isinstance(pos, (list, tuple)) and len(pos) >= 2 and all(
                isinstance(c, (int, float)) and math.isfinite(c) for c in pos[:2]):
            xy = np.asarray(pos[:2], float) + f.offset
        r = f.spec.cfg.same_person_radius_m
        person = next((q for q in f.persons if q.person_id == pid), None)
        if person is None and xy is not None:
            person = next((q for q in f.persons if np.linalg.norm(xy - q.xy) <= r), None)
        if person is None:
            if xy is None:
                raise ValueError(f"no reported person {pid!r} and no usable world_pos")
            person = ReportedPerson(xy, pid, False, 0.0)
            f.persons.append(person)
        was_found = person.found
        person.verdict = verdict
        near = lambda q: np.linalg.norm(np.asarray(q, float) - person.xy) <= r  # noqa: E731
        if verdict == "rejected":
            f.pending_persons = [q for q in f.pending_persons if not near(q)]
        elif verdict == "confirmed":
            looked = any(near(q) for q in f.mm.persons)
            queued = any(near(q) for q in f.pending_persons)
            if not looked and not queued and not f.lost and f.mm.state not in GROUND:
                f.pending_persons.append(person.xy.copy())
        if person.found and not was_found:
            f.persons_found += 1
            self.event(f"person {person.person_id or '?'} at ENU ({person.xy[0]:.1f}, "
                       f"{person.xy[1]:.1f}) m confirmed by {cmd.issued_by or 'the operator'}",
                       "alert")
        return (f"person {self.vehicle}/{pid} {verdict} by {cmd.issued_by or 'the operator'}"
                + (": not inspected again" if verdict == "rejected" else ""))

    def take_lanes(self, cmd: MissionCommandMsg) -> str:
        """Another vehicle's unflown lanes, flown after this vehicle's own (joined by a route
        around the no-fly zones)."""
        f = self._current(cmd, "take lanes")
        a = cmd.args or {}
        piece = SearchPath.from_dict(a.get("search") or {})
        own = f.mm.remaining_search()
        path = piece if own is None else join_paths(own, piece, f.router)
        lanes = sorted({ln for ln in piece.lane_of_leg if ln >= 0})
        if not f.mm.replace_search(path, f"took over {a.get('from', '?')}'s lanes"):
            raise ValueError(f"cannot take lanes in {f.mm.state.value}")
        self._plan()
        return f"takes {len(lanes)} lane(s) of {a.get('from', '?')}"

    def handed_over(self, cmd: MissionCommandMsg) -> str:
        """The coordinator gave this vehicle's lanes to others while it was silent: fly home
        from where it is (the others fly them)."""
        f = self._current(cmd, "hand over")
        f.dropped = True
        if f.mm.state in GROUND or f.mm.state == State.LAND:
            return "on the ground or landing: nothing to do"
        pos = self._mission_pos(f)
        if f.mm.return_from(pos, "lanes handed over while the ground link was lost"):
            self._plan()
            return "its lanes went to others: returning home"
        return "nothing to do"

    # ------------------------------------------------------------------ plans
    def plan_message(self, t: float) -> PlanOut | None:
        """The vehicle's mission/plan in its world frame (the flown trajectory once airborne:
        with inspections and taken-over lanes)."""
        f = self.flight
        if f is None:
            return None
        p = f.mm.plan
        pts = f.mm.traj.points if (f.mm.traj is not None and f.mm.state not in GROUND) \
            else p.points
        ox, oy = (float(c) for c in f.offset)
        home = self.world_origin
        return PlanOut(self.vehicle, MissionPlanMsg(
            stamp=t, mission_id=f.mission_id, altitude_m=p.altitude_m,
            spacing_m=p.spacing_m, speed_mps=p.config.limits.search_speed_mps,
            trigger_distance_m=p.trigger_distance_m,
            path=[[float(q[0]) - ox, float(q[1]) - oy, float(q[2])] for q in np.asarray(pts)],
            area=[[float(x) - ox, float(y) - oy] for x, y in p.area.polygon.exterior.coords],
            no_fly=[[[float(x) - ox, float(y) - oy] for x, y in z.exterior.coords]
                    for z in p.area.no_fly_zones],
            home_lat=home.lat, home_lon=home.lon, lanes=f.mm.lanes_total))

    def _plan(self) -> None:
        msg = self.plan_message(self._t)
        if msg is not None:
            self._out.items.append(msg)

    # ------------------------------------------------------------------ tick
    def tick(self, t: float, inputs: TickInputs) -> Actions:
        out = self._begin(inputs.view)
        self._t = t
        f = self.flight
        self._take_acks(f, inputs.acks)
        self._take_persons(f, inputs.persons)
        self._bus_outage = inputs.bus_outage
        self._ground_link(f, inputs.ground_link_up, inputs.wall)
        if f is not None:
            try:
                self._tick_flight(f, t, inputs.wall)
            except Exception:
                self.log.exception("tick of %s failed", self.vehicle)
        return out

    def _ground_link(self, f: Flight | None, up: bool | None, wall: float) -> None:
        change = self.link.update(up, wall)
        if change is None:
            return
        what, dt = change
        if what == "back":
            self.event(f"ground link back after {dt:.0f} s")
            return
        flying = f is not None and f.active and f.mm.state not in GROUND
        ll = f.spec.spec.lost_link_policy() if f is not None else None
        action, after_s = ll if ll else (self.s.lost_link_action, self.s.lost_link_after_s)
        if what == "lost":
            self.event(f"ground link lost: {action}"
                       + (f" after {after_s:g} s" if action != "continue" else
                          " the search on board, home at its end"), "warning")
            return
        if self.link.fired or dt < after_s or not flying:
            return
        self.link.fired = True
        if action == "continue":
            return
        res = f.mm.command("rtl" if action == "rtl" else "pause")
        f.fleet_recalled = True     # nothing is handed over: the ground cannot hand it out
        self.event(f"ground link lost for {dt:.0f} s: {action} ({res.reason})", "warning")

    def _take_acks(self, f: Flight | None, acks: list[CommandAckMsg]) -> None:
        if f is None:
            return
        for ack in acks:
            for seq in (f.arm, f.land, f.rearm):
                if seq is not None:
                    seq.on_ack(ack.command_id, ack.accepted, ack.result, self._t)
            if not ack.accepted and ack.command_id.startswith("executor-"):
                self.log.info("%s refused: %s", ack.command, ack.result)
                if ack.command == "camera_trigger" and not f.camera_refused:
                    # once, not per mission state: PX4 SITL has no camera and never answers,
                    # while the stack's own camera still follows the command on the bus
                    f.camera_refused = True
                    self.event(f"camera trigger refused by the autopilot ({ack.result}): its "
                               "own trigger takes its frames (further refusals in this mission "
                               "not reported)", "warning")

    def _take_persons(self, f: Flight | None, persons: list[ConfirmedPersonMsg]) -> None:
        for p in persons:
            if f is None or not all(math.isfinite(c) for c in p.world_pos[:2]):
                continue
            xy = np.asarray(p.world_pos[:2], float) + f.offset
            r = f.spec.cfg.same_person_radius_m
            known = next((q for q in f.persons if np.linalg.norm(xy - q.xy) <= r), None)
            if known is not None:
                # the same person again (a closer look, the next lane) may verify a candidate
                known.best_score = max(known.best_score, float(p.score))
                if p.verified and not known.verified:
                    known.verified = True
                    if known.verdict == "unreviewed":
                        self._found(f, known.person_id or p.person_id, known.xy, p)
                continue
            f.persons.append(ReportedPerson(xy, p.person_id, bool(p.verified), float(p.score)))
            if p.verified:
                self._found(f, p.person_id, xy, p)
            else:
                self.event(f"candidate person {p.person_id or '?'} at ENU ({xy[0]:.1f}, "
                           f"{xy[1]:.1f}) m, best score {p.score:.2f}: inspecting to verify")
            if not f.lost and f.mm.state not in GROUND:
                f.pending_persons.append(xy)

    def _found(self, f: Flight, person_id: str, xy, p: ConfirmedPersonMsg) -> None:
        f.persons_found += 1
        where = f" ({p.lat:.6f}, {p.lon:.6f})" if math.isfinite(p.lat) else ""
        self.event(f"person {person_id or '?'} found at ENU ({xy[0]:.1f}, {xy[1]:.1f}) m"
                   f"{where}, {p.n_detections} detections in {p.n_frames} frames, score "
                   f"{p.score:.2f}", "alert")

    def _check_lost(self, f: Flight, wall: float) -> None:
        """Its own autopilot or vehicle services gone in flight: the vehicle is lost to the
        mission and gives its unflown lanes up (the coordinator hands them out)."""
        view = self._view
        gone, disc = view.gone_since, view.disconnected_since
        alive = self._alive()
        st = view.status
        if alive:
            f.seen_alive = True
        if st is not None and st.connected:
            f.seen_connected = True
        if f.lost:
            if alive and st is not None and st.connected and not f.back_noted:
                f.back_noted = True
                self._recover(f, st)
            return
        if not f.started or f.finished:
            return
        vs = view.state
        flying = f.arm is not None and f.arm.ready and f.mm.state in TAKERS \
            and not f.failsafe_hold
        if flying and vs is not None and not vs.armed and (st is None or not st.armed):
            f.disarmed_since = f.disarmed_since or wall
        else:
            f.disarmed_since = None
        why = None
        if f.seen_alive and not alive and gone is not None \
                and wall - gone > self.s.loss_timeout_wall_s:
            why = f"liveliness gone for {wall - gone:.1f} s"
        elif f.seen_connected and disc is not None and wall - disc > self.s.loss_timeout_wall_s:
            why = f"autopilot disconnected for {wall - disc:.1f} s"
        elif f.disarmed_since is not None and \
                wall - f.disarmed_since > self.s.loss_timeout_wall_s:
            why = f"disarmed in flight for {wall - f.disarmed_since:.1f} s"
        if why is None or self._bus_outage:
            return
        f.lost = True
        f.detail = f"lost: {why}"
        self.event(f"lost ({why}) in {f.mm.state.value}", "warning")
        self._give_up_lanes(f, "was lost")

    def _recover(self, f: Flight, st) -> None:
        """Back after being lost: its lanes were given up, so home from where it is."""
        vs = self._view.state
        if st.landed and not st.armed or vs is None:
            self.event("back, on the ground; it stays out of this mission", "warning")
            f.finished = True
            return
        pos = np.array([vs.pos[0] + f.offset[0], vs.pos[1] + f.offset[1], vs.pos[2]])
        if f.mm.return_from(pos, "back after being lost"):
            f.lost = False
            f.frozen_at = None
            self.event("back; its lanes were given up: returning home", "warning")
        else:
            f.finished = True

    def _give_up_lanes(self, f: Flight, why: str) -> None:
        """Give the unflown lanes up: reported in the status for the coordinator to hand to
        the vehicles still searching (a fleet of one, or a fleet-wide recall: nobody)."""
        f.dropped = True
        orphan = f.mm.remaining_search()
        if orphan is None:
            return
        n = len({ln for ln in orphan.lane_of_leg if ln >= 0} - f.mm.lanes_done)
        f.mm.replace_search(None, f"{self.vehicle} {why}")
        if len(f.fleet) < 2 or f.fleet_recalled:
            self.event(f"{why} with {n} lane(s) unflown: no vehicle can take them", "warning")
            return
        f.handover = orphan.to_dict()
        f.handover_seq += 1
        self.event(f"{why} with {n} lane(s) unflown: given up for the others", "warning")

    def _mission_pos(self, f: Flight) -> np.ndarray:
        if f.mm.last_ref is not None and f.mm.state not in GROUND:
            return np.asarray(f.mm.last_ref.pos, float)
        vs = self._view.state
        if vs is not None:
            return np.array([vs.pos[0] + f.offset[0], vs.pos[1] + f.offset[1], vs.pos[2]])
        return np.array([*f.mm.plan.home_xy, 0.0])

    def _tick_flight(self, f: Flight, t: float, wall: float) -> None:
        mm = f.mm
        self._check_lost(f, wall)
        if f.lost or f.finished or not f.started:
            return
        view = self._view
        vs_msg, st = view.state, view.status
        # A stalled vehicle (state silent, or its tokens gone) stops its mission clock: lanes
        # are counted from the reference's time, and must not be while nobody flies them.
        if mm.state not in GROUND and (view.state_age > self.s.state_stale_wall_s
                                       or not self._alive()):
            if f.frozen_at is None:
                f.frozen_at = t
                self.log.info("stalled (state %.2f s old): mission clock stopped",
                              view.state_age)
            return
        if f.frozen_at is not None:
            mm.delay(t - f.frozen_at)
            self.log.info("moving again after %.1f s sim", t - f.frozen_at)
            f.frozen_at = None
        connected = st is not None and st.connected
        armed = vs_msg.armed if vs_msg is not None else (st.armed if st else None)
        if st is not None:
            armed = st.armed if vs_msg is None else (vs_msg.armed or st.armed)
        off = f.offset
        if vs_msg is not None:
            vs = VehicleState(t=t, pos=np.array([vs_msg.pos[0] + off[0], vs_msg.pos[1] + off[1],
                                                 vs_msg.pos[2]]),
                              vel=np.asarray(vs_msg.vel, float), q=np.asarray(vs_msg.q, float))
        else:
            vs = VehicleState(t=t, pos=np.array([*mm.plan.home_xy, 0.0]))
        inputs = MissionInputs(services_ready=self._services_ok())
        if st is not None and self.s.use_battery_reading and math.isfinite(st.battery_frac):
            inputs.battery_remaining_wh = float(st.battery_frac) * mm.plan.energy.usable_wh
        if mm.state == State.PREFLIGHT and f.arm is not None:
            req = f.arm.step(t, wall, connected=connected, services_ok=bool(inputs.services_ready),
                             mode=st.mode if st else "", armed=bool(armed))
            if req:
                self.request(req)
            f.detail = f.arm.describe()
            if f.arm.failed:
                mm.command("abort")
            inputs.autopilot_ready = f.arm.ready
        self._watch_mode(f, st)
        if f.failsafe_hold:
            self._recover_failsafe(f, st, vs_msg, t, wall, bool(armed), connected,
                                   bool(inputs.services_ready))
        if f.pending_persons and mm.state == State.SEARCH:
            inputs.person_xy = tuple(f.pending_persons.pop(0))
        out = mm.tick(t, vs, inputs)
        for a, b, reason in out.transitions:
            self.event(f"{a.value} -> {b.value} ({reason})",
                       "warning" if b == State.RTL and "energy" in reason else "info")
            if b == State.TAKEOFF:
                f.detail = ""
        if f.arm is not None and f.arm.notes:
            for note in f.arm.notes:
                self.event(note, "error" if f.arm.failed else "info")
            f.arm.notes.clear()
        for rep in out.reports:
            self.event(f"person at ENU ({rep['person_xy'][0]:.1f}, {rep['person_xy'][1]:.1f}) m "
                       f"inspected from {rep['altitude_m']:.1f} m", "alert")
        if out.reference is not None:
            r = out.reference
            self._reference([r.pos[0] - off[0], r.pos[1] - off[1], r.pos[2]], r.vel, r.acc,
                            r.yaw, r.yaw_rate, "hold" if mm.state == State.HOLD else "track", t)
        elif (mm.state == State.PREFLIGHT and f.arm is not None and f.arm.streaming) or \
                (mm.state == State.DONE and not (f.land and f.land.disarmed)):
            p = vs_msg.pos if vs_msg is not None else [*(mm.plan.home_xy - off), 0.0]
            yaw = quat_to_yaw(vs_msg.q) if vs_msg is not None else 0.0
            self._reference([p[0], p[1], min(p[2], 0.0) if mm.state == State.DONE else p[2]],
                            [0.0] * 3, [0.0] * 3, yaw, 0.0, "idle", t)
        self._camera(f, out.camera)
        if out.shot:
            f.coverage.add_pose(vs.pos, vs.q)
        if mm.state == State.DONE:
            self._finish_landing(f, t, wall, armed, vs_msg, st)
        elif mm.state == State.IDLE:
            f.finished = True  # preflight failed / aborted / timed out
        # Ended early (energy, an rtl/land/abort of this vehicle, preflight failure) with
        # lanes left: given up for the others.
        if not f.dropped and not f.fleet_recalled and \
                mm.state in (State.RTL, State.LAND, State.DONE, State.IDLE) and \
                mm.remaining_search() is not None:
            self._give_up_lanes(f, f"ended its search early ({mm.state.value})")

    def _watch_mode(self, f: Flight, st) -> None:
        """The autopilot left OFFBOARD under an airborne mission: hold. The pilot's or the
        operator's hold waits for resume; the failsafe's resumes by itself once the controller
        streams again (_recover_failsafe)."""
        mm = f.mm
        mode = st.mode if st else f.last_mode
        if mm.state not in GROUND and f.arm is not None and f.arm.ready and mode:
            if "OFFBOARD" in f.last_mode.upper() and "OFFBOARD" not in mode.upper():
                by_failsafe = bool(st and st.failsafe)
                if by_failsafe and mm.state not in (State.HOLD, State.LAND, State.RTL):
                    self.event(f"autopilot left OFFBOARD (now {mode}, failsafe {st.failsafe}); "
                               "holding until the controller streams again", "warning")
                    mm.command("pause")
                    f.failsafe_hold = True
                else:
                    self.event(f"autopilot left OFFBOARD (now {mode}"
                               f"{', failsafe ' + st.failsafe if st and st.failsafe else ''}); "
                               "the mission holds until resumed", "warning")
                    if mm.state not in (State.HOLD, State.LAND, State.RTL):
                        mm.command("pause")
        if mode:
            f.last_mode = mode

    def _finish_landing(self, f: Flight, t: float, wall: float, armed, vs_msg, st) -> None:
        """Landed: PX4's land (touchdown, auto-disarm), then disarm if still armed."""
        if f.land is None:
            f.land = LandSequence(self.vehicle, self.s, t)
        req = f.land.step(t, wall, armed=armed)
        if req:
            self.request(req)
        if f.land.disarmed:
            f.finished = True
            f.detail = "landed and disarmed"
            self.event("landed and disarmed; mission done for this vehicle")
        elif f.land.stuck and not f.land_reported:
            f.land_reported = True
            where = f" at {vs_msg.pos[2]:.2f} m" if vs_msg is not None else ""
            f.detail = f"landing not complete: {f.land.stuck}"
            self.event(f"landing not complete{where} (mode {st.mode if st else 'unknown'}): "
                       f"{f.land.stuck}; the pilot must land and disarm it", "error")

    def _recover_failsafe(self, f: Flight, st, vs_msg, t: float, wall: float, armed: bool,
                          connected: bool, services_ok: bool) -> None:
        """After the autopilot's offboard-loss failsafe: once the controller streams again, back
        to OFFBOARD (re-arm first if the failsafe landed and disarmed) and resume the search."""
        mm = f.mm
        if mm.state != State.HOLD:        # the operator took over (rtl, land, resume)
            f.failsafe_hold, f.rearm = False, None
            return
        if f.rearm is None and not armed and st is not None and st.landed:
            if vs_msg is not None:
                mm.hold_at([vs_msg.pos[0] + f.offset[0], vs_msg.pos[1] + f.offset[1],
                            vs_msg.pos[2]])
            f.rearm = ArmSequence(self.vehicle, self.s)
            self.event("landed and disarmed by the failsafe; re-arming when the controller "
                       "streams again", "warning")
        if f.rearm is not None:
            req = f.rearm.step(t, wall, connected=connected, services_ok=services_ok,
                               mode=st.mode if st else "", armed=armed)
            if req:
                self.request(req)
            f.detail = "failsafe recovery: " + f.rearm.describe()
            if f.rearm.failed:
                self.event(f"re-arming after the failsafe failed ({f.rearm.failure}); the "
                           "mission holds until resumed", "error")
                f.failsafe_hold, f.rearm = False, None
                return
            if not f.rearm.ready:
                return
        elif not self._controller_streaming(st):
            return
        elif "OFFBOARD" not in (st.mode or "").upper():
            if wall >= f.offboard_retry_wall:
                f.offboard_retry_wall = wall + self.s.command_retry_min_wall_s
                self.request(Request("offboard", new_command_id(self.vehicle, "offboard")))
            return
        if vs_msg is not None:   # resume from where the failsafe left it
            mm.hold_at([vs_msg.pos[0] + f.offset[0], vs_msg.pos[1] + f.offset[1],
                        vs_msg.pos[2]])
        res = mm.command("resume")
        f.failsafe_hold, f.rearm = False, None
        f.detail = ""
        self.event(f"controller streaming again, autopilot in OFFBOARD: {res.reason}",
                   "info" if res.accepted else "warning")

    def _reference(self, pos, vel, acc, yaw, yaw_rate, mode, t) -> None:
        self._out.items.append(ReferenceOut(self.vehicle, ReferenceMsg(
            stamp=t, pos=[float(x) for x in pos], vel=[float(x) for x in vel],
            acc=[float(x) for x in acc], yaw=float(yaw), yaw_rate=float(yaw_rate), mode=mode)))

    # ------------------------------------------------------------------ status
    def display_state(self) -> str:
        f = self.flight
        if f is None:
            return State.IDLE.value
        if f.lost:
            return "LOST"
        if f.mm.state == State.DONE and not f.finished:
            return State.LAND.value  # touched down, not yet disarmed
        if f.finished and f.dropped and f.mm.state not in (State.IDLE, State.DONE):
            return State.DONE.value  # back on the ground after being lost
        return f.mm.state.value

    def status(self, t: float) -> MissionStatusMsg:
        f = self.flight
        if f is None:
            return MissionStatusMsg(stamp=t, state=State.IDLE.value, detail="no mission assigned")
        p = f.mm.progress()
        detail = f.detail
        if f.dropped and not f.lost:
            detail = (detail + "; " if detail else "") + "lanes handed over"
        cells = b""
        if t - self._cells_t >= CELLS_EVERY_S or f.coverage.poses != self._cells_poses \
                and f.finished:
            cells, self._cells_t, self._cells_poses = f.coverage.packed(), t, f.coverage.poses
        return MissionStatusMsg(
            stamp=t, mission_id=f.mission_id, state=self.display_state(),
            lanes_done=p.lanes_done, lanes_total=p.lanes_total,
            coverage=float(f.coverage.fraction), time_left_s=float(p.time_left_s),
            energy_left_wh=float(p.energy_left_wh), persons_found=f.persons_found,
            detail=detail, lanes_flown=sorted(int(x) for x in f.mm.lanes_done),
            covered_cells=cells, handover=f.handover, handover_seq=f.handover_seq,
            finished=f.finished or f.lost)

    def info(self) -> dict | None:
        f = self.flight
        if f is None:
            return None
        return {"mission_id": f.mission_id, "state": self.display_state(),
                "coverage": round(f.coverage.fraction, 4),
                "ground_link": "lost" if self.link.lost_since is not None else
                ("up" if self.link.was_up else "never heard")}

    # ------------------------------------------------------------------ saved state
    def snapshot(self) -> dict | None:
        """What a restarted executor needs to take over this flight (None: nothing to save)."""
        f = self.flight
        if f is None:
            return None
        rem = f.mm.remaining_search()
        return {"version": 1, "vehicle": self.vehicle, "mission_id": f.mission_id,
                "args": f.args, "started": f.started, "finished": f.finished,
                "state": f.mm.state.value, "lanes_done": sorted(int(x) for x in f.mm.lanes_done),
                "search": rem.to_dict() if rem is not None else None,
                "aborted": bool(f.mm.aborted), "dropped": f.dropped,
                "fleet_recalled": f.fleet_recalled, "handover": f.handover,
                "handover_seq": f.handover_seq, "persons_found": f.persons_found,
                "persons": [{"xy": [float(q.xy[0]), float(q.xy[1])], "person_id": q.person_id,
                             "verified": q.verified, "best_score": q.best_score,
                             "verdict": q.verdict} for q in f.persons],
                "inspected": [[float(x) for x in q] for q in f.mm.persons],
                "answers": list(self.answers)[-64:]}

    def restore(self, snap: dict, t: float, view: VehicleView) -> Actions:
        """Take over the saved flight if the vehicle is still flying it (armed, in the air);
        else leave it (self.flight stays None; the reason is logged)."""
        out = self._begin(view)
        self._t = t
        why = self._not_restorable(snap, view)
        if why:
            self.log.info("saved flight not taken over: %s", why)
            return out
        vs, st = view.state, view.status
        self.assign(MissionCommandMsg(mission_id=snap["mission_id"], args=snap["args"]))
        f = self.flight
        f.started = True
        f.arm = ArmSequence(self.vehicle, self.s)
        f.arm.phase = "ready"
        f.dropped, f.fleet_recalled = bool(snap.get("dropped")), bool(snap.get("fleet_recalled"))
        f.handover, f.handover_seq = dict(snap.get("handover") or {}), int(snap.get("handover_seq", 0))
        f.persons_found = int(snap.get("persons_found", 0))
        f.persons = [ReportedPerson(np.asarray(q["xy"], float), q["person_id"], q["verified"],
                                    q["best_score"], q["verdict"]) for q in snap.get("persons", [])]
        f.mm.persons = [np.asarray(q, float) for q in snap.get("inspected", [])]
        for cid in snap.get("answers", []):
            self.answers[cid] = CommandAckMsg(stamp=t, command_id=cid, accepted=True,
                                              result="done before the executor restarted")
        search = SearchPath.from_dict(snap["search"]) if snap.get("search") else None
        pos = np.array([vs.pos[0] + f.offset[0], vs.pos[1] + f.offset[1], vs.pos[2]])
        f.mm.aborted = bool(snap.get("aborted"))
        f.mm.continue_from(t, pos, snap.get("lanes_done", []), search,
                           "executor restarted in flight")
        mode = st.mode if st is not None else ""
        f.last_mode = mode
        if "OFFBOARD" not in mode.upper():
            # the autopilot's offboard-loss failsafe took it while the executor was down
            f.mm.command("pause")
            f.failsafe_hold = True
        self._plan()
        self.event(f"executor restarted in flight: took over mission {f.mission_id!r} "
                   f"({len(f.mm.lanes_done)}/{f.mm.lanes_total} lanes flown, autopilot in "
                   f"{mode or 'unknown mode'})", "warning")
        return out

    def _not_restorable(self, snap: dict | None, view: VehicleView) -> str:
        if not snap or snap.get("vehicle") != self.vehicle or snap.get("version") != 1:
            return "no saved flight of this vehicle"
        if not snap.get("started") or snap.get("finished") or \
                snap.get("state") in (State.IDLE.value, State.DONE.value):
            return f"saved mission {snap.get('mission_id')!r} had ended"
        vs = view.state
        if vs is None or not vs.armed or vs.pos[2] <= self.cfg.landed_altitude_m:
            return f"saved mission {snap.get('mission_id')!r}: the vehicle is not in the air"
        return ""
