"""The ground station's HTTP face: REST under /api/v1 (OpenAPI at /api/v1/openapi.json), the live
stream (WebSocket /api/v1/stream, server-sent events /api/v1/stream/sse) and the web page (/).

Auth: `Authorization: Bearer <token>`; GET requests and the stream may pass `?token=` instead
(an <img> or a WebSocket cannot set headers). viewer reads; operator also commands and edits.
Missing or unknown token: 401; a viewer commanding: 403. Database unusable: 503 with the reason.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
import uuid
from pathlib import Path
from typing import Literal

from fastapi import Body, Depends, FastAPI, HTTPException, Path as PathParam, Query, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.encoders import jsonable_encoder
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, field_validator
from starlette.websockets import WebSocketDisconnect

from ground_station import missions as ms
from ground_station.auth import Principal, TokenAuth
from ground_station.station import GroundStation, plain
from ground_station.store import StoreUnavailable

log = logging.getLogger("sar.ground_station.api")
WEB = Path(__file__).resolve().parent / "web"
API = "/api/v1"
VEHICLE_PATTERN = r"^[a-z][a-z0-9_]{0,31}$"
VEHICLE_OR_FLEET = r"^([a-z][a-z0-9_]{0,31})?$"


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


class BodyLimit:
    """Reject request bodies over `limit` bytes with 413 (by Content-Length, or while reading a
    chunked body), before any handler buffers them."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        cl = headers.get(b"content-length")
        too_big = False
        if cl is not None:
            try:
                too_big = int(cl) > self.limit
            except ValueError:
                too_big = True
        if not too_big:
            chunks, size, more = [], 0, True
            while more:
                msg = await receive()
                if msg["type"] != "http.request":
                    return await self.app(scope, _replay([], msg), send)
                chunks.append(msg.get("body", b""))
                size += len(chunks[-1])
                more = msg.get("more_body", False)
                if size > self.limit:
                    too_big = True
                    break
        if too_big:
            body = json.dumps({"detail": f"request body larger than {self.limit} bytes "
                               "(ground_station.max_upload_bytes)"}).encode()
            await send({"type": "http.response.start", "status": 413,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body})
            return
        return await self.app(scope, _replay(chunks, None), send)


def _replay(chunks: list[bytes], final):
    body = b"".join(chunks)
    sent = False

    async def receive():
        nonlocal sent
        if not sent:
            sent = True
            if final is not None:
                return final
            return {"type": "http.request", "body": body, "more_body": False}
        await asyncio.Event().wait()  # nothing more: wait like a quiet client (until cancelled)
    return receive


def create_app(station: GroundStation) -> FastAPI:
    gs_cfg = station.gs
    auth = TokenAuth(gs_cfg)
    bearer = HTTPBearer(auto_error=False, description="viewer or operator token")

    @contextlib.asynccontextmanager
    async def lifespan(app):
        station.attach_loop(asyncio.get_running_loop())
        task = asyncio.create_task(station.ticker())
        yield
        task.cancel()

    app = FastAPI(title="SAR ground station", version="1.0",
                  description=__doc__, lifespan=lifespan, openapi_url=f"{API}/openapi.json",
                  docs_url=f"{API}/docs", redoc_url=None)
    app.add_middleware(CORSMiddleware, allow_origins=list(gs_cfg.cors_origins),
                       allow_methods=["GET", "POST"], allow_headers=["Authorization",
                                                                      "Content-Type"],
                       allow_credentials=False)
    app.add_middleware(BodyLimit, limit=gs_cfg.max_upload_bytes)

    # ------------------------------------------------------------------ errors
    @app.exception_handler(StoreUnavailable)
    async def _store_down(request, exc: StoreUnavailable):
        return JSONResponse({"detail": f"persistence unavailable: {exc}"}, status_code=503)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request, exc: RequestValidationError):
        errors = jsonable_encoder(exc.errors(), custom_encoder={bytes: lambda b: b.decode(
            "utf-8", "replace")})
        for e in errors:  # the input echo can be large or binary: keep it short
            if "input" in e:
                e["input"] = repr(e["input"])[:200]
            e.pop("ctx", None)
        message = "; ".join(f"{'.'.join(str(p) for p in e.get('loc', []))}: {e.get('msg')}"
                            for e in errors)
        return JSONResponse({"detail": errors, "message": message}, status_code=422)

    def unprocessable(what: str, exc: Exception) -> HTTPException:
        return HTTPException(422, detail=[{"loc": ["body", what], "msg": str(exc),
                                           "type": "value_error"}])

    # ------------------------------------------------------------------ auth
    def principal(request: Request,
                  cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> Principal:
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

    # ------------------------------------------------------------------ basics
    @app.get(f"{API}/health", tags=["system"])
    def health():
        """Liveness of the ground station itself (no token needed)."""
        return {"ok": True, "db": {"available": station.store.available,
                                   "error": station.store.error},
                **station.stats()}

    @app.get(f"{API}/whoami", tags=["system"])
    def whoami(p: Principal = Depends(principal)):
        return {"subject": p.subject, "role": p.role}

    # ------------------------------------------------------------------ vehicles
    @app.get(f"{API}/vehicles", tags=["vehicles"])
    def vehicles(p: Principal = Depends(principal)):
        """Every known vehicle: newest telemetry, link and service health, mission status."""
        with station.lock:
            lives = sorted(station.vehicles.values(), key=lambda v: v.vehicle)
        return [station.vehicle_view(v) for v in lives]

    @app.get(f"{API}/vehicles/{{vehicle}}", tags=["vehicles"])
    def vehicle(vehicle: str = PathParam(pattern=VEHICLE_PATTERN),
                p: Principal = Depends(principal)):
        live = station.vehicles.get(vehicle)
        if live is None:
            raise HTTPException(404, f"no vehicle {vehicle!r} seen")
        return station.vehicle_view(live)

    # ------------------------------------------------------------------ missions
    def _plan(spec: ms.MissionSpec):
        try:
            return ms.plan_mission(spec, station.cfg.planner)
        except Exception as exc:  # the planning library's complaint is about this input
            raise unprocessable("area", exc) from None

    def _create(spec: ms.MissionSpec, who: Principal) -> dict:
        area, plan = _plan(spec)
        mid = "m-" + uuid.uuid4().hex[:10]
        summary = ms.summary(area, plan)
        mission = station.store.add_mission(mid, who.subject, spec.name,
                                            spec.model_dump(mode="json"), summary)
        station.audit(level="info", actor=who.subject, action="mission.create",
                      text=f"{who.subject}: created mission {mid} ({spec.name}, "
                      f"{summary['lanes']} lanes, {summary['area_m2']:.0f} m2)",
                      detail={"mission_id": mid}, stamp=station.clock.now())
        return mission

    @app.post(f"{API}/missions/validate", tags=["missions"])
    def validate_mission(spec: ms.MissionSpec, p: Principal = Depends(principal)):
        """Check a definition and preview its plan without storing it."""
        area, plan = _plan(spec)
        return {"valid": True, "preview": ms.preview(area, plan)}

    @app.post(f"{API}/missions", tags=["missions"], status_code=201)
    def create_mission(spec: ms.MissionSpec, p: Principal = Depends(operator)):
        """Create a mission from a GeoJSON area. Stored (committed) before the answer."""
        return _create(spec, p)

    @app.post(f"{API}/missions/upload", tags=["missions"], status_code=201, openapi_extra={
        "requestBody": {"required": True, "content": {"application/json": {"schema": {
            "type": "object", "description": "a QGroundControl .plan or a GeoJSON file"}}}}})
    async def upload_mission(request: Request, name: str | None = Query(
            None, pattern=ms.NAME_PATTERN), altitude_m: float | None = Query(None, gt=0, le=500),
            side_overlap: float | None = Query(None, ge=0, lt=0.95),
            speed_mps: float | None = Query(None, gt=0, le=30),
            p: Principal = Depends(operator)):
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
        return await asyncio.to_thread(_create, spec, p)

    @app.get(f"{API}/missions", tags=["missions"])
    def list_missions(p: Principal = Depends(principal)):
        return station.store.list_missions()

    def _mission(mission_id: str) -> dict:
        mis = station.store.get_mission(mission_id)
        if mis is None:
            raise HTTPException(404, f"no mission {mission_id!r}")
        return mis

    def _mission_plan(mis: dict):
        spec = ms.MissionSpec.model_validate(mis["definition"])
        return _plan(spec)

    @app.get(f"{API}/missions/{{mission_id}}", tags=["missions"])
    def get_mission(mission_id: str, p: Principal = Depends(principal)):
        return _mission(mission_id)

    @app.get(f"{API}/missions/{{mission_id}}/preview", tags=["missions"])
    def preview_mission(mission_id: str, p: Principal = Depends(principal)):
        """The plan in ENU metres (area, lanes, route) plus its GeoJSON."""
        return ms.preview(*_mission_plan(_mission(mission_id)))

    @app.get(f"{API}/missions/{{mission_id}}/export.plan", tags=["exports"])
    def export_plan(mission_id: str, p: Principal = Depends(principal)):
        """The mission as a QGroundControl .plan."""
        mis = _mission(mission_id)
        area, plan = _mission_plan(mis)
        try:
            doc = ms.qgc_plan(area, plan)
        except ValueError as exc:
            raise HTTPException(409, str(exc)) from None
        return Response(json.dumps(doc, indent=1), media_type="application/json", headers={
            "Content-Disposition": f'attachment; filename="{mission_id}.plan"'})

    @app.post(f"{API}/missions/{{mission_id}}/{{action}}", tags=["missions"])
    def mission_action(mission_id: str, action: Literal["load", "start", "pause", "resume",
                                                        "abort"],
                       target: Target | None = Body(None), p: Principal = Depends(operator)):
        """Send the mission command to the planner (MissionCommandMsg on sar/fleet/mission/
        command). load/start carry the mission definition in args. The audit event is
        committed before the command is sent."""
        mis = _mission(mission_id)
        target = target or Target()
        args = ms.mission_args(mis) if action in ("load", "start") else {}
        state = {"start": "started", "pause": "paused", "resume": "started",
                 "abort": "aborted", "load": "loaded"}[action]
        station.store.set_mission_state(mission_id, state)
        return station.mission_command(p.subject, action, mission_id, target.vehicle, args)

    # ------------------------------------------------------------------ commands
    @app.post(f"{API}/commands", tags=["commands"])
    def command(cmd: AutopilotCommand, p: Principal = Depends(operator)):
        """rtl / land / hold for one vehicle or the fleet: AutopilotCommand to each vehicle's
        autopilot and a MissionCommand to the planner."""
        return station.autopilot_command(p.subject, cmd.command, cmd.vehicle)

    # ------------------------------------------------------------------ detections, persons
    @app.get(f"{API}/detections", tags=["detections"])
    def detections(vehicle: str | None = Query(None, pattern=VEHICLE_PATTERN),
                   min_score: float | None = Query(None, ge=0, le=1),
                   review: Literal["unreviewed", "confirmed", "rejected"] | None = None,
                   since: float | None = Query(None, description="sim time [s]"),
                   until: float | None = None,
                   after_id: int | None = Query(None, ge=0, le=2**62),
                   limit: int = Query(100, ge=1, le=1000),
                   offset: int = Query(0, ge=0, le=10**9),
                   p: Principal = Depends(principal)):
        """Stored detections, newest first."""
        return station.store.list_detections(vehicle, min_score, review, since, until,
                                             after_id, limit, offset)

    @app.get(f"{API}/detections/{{det_id}}", tags=["detections"])
    def detection(det_id: int = PathParam(ge=0, le=2**62), p: Principal = Depends(principal)):
        d = station.store.get_detection(det_id)
        if d is None:
            raise HTTPException(404, f"no detection {det_id}")
        return d

    @app.get(f"{API}/detections/{{det_id}}/crop.jpg", tags=["detections"],
             response_class=Response)
    def detection_crop(det_id: int = PathParam(ge=0, le=2**62),
                       p: Principal = Depends(principal)):
        crop = station.store.detection_crop(det_id)
        if crop is None:
            raise HTTPException(404, f"no crop for detection {det_id}")
        return Response(crop, media_type="image/jpeg")

    @app.post(f"{API}/detections/{{det_id}}/review", tags=["detections"])
    def review_detection(review: Review, det_id: int = PathParam(ge=0, le=2**62),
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

    @app.get(f"{API}/persons", tags=["detections"])
    def persons(p: Principal = Depends(principal)):
        """Confirmed persons (from the detectors' cross-frame confirmation)."""
        return _persons_latlon()

    def _persons_latlon() -> list[dict]:
        out = station.store.list_persons()
        home = station.home()
        for q in out:
            if q["lat"] is None and home is not None:
                q["lat"], q["lon"] = station.enu_to_latlon(q["world_pos"][0], q["world_pos"][1],
                                                           home)
        return out

    @app.get(f"{API}/persons/{{vehicle}}/{{person_id}}/crop.jpg", tags=["detections"],
             response_class=Response)
    def person_crop(person_id: str, vehicle: str = PathParam(pattern=VEHICLE_PATTERN),
                    p: Principal = Depends(principal)):
        crop = station.store.person_crop(vehicle, person_id)
        if crop is None:
            raise HTTPException(404, f"no crop for person {vehicle}/{person_id}")
        return Response(crop, media_type="image/jpeg")

    # ------------------------------------------------------------------ events, tracks
    @app.get(f"{API}/events", tags=["events"])
    def events(after_id: int | None = Query(None, ge=0, le=2**62),
               level: Literal["debug", "info", "warning", "error", "alert"] | None = None,
               actor: str | None = Query(None, max_length=64),
               limit: int = Query(200, ge=1, le=5000), p: Principal = Depends(principal)):
        """The audit log (who commanded what, when) and the services' events, newest first."""
        return station.store.list_events(after_id, level, actor, limit)

    @app.get(f"{API}/tracks", tags=["exports"])
    def tracks(vehicle: str | None = Query(None, pattern=VEHICLE_PATTERN),
               limit: int = Query(20000, ge=1, le=200000), p: Principal = Depends(principal)):
        """Down-sampled flown tracks, ENU: {vehicle: [[t, x, y, z], ...]}."""
        return station.store.tracks(vehicle, limit)

    def _home_or_409():
        home = station.home()
        if home is None:
            raise HTTPException(409, "no geodetic home known (no autopilot reported one, no "
                                "mission has one, ground_station.home_lat/lon unset)")
        return home

    def _tracks_gj():
        home = _home_or_409()
        return ms.tracks_geojson(station.store.tracks(),
                                 lambda x, y: station.enu_to_latlon(x, y, home))

    @app.get(f"{API}/export/persons.geojson", tags=["exports"])
    def export_persons_geojson(p: Principal = Depends(principal)):
        return Response(json.dumps(ms.persons_geojson(_persons_latlon())),
                        media_type="application/geo+json")

    @app.get(f"{API}/export/tracks.geojson", tags=["exports"])
    def export_tracks_geojson(p: Principal = Depends(principal)):
        return Response(json.dumps(_tracks_gj()), media_type="application/geo+json")

    @app.get(f"{API}/export/sar.kml", tags=["exports"])
    def export_kml(p: Principal = Depends(principal)):
        """Found persons and flown tracks as KML."""
        return Response(ms.kml(ms.persons_geojson(_persons_latlon()), _tracks_gj()),
                        media_type="application/vnd.google-earth.kml+xml")

    # ------------------------------------------------------------------ live stream
    @app.websocket(f"{API}/stream")
    async def stream(ws: WebSocket):
        """Live stream: a snapshot, then JSON messages (state per vehicle at stream_rate_hz,
        link, detection, person, event, mission_status, plan, track, review). ?token= required."""
        await ws.accept()
        who = auth.lookup(ws.query_params.get("token"))
        if who is None:
            await ws.close(code=4401, reason="missing or unknown token (?token=...)")
            return
        client = station.add_client(f"ws:{who.subject}@{ws.client.host if ws.client else '?'}")

        async def watch_close():
            with contextlib.suppress(Exception):
                while True:
                    msg = await ws.receive()
                    if msg["type"] == "websocket.disconnect":
                        # 1011: no pong (keepalive timeout); 1005/1006: connection lost
                        # without a close frame (e.g. TCP_USER_TIMEOUT on a stalled reader)
                        if msg.get("code") in (1005, 1006, 1011):
                            client.dropped = f"connection lost (code {msg.get('code')})"
                        client.wake.set()
                        return
        closer = asyncio.create_task(watch_close())
        try:
            while not client.dropped:
                batch = await client.next_batch()
                if closer.done() or client.dropped:
                    break
                for text in batch:
                    await asyncio.wait_for(ws.send_text(text), gs_cfg.client_send_timeout_s)
                    client.sent += 1
            if client.dropped:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(ws.close(code=1013, reason=client.dropped[:120]), 1.0)
        except asyncio.TimeoutError:
            client.dropped = f"send blocked > {gs_cfg.client_send_timeout_s:g} s"
        except (WebSocketDisconnect, RuntimeError, OSError) as exc:
            if not closer.done():
                client.dropped = client.dropped or f"send failed ({type(exc).__name__})"
        finally:
            closer.cancel()
            station.remove_client(client)

    @app.get(f"{API}/stream/sse", tags=["system"])
    async def stream_sse(request: Request, p: Principal = Depends(principal)):
        """The live stream as server-sent events (same messages as the WebSocket)."""
        client = station.add_client(f"sse:{p.subject}")

        async def gen():
            try:
                while not client.dropped:
                    batch = await client.next_batch()
                    if await request.is_disconnected():
                        break
                    yield "".join(f"data: {t}\n\n" for t in batch)
                    client.sent += len(batch)
            finally:
                station.remove_client(client)
        return StreamingResponse(gen(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache"})

    # ------------------------------------------------------------------ page
    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(WEB / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=WEB), name="static")
    app.state.station = station
    app.state.started = time.time()
    return app
