"""The executor's watch over its own vehicle (a mixin of VehicleExecutor, pure): its loss
(autopilot or vehicle services gone, disarmed in flight) and return, the lanes it gives up, the
autopilot leaving OFFBOARD, the offboard-loss failsafe's recovery, the landing's end."""
from __future__ import annotations

import numpy as np

from services.planner.autopilot import ArmSequence, LandSequence, Request, new_command_id
from services.planner.flight import TAKERS, Flight
from services.planner.mission_types import GROUND, State


class FlightRecovery:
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
