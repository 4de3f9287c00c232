"""What every route of the ground station's API depends on: the station and the caller
(FastAPI dependencies, so a test can override them), the request models and the error shape.

Auth: `Authorization: Bearer <token>`; GET requests and the stream may pass `?token=` instead
(an <img> or a WebSocket cannot set headers). viewer reads; operator also commands and edits.
Missing or unknown token: 401; a viewer commanding: 403.
"""
from __future__ import annotations

from typing import Literal

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ground_station.auth import Principal, TokenAuth
from ground_station.station import GroundStation

API = "/api/v1"
VEHICLE_PATTERN = r"^[a-z][a-z0-9_]{0,31}$"
VEHICLE_OR_FLEET = r"^([a-z][a-z0-9_]{0,31})?$"

bearer = HTTPBearer(auto_error=False, description="viewer or operator token")


def get_station(request: Request) -> GroundStation:
    return request.app.state.station


def get_auth(request: Request) -> TokenAuth:
    return request.app.state.auth


def principal(request: Request,
              cred: HTTPAuthorizationCredentials | None = Depends(bearer),
              auth: TokenAuth = Depends(get_auth)) -> Principal:
    token = cred.credentials if cred else None
    if token is None and request.method == "GET":
        token = request.query_params.get("token")
    if not token:
        raise HTTPException(401, "missing bearer token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})
    p = auth.lookup(token)
    if p is None:
        raise HTTPException(401, "unknown or revoked token",
                            headers={"WWW-Authenticate": 'Bearer error="invalid_token"'})
    return p


def operator(p: Principal = Depends(principal)) -> Principal:
    if not p.has("operator"):
        raise HTTPException(403, f"{p.subject} has role {p.role}; this needs operator")
    return p


def unprocessable(what: str, exc: Exception) -> HTTPException:
    return HTTPException(422, detail=[{"loc": ["body", what], "msg": str(exc),
                                       "type": "value_error"}])


class Target(BaseModel):
    model_config = ConfigDict(extra="forbid")
    vehicle: str = Field("", pattern=VEHICLE_OR_FLEET, description="vehicle id; \"\" = fleet")

    @field_validator("vehicle")
    @classmethod
    def _not_fleet(cls, v: str) -> str:
        if v == "fleet":
            raise ValueError("'fleet' is not a vehicle id: use \"\" for the whole fleet")
        return v


class AutopilotCommand(Target):
    command: Literal["rtl", "land", "hold"]


class Review(BaseModel):
    model_config = ConfigDict(extra="forbid")
    verdict: Literal["confirmed", "rejected", "unreviewed"]
    note: str = Field("", max_length=500)
