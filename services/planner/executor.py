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
                                       over a flight in progress (saved_flight.py)

Its flight and the links it watches are in flight.py, the orders in orders.py, the watch over
its own vehicle (loss, failsafe recovery, the landing's end) in recovery.py.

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
import logging
import math

import numpy as np

from services.common.flight import VehicleState
from services.common.frames import quat_to_yaw
from services.common.messages import (CommandAckMsg, ConfirmedPersonMsg, MissionCommandMsg,
                                      MissionPlanMsg, MissionStatusMsg, ReferenceMsg)
from services.planner.actions import (Actions, AutopilotRequest, EventOut, NO_VIEW, OrderAck,
                                      PlanOut, ReferenceOut, ReportedPerson, TickInputs,
                                      VehicleView)
from services.planner.autopilot import Request, new_command_id
from services.planner.flight import Flight, GroundLink
from services.planner.mission_types import COMMANDS, GROUND, MissionInputs, State
from services.planner.orders import FlightOrders
from services.planner.recovery import FlightRecovery
from services.planner.saved_flight import SavedFlight
from services.shared.planning.areas import GeoPoint
from services.shared.planning.config import PlannerConfig

ORDERS = ("assign", "start", "review", "take_lanes", "handed_over", *COMMANDS)
ALIASES = {"hold": "pause", "load": "assign"}
ANSWERS_KEPT = 512        # order ids remembered for idempotency
# sim s between two reports of the covered cells: sent whether or not they changed, so that
# cells whose status was lost on the ground link (an outage) reach the ground with a later one
CELLS_EVERY_S = 4.0


class VehicleExecutor(FlightOrders, FlightRecovery, SavedFlight):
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
            home_lat=home.lat, home_lon=home.lon, lanes=f.mm.lanes_total,
            assignment=dict(f.args)))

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
            f.persons.append(ReportedPerson(xy, p.person_id, bool(p.verified), float(p.score),
                                            vehicle=self.vehicle))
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

