"""The station's operator commands and their audit: every operator action is committed to the
event log first (a store that cannot take it refuses the action: 503, nothing sent), then sent
on the bus; where a command stands from the coordinator's answer; a person's review.

Commands is a part of ground_station.station.GroundStation (it uses the station's `store`,
`bus`, `clock`, `lock`, `vehicles`, `planner_watch`, `broadcast`).
"""
from __future__ import annotations

import logging
import time
import uuid

from ground_station.json_safe import plain
from ground_station.store import StoreUnavailable
from services.common import messages as m

log = logging.getLogger("sar.ground_station")

MISSION_COMMANDS = ("load", "start", "pause", "resume", "abort")
AUTOPILOT_COMMANDS = ("rtl", "land", "hold")


class Commands:
    """Operator commands out, audited."""

    def audit(self, **kw) -> dict:
        """Operator action: committed first (StoreUnavailable propagates -> 503, nothing sent)."""
        ev = self.store.add_event(source="ground_station", **kw)
        self.broadcast({"type": "event", **plain(ev)})
        return ev

    def audit_refusal(self, *, actor: str, reason: str, text: str, detail: dict) -> None:
        """A refused request: stored when the log can take it, never turned into a 503."""
        try:
            self.audit(level="warning", actor=actor, action="auth.refused", accepted=False,
                       text=text, detail={"reason": reason, **detail})
        except StoreUnavailable as exc:
            log.warning("refused request not audited (%s): %s", exc, text)

    def targets(self, vehicle: str) -> list[str]:
        if vehicle:
            return [vehicle]
        with self.lock:
            return sorted(self.vehicles)

    def mission_command(self, who: str, command: str, mission_id: str = "", vehicle: str = "",
                        args: dict | None = None, note: str = "") -> dict:
        if command not in MISSION_COMMANDS + AUTOPILOT_COMMANDS:
            raise ValueError(f"unknown mission command {command!r}")
        cid = uuid.uuid4().hex[:16]
        where = vehicle or "fleet"
        ev = self.audit(level="info", actor=who, action=f"mission.{command}", vehicle=vehicle,
                        command_id=cid, text=f"{who}: {command} mission {mission_id or '-'} "
                        f"on {where}" + (f" ({note})" if note else ""),
                        detail={"mission_id": mission_id}, stamp=self.clock.now())
        if command in MISSION_COMMANDS:
            with self._watch_lock:
                self.planner_watch.sent(mission_id, command, vehicle, args or {},
                                        time.monotonic())
        self.bus.publish("mission/command", m.MissionCommandMsg(
            command=command, mission_id=mission_id, vehicle=vehicle, issued_by=who,
            command_id=cid, args=args or {}))
        return {"command_id": cid, "command": command, "vehicle": vehicle,
                "mission_id": mission_id, "event_id": ev["id"]}

    def command_state(self, command_id: str) -> dict | None:
        """Where one of the operator's commands stands: `pending` (sent, no answer yet: the
        coordinator resends its orders until each vehicle's executor acknowledges them),
        `done`, `refused` or `expired` (an order no vehicle answered in time), from the answer
        the coordinator stored under its id; None for an id this station never sent."""
        events = self.store.events_of_command(command_id)
        sent = next((e for e in events if e["source"] == "ground_station"), None)
        if sent is None:
            return None
        answer = next((e for e in events if e["source"] == "coordinator"), None)
        if answer is None:
            state = "pending"
        elif answer["accepted"]:
            state = "done"
        else:
            state = "expired" if "expired:" in answer["text"] else "refused"
        return {"command_id": command_id, "state": state, "sent": sent,
                "answer": answer}

    def review_person(self, who: str, vehicle: str, person_id: str, verdict: str,
                      note: str = "") -> dict | None:
        """The operator's verdict on a person: stored and audited first, then shown and sent to
        the planner (mission command `review`); None when no such person is stored."""
        key = self.store.person_key(vehicle, person_id)
        if key is None:
            return None
        self.store.review_person(key, verdict, who, note)
        person = self.store.get_person(key)
        cid = uuid.uuid4().hex[:16]
        self.audit(level="warning" if verdict == "rejected" else "info", actor=who,
                   action=f"person.{verdict}", vehicle=person["vehicle"], command_id=cid,
                   text=f"{who}: person {key} {verdict}" + (f" ({note})" if note else ""),
                   detail={"person": key}, stamp=self.clock.now())
        self.bus.publish("mission/command", m.MissionCommandMsg(
            command="review", issued_by=who, command_id=cid, args={
                "vehicle": person["vehicle"], "person_id": person["person_id"],
                "world_pos": person["world_pos"], "verdict": verdict}))
        self.broadcast({"type": "person_review", "vehicle": person["vehicle"],
                        "person_id": person["person_id"], "review": verdict,
                        "reviewed_by": who, "note": note})
        return person

    def autopilot_command(self, who: str, command: str, vehicle: str = "") -> dict:
        """rtl / land / hold: to each target's autopilot (the gateway executes it even when the
        planner or controller is down) and, on the fleet key, to the planner so its mission
        follows (it must not fight the autopilot)."""
        if command not in AUTOPILOT_COMMANDS:
            raise ValueError(f"unknown autopilot command {command!r}")
        targets = self.targets(vehicle)
        cid = uuid.uuid4().hex[:16]
        ev = self.audit(level="warning", actor=who, action=f"autopilot.{command}",
                        vehicle=vehicle, command_id=cid,
                        text=f"{who}: {command} {', '.join(targets) or 'no vehicle'}",
                        detail={"targets": targets}, stamp=self.clock.now())
        for v in targets:
            self.bus.publish("autopilot/command", m.AutopilotCommandMsg(
                command=command, command_id=cid, issued_by=who), vehicle=v)
        self.bus.publish("mission/command", m.MissionCommandMsg(
            command=command, vehicle=vehicle, issued_by=who, command_id=cid))
        return {"command_id": cid, "command": command, "targets": targets, "event_id": ev["id"]}
