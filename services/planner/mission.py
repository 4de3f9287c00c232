"""The mission state machine, as a pure class driven by explicit inputs (no clock, no I/O).

    IDLE -start-> PREFLIGHT -(autopilot and services ready)-> TAKEOFF -> TRANSIT -> SEARCH
    SEARCH -(confirmed person)-> INSPECT (fly over it, descend, hover, report) -> RESUME | RTL
    RESUME -> SEARCH;  SEARCH -(last lane done)-> RTL -> LAND -> DONE
    pause: any airborne state but LAND -> HOLD; resume: HOLD -> the paused state,
           RTL (not aborted, search unfinished) -> RESUME
    rtl: airborne, not already returning or landing -> RTL;  land: airborne -> LAND (in place)
    abort: PREFLIGHT -> IDLE; airborne, not returning/landing -> RTL (the mission cannot resume)
    energy: remaining - cost of the way home <= reserve -> RTL
An invalid command in the current state is rejected with a reason (CommandResult).

`tick(t, vehicle_state, inputs)` returns a MissionOutput with the Reference to fly (None on the
ground), progress (lanes done, area covered, time and energy left), transitions, reports.
The states and records are in mission_types.py, the references each state flies in
mission_routes.py, the fleet's and the executor's hand-overs in mission_handover.py.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.camera_trigger import CameraTrigger
from services.common.flight import Reference, VehicleState
from services.planner.coverage import CoverageGrid
from services.planner.mission_handover import MissionHandover
from services.planner.mission_routes import inspection, land_here, return_home, to_search
from services.planner.mission_types import (COMMANDS, GROUND, INTERRUPTIBLE, CommandResult,
                                            MissionInputs, MissionOutput, Progress, State)
from services.shared.planning.energy import BudgetMonitor
from services.shared.planning.plan import MissionPlan, search_yaw
from services.shared.planning.search_path import SearchPath
from services.shared.planning.trajectory import Trajectory


# the energy reserve against the cost of the way home, every this many sim seconds
ENERGY_CHECK_S = 0.5

_KIND_STATE = {"takeoff": State.TAKEOFF, "transit": State.TRANSIT, "search": State.SEARCH,
               "turn": State.SEARCH, "resume": State.RESUME, "return": State.RTL,
               "land": State.LAND, "inspect": State.INSPECT, "hover": State.HOLD}


class MissionManager(MissionHandover):
    def __init__(self, plan: MissionPlan):
        self.plan = plan
        self.cfg = plan.config
        self.state = State.IDLE
        self.t = 0.0
        self.traj: Trajectory | None = None
        self.offset = 0.0
        self.search_rem: SearchPath | None = None  # search still to fly (from the resume point)
        self.search_leg0: int | None = None        # its first leg's index in self.traj
                                                   # (None: self.traj does not fly it)
        self.lanes_total = plan.search.lane_count
        self.lanes_done: set[int] = set()
        self.paused_from: State | None = None
        self.aborted = False
        self.persons: list[np.ndarray] = []
        self.inspect_xy: np.ndarray | None = None
        self.autopilot_ready = False
        self.services_ready = False
        self.preflight_t = 0.0
        self.last_ref: Reference | None = None
        self.monitor = BudgetMonitor(plan.energy, self.cfg.limits.transit_speed_mps,
                                     self.cfg.limits.descent_speed_mps)
        self.coverage = CoverageGrid(plan.area.region, plan.camera, self.cfg.max_gsd_cm,
                                     max(self.cfg.coverage_cell_m, 1.0))
        # the autopilot's camera trigger rule, run here on the flown poses: coverage counts the
        # shots the commanded trigger takes
        self.shutter = CameraTrigger()
        self._next_energy_check = -math.inf
        self._land_stuck_since: float | None = None   # LAND: reference ended, vehicle above
        self.camera_mode: tuple[str, float] = ("off", 0.0)
        self._transitions: list[tuple[State, State, str]] = []
        self._reports: list[dict] = []
        self.alt = plan.altitude_m
        self.yaw = search_yaw(self.cfg, plan.search)
        self.lane_yaw: dict[int, float] = {}  # taken-over lanes along another grid axis

    # --- commands -------------------------------------------------------------------------------
    def command(self, name: str) -> CommandResult:
        before = self.state
        name = (name or "").strip().lower()
        ok, reason = self._apply(name)
        return CommandResult(name, ok, reason, before, self.state)

    def _apply(self, name: str) -> tuple[bool, str]:
        s = self.state
        if name not in COMMANDS:
            return False, f"unknown command {name!r} (one of {', '.join(COMMANDS)})"
        if name == "start":
            if s not in (State.IDLE, State.DONE):
                return False, f"a mission is already running (state {s.value})"
            self._reset_mission()
            self._go(State.PREFLIGHT, "start")
            self.preflight_t = self.t
            return True, "preflight checks"
        if s in (State.IDLE, State.DONE):
            return False, f"not flying (state {s.value}); use start"
        if name == "abort":
            if s == State.PREFLIGHT:
                self._go(State.IDLE, "abort")
                return True, "mission cancelled before take-off"
            if s in INTERRUPTIBLE:
                self.aborted = True
                self._leave_search()
                self._start_rtl("abort")
                return True, "mission aborted, returning home"
            return False, f"already {'returning home' if s == State.RTL else 'landing'}"
        if s == State.PREFLIGHT:
            return False, f"{name} is not possible during preflight (only abort)"
        if name == "pause":
            if s == State.HOLD:
                return False, "already paused"
            if s == State.LAND:
                return False, "landing cannot be paused"
            self._leave_search()
            self.paused_from = s
            self._set_traj(Trajectory.through(self._here()[None, :], [], self.cfg.limits,
                                              t0=0.0, initial_velocity=self._vel(),
                                              initial_yaw=self._yaw()))
            self._go(State.HOLD, "pause")
            return True, f"holding (paused {s.value})"
        if name == "resume":
            if s == State.HOLD:
                return self._resume_from(self.paused_from)
            if s == State.RTL and not self.aborted and self._search_left():
                self._start_to_search(State.RESUME, "resume")
                return True, "resuming the search"
            if s == State.RTL:
                return False, "the mission was aborted" if self.aborted else "search is complete"
            return False, f"nothing to resume (state {s.value})"
        if name == "rtl":
            if s == State.RTL:
                return False, "already returning home"
            if s == State.LAND:
                return False, "landing in progress"
            self._leave_search()
            self._start_rtl("rtl")
            return True, "returning home"
        if name == "land":
            if s == State.LAND:
                return False, "already landing"
            self._leave_search()
            self._start_land("land")
            return True, "landing here"
        return False, "unreachable"

    # --- tick ---------------------------------------------------------------------------------
    def tick(self, t: float, vehicle: VehicleState, inputs: MissionInputs | None = None
             ) -> MissionOutput:
        if not math.isfinite(t):
            raise ValueError(f"tick time must be finite, got {t}")
        self.t = float(t)
        inputs = inputs or MissionInputs()
        results = [self.command(c) for c in inputs.commands]
        if inputs.autopilot_ready is not None:
            self.autopilot_ready = bool(inputs.autopilot_ready)
        if inputs.services_ready is not None:
            self.services_ready = bool(inputs.services_ready)
        ref = None
        # Energy from what the vehicle actually does (a battery reading overrides the estimate).
        self.monitor.update(self.t, vehicle.vel,
                            None if self.last_ref is None or self.state in GROUND
                            else self.last_ref.acc, inputs.battery_remaining_wh)
        if self.state == State.PREFLIGHT:
            if self.autopilot_ready and self.services_ready:
                self.search_rem = self.plan.search
                self._set_traj(self.plan.trajectory, next(
                    i for i, lg in enumerate(self.plan.legs) if lg.kind in ("search", "turn")))
                self._go(State.TAKEOFF, "autopilot and services ready")
            elif self.t - self.preflight_t > self.cfg.preflight_timeout_s:
                self._go(State.IDLE, "preflight timeout: autopilot or services not ready")
        if self.state not in GROUND and self.traj is not None:
            tau = self.t - self.offset
            ref = self.traj.sample(tau)
            self.last_ref = ref
            self._follow(tau, vehicle, inputs)
            if self.state not in GROUND and self.traj is not None:
                ref = self.traj.sample(self.t - self.offset)
                self.last_ref = ref
            else:
                ref = None
        # The camera: by distance while searching, by time while inspecting, else off; coverage
        # from the shots that rule takes on what the vehicle actually does.
        mode = self.camera_wanted()
        if mode != self.camera_mode:
            self.camera_mode = mode
            if mode[0] == "distance":
                self.shutter.set_distance(mode[1], vehicle.pos[:2], self.t)
            elif mode[0] == "interval":
                self.shutter.set_interval(mode[1], self.t)
            else:
                self.shutter.off()
        shot = self.shutter.due(self.t, vehicle.pos[:2]) and vehicle.pos[2] > 1.0
        if shot:
            self.coverage.add_pose(vehicle.pos, vehicle.q)
        out = MissionOutput(self.t, self.state, ref, self.progress(), results,
                            self._transitions, self._reports, camera=mode, shot=shot)
        self._transitions, self._reports = [], []
        return out

    def _landing_handed_over(self, tau: float, vehicle: VehicleState) -> bool:
        """LAND -> DONE: down to the hand-over height in the final descent (the autopilot's
        AUTO.LAND then lands and disarms: the executor's LandSequence), or the descent's reference
        ended with the vehicle held above it for land_settle_s. False: keep descending."""
        traj, cfg = self.traj, self.cfg
        z = float(vehicle.pos[2])
        handover = max(cfg.land_handover_altitude_m, cfg.landed_altitude_m)
        in_descent = traj.legs[traj.leg_at(tau)].kind == "land"
        ended = tau >= traj.duration
        if not ended:
            self._land_stuck_since = None
            if not (in_descent and z <= handover):
                return False
            reason = "touchdown handed to the autopilot" if cfg.land_handover_altitude_m > 0 \
                else "landed"
        elif z <= handover:
            reason = "landed" if z <= cfg.landed_altitude_m else \
                "touchdown handed to the autopilot"
        else:
            if self._land_stuck_since is None:
                self._land_stuck_since = self.t
            if self.t - self._land_stuck_since < cfg.land_settle_s:
                return True
            reason = (f"descent stopped at {z:.2f} m for {cfg.land_settle_s:g} s: touchdown "
                      "handed to the autopilot")
        self.traj = None
        self._go(State.DONE, reason)
        return True

    def camera_wanted(self) -> tuple[str, float]:
        if self.state == State.SEARCH:
            return ("distance", round(self.plan.trigger_distance_m, 4))
        if self.state == State.INSPECT:
            return ("interval", float(self.cfg.inspect_frame_interval_s))
        return ("off", 0.0)

    def _follow(self, tau: float, vehicle: VehicleState, inputs: MissionInputs) -> None:
        s = self.state
        traj = self.traj
        # Lanes completed on this reference (only one that flies the search: a return or a
        # landing cut short mid-lane must not count the lane's remaining legs as flown).
        if self.search_rem is not None and self.search_leg0 is not None and s in (
                State.SEARCH, State.RESUME, State.TRANSIT, State.TAKEOFF, State.RTL, State.LAND):
            for k, lane in enumerate(self.search_rem.lane_of_leg):
                i = self.search_leg0 + k
                if lane >= 0 and i < len(traj.legs) and traj.leg_end_t[i] <= tau:
                    self.lanes_done.add(lane)
        # Energy reserve (a slow quantity: checked every ENERGY_CHECK_S of sim time).
        if s in INTERRUPTIBLE and self.t >= self._next_energy_check:
            self._next_energy_check = self.t + ENERGY_CHECK_S
            must = self.monitor.must_return(vehicle.pos, self.plan.home_xy)
        else:
            must = False
        if must:
            self._leave_search()
            self._start_rtl("energy reserve reached")
            return
        if s == State.SEARCH and inputs.person_xy is not None:
            p = np.asarray(inputs.person_xy, float)[:2]
            if np.all(np.isfinite(p)) and all(np.linalg.norm(p - q) > self.cfg.same_person_radius_m
                                              for q in self.persons):
                self.persons.append(p)
                self._leave_search()
                self._start_inspect(p)
                return
        if s == State.INSPECT and tau >= traj.duration:
            self._reports.append({"t": self.t, "person_xy": [float(v) for v in self.inspect_xy],
                                  "vehicle_pos": [float(v) for v in vehicle.pos],
                                  "altitude_m": float(vehicle.pos[2])})
            if self.cfg.continue_after_find and self._search_left():
                self._start_to_search(State.RESUME, "person reported, resuming")
            else:
                self._start_rtl("person reported")
            return
        if s in (State.HOLD, State.INSPECT):
            return
        if s == State.LAND and self._landing_handed_over(tau, vehicle):
            return
        kind = traj.legs[traj.leg_at(tau)].kind
        new = _KIND_STATE.get(kind, s)
        if new != s:
            reason = {State.RTL: "search complete", State.LAND: "home reached",
                      State.SEARCH: "search area reached", State.TRANSIT: "take-off altitude "
                      "reached"}.get(new, kind)
            if new == State.RTL:
                self.search_rem = None
            self._go(new, reason)

    # --- progress -----------------------------------------------------------------------------
    def progress(self) -> Progress:
        left = 0.0
        if self.traj is not None and self.state not in GROUND:
            left = max(0.0, self.traj.duration - (self.t - self.offset))
        return Progress(self.state, len(self.lanes_done), self.lanes_total,
                        self.coverage.fraction, self.coverage.covered_area_m2, left,
                        self.monitor.used_wh,
                        self.monitor.remaining_wh - self.monitor.model.reserve_wh)

    # --- helpers ----------------------------------------------------------------------------------
    def _go(self, new: State, reason: str) -> None:
        if new != self.state:
            self._transitions.append((self.state, new, reason))
            self.state = new

    def _reset_mission(self) -> None:
        self.lanes_done = set()
        # Readiness must be reported afresh for each mission (a check after `start`).
        self.autopilot_ready = self.services_ready = False
        self.persons = []
        self.aborted = False
        self.lane_yaw = {}
        self.paused_from = None
        self.search_rem = None
        self.traj = None
        self.coverage.covered[:] = False
        self.monitor.used_wh = 0.0
        self.monitor.measured_remaining_wh = None

    def _set_traj(self, traj: Trajectory, search_leg0: int | None = None) -> None:
        """Fly `traj` from now; search_leg0: index of its first search leg (None: it does not
        fly the remaining search)."""
        self.traj = traj
        self.offset = self.t - traj.t_start
        self.search_leg0 = search_leg0

    def _here(self) -> np.ndarray:
        return np.asarray(self.last_ref.pos if self.last_ref is not None else [0, 0, 0], float)

    def _vel(self) -> np.ndarray:
        return np.asarray(self.last_ref.vel if self.last_ref is not None else [0, 0, 0], float)

    def _yaw(self) -> float:
        return float(self.last_ref.yaw) if self.last_ref is not None else 0.0

    def _search_left(self) -> bool:
        return self.search_rem is not None and any(
            ln >= 0 and ln not in self.lanes_done for ln in self.search_rem.lane_of_leg)

    def _search_from_here(self) -> SearchPath | None:
        """What is left of the search: the rest of the current leg onward (pure)."""
        rem = self.search_rem
        if rem is None or self.traj is None or self.search_leg0 is None:
            return rem  # not flying it now: what was left when it was left
        i = self.traj.leg_at(self.t - self.offset) - self.search_leg0
        if i < 0:
            return rem  # not in the search yet: all of it
        if i >= len(rem.lane_of_leg):
            return None
        wps = np.vstack([self._here()[:2], rem.waypoints[i + 1:]])
        return SearchPath(rem.pattern, wps, list(rem.lane_of_leg[i:]), rem.spacing_m,
                          rem.grid_angle_deg)

    def _leave_search(self) -> None:
        """Remember where the search was left (a new trajectory is set right after)."""
        self.search_rem = self._search_from_here()

    def _start_to_search(self, state: State, reason: str, first_kind: str = "resume") -> None:
        traj, k0 = to_search(self.plan, self._here(), self.search_rem, self.alt, self.yaw,
                             self.lane_yaw, first_kind, self._vel(), self._yaw())
        self._set_traj(traj, k0)
        self._go(state, reason)

    def _start_rtl(self, reason: str) -> None:
        self._set_traj(return_home(self.plan, self._here(), self.alt, self.yaw, self._vel(),
                                   self._yaw()))
        self._go(State.RTL, reason)

    def _start_land(self, reason: str) -> None:
        self._set_traj(land_here(self._here(), self.cfg.limits, self._vel(), self._yaw()))
        self._go(State.LAND, reason)

    def _start_inspect(self, p: np.ndarray) -> None:
        """Fly to the candidate and look at it from around it (mission_routes.inspection)."""
        self.inspect_xy = p
        self._set_traj(inspection(self.plan, self._here(), p, self._yaw(), self._vel()))
        self._go(State.INSPECT, "confirmed person")

    def _resume_from(self, prev: State | None) -> tuple[bool, str]:
        if prev in (State.TAKEOFF, State.TRANSIT, State.SEARCH, State.RESUME):
            if not self._search_left():
                self._start_rtl("nothing left to search")
                return True, "search complete, returning home"
            kind = {State.TAKEOFF: "transit", State.TRANSIT: "transit"}.get(prev, "resume")
            target = State.TRANSIT if kind == "transit" else State.RESUME
            self._start_to_search(target, "resume", first_kind=kind)
            return True, f"resuming ({target.value})"
        if prev == State.INSPECT:
            self._start_inspect(self.inspect_xy)
            return True, "resuming the inspection"
        if prev == State.RTL:
            self._start_rtl("resume")
            return True, "resuming the return home"
        return False, "nothing to resume"
