"""rtl / land / hold for one vehicle or the fleet."""
from __future__ import annotations

from fastapi import APIRouter, Depends

from ground_station.api import models
from ground_station.api.deps import AutopilotCommand, get_station, operator
from ground_station.auth import Principal
from ground_station.station import GroundStation

router = APIRouter(tags=["commands"])


@router.post("/commands", response_model=models.AutopilotCommandAnswer)
def command(cmd: AutopilotCommand, station: GroundStation = Depends(get_station),
            p: Principal = Depends(operator)):
    """rtl / land / hold for one vehicle or the fleet: AutopilotCommand to each vehicle's
    autopilot and a MissionCommand to the planner."""
    return station.autopilot_command(p.subject, cmd.command, cmd.vehicle)
