"""A test's or bench's hands inside one of its network-namespace hosts (sar_app/bench/netns.py),
driven by JSON lines on stdin, answering JSON lines on stdout:

    python -m sar_app.bench.field_probe ground   # beside the ground station: HTTP, bus commands
    python -m sar_app.bench.field_probe vehicle v0   # on a vehicle host: a detector's output

    {"op": "http", "method": "GET", "path": "/api/v1/events"}      -> {"status", "body"}
    {"op": "send", "command": "hold", "args": {}}                  -> {"command_id"}
    {"op": "person", "person_id": "p1", "world_pos": [x, y, 0], "verified": true} -> {"ok"}
    {"op": "fleet"}                      -> the coordinator's newest FleetStatus, as a dict
    {"op": "status"}                     -> each vehicle's newest MissionStatus (ground side)
    {"op": "health"}                     -> every service's newest health info, "v0/detector": {}

Persons go out as the detector publishes them (the catalog's durable `persons` topic): the
probe stays up across an outage, its publisher cache with it, as a detector process does.
Its config comes in SAR_CONFIG_JSON."""
from __future__ import annotations

import json
import sys
import threading
import time
import uuid

import httpx

from sar_app.config import load_config
from services.common.bus import Bus
from services.common import topics as tp
from services.common.messages import ConfirmedPersonMsg, MissionCommandMsg, ServiceHealthMsg


def main() -> int:
    role = sys.argv[1]
    cfg = load_config(env=None)
    lock = threading.Lock()
    latest: dict = {"fleet": None, "status": {}, "health": {}}
    deadline = time.monotonic() + 60.0
    while True:   # the host's router may still be starting
        try:
            bus = Bus(cfg, *(("detector", sys.argv[2]) if role == "vehicle"
                             else ("operator", "fleet")), liveliness=False, health=False)
            break
        except ConnectionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    if role != "vehicle":

        def on_fleet(k, m):
            with lock:
                latest["fleet"] = m

        def on_status(k, m):
            with lock:
                latest["status"][k.split("/")[1]] = m
        def on_health(k, m):
            with lock:
                latest["health"][f"{m.vehicle}/{m.service}"] = m.info
        bus.subscribe_topic("mission/fleet", on_fleet)
        bus.subscribe_topic("mission/status", on_status)
        bus.subscribe(tp.HEALTH_WILDCARD, ServiceHealthMsg, on_health)
    gs = f"http://127.0.0.1:{cfg.ground_station.port}"
    headers = {"Authorization": "Bearer dev-operator"}
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        op = req["op"]
        try:
            if op == "http":
                r = httpx.request(req["method"], gs + req["path"], json=req.get("json"),
                                  headers=headers, timeout=30)
                out = {"status": r.status_code, "body": r.json() if r.content else None}
            elif op == "send":
                cid = uuid.uuid4().hex[:10]
                bus.publish("mission/command", MissionCommandMsg(
                    command=req["command"], vehicle=req.get("vehicle", ""),
                    mission_id=req.get("mission_id", ""), issued_by="test", command_id=cid,
                    args=req.get("args") or {}))
                out = {"command_id": cid}
            elif op == "person":
                bus.publish("persons", ConfirmedPersonMsg(
                    person_id=req["person_id"], world_pos=req["world_pos"], n_detections=6,
                    n_frames=4, score=0.9, verified=bool(req.get("verified", True))))
                out = {"ok": True}
            elif op == "fleet":
                with lock:
                    f = latest["fleet"]
                out = None if f is None else {"mission_id": f.mission_id, "state": f.state,
                                              "coverage": f.coverage, "vehicles": f.vehicles,
                                              "persons_found": f.persons_found,
                                              "orders_pending": f.orders_pending}
            elif op == "health":
                with lock:
                    out = json.loads(json.dumps(latest["health"], default=str))
            elif op == "status":
                with lock:
                    out = {v: {"state": s.state, "lanes_done": s.lanes_done,
                               "lanes_total": s.lanes_total, "mission_id": s.mission_id,
                               "finished": s.finished}
                           for v, s in latest["status"].items()}
            else:
                out = {"error": f"unknown op {op!r}"}
        except Exception as exc:   # answered, not raised: the test reads the reason
            out = {"error": f"{exc.__class__.__name__}: {exc}"}
        print(json.dumps(out), flush=True)
    bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
