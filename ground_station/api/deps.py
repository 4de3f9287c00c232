"""What every route of the ground station's API depends on: the station and the caller
(FastAPI dependencies, so a test can override them), the request models and the error shape.

Auth: `Authorization: Bearer <token>`; GET requests and the stream may pass `?token=` instead
(an <img> or a WebSocket cannot set headers). viewer reads; operator also commands and edits.
Missing, unknown, expired or (off loopback) development token: 401; a viewer commanding: 403.
Every refusal is audited (action `auth.refused`, rate-limited per client and reason).
"""
from __future__ import annotations

from typing import Literal

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ground_station.auth import REFUSAL_TEXT, Principal, TokenAuth
from ground_station.station import GroundStation

API = "/api/v1"
VEHICLE_PATTERN = r"^[a-z][a-z0-9_]{0,31}$"
VEHICLE_OR_FLEET = r"^([a-z][a-z0-9_]{0,31})?$"

bearer = HTTPBearer(auto_error=False, description="viewer or operator token")


def get_station(request: Request) -> GroundStation:
    return request.app.state.station


def get_auth(request: Request) -> TokenAuth:
    return request.app.state.auth


def audit_refusal(conn, reason: str, subject: str = "") -> None:
    """Record a refused request (Request or WebSocket) in the audit log."""
    station: GroundStation = conn.app.state.station
    client = conn.client.host if conn.client else "?"
    folded = conn.app.state.refusals.admit((client, reason))
    if folded is None:
        return
    method = getattr(conn, "method", "WEBSOCKET")
    station.audit_refusal(actor=subject or "anonymous", reason=reason,
                          text=f"{method} {conn.url.path} from {client}: {REFUSAL_TEXT[reason]}",
                          detail={"client": client, "method": method, "path": conn.url.path,
                                  "folded": folded})


def principal(request: Request,
              cred: HTTPAuthorizationCredentials | None = Depends(bearer),
              auth: TokenAuth = Depends(get_auth)) -> Principal:
    token = cred.credentials if cred else None
    if token is None and request.method == "GET":
        token = request.query_params.get("token")
    verdict = auth.check(token)
    if verdict.principal is None:
        audit_refusal(request, verdict.reason)
        challenge = "Bearer" if verdict.reason == "missing" else 'Bearer error="invalid_token"'
        raise HTTPException(401, REFUSAL_TEXT[verdict.reason],
                            headers={"WWW-Authenticate": challenge})
    return verdict.principal


def operator(request: Request, p: Principal = Depends(principal)) -> Principal:
    if not p.has("operator"):
        audit_refusal(request, "forbidden", p.subject)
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
