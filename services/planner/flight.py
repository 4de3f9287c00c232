"""One vehicle's flight as the executor keeps it, and the links it watches (pure, no bus):
`Flight` (the vehicle's part of the current mission), `GroundLink` (the coordinator heard lately,
and the lost-link policy's moment), `BusLinkWatch` (the executor's own router), the plan digest
an assignment's ack carries, the assignment itself (`Assignment`)."""
from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from services.common.topics import check_vehicle_id
from services.planner.actions import ReportedPerson
from services.planner.autopilot import ArmSequence, LandSequence
from services.planner.coverage import CoverageGrid
from services.planner.mission import MissionManager
from services.planner.mission_types import State
from services.shared.planning.mission_plans import ParsedMission, parse_mission
from services.shared.planning.no_fly import NoFlyRouter

# States in which a vehicle can take over another's lanes.
TAKERS = {State.TAKEOFF, State.TRANSIT, State.SEARCH, State.RESUME, State.INSPECT, State.HOLD}


@dataclass
class Flight:
    """The vehicle's part of the current mission."""
    mission_id: str
    spec: ParsedMission
    args: dict                              # the assignment it was made from
    mm: MissionManager
    offset: np.ndarray                      # mission frame = vehicle frame + offset (x, y)
    coverage: CoverageGrid                  # the whole mission area, from this vehicle's shots
    router: NoFlyRouter
    arm: ArmSequence | None = None
    land: LandSequence | None = None
    started: bool = False
    finished: bool = False
    dropped: bool = False                   # its unflown lanes were given up
    lost: bool = False                      # its own autopilot / vehicle services are gone
    fleet_recalled: bool = False            # a fleet-wide rtl/abort/land: nothing handed over
    seen_alive: bool = False
    seen_connected: bool = False
    back_noted: bool = False
    pending_persons: list = field(default_factory=list)
    persons: list[ReportedPerson] = field(default_factory=list)
    persons_found: int = 0
    last_mode: str = ""
    frozen_at: float | None = None          # sim time its mission clock stopped (stalled)
    disarmed_since: float | None = None     # wall time it was seen disarmed in flight
    failsafe_hold: bool = False             # held because the autopilot's failsafe took over
    rearm: ArmSequence | None = None        # re-arming after a failsafe landing
    offboard_retry_wall: float = -math.inf  # next OFFBOARD request after a failsafe
    camera_sent: tuple | None = None        # the camera trigger last commanded
    camera_refused: bool = False
    land_reported: bool = False
    handover: dict = field(default_factory=dict)   # the search given up (SearchPath.to_dict)
    handover_seq: int = 0
    detail: str = ""

    @property
    def fleet(self) -> list[str]:
        return list(self.args.get("fleet") or [])

    @property
    def active(self) -> bool:
        return self.started and not self.finished and not self.lost


class GroundLink:
    """The ground link as the executor sees it (the coordinator's heartbeat heard lately), and
    the mission's policy once it has been lost for `after_s`: fired once per outage."""

    def __init__(self):
        self.was_up = False
        self.lost_since: float | None = None
        self.fired = False

    def update(self, up: bool | None, wall: float) -> tuple[str, float] | None:
        """('lost', 0) | ('back', outage s) | ('policy', outage s) | None."""
        if up is None:
            return None
        if up:
            self.was_up = True
            if self.lost_since is not None:
                dt, self.lost_since, self.fired = wall - self.lost_since, None, False
                return "back", dt
            return None
        if not self.was_up:
            return None
        if self.lost_since is None:
            self.lost_since = wall
            return "lost", 0.0
        return "policy", wall - self.lost_since


class BusLinkWatch:
    """The executor's own bus link (its router killed or restarted: no router, no peer). While
    it is down every token and status of its vehicle is gone at once, which says nothing about
    the vehicle: it is not lost then, nor for `grace_s` after the link is back (each client
    reconnects on its own retry schedule); the autopilot's failsafe keeps it safe meanwhile,
    and the failsafe recovery takes it back to the search."""

    def __init__(self, grace_s: float, log: logging.Logger | None = None):
        self.grace_s = grace_s
        self.log = log or logging.getLogger(__name__)
        self.seen_up = False
        self.down_since: float | None = None
        self.back_at = -math.inf

    def update(self, up: bool, wall: float) -> None:
        if up:
            if self.down_since is not None:
                self.log.warning("bus link back after %.1f s: the vehicle has %.0f s to "
                                 "reconnect", wall - self.down_since, self.grace_s)
                self.back_at = wall
                self.down_since = None
            self.seen_up = True
        elif self.seen_up and self.down_since is None:
            self.down_since = wall
            self.log.warning("bus link lost (no router, no peer): the vehicle is not lost "
                             "until it is back")

    def outage(self, wall: float) -> bool:
        """Down, or back less than the grace ago."""
        return self.down_since is not None or wall - self.back_at < self.grace_s


def plan_digest(path) -> str:
    """A short digest of a plan's path (mm), echoed in the assignment's ack so that the
    coordinator sees the vehicle derived the same plan it did."""
    q = np.round(np.asarray(path, float) * 1000.0).astype(np.int64)
    return hashlib.sha256(q.tobytes()).hexdigest()[:12]


@dataclass
class Assignment:
    """What the coordinator sends a vehicle (an order's args) and what both ends plan from:
    the mission definition, the fleet it is shared by, and each vehicle's start (ENU of the
    mission's home). One reader for the executor and for a restarted coordinator taking a
    mission over from a vehicle's plan."""
    spec: ParsedMission
    mission: dict                  # the mission definition, as the operator gave it
    fleet: list[str]
    starts: dict[str, np.ndarray]

    def to_args(self) -> dict:
        return {"mission": self.mission, "fleet": list(self.fleet),
                "starts": {v: [float(x) for x in xy] for v, xy in self.starts.items()}}

    @classmethod
    def from_args(cls, args: dict | None, cfg, world_origin, default_fleet: list[str]
                  ) -> "Assignment":
        """ValueError, saying what is wrong, for an assignment that cannot be planned from."""
        a = args or {}
        if not isinstance(a.get("mission"), dict):
            raise ValueError("an assignment needs the mission definition in args.mission")
        fleet = a.get("fleet") or default_fleet
        if not isinstance(fleet, list) or not fleet:
            raise ValueError(f"an assignment's fleet is a list of vehicle ids, not {fleet!r}")
        fleet = [check_vehicle_id(str(v)) for v in fleet]
        spec = parse_mission(a["mission"], cfg, fallback_home=world_origin)
        return cls(spec, dict(a["mission"]), fleet, assignment_starts(a))


def assignment_starts(args: dict) -> dict[str, np.ndarray]:
    out = {}
    for v, xy in (args.get("starts") or {}).items():
        if isinstance(xy, (list, tuple)) and len(xy) >= 2:
            out[str(v)] = np.asarray(xy[:2], float)
    return out
