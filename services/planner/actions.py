"""What the planner's two pure cores take in and give out (no bus, no clock of their own).

- `VehicleExecutor` (executor.py), on board: one vehicle's view and orders in; references,
  autopilot requests, plans, events and order acks out.
- `FleetCoordinator` (coordinator.py), on the ground: the operator's mission commands and the
  vehicles' statuses and acks in; orders to each vehicle's executor and events out.

The adapters (service_executor.py, service_coordinator.py) publish the actions in the order the
core decided them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.messages import (AutopilotStatusMsg, CommandAckMsg, ConfirmedPersonMsg,
                                      EventMsg,
                                      MissionCommandMsg, MissionPlanMsg, ReferenceMsg,
                                      VehicleStateMsg)
from services.planner.autopilot import Request


# ---------------------------------------------------------------------------------- persons
@dataclass
class ReportedPerson:
    """A person a detector confirmed, as the executor (its own vehicle's) and the coordinator
    (the fleet's, merged by same_person_radius_m) keep it."""
    xy: np.ndarray            # ENU, mission frame
    person_id: str
    verified: bool
    best_score: float = 0.0
    verdict: str = "unreviewed"   # the operator's: confirmed | rejected | unreviewed
    vehicle: str = ""             # who reported it first

    @property
    def found(self) -> bool:
        """Verified by inspection or confirmed by the operator, and not rejected by them."""
        return self.verdict == "confirmed" or (self.verified and self.verdict != "rejected")


# ---------------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class VehicleView:
    """What the executor's adapter knows of its vehicle when an order or tick is handled."""
    state: VehicleStateMsg | None = None      # the state to act on (lockstep: the sim tick before)
    state_age: float = math.inf                # its age: sim s in lockstep, wall s on a wall clock
    status: AutopilotStatusMsg | None = None   # None when absent or older than status_timeout_wall_s
    services: frozenset[str] = frozenset()     # the vehicle's liveliness tokens up
    gone_since: float | None = None            # wall: none of vehicle_services up since
    disconnected_since: float | None = None    # wall: its autopilot reported disconnected since


NO_VIEW = VehicleView()


@dataclass
class TickInputs:
    wall: float
    view: VehicleView = NO_VIEW
    acks: list[CommandAckMsg] = field(default_factory=list)          # autopilot acks
    persons: list[ConfirmedPersonMsg] = field(default_factory=list)  # due now
    ground_link_up: bool | None = None   # the coordinator heard lately (None: never heard)
    bus_outage: bool = False             # the executor's own bus link is down (or just back)


# --------------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class EventOut:
    text: str
    level: str = "info"          # info | warning | error | alert
    command_id: str = ""
    accepted: bool = True

    def log_to(self, log) -> None:
        """Into the service's own log (an alert is a warning there)."""
        level = {"warning": "warning", "error": "error", "alert": "warning"}.get(self.level,
                                                                                "info")
        getattr(log, level)("%s%s", self.text, f" [{self.command_id}]" if self.command_id else "")

    def message(self, stamp: float, source: str) -> EventMsg:
        return EventMsg(stamp=stamp, level=self.level, source=source, text=self.text,
                        command_id=self.command_id, accepted=self.accepted)


@dataclass(frozen=True)
class AutopilotRequest:
    vehicle: str
    request: Request


@dataclass(frozen=True)
class ReferenceOut:
    vehicle: str
    msg: ReferenceMsg


@dataclass(frozen=True)
class PlanOut:
    vehicle: str
    msg: MissionPlanMsg


@dataclass(frozen=True)
class OrderAck:
    """The executor's answer to one order (`executor/ack`), by the order's command_id."""
    vehicle: str
    msg: CommandAckMsg


@dataclass(frozen=True)
class OrderOut:
    """An order from the coordinator to one vehicle's executor (`executor/command`)."""
    vehicle: str
    msg: MissionCommandMsg


Action = EventOut | AutopilotRequest | ReferenceOut | PlanOut | OrderAck | OrderOut


@dataclass
class Actions:
    """What an order, command or tick decided, in the order it was decided."""
    items: list[Action] = field(default_factory=list)

    def _of(self, kind) -> list:
        return [a for a in self.items if isinstance(a, kind)]

    @property
    def events(self) -> list[EventOut]:
        return self._of(EventOut)

    @property
    def requests(self) -> list[AutopilotRequest]:
        return self._of(AutopilotRequest)

    @property
    def references(self) -> list[ReferenceOut]:
        return self._of(ReferenceOut)

    @property
    def plans(self) -> list[PlanOut]:
        return self._of(PlanOut)

    @property
    def acks(self) -> list[OrderAck]:
        return self._of(OrderAck)

    @property
    def orders(self) -> list[OrderOut]:
        return self._of(OrderOut)


def current_mission(held, cmd: MissionCommandMsg, nothing: str):
    """The mission (or flight) an operator command is for: the one held, unless there is none
    or the command names another (ValueError, the refusal's reason)."""
    if held is None:
        raise ValueError(nothing)
    if cmd.mission_id and cmd.mission_id != held.mission_id:
        raise ValueError(f"mission {cmd.mission_id!r} is not the current one "
                         f"({held.mission_id!r})")
    return held
