"""The vehicles the station has seen: telemetry, link and service health, mission status."""
from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Path as PathParam

from ground_station.api.deps import VEHICLE_PATTERN, get_station, principal
from ground_station.auth import Principal
from ground_station.station import GroundStation

router = APIRouter(tags=["vehicles"])


@router.get("/vehicles")
def vehicles(station: GroundStation = Depends(get_station), p: Principal = Depends(principal)):
    """Every known vehicle: newest telemetry, link and service health, mission status."""
    with station.lock:
        lives = sorted(station.vehicles.values(), key=lambda v: v.vehicle)
    return [station.vehicle_view(v) for v in lives]


@router.get("/vehicles/{vehicle}")
def vehicle(vehicle: str = PathParam(pattern=VEHICLE_PATTERN),
            station: GroundStation = Depends(get_station), p: Principal = Depends(principal)):
    live = station.vehicles.get(vehicle)
    if live is None:
        raise HTTPException(404, f"no vehicle {vehicle!r} seen")
    return station.vehicle_view(live)
