"""What the fleet coordinator keeps (pure data): the orders waiting for an executor's ack, the
operator's commands waiting for every order's answer, each vehicle's link as heard, and the
mission as the fleet flies it."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.common.messages import MissionCommandMsg, MissionStatusMsg
from services.planner.actions import ReportedPerson
from services.planner.coverage import CoverageGrid
from services.shared.planning.mission_plans import ParsedMission
from services.shared.planning.no_fly import NoFlyRouter
from services.shared.planning.search_path import SearchPath


@dataclass
class PendingOrder:
    vehicle: str
    msg: MissionCommandMsg
    parent: str              # the operator's command_id it answers for ("" for the coordinator's)
    sent_wall: float
    expires_wall: float
    next_wall: float


@dataclass
class OperatorCommand:
    """One command of the operator's, answered once all its orders are."""
    name: str
    command_id: str
    answers: dict[str, tuple[bool, str] | None]   # vehicle -> (accepted, text); None: pending
    head: str = ""


@dataclass
class VehicleLink:
    status: MissionStatusMsg | None = None
    heard_wall: float | None = None
    lost_since: float | None = None       # wall: no status since
    reassigned: bool = False              # its lanes went to others while it was silent
    handover_seen: int = 0


@dataclass
class FleetMission:
    mission_id: str
    spec: ParsedMission
    args: dict
    vehicles: list[str]
    searches: dict[str, SearchPath]       # what each vehicle was given to search (joined)
    digests: dict[str, str]
    offset: np.ndarray
    coverage: CoverageGrid
    router: NoFlyRouter
    started: bool = False
    complete: bool = False
    fleet_recalled: bool = False
    # taken over after a restart: whether a vehicle has flown it since (else its end was
    # announced by the coordinator before the restart, and is not announced twice)
    taken_over: bool = False
    flown_since_take_over: bool = False
    persons: list[ReportedPerson] = field(default_factory=list)
