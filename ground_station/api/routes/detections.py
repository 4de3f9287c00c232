"""Detections (with crops and the operator's review) and confirmed persons."""
from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Path as PathParam, Query, Response

from ground_station.api import models
from ground_station.api.deps import Review, VEHICLE_PATTERN, get_station, operator, principal
from ground_station.auth import Principal
from ground_station.station import GroundStation

router = APIRouter(tags=["detections"])


def mission_filter(mission: str | None = Query(
        None, min_length=1, max_length=80, pattern=r"^[A-Za-z0-9_.:\-]+$",
        description="only what this mission found or flew (a mission id); unset: all"),
        station: GroundStation = Depends(get_station)) -> str | None:
    if mission is not None and station.store.get_mission(mission) is None:
        raise HTTPException(404, f"no mission {mission!r} (the mission filter names a mission "
                            "id from GET /missions)")
    return mission


@router.get("/detections", response_model=list[models.DetectionRecord])
def detections(vehicle: str | None = Query(None, pattern=VEHICLE_PATTERN),
               min_score: float | None = Query(None, ge=0, le=1),
               review: Literal["unreviewed", "confirmed", "rejected"] | None = None,
               since: float | None = Query(None, description="sim time [s]"),
               until: float | None = None,
               after_id: int | None = Query(None, ge=0, le=2**62),
               limit: int = Query(100, ge=1, le=1000),
               offset: int = Query(0, ge=0, le=10**9),
               mission: str | None = Depends(mission_filter),
               station: GroundStation = Depends(get_station),
               p: Principal = Depends(principal)):
    """Stored detections, newest first."""
    return station.store.list_detections(vehicle, min_score, review, since, until,
                                         after_id, limit, offset, mission)


@router.get("/detections/{det_id}", response_model=models.DetectionRecord)
def detection(det_id: int = PathParam(ge=0, le=2**62),
              station: GroundStation = Depends(get_station), p: Principal = Depends(principal)):
    d = station.store.get_detection(det_id)
    if d is None:
        raise HTTPException(404, f"no detection {det_id}")
    return d


@router.get("/detections/{det_id}/crop.jpg", response_class=Response)
def detection_crop(det_id: int = PathParam(ge=0, le=2**62),
                   station: GroundStation = Depends(get_station),
                   p: Principal = Depends(principal)):
    crop = station.store.detection_crop(det_id)
    if crop is None:
        raise HTTPException(404, f"no crop for detection {det_id}")
    return Response(crop, media_type="image/jpeg")


@router.post("/detections/{det_id}/review", response_model=models.DetectionRecord)
def review_detection(review: Review, det_id: int = PathParam(ge=0, le=2**62),
                     station: GroundStation = Depends(get_station),
                     p: Principal = Depends(operator)):
    """Operator confirms or rejects a detection (audited)."""
    if station.store.get_detection(det_id) is None:
        raise HTTPException(404, f"no detection {det_id}")
    station.store.review_detection(det_id, review.verdict, p.subject, review.note)
    station.audit(level="info", actor=p.subject, action=f"detection.{review.verdict}",
                  text=f"{p.subject}: detection {det_id} {review.verdict}"
                  + (f" ({review.note})" if review.note else ""),
                  detail={"detection_id": det_id}, stamp=station.clock.now())
    d = station.store.get_detection(det_id)
    station.broadcast({"type": "review", **d})
    return d


def persons_latlon(station: GroundStation, mission: str | None = None) -> list[dict]:
    out = station.store.list_persons(mission)
    home = station.home()
    for q in out:
        if q["lat"] is None and home is not None:
            q["lat"], q["lon"] = station.enu_to_latlon(q["world_pos"][0], q["world_pos"][1],
                                                       home)
    return out


@router.get("/persons", response_model=list[models.PersonRecord])
def persons(mission: str | None = Depends(mission_filter),
            station: GroundStation = Depends(get_station), p: Principal = Depends(principal)):
    """Confirmed persons (from the detectors' cross-frame confirmation), each once (reports
    of the same person merged), with the mission it was found in."""
    return persons_latlon(station, mission)


@router.post("/persons/{vehicle}/{person_id}/review", response_model=models.PersonRecord)
def review_person(review: Review, person_id: str = PathParam(max_length=64),
                  vehicle: str = PathParam(pattern=VEHICLE_PATTERN),
                  station: GroundStation = Depends(get_station),
                  p: Principal = Depends(operator)):
    """Operator confirms or rejects a person (audited, stored, sent to the planner: a rejected
    candidate is not inspected again, a confirmed one counts as found and is inspected)."""
    person = station.review_person(p.subject, vehicle, person_id, review.verdict, review.note)
    if person is None:
        raise HTTPException(404, f"no person {vehicle}/{person_id}")
    return person


@router.get("/persons/{vehicle}/{person_id}/crop.jpg", response_class=Response)
def person_crop(person_id: str, vehicle: str = PathParam(pattern=VEHICLE_PATTERN),
                station: GroundStation = Depends(get_station),
                p: Principal = Depends(principal)):
    crop = station.store.person_crop(vehicle, person_id)
    if crop is None:
        raise HTTPException(404, f"no crop for person {vehicle}/{person_id}")
    return Response(crop, media_type="image/jpeg")
