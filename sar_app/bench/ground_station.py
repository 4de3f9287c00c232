"""`sar bench gs`: stream load on a real ground station. A router, the ground station and
`vehicles` fake vehicles (50 Hz state each) run as their own processes; this process opens
`clients` WebSocket stream clients that read everything, plus `stalled` clients that complete
the WebSocket handshake and then never read a byte. Reported per fast client: telemetry rate
per vehicle and staleness = (shared sim clock at receipt) - (state stamp), i.e. publisher ->
bus -> ground station -> WebSocket -> client; and whether the ground station dropped the
stalled clients.
"""
from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import websockets

from sar_app.bench.gs_harness import GroundStationProcess, fake_vehicle, gs_config
from sar_app.bench.harness import percentile, register
from sar_app.config import load_config
from sar_app.launcher import RouterProcess
from services.common.clock import Clock, WallClock


def _stalled_client(host: str, port: int, token: str) -> socket.socket:
    """A WebSocket client that never reads: handshake, then silence (socket kept open)."""
    s = socket.create_connection((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /api/v1/stream?token={token} HTTP/1.1\r\nHost: {host}:{port}\r\n"
               "Upgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    return s


async def _fast_client(url: str, clock: Clock, duration: float, out: dict) -> None:
    stale: list[float] = []
    per_vehicle: dict[str, int] = {}
    other = 0
    async with websockets.connect(url, max_size=2**22) as ws:
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration:
            try:
                text = await asyncio.wait_for(ws.recv(), 1.0)
            except asyncio.TimeoutError:
                continue
            msg = json.loads(text)
            if msg["type"] == "state":
                stale.append(clock.now() - msg["stamp"])
                per_vehicle[msg["vehicle"]] = per_vehicle.get(msg["vehicle"], 0) + 1
            else:
                other += 1
    out["stale"] = stale
    out["per_vehicle"] = per_vehicle
    out["other"] = other


def _wait_for_telemetry(url: str, vehicles: int, timeout_s: float = 60.0) -> None:
    """Start measuring only once every vehicle's state reaches the ground station."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            vs = httpx.get(url + "/api/v1/vehicles", timeout=5,
                           headers={"Authorization": "Bearer dev-viewer"}).json()
            if sum(1 for v in vs if v["link"]["state_ok"]) >= vehicles:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"no telemetry from {vehicles} fake vehicle(s) within {timeout_s:g} s")


def _pct(x, q) -> float | None:
    """The q-th percentile of staleness samples in seconds, as milliseconds."""
    return percentile(x, q, scale=1e3)


def run_bench(clients: int = 20, stalled: int = 1, vehicles: int = 2, duration_s: float = 10.0,
              rate_hz: float = 50.0, workdir: str | None = None, **gs_overrides) -> dict:
    # no sim owns a lockstep clock here: the fake vehicles stamp in the run's wall time
    base = load_config(env={}, overrides=['run.clock="wall"'])
    base.run.epoch = time.time()
    tmp = Path(workdir or tempfile.mkdtemp(prefix="sar_bench_gs_"))
    router = RouterProcess().start()
    procs = []
    try:
        cfg = base.model_copy(deep=True)
        cfg.bus.connect = [router.endpoint]
        cfg = gs_config(cfg, tmp / "gs.sqlite3", **gs_overrides)
        gs = GroundStationProcess(cfg, log_path=tmp / "gs.log").start()
        procs.append(gs)
        for i in range(vehicles):
            procs.append(fake_vehicle(cfg, f"v{i}", rate=rate_hz, det_period=1.0,
                                      log_path=tmp / f"v{i}.log"))
        host, port = cfg.ground_station.host, cfg.ground_station.port
        _wait_for_telemetry(f"http://{host}:{port}", vehicles)
        stalls = [_stalled_client(host, port, "dev-viewer") for _ in range(stalled)]
        clock = WallClock(cfg.run.speed, cfg.run.epoch)
        url = f"ws://{host}:{port}/api/v1/stream?token=dev-viewer"
        results = [dict() for _ in range(clients)]

        watch = {"dropped_at_s": None, "max_clients": 0}

        async def monitor():
            t0 = time.monotonic()
            async with httpx.AsyncClient(timeout=5) as c:
                while time.monotonic() - t0 < duration_s - 0.5:
                    h = (await c.get(f"http://{host}:{port}/api/v1/health")).json()
                    watch["max_clients"] = max(watch["max_clients"], h["clients"])
                    if watch["dropped_at_s"] is None and h["clients_dropped"] >= stalled > 0:
                        watch["dropped_at_s"] = round(time.monotonic() - t0, 1)
                    await asyncio.sleep(0.5)

        async def all_clients():
            await asyncio.gather(monitor(), *(_fast_client(url, clock, duration_s, r)
                                              for r in results))
        asyncio.run(all_clients())
        health = httpx.get(f"http://{host}:{port}/api/v1/health", timeout=5).json()
        for s in stalls:
            s.close()
    finally:
        for p in reversed(procs):
            p.stop()
        router.stop()
    all_stale = np.concatenate([np.asarray(r["stale"], float) for r in results])
    rates = [r["per_vehicle"].get(f"v{i}", 0) / duration_s for r in results
             for i in range(vehicles)]
    per_client_p95 = [_pct(r["stale"], 95) for r in results if r["stale"]]
    return {
        "clients": clients, "stalled_clients": stalled, "vehicles": vehicles,
        "state_rate_in_hz": rate_hz, "duration_s": duration_s,
        "stream_rate_hz_cfg": cfg.ground_station.stream_rate_hz,
        "telemetry_rate_per_vehicle_hz": {"min": round(min(rates), 2),
                                          "mean": round(float(np.mean(rates)), 2)},
        "staleness_ms": {"p50": _pct(all_stale, 50), "p95": _pct(all_stale, 95),
                         "p99": _pct(all_stale, 99),
                         "max": round(float(all_stale.max()) * 1e3, 1) if len(all_stale) else None,
                         "worst_client_p95": max(per_client_p95) if per_client_p95 else None},
        "messages_per_client": round(float(np.mean([len(r["stale"]) + r["other"]
                                                    for r in results])), 1),
        "ground_station": {"max_clients": watch["max_clients"],
                           **{k: health[k] for k in ("clients_dropped", "ingest_dropped",
                                                     "persist_failures")}},
        # when the never-reading clients were dropped (their kernel socket buffers and the
        # server's write buffer fill first, then a send blocks > client_send_timeout_s)
        "stalled_dropped_after_s": watch["dropped_at_s"],
        "workdir": str(tmp),
    }


def run_gs(args, _cfg) -> dict:
    return run_bench(args.clients, args.stalled, args.vehicles, args.duration, args.rate)


def format_gs(res: dict) -> str:
    s = res["staleness_ms"]
    return (f"{res['clients']} clients (+{res['stalled_clients']} never reading), "
            f"{res['vehicles']} vehicles at {res['state_rate_in_hz']:g} Hz: telemetry "
            f"{res['telemetry_rate_per_vehicle_hz']['mean']} Hz/vehicle, staleness p50 "
            f"{s['p50']} ms p95 {s['p95']} ms max {s['max']} ms; dropped clients "
            f"{res['ground_station']['clients_dropped']}")


def add_commands(sub, bench) -> None:
    b = register(bench, "gs", run_gs, text=format_gs, run_args=False,
                 help="ground-station stream load: staleness seen by clients",
                 headline={"ground station stream, 20 clients: staleness p95 [ms]":
                           "staleness_ms.p95"})
    b.add_argument("--clients", type=int, default=20)
    b.add_argument("--stalled", type=int, default=1, help="clients that never read")
    b.add_argument("--vehicles", type=int, default=2)
    b.add_argument("--duration", type=float, default=10.0)
    b.add_argument("--rate", type=float, default=50.0, help="state rate per vehicle [Hz]")
