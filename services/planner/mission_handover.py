"""What the fleet and the executor do to a flight from outside the mission's own inputs: hand
lanes between vehicles (remaining_search, replace_search), take a flight over after an executor
restart (continue_from), and re-anchor the reference after a stall, a stale reference or an
autopilot failsafe (delay, return_from, hold_at). A part of MissionManager (mission.py), which
it is mixed into: it uses the manager's state and its helpers."""
from __future__ import annotations

import math

import numpy as np

from services.common.flight import Reference
from services.planner.mission_routes import lane_yaws
from services.planner.mission_types import GROUND, State
from services.shared.planning.search_path import SearchPath
from services.shared.planning.trajectory import Trajectory


class MissionHandover:
    """MissionManager's operations for a coordinator and a restarted executor."""

    def remaining_search(self) -> SearchPath | None:
        """What this vehicle has still to search, from where its reference is now (the whole
        planned search before take-off; None when nothing is left). Changes nothing."""
        if self.state in (State.IDLE, State.PREFLIGHT) and self.search_rem is None \
                and not self.lanes_done:
            return self.plan.search
        rem = self._search_from_here()
        if rem is None or not any(ln >= 0 and ln not in self.lanes_done
                                  for ln in rem.lane_of_leg):
            return None
        return rem

    def replace_search(self, search: SearchPath | None, reason: str) -> bool:
        """Fly `search` (e.g. its own unflown lanes joined with a lost vehicle's, from
        fleet.reassign_lanes) instead of what was left of the own search; None drops the rest
        of the search (its lanes went to other vehicles). Returns False, changing nothing, when
        the vehicle cannot take it: on the ground, landing, or its mission was aborted."""
        s = self.state
        if s in GROUND or s == State.LAND or self.aborted:
            return False
        if search is None:
            if s in (State.HOLD, State.INSPECT):
                self.search_rem = None
            elif self.search_rem is not None:
                self._leave_search()
                self.search_rem = None
                if s in (State.TAKEOFF, State.TRANSIT, State.SEARCH, State.RESUME):
                    self._start_rtl(reason)
            self.lanes_total = len(self.lanes_done)
            return True
        if not search.lane_of_leg or len(search.waypoints) != len(search.lane_of_leg) + 1:
            raise ValueError("replace_search: a search path needs one more waypoint than legs")
        self.lanes_total = len(self.lanes_done | {ln for ln in search.lane_of_leg if ln >= 0})
        self.lane_yaw = lane_yaws(search, self.yaw)
        if s in (State.HOLD, State.INSPECT):
            # Taken up when the pause or the inspection ends.
            self.search_rem = search
            if s == State.HOLD and self.paused_from == State.RTL:
                self.paused_from = State.RESUME
            return True
        self.search_rem = search
        if s in (State.TAKEOFF, State.TRANSIT):
            self._start_to_search(State.TRANSIT, reason, first_kind="transit")
        else:  # SEARCH, RESUME, or RTL after finishing its own part
            self._start_to_search(State.RESUME, reason)
        return True

    def delay(self, dt: float) -> None:
        """Shift the current reference dt seconds later: the vehicle stalled (its state stopped
        coming) and must go on from where it was, not from where the clock got to."""
        if math.isfinite(dt) and dt > 0:
            self.offset += dt

    def return_from(self, pos, reason: str) -> bool:
        """Fly home from `pos` (ENU), dropping the rest of the search: for a vehicle whose
        reference went stale (lost and back). False on the ground."""
        if self.state in GROUND:
            return False
        p = np.asarray(pos, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"return_from: position must be a finite (x, y, z), got {pos!r}")
        self.last_ref = Reference(t=self.t, pos=p.copy(), yaw=self._yaw())
        self.search_rem = None
        self.aborted = True  # its lanes went to others: it cannot resume them
        self._start_rtl(reason)
        return True

    def continue_from(self, t: float, pos, lanes_done, search: SearchPath | None,
                      reason: str) -> None:
        """Take over a flight in progress (the executor restarted in the air): from `pos`
        (ENU) fly what is left of `search` (None: nothing, home), the lanes in `lanes_done`
        already flown."""
        p = np.asarray(pos, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"continue_from: position must be a finite (x, y, z), got {pos!r}")
        self.t = float(t)
        self.last_ref = Reference(t=self.t, pos=p.copy(), yaw=self._yaw())
        self.lanes_done = {int(x) for x in lanes_done}
        self.autopilot_ready = self.services_ready = True
        self.search_rem = search
        if search is not None:
            self.lanes_total = len(self.lanes_done | {ln for ln in search.lane_of_leg if ln >= 0})
            self.lane_yaw = lane_yaws(search, self.yaw)
        if self._search_left():
            self._start_to_search(State.RESUME, reason)
        else:
            self.search_rem = None
            self._start_rtl(reason)

    def hold_at(self, pos) -> bool:
        """Re-anchor a HOLD at `pos` (ENU): the autopilot's failsafe landed the vehicle while the
        mission held, so a later resume must start from where it is, not from the air. False
        unless holding."""
        if self.state != State.HOLD:
            return False
        p = np.asarray(pos, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"hold_at: position must be a finite (x, y, z), got {pos!r}")
        self.last_ref = Reference(t=self.t, pos=p.copy(), yaw=self._yaw())
        self._set_traj(Trajectory.through(p[None, :], [], self.cfg.limits, t0=0.0,
                                          initial_yaw=self._yaw()))
        return True
