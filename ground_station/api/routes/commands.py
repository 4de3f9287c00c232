"""rtl / land / hold for one vehicle or the fleet."""
from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Path as PathParam

from ground_station.api import models
from ground_station.api.deps import AutopilotCommand, get_station, operator, principal
from ground_station.auth import Principal
from ground_station.station import GroundStation

router = APIRouter(tags=["commands"])


@router.post("/commands", response_model=models.AutopilotCommandAnswer)
def command(cmd: AutopilotCommand, station: GroundStation = Depends(get_station),
            p: Principal = Depends(operator)):
    """rtl / land / hold for one vehicle or the fleet: AutopilotCommand to each vehicle's
    autopilot and a MissionCommand to the planner."""
    return station.autopilot_command(p.subject, cmd.command, cmd.vehicle)


@router.get("/commands/{command_id}")
def command_state(command_id: str = PathParam(pattern=r"^[0-9a-f]{1,32}$"),
                  station: GroundStation = Depends(get_station),
                  p: Principal = Depends(principal)):
    """Where a command sent from this station stands: pending (not yet acknowledged by every
    vehicle's executor: resent meanwhile), done, refused or expired; with the command as
    sent and the coordinator's answer."""
    state = station.command_state(command_id)
    if state is None:
        raise HTTPException(404, f"no command {command_id!r} was sent from this station")
    return state
