"""The live stream: WebSocket and server-sent events (the same messages)."""
from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, Depends, Request, WebSocket
from fastapi.responses import StreamingResponse
from starlette.websockets import WebSocketDisconnect

from ground_station.api.deps import audit_refusal, get_station, principal
from ground_station.auth import REFUSAL_TEXT, Principal
from ground_station.station import GroundStation

router = APIRouter()


@router.websocket("/stream")
async def stream(ws: WebSocket):
    """Live stream: a snapshot, then JSON messages (state per vehicle at stream_rate_hz,
    link, detection, person, event, mission_status, plan, track, review). ?token= required."""
    station: GroundStation = ws.app.state.station
    send_timeout_s = station.gs.client_send_timeout_s
    await ws.accept()
    verdict = ws.app.state.auth.check(ws.query_params.get("token"))
    who = verdict.principal
    if who is None:
        audit_refusal(ws, verdict.reason)
        await ws.close(code=4401, reason=f"{REFUSAL_TEXT[verdict.reason]} (?token=...)"[:120])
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
                await asyncio.wait_for(ws.send_text(text), send_timeout_s)
                client.sent += 1
        if client.dropped:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(code=1013, reason=client.dropped[:120]), 1.0)
    except asyncio.TimeoutError:
        client.dropped = f"send blocked > {send_timeout_s:g} s"
    except (WebSocketDisconnect, RuntimeError, OSError) as exc:
        if not closer.done():
            client.dropped = client.dropped or f"send failed ({type(exc).__name__})"
    finally:
        closer.cancel()
        station.remove_client(client)


@router.get("/stream/sse", tags=["system"])
async def stream_sse(request: Request, station: GroundStation = Depends(get_station),
                     p: Principal = Depends(principal)):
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
