"""Liveness and identity."""
from __future__ import annotations

from fastapi import APIRouter, Depends
from pydantic import BaseModel

from ground_station.api.deps import get_station, principal
from ground_station.auth import Principal
from ground_station.station import GroundStation

router = APIRouter(tags=["system"])


class DbState(BaseModel):
    available: bool
    error: str | None = None


class Health(BaseModel, extra="allow"):
    """ok, the database state, and the station's counters (clients, relay, drops)."""
    ok: bool
    db: DbState


class WhoAmI(BaseModel):
    subject: str
    role: str


@router.get("/health", response_model=Health)
def health(station: GroundStation = Depends(get_station)):
    """Liveness of the ground station itself (no token needed)."""
    return {"ok": True, "db": {"available": station.store.available,
                               "error": station.store.error},
            **station.stats()}


@router.get("/whoami", response_model=WhoAmI)
def whoami(p: Principal = Depends(principal)):
    return {"subject": p.subject, "role": p.role}
