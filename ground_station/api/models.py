"""Response models of the API: what each route answers, in the OpenAPI document, checked on the
way out. The stored rows (ground_station/store.py) are the source; these name their fields
once for clients (the web page, QGC-style tools, a coordinator's scripts)."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

ReviewState = Literal["unreviewed", "confirmed", "rejected"]


class MissionRecord(BaseModel):
    id: str
    created: float = Field(description="wall time [unix s]")
    created_by: str
    name: str
    definition: dict[str, Any] = Field(description="the MissionSpec as stored")
    summary: dict[str, Any] = Field(description="the plan's figures: lanes, area_m2, "
                                    "altitude_m, length_m, duration_s, energy_wh, ...")
    state: str = Field(description="created | loaded | started | paused | aborted | complete "
                       "(every vehicle flying it down and disarmed, or lost)")


class MissionValidation(BaseModel):
    valid: bool
    preview: dict[str, Any] = Field(description="what the page draws: frame, area, holes, "
                                    "no_fly, search, route, lanes, summary, geojson")


class MissionCommandAnswer(BaseModel):
    """The command went on the bus; the planner's answer comes as an event with command_id."""
    command_id: str
    command: str
    vehicle: str
    mission_id: str
    event_id: int | None = Field(description="the audit-log entry (None: the log is down)")


class AutopilotCommandAnswer(BaseModel):
    command_id: str
    command: str
    targets: list[str]
    event_id: int | None


class Detection(BaseModel):
    id: int
    vehicle: str
    frame_id: int
    stamp: float = Field(description="sim time [s]")
    received: float = Field(description="wall time [unix s]")
    label: str
    score: float
    box_xyxy_px: list[float]
    world_pos: list[float] = Field(description="ENU [m] around the run's home")
    cov_xy: list[float]
    review: ReviewState
    reviewed_by: str | None
    reviewed_at: float | None
    note: str | None
    has_crop: bool


class Person(BaseModel):
    person_id: str
    vehicle: str
    world_pos: list[float | None]
    cov_xy: list[float]
    lat: float | None
    lon: float | None
    n_detections: int | None
    n_frames: int | None
    score: float | None
    first_seen: float | None
    received: float
    verified: bool = Field(description="verified by the detector's closer look (inspection)")
    review: str = Field(description="the operator's verdict: unreviewed | confirmed | rejected")
    reviewed_by: str | None
    reviewed_at: float | None
    note: str | None
    has_crop: bool
    merged: list[str] = Field(description="other reports (vehicle/person_id) of this person")


class Event(BaseModel):
    id: int
    wall: float
    stamp: float
    level: str
    source: str
    actor: str
    action: str
    vehicle: str
    command_id: str
    accepted: bool
    text: str
    detail: Any
