"""The audit log, the flown tracks and the exports (GeoJSON, KML)."""
from __future__ import annotations

import json
from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Response

from ground_station import missions as ms
from ground_station.api import models
from ground_station.api.deps import VEHICLE_PATTERN, get_station, principal
from ground_station.api.routes.detections import mission_filter, persons_latlon
from ground_station.auth import Principal
from ground_station.station import GroundStation

router = APIRouter()


@router.get("/events", tags=["events"], response_model=list[models.EventRecord])
def events(after_id: int | None = Query(None, ge=0, le=2**62),
           level: Literal["debug", "info", "warning", "error", "alert"] | None = None,
           actor: str | None = Query(None, max_length=64),
           limit: int = Query(200, ge=1, le=5000),
           station: GroundStation = Depends(get_station), p: Principal = Depends(principal)):
    """The audit log (who commanded what, when) and the services' events, newest first."""
    return station.store.list_events(after_id, level, actor, limit)


@router.get("/tracks", tags=["exports"])
def tracks(vehicle: str | None = Query(None, pattern=VEHICLE_PATTERN),
           limit: int = Query(20000, ge=1, le=200000),
           mission: str | None = Depends(mission_filter),
           station: GroundStation = Depends(get_station), p: Principal = Depends(principal)):
    """Down-sampled flown tracks, ENU: {vehicle: [[t, x, y, z], ...]}."""
    return station.store.tracks(vehicle, limit, mission)


def home_or_409(station: GroundStation):
    home = station.home()
    if home is None:
        raise HTTPException(409, "no geodetic home known (no autopilot reported one, no "
                            "mission has one, ground_station.home_lat/lon unset)")
    return home


def tracks_geojson(station: GroundStation, mission: str | None = None) -> dict:
    home = home_or_409(station)
    return ms.tracks_geojson(station.store.tracks(mission_id=mission),
                             lambda x, y: station.enu_to_latlon(x, y, home))


@router.get("/export/persons.geojson", tags=["exports"])
def export_persons_geojson(mission: str | None = Depends(mission_filter),
                           station: GroundStation = Depends(get_station),
                           p: Principal = Depends(principal)):
    return Response(json.dumps(ms.persons_geojson(persons_latlon(station, mission))),
                    media_type="application/geo+json")


@router.get("/export/tracks.geojson", tags=["exports"])
def export_tracks_geojson(mission: str | None = Depends(mission_filter),
                          station: GroundStation = Depends(get_station),
                          p: Principal = Depends(principal)):
    return Response(json.dumps(tracks_geojson(station, mission)),
                    media_type="application/geo+json")


@router.get("/export/sar.kml", tags=["exports"])
def export_kml(mission: str | None = Depends(mission_filter),
               station: GroundStation = Depends(get_station), p: Principal = Depends(principal)):
    """Found persons and flown tracks as KML."""
    return Response(ms.kml(ms.persons_geojson(persons_latlon(station, mission)),
                           tracks_geojson(station, mission)),
                    media_type="application/vnd.google-earth.kml+xml")
