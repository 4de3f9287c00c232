"""The ground station's HTTP face: REST under /api/v1 (OpenAPI at /api/v1/openapi.json), the live
stream (WebSocket /api/v1/stream, server-sent events /api/v1/stream/sse) and the web page (/).

One router an area (ground_station/api/routes/); what the routes depend on, the station and the
caller, are FastAPI dependencies (ground_station/api/deps.py: get_station, principal,
operator), so a test can build the app on an in-process station (TestClient) and override them.
Auth: deps.py. Database unusable: 503 with the reason.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from pathlib import Path

from fastapi import FastAPI
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from ground_station.api.deps import API
from ground_station.api.routes import (commands, detections, maps, missions, records, stream,
                                       system, vehicles)
from ground_station.auth import RefusalLimiter, TokenAuth
from ground_station.station import GroundStation
from ground_station.store import StoreUnavailable

log = logging.getLogger("sar.ground_station.api")
WEB = Path(__file__).resolve().parents[1] / "web"
ROUTERS = (system, vehicles, missions, commands, detections, records, maps, stream)
# Leaflet, installed from npm by `make web` (ground_station/web/package-lock.json)
LEAFLET = WEB / "node_modules" / "leaflet" / "dist"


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

    @contextlib.asynccontextmanager
    async def lifespan(app):
        station.attach_loop(asyncio.get_running_loop())
        task = asyncio.create_task(station.ticker())
        yield
        task.cancel()

    app = FastAPI(title="SAR ground station", version="1.0",
                  description=__doc__, lifespan=lifespan, openapi_url=f"{API}/openapi.json",
                  docs_url=f"{API}/docs", redoc_url=None)
    app.state.station = station
    app.state.auth = auth
    app.state.refusals = RefusalLimiter(gs_cfg.refusal_audit_interval_s)
    app.state.started = time.time()
    app.add_middleware(CORSMiddleware, allow_origins=list(gs_cfg.cors_origins),
                       allow_methods=["GET", "POST"], allow_headers=["Authorization",
                                                                      "Content-Type"],
                       allow_credentials=False)
    app.add_middleware(BodyLimit, limit=gs_cfg.max_upload_bytes)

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

    for area in ROUTERS:
        app.include_router(area.router, prefix=API)

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(WEB / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/vendor/leaflet", StaticFiles(directory=LEAFLET, check_dir=False), name="leaflet")
    app.mount("/static", StaticFiles(directory=WEB), name="static")
    return app
