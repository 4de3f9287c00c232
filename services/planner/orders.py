"""The executor's orders from the coordinator (a mixin of VehicleExecutor, pure): the
assignment (the vehicle's plan derived from the mission, the fleet and the starts), start, the
flight commands, the operator's verdicts on persons, lanes taken over and handed over."""
from __future__ import annotations

import math

import numpy as np

from services.common.messages import MissionCommandMsg
from services.planner.actions import ReportedPerson, current_mission
from services.planner.autopilot import ArmSequence, Request, new_command_id
from services.planner.coverage import CoverageGrid
from services.planner.flight import Assignment, Flight, plan_digest
from services.planner.mission import MissionManager
from services.planner.mission_types import GROUND, State
from services.shared.planning.camera import Camera
from services.shared.planning.fleet import join_paths
from services.shared.planning.mission_plans import geodetic_offset, plan_vehicles
from services.shared.planning.no_fly import NoFlyRouter
from services.shared.planning.search_path import SearchPath


class FlightOrders:
    def assign(self, cmd: MissionCommandMsg, starting: bool = False) -> str:
        f = self.flight
        if f is not None and f.active:
            raise ValueError(f"mission {f.mission_id!r} is running ({f.mm.state.value}); "
                             "abort it first")
        if not cmd.mission_id:
            raise ValueError("an assignment needs a mission_id")
        a = Assignment.from_args(cmd.args, self.cfg, self.world_origin, [self.vehicle])
        spec, fleet, starts = a.spec, a.fleet, a.starts
        if self.vehicle not in fleet:
            raise ValueError(f"{self.vehicle} is not in the assignment's fleet {fleet}")
        offset = geodetic_offset(self.world_origin, spec.area.home)
        if self.vehicle not in starts and self._view.state is not None:
            starts[self.vehicle] = np.asarray(self._view.state.pos[:2], float) + offset
        plan = plan_vehicles(spec, fleet, starts)[self.vehicle]
        grid = CoverageGrid(spec.area.region, Camera.from_settings(spec.cfg.camera),
                            spec.cfg.max_gsd_cm, max(spec.cfg.coverage_cell_m, 0.5))
        router = NoFlyRouter(spec.area.no_fly_zones, spec.cfg.no_fly_margin_m)
        self.flight = Flight(cmd.mission_id, spec, dict(cmd.args), MissionManager(plan), offset,
                             grid, router)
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
        return current_mission(self.flight, cmd, f"no mission assigned: nothing to {what}")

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
            person = ReportedPerson(xy, pid, False, 0.0, vehicle=self.vehicle)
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
