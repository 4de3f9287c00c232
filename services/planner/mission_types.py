"""The mission state machine's vocabulary: its states, the operator's commands, and the
records a tick takes and gives (MissionInputs in; MissionOutput with Progress and CommandResults
out). Pure data; the machine is MissionManager (mission.py)."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from services.common.flight import Reference


class State(str, Enum):
    IDLE = "IDLE"
    PREFLIGHT = "PREFLIGHT"
    TAKEOFF = "TAKEOFF"
    TRANSIT = "TRANSIT"
    SEARCH = "SEARCH"
    INSPECT = "INSPECT"
    RESUME = "RESUME"
    RTL = "RTL"
    LAND = "LAND"
    HOLD = "HOLD"
    DONE = "DONE"


COMMANDS = ("start", "pause", "resume", "abort", "rtl", "land")
GROUND = {State.IDLE, State.PREFLIGHT, State.DONE}
# Airborne states an operator may interrupt (LAND is committed, RTL only by land/pause).
INTERRUPTIBLE = {State.TAKEOFF, State.TRANSIT, State.SEARCH, State.INSPECT, State.RESUME,
                 State.HOLD}

@dataclass
class MissionInputs:
    """What the adapter feeds each tick. Readiness flags are sticky (None = no news) within a
    mission; `start` clears them, so PREFLIGHT waits for fresh reports."""
    autopilot_ready: bool | None = None
    services_ready: bool | None = None
    person_xy: tuple[float, float] | None = None  # a confirmed person's estimated ENU position
    commands: list[str] = field(default_factory=list)
    battery_remaining_wh: float | None = None


@dataclass
class CommandResult:
    command: str
    accepted: bool
    reason: str
    state_before: State
    state_after: State


@dataclass
class Progress:
    state: State
    lanes_done: int
    lanes_total: int
    area_covered: float       # fraction of the region imaged at the required GSD
    covered_m2: float
    time_left_s: float        # on the current reference (ends landed, except HOLD/INSPECT)
    energy_used_wh: float
    energy_left_wh: float     # above the reserve


@dataclass
class MissionOutput:
    t: float
    state: State
    reference: Reference | None
    progress: Progress
    command_results: list[CommandResult] = field(default_factory=list)
    transitions: list[tuple[State, State, str]] = field(default_factory=list)
    reports: list[dict] = field(default_factory=list)
    # the camera trigger this state wants: ("distance", m) | ("interval", s) | ("off", 0)
    camera: tuple[str, float] = ("off", 0.0)
    shot: bool = False        # the trigger (as the autopilot runs it) fired on this tick
