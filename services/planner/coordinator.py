"""The fleet coordinator: the ground's part of the planner, as a pure core.

    command(cmd, wall, fleet)  -> Actions  (the operator's load / start / pause / resume / abort /
                                            rtl / land / review: split into one order per vehicle,
                                            answered by one EventOut once every executor
                                            acknowledged its order or the order expired)
    on_status / on_ack / on_person          (what the executors report over the ground link)
    tick(wall)                 -> Actions  (order resends and expiry, each vehicle's link,
                                            lanes handed out, the mission's completion)
    fleet_status(t)            -> FleetStatusMsg (1 Hz: the picture, and the executors' heartbeat)

It never flies anything: each vehicle gets its whole plan once, as an assignment (the mission
definition, the fleet and every vehicle's start, from which the executor derives its part with
the same code; its ack carries the plan's digest, checked here), and nothing it sends is needed
faster than 1 Hz. What it decides for a vehicle whose link is lost is the mission's
silent_vehicle policy: wait (default: the vehicle flies its own lanes on board), or hand its
unflown lanes to the others after after_s.

Times are the adapter's monotonic wall clock.
"""
from __future__ import annotations

import itertools
import logging
import math
import re
import time
from typing import Callable, Iterable

import numpy as np

from services.common import topics as tp
from services.common.messages import (CommandAckMsg, ConfirmedPersonMsg, FleetStatusMsg,
                                      MissionCommandMsg, MissionPlanMsg, MissionStatusMsg)
from services.planner.actions import (Actions, EventOut, OrderOut, ReportedPerson,
                                      current_mission)
from services.planner.fleet_state import FleetMission, OperatorCommand, PendingOrder, VehicleLink
from services.planner.coverage import CoverageGrid
from services.planner.flight import Assignment, plan_digest
from services.shared.planning.fleet import hand_out_lanes, join_paths, remaining_lanes
from services.shared.planning.mission_plans import (geodetic_offset, parse_mission,
                                              plan_vehicles)
from services.shared.planning.areas import GeoPoint
from services.shared.planning.camera import Camera
from services.shared.planning.config import PlannerConfig
from services.shared.planning.no_fly import NoFlyRouter
from services.shared.planning.plan import slice_lanes
from services.shared.planning.search_path import SearchPath

COMMANDS = ("load", "start", "review", "pause", "resume", "abort", "rtl", "land")
ALIASES = {"hold": "pause"}
# executor states (MissionStatusMsg.state) in which a vehicle can take another's lanes
TAKER_STATES = {"TAKEOFF", "TRANSIT", "SEARCH", "RESUME", "INSPECT", "HOLD"}
ENDED_STATES = {"IDLE", "DONE"}
EARLY_PERSONS_KEPT = 1000   # persons heard before the mission they belong to (a restart)
_DIGEST = re.compile(r"plan ([0-9a-f]{12})")


def default_mission_id() -> str:
    return f"mission-{int(time.time())}"


class FleetCoordinator:
    def __init__(self, cfg: PlannerConfig, world_origin: GeoPoint, run_vehicles: Iterable[str],
                 *, log: logging.Logger | None = None,
                 new_mission_id: Callable[[], str] = default_mission_id):
        self.cfg = cfg
        self.s = cfg.service
        self.world_origin = world_origin
        self.run_vehicles = list(run_vehicles)
        self.log = log or logging.getLogger(__name__)
        self.new_mission_id = new_mission_id
        self.mission: FleetMission | None = None
        self.links: dict[str, VehicleLink] = {}
        self.pending: dict[str, PendingOrder] = {}
        self.commands: dict[str, OperatorCommand] = {}
        self._ids = itertools.count(1)
        # vehicle -> (mission_id, assignment, stamp) of its latest plan
        self.assignments: dict[str, tuple[str, dict, float]] = {}
        self.early_persons: list[tuple[str, ConfirmedPersonMsg]] = []
        self._out = Actions()
        self._wall = 0.0

    # ------------------------------------------------------------------ plumbing
    def _begin(self, wall: float) -> Actions:
        self._out = Actions()
        self._wall = wall
        return self._out

    def event(self, text: str, level: str = "info", command_id: str = "",
              accepted: bool = True) -> None:
        self._out.items.append(EventOut(text, level, command_id, accepted))

    def link(self, v: str) -> VehicleLink:
        return self.links.setdefault(v, VehicleLink())

    def _send(self, v: str, command: str, mission_id: str, args: dict | None = None,
              parent: str = "", issued_by: str = "coordinator") -> None:
        oid = f"{parent or 'coordinator'}/{v}/{next(self._ids)}"
        msg = MissionCommandMsg(command=command, mission_id=mission_id, vehicle=v,
                                issued_by=issued_by, command_id=oid, args=args or {})
        self.pending[oid] = PendingOrder(v, msg, parent, self._wall,
                                         self._wall + self.s.order_expiry_wall_s,
                                         self._wall + self.s.order_retry_wall_s)
        self._out.items.append(OrderOut(v, msg))

    # ------------------------------------------------------------------ operator commands
    def command(self, cmd: MissionCommandMsg, wall: float,
                positions: dict[str, np.ndarray] | None = None,
                alive: Iterable[str] = ()) -> Actions:
        """positions: each vehicle's world-frame ENU position (x, y) as last heard; alive: the
        vehicles whose gateway or sim is up."""
        out = self._begin(wall)
        name = ALIASES.get(cmd.command.strip().lower(), cmd.command.strip().lower())
        cid = cmd.command_id
        try:
            if name not in COMMANDS:
                raise ValueError(f"unknown command {cmd.command!r} (one of "
                                 f"{', '.join(COMMANDS)})")
            if cmd.vehicle and cmd.vehicle != tp.FLEET:
                tp.check_vehicle_id(cmd.vehicle)
            if cid in self.commands:
                return out              # the same command again: its answer is on its way
            if self._taken_already(name, cmd):
                self.event(f"{name} of mission {cmd.mission_id!r} again: already taken, "
                           "nothing to do", "info", cid, True)
                return out
            if name in ("load", "start"):
                self._assign(name, cmd, positions or {}, list(alive))
            elif name == "review":
                self._review(cmd)
            else:
                self._flight(name, cmd)
        except ValueError as exc:
            self.event(f"{cmd.command or '(empty)'} refused: {exc}", "warning", cid, False)
        except Exception as exc:  # a coordinator bug must not take the service down
            self.log.exception("command %s failed", name)
            self.event(f"{name} refused: internal error ({exc.__class__.__name__}: {exc})",
                       "error", cid, False)
        return out

    def _taken_already(self, name: str, cmd: MissionCommandMsg) -> bool:
        m = self.mission
        return (name in ("load", "start") and m is not None and bool(cmd.args)
                and cmd.mission_id == m.mission_id and cmd.args == m.args
                and (self.running if name == "start" else not self.running))

    @property
    def running(self) -> bool:
        m = self.mission
        if m is None or not m.started or m.complete:
            return False
        return any(not self._ended(v) for v in m.vehicles)

    def _ended(self, v: str) -> bool:
        st = self.link(v).status
        m = self.mission
        return st is not None and m is not None and st.mission_id == m.mission_id and st.finished

    def _targets(self, cmd: MissionCommandMsg) -> list[str]:
        return [cmd.vehicle] if cmd.vehicle and cmd.vehicle != tp.FLEET else []

    def _assign(self, name: str, cmd: MissionCommandMsg, positions: dict, alive: list) -> None:
        if not cmd.args:
            if name == "load":
                raise ValueError("load needs the mission definition in args (area, ...)")
            m = self.mission
            if m is None:
                raise ValueError("no mission loaded: send load first, or start with the "
                                 "mission definition in args")
            if cmd.mission_id and cmd.mission_id != m.mission_id:
                raise ValueError(f"mission {cmd.mission_id!r} is not loaded (loaded: "
                                 f"{m.mission_id!r})")
            if self.running:
                raise ValueError(f"mission {m.mission_id!r} is already running")
            args, mission_id = m.args, m.mission_id
        else:
            if self.running:
                m = self.mission
                raise ValueError(f"mission {m.mission_id!r} is running ("
                                 + ", ".join(f"{v} {self._state(v)}" for v in m.vehicles)
                                 + "); abort it first")
            args = dict(cmd.args)
            mission_id = cmd.mission_id or str(args.get("mission_id") or "")
        spec = parse_mission(args, self.cfg, fallback_home=self.world_origin)
        if not cmd.args:
            vehicles = self.mission.vehicles
            for v in self._targets(cmd):
                if v not in vehicles:
                    raise ValueError(f"{v} is not in mission {mission_id!r} "
                                     f"({', '.join(vehicles)})")
        else:
            vehicles = spec.vehicles or self._targets(cmd) or \
                [v for v in self.run_vehicles if v in set(alive)] or list(self.run_vehicles)
        mission_id = mission_id or self.new_mission_id()
        offset = geodetic_offset(self.world_origin, spec.area.home)
        starts = {}
        for v in vehicles:
            if v in positions:
                starts[v] = np.asarray(positions[v][:2], float) + offset
            elif np.any(offset):
                starts[v] = offset
        plans = self._plan_mission(mission_id, spec, args, vehicles, starts, name == "start")
        for v in vehicles:
            lk = self.link(v)
            lk.reassigned, lk.handover_seen = False, 0
            lk.status = None      # a status of the previous flight says nothing of this one
        lanes = sum(p.search.lane_count for p in plans.values())
        e = max(p.energy_wh for p in plans.values())
        head = (f"mission {mission_id!r} {'planned' if name == 'start' else 'loaded'}: "
                f"{spec.area.name}, {spec.area.region.area:.0f} m2, {len(vehicles)} vehicle(s) "
                f"({', '.join(vehicles)}), {lanes} lanes, {spec.cfg.pattern}, "
                f"{plans[vehicles[0]].altitude_m:g} m, max {e:.1f} Wh per vehicle")
        order = Assignment(spec, args, vehicles, starts).to_args()
        self._fan_out(name, cmd, (self._targets(cmd) if not cmd.args else []) or vehicles,
                      "assign" if name == "load" else "start", mission_id, order, head)

    def _plan_mission(self, mission_id: str, spec, args: dict, vehicles: list[str],
                      starts: dict, started: bool) -> dict:
        """Plan every vehicle's part as its executor will (the same code, the same starts) and
        hold the mission; ValueError: refused, nothing held."""
        plans = plan_vehicles(spec, vehicles, starts)
        grid = CoverageGrid(spec.area.region, Camera.from_settings(spec.cfg.camera),
                            spec.cfg.max_gsd_cm, max(spec.cfg.coverage_cell_m, 0.5))
        self.mission = FleetMission(
            mission_id, spec, args, vehicles, {v: p.search for v, p in plans.items()},
            {v: plan_digest(p.points) for v, p in plans.items()},
            geodetic_offset(self.world_origin, spec.area.home), grid,
            NoFlyRouter(spec.area.no_fly_zones, spec.cfg.no_fly_margin_m), started=started)
        return plans

    # ------------------------------------------------------------------ a restart
    def on_plan(self, v: str, plan: MissionPlanMsg, wall: float) -> Actions:
        """Each vehicle's plan carries the assignment it was derived from (a durable topic: a
        restarted coordinator gets every vehicle's latest). A coordinator that holds no mission
        takes over the one a vehicle's status says it flies."""
        out = self._begin(wall)
        held = self.assignments.get(v)
        if plan.mission_id and isinstance(plan.assignment, dict) and plan.assignment and \
                (held is None or plan.stamp >= held[2]):   # history may come after a newer one
            self.assignments[v] = (plan.mission_id, plan.assignment, plan.stamp)
            self._take_over(v)
        return out

    def _take_over(self, v: str) -> None:
        st = self.link(v).status
        got = self.assignments.get(v)
        if self.mission is not None or st is None or got is None or got[0] != st.mission_id:
            return
        mission_id, order, _ = got
        try:
            a = Assignment.from_args(order, self.cfg, self.world_origin, [v])
            fleet = a.fleet
            self._plan_mission(mission_id, a.spec, a.mission, fleet, a.starts,
                               st.state not in ("IDLE", "PREFLIGHT"))
        except ValueError as exc:
            del self.assignments[v]
            self.event(f"{v} flies mission {mission_id!r}, which cannot be taken over: {exc}",
                       "warning")
            return
        self.mission.taken_over = True
        self.event(f"mission {mission_id!r} taken over from {v}'s assignment (the coordinator "
                   f"held none: restarted): {len(fleet)} vehicle(s) ({', '.join(fleet)})")
        early, self.early_persons = self.early_persons, []
        for u, p in early:
            self.on_person(u, p)

    def _fan_out(self, name: str, cmd: MissionCommandMsg, vehicles: list[str], order: str,
                 mission_id: str, args: dict, head: str = "") -> None:
        self.commands[cmd.command_id] = OperatorCommand(name, cmd.command_id,
                                                        {v: None for v in vehicles}, head)
        for v in vehicles:
            self._send(v, order, mission_id, args, cmd.command_id, cmd.issued_by or "operator")

    def _state(self, v: str) -> str:
        st = self.link(v).status
        return st.state if st is not None else "unknown"

    def _flight(self, name: str, cmd: MissionCommandMsg) -> None:
        m = current_mission(self.mission, cmd, f"no mission loaded: nothing to {name}")
        targets = self._targets(cmd) or m.vehicles
        for v in targets:
            if v not in m.vehicles:
                raise ValueError(f"{v} is not in mission {m.mission_id!r} "
                                 f"({', '.join(m.vehicles)})")
        fleet_wide = not self._targets(cmd)
        if fleet_wide and name in ("rtl", "abort", "land"):
            m.fleet_recalled = True
        elif fleet_wide and name == "resume":
            m.fleet_recalled = False
        self._fan_out(name, cmd, targets, name, m.mission_id, {"fleet_wide": fleet_wide})

    def _review(self, cmd: MissionCommandMsg) -> None:
        m = self.mission
        if m is None:
            raise ValueError("no mission loaded")
        a = cmd.args or {}
        v = str(a.get("vehicle") or (cmd.vehicle if cmd.vehicle != tp.FLEET else ""))
        if v not in m.vehicles:
            raise ValueError(f"review needs args.vehicle, one of {', '.join(m.vehicles)}")
        verdict = str(a.get("verdict", ""))
        if verdict not in ("confirmed", "rejected", "unreviewed"):
            raise ValueError(f"review verdict must be confirmed, rejected or unreviewed, not "
                             f"{verdict!r}")
        pid = str(a.get("person_id", ""))
        for q in m.persons:
            if q.vehicle == v and q.person_id == pid:
                q.verdict = verdict
        self._fan_out("review", cmd, [v], "review", m.mission_id, dict(a))

    # ------------------------------------------------------------------ from the vehicles
    def on_ack(self, v: str, ack: CommandAckMsg, wall: float) -> Actions:
        out = self._begin(wall)
        p = self.pending.pop(ack.command_id, None)
        if p is None:
            return out      # a duplicate ack (the order was resent), or one that expired
        m = self.mission
        if ack.accepted and p.msg.command in ("assign", "start") and m is not None \
                and p.msg.mission_id == m.mission_id:
            got = _DIGEST.search(ack.result)
            want = m.digests.get(v)
            if got and want and got.group(1) != want:
                self.event(f"{v} derived another plan than the coordinator (digest "
                           f"{got.group(1)}, expected {want}): the vehicle flies its own",
                           "error")
        self._answer(p, ack.accepted, ack.result)
        return out

    def _answer(self, p: PendingOrder, accepted: bool, text: str) -> None:
        c = self.commands.get(p.parent)
        if c is None:
            if not accepted:
                self.event(f"{p.vehicle}: {p.msg.command} refused: {text}", "warning")
            return
        c.answers[p.vehicle] = (accepted, text)
        if any(a is None for a in c.answers.values()):
            return
        del self.commands[p.parent]
        ok = any(a[0] for a in c.answers.values())
        parts = "; ".join(f"{v}: {a[1]}" for v, a in c.answers.items())
        text = (c.head + "; " if c.head else "") + f"{c.name}: {parts}"
        if ok:
            self.event(text, "info", c.command_id, True)
        else:
            self.event(f"{c.name} refused: {parts}", "warning", c.command_id, False)

    def on_status(self, v: str, st: MissionStatusMsg, wall: float) -> Actions:
        out = self._begin(wall)
        lk = self.link(v)
        if lk.lost_since is not None:
            self.event(f"{v}: ground link back after {wall - lk.lost_since:.0f} s "
                       f"({st.state})")
            if lk.reassigned and self.mission is not None and st.mission_id == \
                    self.mission.mission_id and not st.finished:
                self._send(v, "handed_over", st.mission_id)
        lk.lost_since = None
        lk.status, lk.heard_wall = st, wall
        self._take_over(v)
        m = self.mission
        if m is None or st.mission_id != m.mission_id:
            return out
        if st.state not in ("IDLE", "PREFLIGHT"):
            m.started = True
        if not st.finished:
            m.flown_since_take_over = True
        if st.covered_cells:
            try:
                m.coverage.merge_packed(st.covered_cells)
            except ValueError as exc:
                self.log.warning("%s: coverage cells not taken: %s", v, exc)
        if st.handover_seq > lk.handover_seen and st.handover:
            lk.handover_seen = st.handover_seq
            try:
                self._hand_out(v, SearchPath.from_dict(st.handover), set(st.lanes_flown),
                               "gave its lanes up")
            except ValueError as exc:
                self.event(f"{v}: lanes given up cannot be handed out: {exc}", "warning")
        return out

    def on_person(self, v: str, p: ConfirmedPersonMsg) -> None:
        m = self.mission
        if m is None:
            if len(self.early_persons) < EARLY_PERSONS_KEPT:
                self.early_persons.append((v, p))   # a restart: its mission is not known yet
            return
        if v not in m.vehicles or not all(math.isfinite(c) for c in p.world_pos[:2]):
            return
        xy = np.asarray(p.world_pos[:2], float) + m.offset
        r = m.spec.cfg.same_person_radius_m
        known = next((q for q in m.persons if np.linalg.norm(xy - q.xy) <= r), None)
        if known is None:
            m.persons.append(ReportedPerson(xy, p.person_id, bool(p.verified), float(p.score),
                                            vehicle=v))
        elif p.verified:
            known.verified = True

    # ------------------------------------------------------------------ lanes
    def _hand_out(self, v: str, orphan: SearchPath, done: set[int], why: str) -> None:
        m = self.mission
        takers = [u for u in m.vehicles if u != v and self._taker(u)]
        n = len(remaining_lanes(orphan, done))
        if not n:
            return
        if not takers or m.fleet_recalled:
            self.event(f"{v} {why} with {n} lane(s) unflown: no vehicle can take them",
                       "warning")
            return
        idx = {u: m.vehicles.index(u) for u in m.vehicles}
        ends = {}
        for u in takers:
            st = self.link(u).status
            rem = remaining_lanes(m.searches[u], set(st.lanes_flown) if st else set())
            ends[idx[u]] = (slice_lanes(m.searches[u], rem).waypoints[-1] if rem
                            else m.searches[u].waypoints[-1])
        pieces = hand_out_lanes(orphan, done, idx[v], ends)
        given = []
        for i, piece in pieces.items():
            u = m.vehicles[i]
            m.searches[u] = join_paths(m.searches[u], piece, m.router)
            lanes = sorted(ln for ln in piece.lane_of_leg if ln >= 0)
            self._send(u, "take_lanes", m.mission_id, {"from": v, "search": piece.to_dict()})
            given.append(f"{u} takes {len(lanes)} lane(s)")
        self.event(f"{v} {why}: its {n} unflown lane(s) handed out: " + "; ".join(given),
                   "warning")

    def _taker(self, u: str) -> bool:
        lk = self.link(u)
        st = lk.status
        return st is not None and lk.lost_since is None and not lk.reassigned and \
            st.state in TAKER_STATES and not st.finished and \
            st.mission_id == self.mission.mission_id

    # ------------------------------------------------------------------ tick
    def tick(self, wall: float) -> Actions:
        out = self._begin(wall)
        for oid, p in list(self.pending.items()):
            if wall >= p.expires_wall:
                del self.pending[oid]
                self._answer(p, False, f"expired: no answer from {p.vehicle} in "
                                       f"{self.s.order_expiry_wall_s:g} s")
            elif wall >= p.next_wall:
                p.next_wall = wall + self.s.order_retry_wall_s
                self._out.items.append(OrderOut(p.vehicle, p.msg))
        m = self.mission
        for v in (m.vehicles if m else self.run_vehicles):
            lk = self.link(v)
            if lk.heard_wall is None or lk.lost_since is not None:
                continue
            if wall - lk.heard_wall > self.s.link_lost_after_wall_s:
                lk.lost_since = lk.heard_wall
                self.event(f"{v}: ground link lost (no status for "
                           f"{wall - lk.heard_wall:.1f} s)", "warning")
        if m is not None and m.started:
            self._silent_vehicles(m, wall)
            self._complete(m)
        return out

    def _silent_vehicles(self, m: FleetMission, wall: float) -> None:
        pol = m.spec.spec.silent_vehicle_policy() or (self.s.silent_vehicle,
                                                      self.s.silent_reassign_after_s)
        if pol[0] != "reassign":
            return
        for v in m.vehicles:
            lk = self.link(v)
            st = lk.status
            if lk.lost_since is None or lk.reassigned or st is None or st.finished or \
                    st.state not in TAKER_STATES or wall - lk.lost_since < pol[1]:
                continue
            lk.reassigned = True
            self._hand_out(v, m.searches[v], set(st.lanes_flown),
                           f"silent for {wall - lk.lost_since:.0f} s")

    def _complete(self, m: FleetMission) -> None:
        if m.complete:
            return
        sts = {v: self.link(v).status for v in m.vehicles}
        if any(st is None or st.mission_id != m.mission_id or not st.finished
               for st in sts.values()):
            return
        m.complete = True
        if m.taken_over and not m.flown_since_take_over:
            self.log.info("mission %r was over before it was taken over: its end was "
                          "announced then", m.mission_id)
            return
        lanes = {v: f"{st.lanes_done}/{st.lanes_total}" for v, st in sts.items()}
        found = sum(1 for q in m.persons if q.found)
        rejected = sum(1 for q in m.persons if q.verdict == "rejected")
        unverified = [q for q in m.persons if not q.found and q.verdict != "rejected"]
        self.event(f"mission {m.mission_id!r} complete: coverage {m.coverage.fraction:.1%}, "
                   f"{found} person(s) found, lanes {lanes}"
                   + (f", {rejected} candidate(s) rejected by the operator" if rejected else "")
                   + "".join(f", {v} lost" for v, st in sts.items() if st.state == "LOST")
                   + (f"; {len(unverified)} candidate(s) not verified by inspection: "
                      + ", ".join(f"ENU ({q.xy[0]:.1f}, {q.xy[1]:.1f})" for q in unverified)
                      if unverified else ""))

    # ------------------------------------------------------------------ status
    def fleet_status(self, t: float, wall: float) -> FleetStatusMsg:
        m = self.mission
        vehicles = {}
        for v in (m.vehicles if m else self.run_vehicles):
            lk = self.link(v)
            st = lk.status
            silent = wall - lk.heard_wall if lk.heard_wall is not None else -1.0
            vehicles[v] = {"state": st.state if st else "unknown",
                           "link": "lost" if lk.lost_since is not None else
                           ("up" if lk.heard_wall is not None else "never heard"),
                           "silent_s": round(silent, 1),
                           "since": round(time.time() - (wall - lk.lost_since), 1)
                           if lk.lost_since is not None else 0.0}
        if m is None:
            return FleetStatusMsg(stamp=t, vehicles=vehicles, orders_pending=len(self.pending))
        sts = [self.link(v).status for v in m.vehicles]
        sts = [s for s in sts if s is not None and s.mission_id == m.mission_id]
        return FleetStatusMsg(
            stamp=t, mission_id=m.mission_id,
            state="COMPLETE" if m.complete else ("RUNNING" if m.started else "LOADED"),
            coverage=float(m.coverage.fraction),
            persons_found=sum(1 for q in m.persons if q.found),
            lanes_done=sum(s.lanes_done for s in sts), lanes_total=sum(s.lanes_total for s in sts),
            vehicles=vehicles, orders_pending=len(self.pending))

    def info(self) -> dict | None:
        m = self.mission
        if m is None:
            return None
        return {"mission_id": m.mission_id, "coverage": round(m.coverage.fraction, 4),
                "states": {v: self._state(v) for v in m.vehicles},
                "orders_pending": len(self.pending)}
