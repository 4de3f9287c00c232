"""The executor's saved flight (a mixin of VehicleExecutor, pure): what a restarted executor
needs to take over a flight in progress, and the taking over."""
from __future__ import annotations

import base64

import numpy as np

from services.common.messages import CommandAckMsg, MissionCommandMsg
from services.planner.actions import Actions, ReportedPerson, VehicleView
from services.planner.autopilot import ArmSequence
from services.planner.mission_types import State
from services.shared.planning.search_path import SearchPath


class SavedFlight:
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
                # the cells imaged so far: the coverage it reports (to a coordinator that may
                # itself have restarted) keeps what was flown before the restart
                "coverage": base64.b64encode(f.coverage.packed()).decode("ascii"),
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
                                    q["best_score"], q["verdict"], self.vehicle)
                     for q in snap.get("persons", [])]
        f.mm.persons = [np.asarray(q, float) for q in snap.get("inspected", [])]
        if snap.get("coverage"):
            try:
                f.coverage.merge_packed(base64.b64decode(snap["coverage"], validate=True))
            except ValueError as exc:      # binascii.Error is one
                self.log.warning("saved coverage not taken over: %s", exc)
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
