"""Missions: plan without starting (the page's live preview), import a drawing (GeoJSON, .plan,
KML), validate, create (JSON or an uploaded .plan / GeoJSON), list, preview, export as a
QGroundControl .plan, and the actions that go to the planner (load, start, pause, resume,
abort)."""
from __future__ import annotations

import asyncio
import json
import time
import uuid
from typing import Literal

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, Response

from ground_station import missions as ms
from ground_station.api import models
from ground_station.api.deps import Target, get_station, operator, principal, unprocessable
from ground_station.auth import Principal
from ground_station.station import GroundStation

router = APIRouter(tags=["missions"])


def plan(station: GroundStation, spec: ms.MissionSpec):
    try:
        return ms.plan_mission(spec, station.cfg.planner)
    except Exception as exc:  # the planning library's complaint is about this input
        raise unprocessable("area", exc) from None


def create(station: GroundStation, spec: ms.MissionSpec, who: Principal,
           geofence_m: float | None = None) -> dict:
    area, mission_plan = plan(station, spec)
    mid = "m-" + uuid.uuid4().hex[:10]
    summary = ms.summary(area, mission_plan)
    if geofence_m is not None:
        summary["geofence_m"] = geofence_m
    mission = station.store.add_mission(mid, who.subject, spec.name,
                                        spec.model_dump(mode="json"), summary)
    station.previews.put(mid, ms.preview(area, mission_plan))
    station.audit(level="info", actor=who.subject, action="mission.create",
                  text=f"{who.subject}: created mission {mid} ({spec.name}, "
                  f"{summary['lanes']} lanes, {summary['area_m2']:.0f} m2)",
                  detail={"mission_id": mid}, stamp=station.clock.now())
    return mission


def stored(station: GroundStation, mission_id: str) -> dict:
    mis = station.store.get_mission(mission_id)
    if mis is None:
        raise HTTPException(404, f"no mission {mission_id!r}")
    return mis


def stored_plan(station: GroundStation, mis: dict):
    return plan(station, ms.MissionSpec.model_validate(mis["definition"]))


def fleet_view(station: GroundStation, spec: ms.MissionSpec
               ) -> tuple[list[str], dict[str, tuple[float, float]]]:
    """The vehicles a plan is for (the mission's own, else those seen alive, else the run's)
    and where each stands now (world ENU), as the planner would take them."""
    now = time.monotonic()
    with station.lock:
        lives = {v: (live.state, live.state_rx) for v, live in station.vehicles.items()}
    positions = {v: (float(s.pos[0]), float(s.pos[1])) for v, (s, _) in lives.items()
                 if s is not None}
    alive = sorted(v for v, (s, rx) in lives.items() if s is not None and now - rx < 3.0)
    return spec.vehicle_ids() or alive or sorted(lives), positions


GEOFENCE_QUERY = Query(None, gt=0, le=50_000, description="geofence: the largest horizontal "
                       "distance [m] from a vehicle's take-off point its route may reach (PX4 "
                       "GF_MAX_HOR_DIST); none: not checked")


@router.post("/missions/plan", response_model=models.PlanPreview, responses={
    422: {"description": "the definition or its area is invalid: detail names the field "
          "and the problem"}})
def plan_without_start(spec: ms.MissionSpec, geofence_m: float | None = GEOFENCE_QUERY,
                       station: GroundStation = Depends(get_station),
                       p: Principal = Depends(principal)):
    """Plan a mission without storing or starting it: the planner's own code on the vehicles
    that would fly it, where they stand. Answers each vehicle's lanes and route, flight time,
    energy against its battery budget (usable minus reserve), GSD, a person's size in pixels,
    and warnings: the area crossing a no-fly zone, lanes beyond the geofence, not enough
    battery (how many vehicles, how much area would fit)."""
    vehicles, positions = fleet_view(station, spec)
    try:
        return ms.plan_preview(spec, station.cfg.planner, vehicles, station.home(), positions,
                               geofence_m)
    except ValueError as exc:
        raise unprocessable("area", exc) from None


@router.post("/missions/import", response_model=models.AreaImport, openapi_extra={
    "requestBody": {"required": True, "content": {"application/octet-stream": {"schema": {
        "type": "string", "format": "binary",
        "description": "a GeoJSON, QGroundControl .plan or KML file"}}}}})
async def import_area(request: Request, filename: str = Query("", max_length=200),
                      station: GroundStation = Depends(get_station),
                      p: Principal = Depends(principal)):
    """Read an area file (GeoJSON, .plan, KML) into the page's editable drawing: a lon/lat
    FeatureCollection of the search area, no-fly zones and home. Nothing is stored."""
    raw = await request.body()
    try:
        area, alt = ms.import_area(raw, filename, station.home())
    except ValueError as exc:
        raise unprocessable("file", exc) from None
    return {"area": area, "altitude_m": alt}


@router.post("/missions/export.plan", tags=["exports"])
def export_drawn_plan(spec: ms.MissionSpec, station: GroundStation = Depends(get_station),
                      p: Principal = Depends(principal)):
    """A definition (the page's drawing) as a QGroundControl .plan, without storing it."""
    area, mission_plan = plan(station, spec)
    try:
        doc = ms.qgc_plan(area, mission_plan)
    except ValueError as exc:
        raise HTTPException(409, str(exc)) from None
    return Response(json.dumps(doc, indent=1), media_type="application/json", headers={
        "Content-Disposition": 'attachment; filename="drawing.plan"'})


@router.post("/missions/validate", response_model=models.MissionValidation)
def validate_mission(spec: ms.MissionSpec, station: GroundStation = Depends(get_station),
                     p: Principal = Depends(principal)):
    """Check a definition and preview its plan without storing it."""
    area, mission_plan = plan(station, spec)
    return {"valid": True, "preview": ms.preview(area, mission_plan)}


@router.post("/missions", status_code=201, response_model=models.MissionRecord)
def create_mission(spec: ms.MissionSpec, geofence_m: float | None = GEOFENCE_QUERY,
                   station: GroundStation = Depends(get_station),
                   p: Principal = Depends(operator)):
    """Create a mission from a GeoJSON area (the page's drawing: search area, no-fly zones,
    home) and its settings, kept as drawn in the record. Stored (committed) before the
    answer."""
    return create(station, spec, p, geofence_m)


@router.post("/missions/upload", status_code=201, response_model=models.MissionRecord,
             openapi_extra={
    "requestBody": {"required": True, "content": {"application/json": {"schema": {
        "type": "object", "description": "a QGroundControl .plan or a GeoJSON file"}}}}})
async def upload_mission(request: Request, name: str | None = Query(
        None, pattern=ms.NAME_PATTERN), altitude_m: float | None = Query(None, gt=0, le=500),
        side_overlap: float | None = Query(None, ge=0, lt=0.95),
        speed_mps: float | None = Query(None, gt=0, le=30),
        station: GroundStation = Depends(get_station), p: Principal = Depends(operator)):
    """Create a mission from an uploaded file (body = the file: a QGC .plan or GeoJSON).
    A .plan's survey altitude is used unless altitude_m is given."""
    raw = await request.body()
    try:
        data = json.loads(raw)
        if not isinstance(data, dict):
            raise ValueError("top level must be a JSON object")
    except (ValueError, UnicodeDecodeError) as exc:
        raise unprocessable("file", f"not a JSON file: {exc}") from None
    fields = {"name": name or str(data.get("name") or "upload")[:80],
              "altitude_m": altitude_m, "side_overlap": side_overlap, "speed_mps": speed_mps}
    if data.get("fileType") == "Plan":
        try:
            area = ms.SearchArea.from_plan(data, name=fields["name"])
        except Exception as exc:
            raise unprocessable("file", exc) from None
        fields["area"] = area.to_geojson()
        if fields["altitude_m"] is None and area.altitude_hint_m:
            fields["altitude_m"] = area.altitude_hint_m
    else:
        fields["area"] = data
    try:
        spec = ms.MissionSpec.model_validate(fields)
    except Exception as exc:
        raise unprocessable("file", exc) from None
    return await asyncio.to_thread(create, station, spec, p)


@router.get("/missions", response_model=list[models.MissionRecord])
def list_missions(station: GroundStation = Depends(get_station),
                  p: Principal = Depends(principal)):
    return station.store.list_missions()


@router.get("/missions/{mission_id}", response_model=models.MissionRecord)
def get_mission(mission_id: str, station: GroundStation = Depends(get_station),
                p: Principal = Depends(principal)):
    return stored(station, mission_id)


@router.get("/missions/{mission_id}/preview")
def preview_mission(mission_id: str, station: GroundStation = Depends(get_station),
                    p: Principal = Depends(principal)):
    """The plan in ENU metres (area, lanes, route) plus its GeoJSON. A stored mission never
    changes: its plan is computed once (it takes the planner hundreds of ms)."""
    got = station.previews.get(mission_id)
    if got is None:
        got = ms.preview(*stored_plan(station, stored(station, mission_id)))
        station.previews.put(mission_id, got)
    return got


@router.get("/missions/{mission_id}/export.plan", tags=["exports"])
def export_plan(mission_id: str, station: GroundStation = Depends(get_station),
                p: Principal = Depends(principal)):
    """The mission as a QGroundControl .plan."""
    area, mission_plan = stored_plan(station, stored(station, mission_id))
    try:
        doc = ms.qgc_plan(area, mission_plan)
    except ValueError as exc:
        raise HTTPException(409, str(exc)) from None
    return Response(json.dumps(doc, indent=1), media_type="application/json", headers={
        "Content-Disposition": f'attachment; filename="{mission_id}.plan"'})


@router.post("/missions/{mission_id}/{action}", response_model=models.MissionCommandAnswer)
def mission_action(mission_id: str, action: Literal["load", "start", "pause", "resume",
                                                    "abort"],
                   target: Target | None = Body(None),
                   station: GroundStation = Depends(get_station),
                   p: Principal = Depends(operator)):
    """Send the mission command to the planner (MissionCommandMsg on sar/fleet/mission/
    command). load/start carry the mission definition in args. The audit event is
    committed before the command is sent."""
    mis = stored(station, mission_id)
    target = target or Target()
    args = ms.mission_args(mis) if action in ("load", "start") else {}
    state = {"start": "started", "pause": "paused", "resume": "started",
             "abort": "aborted", "load": "loaded"}[action]
    station.store.set_mission_state(mission_id, state)
    return station.mission_command(p.subject, action, mission_id, target.vehicle, args)
