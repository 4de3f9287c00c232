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
    started: float | None = Field(None, description="wall time [unix s] it was last loaded or "
                                  "started: what arrives belongs to the mission started last "
                                  "(else to the one created last)")


class MissionValidation(BaseModel):
    valid: bool
    preview: dict[str, Any] = Field(description="what the page draws: frame, area, holes, "
                                    "no_fly, search, route, lanes, summary, geojson")


class PlanWarning(BaseModel):
    code: Literal["no_fly", "geofence", "battery"] = Field(
        description="no_fly: the area crosses a no-fly zone; geofence: lanes beyond the "
        "geofence; battery: a vehicle's part exceeds its battery minus the reserve")
    text: str = Field(description="what the coordinator reads")
    zone: int | None = None
    area_m2: float | None = Field(None, description="no_fly: area of the zone inside the area")
    vehicle: str | None = None
    max_distance_m: float | None = None
    lanes_beyond: int | None = None
    vehicles_needed: int | None = Field(None, description="battery: vehicles (one battery "
                                        "each) the area needs at these settings")
    area_fits_m2: float | None = Field(None, description="battery: area these vehicles cover")


class VehiclePlan(BaseModel):
    vehicle: str
    altitude_m: float
    lanes: int
    spacing_m: float
    gsd_cm: float
    grid_angle_deg: float | None = Field(description="the lanes' direction (deg from east; "
                                         "None: the pattern has none)")
    search: list[list[float]] = Field(description="search path waypoints, ENU [m] around home")
    route: list[list[float]] = Field(description="the whole route [x, y, z]: take-off, transit, "
                                     "search, return, landing")
    home_xy: list[float] = Field(description="take-off point, ENU [m]")
    flight_time_s: float
    search_time_s: float
    energy_wh: float
    budget_wh: float = Field(description="usable battery minus the reserve")
    reserve_wh: float
    margin_wh: float = Field(description="budget - energy (negative: does not fit)")
    fits: bool


class PlanPreview(BaseModel):
    """A plan computed by the planner's own code (services/shared/planning/mission_plans.py) and not
    started: what the page's live preview draws."""
    frame: Literal["enu"]
    home: dict[str, float] = Field(description="the ENU origin: lat, lon, alt")
    area: list[list[float]]
    holes: list[list[list[float]]]
    no_fly: list[list[list[float]]]
    vehicles: list[VehiclePlan]
    left_over: list[list[list[float]]] = Field(description="battery short: search paths of the "
                                               "sorties no vehicle is left for")
    summary: dict[str, Any] = Field(description="area_m2, searched_m2, pattern, altitude_m, "
                                    "gsd_cm, person_px [standing, lying], spacing_m, lanes, "
                                    "flight_time_s, energy_wh, budget_wh, reserve_wh, fits, ...")
    warnings: list[PlanWarning]
    planning_ms: float = Field(description="time the planner's code took for this answer")


class AreaImport(BaseModel):
    area: dict[str, Any] = Field(description="GeoJSON FeatureCollection, [lon, lat], features "
                                 "with role search_area, no_fly and home")
    altitude_m: float | None = Field(description="the file's survey altitude (.plan), if any")


class MissionCommandAnswer(BaseModel):
    """The command went on the bus; the coordinator's answer comes as an event with command_id
    once every vehicle's executor acknowledged it (GET /commands/{command_id}: pending, done,
    refused, expired)."""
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


class DetectionRecord(BaseModel):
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
    mission_id: str | None = Field(None, description="the mission it was detected in")


class PersonRecord(BaseModel):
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
    mission_id: str | None = Field(None, description="the mission it was found in (None: "
                                   "found before any mission)")


class EventRecord(BaseModel):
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
