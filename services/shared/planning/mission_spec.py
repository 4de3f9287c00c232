"""The mission specification: one pydantic model for the ground station's API (its JSON schema is
in the OpenAPI document), the planner service (MissionCommandMsg.args of load / start) and
`sar plan`. A null field takes the planner's config value.

    {"area": GeoJSON,              # Polygon / Feature / FeatureCollection (planning/areas.py)
     "crs_enu": bool,              # area coordinates are local ENU metres around home
     "home": {"lat", "lon", "alt"} | [lat, lon(, alt)],   # the mission's ENU origin
     "altitude_m", "side_overlap", "front_overlap", "speed_mps", "pattern", "grid_angle_deg",
     "inspect_altitude_m", "continue_after_find",
     "camera": {planner.camera fields; the others stay the planner's},
     "vehicles": [ids] | n,        # [] = the whole fleet (the planner decides)
     "lost_link": {"action": "continue" | "rtl" | "hold", "after_s": s},   # on board
     "silent_vehicle": {"action": "wait" | "reassign", "after_s": s},     # on the ground
     "name", "mission_id"}
"""
from __future__ import annotations

import copy
from typing import Literal

from pydantic import (BaseModel, ConfigDict, Field, StrictBool, ValidationError, create_model,
                      field_validator, model_validator)

from services.common import topics as tp
from services.shared.planning.areas import GeoPoint, SearchArea
from services.shared.planning.config import CameraSettings, PlannerConfig

NAME_PATTERN = r"^[A-Za-z0-9 _.,:()\-]{1,80}$"

# Every camera field optional: a mission changes the ones it names, the rest stay the planner's.
CameraOverrides = create_model(
    "CameraOverrides", __config__=ConfigDict(extra="forbid"),
    **{name: (f.annotation | None, Field(None, description=f.description))
       for name, f in CameraSettings.model_fields.items()})


class LostLinkSpec(BaseModel):
    """What a vehicle does on board once its ground link has been lost for after_s (PX4's
    NAV_DLL_ACT after COM_DL_LOSS_T): continue the search and come home at its end, return
    home, or hold where it is."""
    model_config = ConfigDict(extra="forbid")
    action: Literal["continue", "rtl", "hold"] = "continue"
    after_s: float = Field(10.0, ge=0, le=3600)


class SilentVehicleSpec(BaseModel):
    """What the coordinator does with a vehicle whose link is lost: wait for it (it flies its
    lanes on board), or hand its unflown lanes to the others after after_s (they may then be
    flown twice: by the others, and by it if it is still flying them)."""
    model_config = ConfigDict(extra="forbid")
    action: Literal["wait", "reassign"] = "wait"
    after_s: float = Field(60.0, gt=0, le=3600)


class HomeSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    alt: float = Field(0.0, ge=-500, le=9000)

    def point(self) -> GeoPoint:
        return GeoPoint(self.lat, self.lon, self.alt)


class MissionSpec(BaseModel):
    """A search mission: the area and how to fly it. Unset (null) fields take the planner's
    config."""
    model_config = ConfigDict(extra="forbid")
    mission_id: str | None = Field(None, max_length=80, description="set by the ground station")
    name: str = Field("mission", pattern=NAME_PATTERN)
    area: dict = Field(description="GeoJSON Polygon / Feature / FeatureCollection "
                       "([lon, lat], or \"frame\": \"enu\" for [x, y] metres around home); "
                       "features with role no_fly are no-fly zones")
    # booleans strict: "yes" or 1 is a mistake, not true
    crs_enu: StrictBool = Field(False, description="area coordinates are ENU metres around home "
                          "(the same as \"frame\": \"enu\" in the GeoJSON)")
    home: HomeSpec | None = Field(None, description="ENU origin (default: the area's home point, "
                                  "else the first vehicle's home, else the first vertex)")
    altitude_m: float | None = Field(None, gt=0, le=500, description="search altitude [m]")
    side_overlap: float | None = Field(None, ge=0, lt=0.95, description="lane overlap, 0..0.95")
    front_overlap: float | None = Field(None, ge=0, lt=0.95)
    speed_mps: float | None = Field(None, gt=0, le=30, description="search speed [m/s]")
    pattern: Literal["parallel", "spiral", "expanding_square"] | None = None
    grid_angle_deg: float | None = Field(None, ge=-360, le=360,
                                         description="fixed lane direction (deg from east)")
    inspect_altitude_m: float | None = Field(None, gt=0, le=500,
                                             description="inspection altitude over a candidate")
    continue_after_find: StrictBool | None = Field(None, description="resume the search after an "
                                             "inspection (else return to launch)")
    camera: CameraOverrides | None = None  # type: ignore[valid-type]
    vehicles: list[str] | int = Field(default_factory=list, description="vehicle ids, or a count "
                                      "(v0..vN-1); [] = the whole fleet")
    lost_link: LostLinkSpec | None = Field(None, description="on board, the ground link lost "
                                           "(default: planner.service.lost_link_*)")
    silent_vehicle: SilentVehicleSpec | None = Field(None, description="on the ground, a "
                                                     "vehicle's link lost (default: "
                                                     "planner.service.silent_*)")

    @field_validator("home", mode="before")
    @classmethod
    def _home_list(cls, v):
        if isinstance(v, (list, tuple)):
            if len(v) not in (2, 3):
                raise ValueError("home must be [lat, lon], [lat, lon, alt] or {lat, lon, alt}")
            return dict(zip(("lat", "lon", "alt"), v))
        return v

    @field_validator("area")
    @classmethod
    def _area(cls, v):
        if "type" not in v:
            raise ValueError("area must be a GeoJSON object (Polygon, Feature or "
                             "FeatureCollection)")
        return v

    @field_validator("vehicles")
    @classmethod
    def _vehicles(cls, v):
        if isinstance(v, int):
            if not 1 <= v <= 32:
                raise ValueError(f"a vehicle count must be 1..32, got {v}")
            return v
        if len(v) > 32:
            raise ValueError("at most 32 vehicles")
        for x in v:
            tp.check_vehicle_id(x)
        if len(set(v)) != len(v):
            raise ValueError(f"vehicles lists an id twice: {v}")
        return v

    @model_validator(mode="before")
    @classmethod
    def _nulls_are_unset(cls, data):
        # the ground station sends every field, null for "the planner's value"
        if isinstance(data, dict):
            return {k: v for k, v in data.items() if v is not None}
        return data

    def vehicle_ids(self) -> list[str] | None:
        """The vehicles asked for; None: the planner decides (the whole fleet)."""
        if isinstance(self.vehicles, int):
            return tp.vehicle_ids(self.vehicles)
        return list(self.vehicles) or None

    def lost_link_policy(self) -> tuple[str, float] | None:
        """(action, after_s) if the mission sets one."""
        return (self.lost_link.action, self.lost_link.after_s) if self.lost_link else None

    def silent_vehicle_policy(self) -> tuple[str, float] | None:
        return (self.silent_vehicle.action, self.silent_vehicle.after_s) \
            if self.silent_vehicle else None

    def planner_config(self, base: PlannerConfig) -> PlannerConfig:
        """`base` with this mission's settings. Raises ValueError naming what is wrong."""
        tree = base.model_dump()
        for key in ("altitude_m", "side_overlap", "front_overlap", "pattern", "grid_angle_deg",
                    "inspect_altitude_m", "continue_after_find"):
            if getattr(self, key) is not None:
                tree[key] = getattr(self, key)
        if self.speed_mps is not None:
            tree["limits"]["search_speed_mps"] = self.speed_mps
        if self.camera is not None:
            tree["camera"].update(self.camera.model_dump(exclude_none=True))
        try:
            return PlannerConfig.model_validate(tree)
        except ValidationError as exc:
            raise ValueError(f"mission settings invalid: {brief(exc)}") from None

    def search_area(self, fallback_home: GeoPoint | None = None) -> SearchArea:
        """The area in its ENU frame: around `home`, else the area's own home point, else
        `fallback_home` (e.g. the first vehicle's autopilot home), else its first vertex."""
        data = copy.deepcopy(self.area)
        if self.crs_enu:
            data["frame"] = "enu"
        home = self.home.point() if self.home else None
        if home is None and data.get("frame", "wgs84") != "enu" and not _has_home_point(data):
            home = fallback_home
        return SearchArea.from_geojson(data, home=home, name=self.name)


def _has_home_point(data: dict) -> bool:
    feats = data.get("features") if data.get("type") == "FeatureCollection" else []
    return any(isinstance(f, dict) and (f.get("geometry") or {}).get("type") == "Point"
               and (f.get("properties") or {}).get("role") == "home" for f in feats or [])


def brief(exc: ValidationError) -> str:
    """A pydantic error in one line per problem: `field.path: message`."""
    def msg(e) -> str:
        return "unknown field (not a mission setting)" if e["type"] == "extra_forbidden" \
            else e["msg"]
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'mission'}: {msg(e)}"
                     for e in exc.errors(include_url=False))


def parse_mission_spec(data) -> MissionSpec:
    """Validate a mission definition (a dict). Raises ValueError naming every bad field."""
    if not isinstance(data, dict):
        raise ValueError("a mission must be a map of fields")
    try:
        return MissionSpec.model_validate(data)
    except ValidationError as exc:
        raise ValueError(f"invalid mission: {brief(exc)}") from None
