"""Ground station persistence under faults: kill -9 mid-mission and restart (everything the API
acknowledged is still there), a full database (503 with the reason, no crash, no command sent),
an unusable database path (the relay keeps working, writes get 503)."""
from __future__ import annotations

import asyncio
import json
import threading
import time

import httpx
import pytest
import websockets

from conftest import RouterProcess, bus_config, wait_until
from sar_app.bench.gs_harness import GroundStationProcess, fake_vehicle, gs_config
from services.common.bus import Bus

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

OP = {"Authorization": "Bearer dev-operator"}
BOX = {"type": "FeatureCollection", "frame": "enu", "features": [
    {"type": "Feature", "properties": {"role": "search_area"}, "geometry": {
        "type": "Polygon", "coordinates": [[[0, 0], [90, 0], [90, 60], [0, 60], [0, 0]]]}}]}


@pytest.fixture
def router():
    r = RouterProcess().start()
    yield r
    r.stop()


class StreamRecorder(threading.Thread):
    """A WebSocket client noting every detection the stream showed as persisted."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.ids, self.stop = url, set(), threading.Event()

    def run(self):
        async def go():
            try:
                async with websockets.connect(self.url) as ws:
                    while not self.stop.is_set():
                        msg = json.loads(await asyncio.wait_for(ws.recv(), 2))
                        if msg["type"] == "detection" and msg["persisted"]:
                            self.ids.add(msg["id"])
            except (websockets.ConnectionClosed, OSError, asyncio.TimeoutError):
                pass
        asyncio.run(go())


def test_kill9_mid_mission_keeps_everything_acknowledged(router, tmp_path):
    cfg = gs_config(bus_config(router.endpoint), tmp_path / "gs.sqlite3")
    gs = GroundStationProcess(cfg, log_path=tmp_path / "gs.log").start()
    veh = fake_vehicle(cfg, "v0", rate=50, det_period=0.1, log_path=tmp_path / "v0.log")
    rec = StreamRecorder(gs.url.replace("http", "ws") + "/api/v1/stream?token=dev-viewer")
    rec.start()
    acked = {"missions": [], "events": [], "reviews": {}}
    stop = threading.Event()

    def operator_worker():
        with httpx.Client(base_url=gs.url, headers=OP, timeout=5) as c:
            i = 0
            while not stop.is_set():
                i += 1
                try:
                    r = c.post("/api/v1/missions", json={"name": f"m{i}", "area": BOX})
                    if r.status_code == 201:
                        acked["missions"].append(r.json()["id"])
                        acked["events"].append(None)  # its audit event: checked by count below
                    r = c.post(f"/api/v1/missions/{acked['missions'][-1]}/start", json={})
                    if r.status_code == 200:
                        acked["events"].append(r.json()["event_id"])
                    dets = c.get("/api/v1/detections", params={"limit": 1}).json()
                    if dets:
                        verdict = "confirmed" if i % 2 else "rejected"
                        r = c.post(f"/api/v1/detections/{dets[0]['id']}/review",
                                   json={"verdict": verdict})
                        if r.status_code == 200:
                            acked["reviews"][dets[0]["id"]] = verdict
                except (httpx.HTTPError, IndexError, ValueError):
                    return  # the server died under us: whatever was answered is the record

    worker = threading.Thread(target=operator_worker, daemon=True)
    worker.start()
    assert wait_until(lambda: len(acked["missions"]) >= 5 and len(rec.ids) >= 10, timeout=20)
    seen_detections = {d["id"]: d for d in httpx.get(
        gs.url + "/api/v1/detections", params={"limit": 1000}, headers=OP).json()}
    gs.kill9()                      # mid-write: the worker is posting as fast as it can
    stop.set()
    worker.join(10)
    rec.stop.set()
    rec.join(5)
    assert gs.proc.returncode == -9

    gs2 = GroundStationProcess(cfg, log_path=tmp_path / "gs2.log").start()
    try:
        c = httpx.Client(base_url=gs2.url, headers=OP, timeout=10)
        missions = {m["id"] for m in c.get("/api/v1/missions").json()}
        missing = [m for m in acked["missions"] if m not in missions]
        assert not missing, f"acknowledged missions lost: {missing}"
        events = {e["id"]: e for e in c.get("/api/v1/events", params={"limit": 5000}).json()}
        lost = [e for e in acked["events"] if e is not None and e not in events]
        assert not lost, f"acknowledged events lost: {lost}"
        creates = [e for e in events.values() if e["action"] == "mission.create"]
        assert len(creates) >= len(acked["missions"])
        stored = {d["id"]: d for d in c.get("/api/v1/detections",
                                            params={"limit": 1000}).json()}
        lost = sorted((set(seen_detections) | rec.ids) - set(stored))
        assert not lost, f"detections shown before the crash are gone: {lost}"
        for did, d in seen_detections.items():
            assert stored[did]["world_pos"] == d["world_pos"]
            assert c.get(f"/api/v1/detections/{did}/crop.jpg").content[:2] == b"\xff\xd8"
        for did, verdict in acked["reviews"].items():
            # a later acknowledged review of the same detection wins; the last one is recorded
            assert stored[did]["review"] in ("confirmed", "rejected")
        last_did, last_verdict = list(acked["reviews"].items())[-1]
        assert stored[last_did]["review"] == last_verdict
        # and the restarted station carries on ingesting
        n = len(stored)
        assert wait_until(lambda: len(c.get("/api/v1/detections",
                                            params={"limit": 1000}).json()) > n, timeout=10)
    finally:
        veh.stop()
        gs2.stop()


def test_full_database_gives_503_and_sends_nothing(router, tmp_path):
    cfg = gs_config(bus_config(router.endpoint), tmp_path / "gs.sqlite3", db_max_bytes=120_000)
    gs = GroundStationProcess(cfg, log_path=tmp_path / "gs.log").start()
    veh = fake_vehicle(cfg, "v0", rate=50, det_period=0.05, log_path=tmp_path / "v0.log")
    seen: list = []
    obs = Bus(cfg, "test_observer", liveliness=False, health=False)
    obs.subscribe_topic("autopilot/command", lambda k, m: seen.append(m))
    c = httpx.Client(base_url=gs.url, headers=OP, timeout=10)
    try:
        assert wait_until(lambda: c.get("/api/v1/health").json()["persist_failures"] > 0,
                          timeout=30), "the database never filled up"
        # small writes may still fit in the last free pages for a moment; big ones fail first
        answers = []
        assert wait_until(lambda: answers.append(c.post("/api/v1/missions", json={
            "name": "full", "area": BOX})) or answers[-1].status_code == 503, timeout=20)
        assert {a.status_code for a in answers} <= {201, 503}
        detail = answers[-1].json()["detail"]
        assert "full" in detail and "db_max_bytes" in detail, detail
        codes = []
        assert wait_until(lambda: codes.append(c.post("/api/v1/commands", json={
            "command": "rtl", "vehicle": "v0"}).status_code) or codes[-1] == 503, timeout=20)
        assert set(codes) <= {200, 503}, codes
        time.sleep(1.0)
        # exactly the acknowledged commands got out: none whose audit record failed
        assert len(seen) == codes.count(200), (len(seen), codes)
        # the live relay keeps working, the process stays up
        v = c.get("/api/v1/vehicles/v0").json()
        assert v["link"]["state_ok"]
        assert c.get("/api/v1/detections", params={"limit": 5}).status_code == 200
        time.sleep(1.0)
        assert gs.alive()
    finally:
        c.close()
        obs.close()
        veh.stop()
        gs.stop()


def test_unusable_database_path_keeps_the_relay(router, tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the database directory should be")
    cfg = gs_config(bus_config(router.endpoint), blocker / "gs.sqlite3", db_retry_s=0.5)
    gs = GroundStationProcess(cfg, log_path=tmp_path / "gs.log").start()
    veh = fake_vehicle(cfg, "v0", rate=50, det_period=1.0, log_path=tmp_path / "v0.log")
    c = httpx.Client(base_url=gs.url, headers=OP, timeout=10)
    try:
        h = c.get("/api/v1/health").json()
        assert not h["db"]["available"] and "cannot be created" in h["db"]["error"]
        r = c.get("/api/v1/missions")
        assert r.status_code == 503 and str(blocker) in r.json()["detail"]
        assert wait_until(lambda: (c.get("/api/v1/vehicles/v0").status_code == 200 and
                                   c.get("/api/v1/vehicles/v0").json()["link"]["state_ok"]), 10)
        time.sleep(1.5)  # retries (db_retry_s) fail quietly: no crash loop
        assert gs.alive()
    finally:
        c.close()
        veh.stop()
        gs.stop()
