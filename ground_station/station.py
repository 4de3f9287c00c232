"""The ground station's core, independent of HTTP: the bus relay, the live picture of the fleet,
the ingest of bus data into the store and the fan-out to stream clients.

Threads and rates:
- Zenoh callbacks (zenoh's threads) only record: the newest state per vehicle (100 Hz in, an
  O(1) assignment), status/health messages, and detections/persons/events onto the ingest queue.
  Nothing on that path waits for a client or for the disk, so no client can slow the bus.
- The ingest thread commits bus data in batches (every `ingest_batch_s`) and only then tells the
  stream clients about it (a detection a client was shown is in the database).
- The stream ticker (on the web server's event loop) sends each vehicle's newest telemetry at
  `stream_rate_hz`. Each client holds at most one pending telemetry message per vehicle
  (a slow client gets fewer, never older, updates) and a bounded queue of discrete messages
  (detections, persons, events); overflowing that queue, or a send blocked longer than
  `client_send_timeout_s`, drops the client. Messages are JSON-encoded once for all clients.
"""
from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any


from ground_station.json_safe import finite_or_none, plain
from ground_station.planner_watch import PlannerMissionWatch
from ground_station.store import Store, StoreUnavailable
from services.common import messages as m
from services.common import topics as tp
from services.common.bus import Bus
from services.common.clock import Clock
from services.common.frames import quat_to_yaw
from services.shared.planning.areas import GeoPoint
from services.shared.planning.camera import Camera

log = logging.getLogger("sar.ground_station")

MISSION_COMMANDS = ("load", "start", "pause", "resume", "abort")
AUTOPILOT_COMMANDS = ("rtl", "land", "hold")
HEALTH_STALE_S = 3.0


@dataclass
class VehicleLive:
    vehicle: str
    state: m.VehicleStateMsg | None = None
    state_rx: float = 0.0          # monotonic receipt time
    state_n: int = 0
    state_sent_n: int = 0          # state_n at the last stream tick
    autopilot: m.AutopilotStatusMsg | None = None
    autopilot_rx: float = 0.0
    mission: m.MissionStatusMsg | None = None
    mission_rx: float = 0.0
    plan: dict | None = None
    health: dict = field(default_factory=dict)   # service -> (ServiceHealthMsg, rx)
    last_track: tuple | None = None              # (stamp, x, y)
    last_ack: dict | None = None
    # the ground link as the coordinator sees it (FleetStatus): {"link": "up" | "lost" |
    # "never heard", "silent_s", "since" (unix s, while lost)}
    ground_link: dict | None = None


class StreamClient:
    """One live-stream connection's outbox (see module docstring)."""

    def __init__(self, name: str, maxlen: int):
        self.name = name
        self.queue: collections.deque[str] = collections.deque()
        self.maxlen = maxlen
        self.telemetry: dict[str, str] = {}
        self.wake = asyncio.Event()
        self.dropped: str = ""
        self.sent = 0
        self.coalesced = 0

    def push(self, text: str) -> None:
        if self.dropped:
            return
        if len(self.queue) >= self.maxlen:
            self.dropped = f"queue overflow ({self.maxlen} messages not taken)"
        else:
            self.queue.append(text)
        self.wake.set()

    def push_telemetry(self, vehicle: str, text: str) -> None:
        if vehicle in self.telemetry:
            self.coalesced += 1
        self.telemetry[vehicle] = text
        self.wake.set()

    async def next_batch(self) -> list[str]:
        """Wait for something to send; discrete messages first, then newest telemetry."""
        while not (self.queue or self.telemetry or self.dropped):
            self.wake.clear()
            await self.wake.wait()
        out = list(self.queue)
        self.queue.clear()
        out.extend(self.telemetry.values())
        self.telemetry.clear()
        return out


class PreviewCache:
    """Mission previews by mission id (stored missions never change), newest kept."""

    def __init__(self, size: int = 32):
        self._d: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()
        self.size = size

    def get(self, mission_id: str):
        with self._lock:
            return self._d.get(mission_id)

    def put(self, mission_id: str, preview: dict) -> None:
        with self._lock:
            self._d[mission_id] = preview
            while len(self._d) > self.size:
                self._d.popitem(last=False)


class GroundStation:
    def __init__(self, cfg: Any, bus: Bus, clock: Clock | None = None):
        """`cfg`: the run's whole config (sar_app.config.SarConfig)."""
        self.cfg, self.gs, self.bus = cfg, cfg.ground_station, bus
        self.clock = clock or bus.clock
        self.store = Store(self.gs.db_path, self.gs.db_synchronous, self.gs.db_max_bytes,
                           self.gs.db_retry_s)
        self.camera = Camera.from_settings(cfg.planner.camera)
        self.lock = threading.Lock()
        self.vehicles: dict[str, VehicleLive] = {v: VehicleLive(v)
                                                 for v in tp.vehicle_ids(cfg.run.vehicles)}
        self.clients: set[StreamClient] = set()
        self.clients_dropped = 0
        # the planner's state of each vehicle per mission id (ingest thread only)
        self._mission_vehicles: dict[str, dict[str, str]] = {}
        self._missions_complete: set[str] = set()
        # the API's threads and the ingest thread both tell it things
        self.planner_watch = PlannerMissionWatch(self.gs.mission_resend_after_s)
        self._watch_lock = threading.Lock()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._ingest: queue.Queue = queue.Queue(maxsize=20000)
        self.ingest_dropped = 0
        self.persist_failures = 0
        self._last_persist_log = 0.0
        self._stop = threading.Event()
        self._ingest_thread = threading.Thread(target=self._ingest_loop, daemon=True,
                                               name="gs-ingest")
        self._ingest_thread.start()
        self.mosaic = None
        mc = self.gs.mosaic
        if mc.enabled:
            from ground_station.mosaic import MosaicWorker
            self.mosaic = MosaicWorker(self._make_mosaic, mc.min_frame_spacing_m,
                                       mc.min_altitude_m, mc.flush_interval_s, nice=mc.nice)
        self.previews = PreviewCache()
        self._stored_mosaic: dict | None = None   # the newest stored mosaic, read once
        self.basemap = None
        if self.gs.basemap:
            from ground_station.basemap import TileSource
            self.basemap = TileSource(self.gs.basemap)
        self._subscribe()

    # ------------------------------------------------------------------ bus in
    def _subscribe(self) -> None:
        b = self.bus
        # over a radio link the vehicles' downlink sends thinned copies (run.ground_link)
        field = self.cfg.run.ground_link == "field"
        b.subscribe_topic("downlink/state" if field else "state", self._on_state)
        b.subscribe_topic("autopilot/status", self._on_autopilot)
        b.subscribe_topic("mission/status", self._on_mission_status)
        b.subscribe_topic("mission/plan", self._on_plan)
        b.subscribe_topic("mission/fleet", self._on_fleet)
        b.subscribe_topic("detections", lambda k, msg: self._enqueue(("det", k, msg)))
        b.subscribe_topic("persons", lambda k, msg: self._enqueue(("person", k, msg)))
        b.subscribe_topic("events", lambda k, msg: self._enqueue(("event", k, msg)))
        b.subscribe_topic("autopilot/ack", lambda k, msg: self._enqueue(("ack", k, msg)))
        b.subscribe(tp.HEALTH_WILDCARD, m.ServiceHealthMsg, self._on_health)
        if self.mosaic is not None:
            b.subscribe_topic("downlink/frame" if field else "camera/frame", self._on_frame)

    # ------------------------------------------------------------------ mosaic
    def _on_frame(self, key: str, msg: m.CameraFrameMsg) -> None:
        live = self._vehicle(key)
        if live is None:
            return
        mission_id = live.mission.mission_id if live.mission is not None else ""
        self.mosaic.offer(live.vehicle, mission_id or "no-mission", msg)

    def _make_mosaic(self, mission_id: str, frame: m.CameraFrameMsg):
        from ground_station.mosaic import Mosaic, zoom_for_gsd
        home = self.home()
        fx = float(frame.K[0]) if frame.K else 0.0
        if home is None or not fx > 0:
            return None
        mc = self.gs.mosaic
        zoom = mc.max_zoom or zoom_for_gsd(home.lat, max(float(frame.cam_pos[2]), 1.0) / fx)
        if mc.keep_missions:
            gone = self.store.prune_mosaics(mc.keep_missions, mission_id)
            if gone:
                log.info("mosaic: the tiles of %d older mission(s) deleted "
                         "(ground_station.mosaic.keep_missions=%d)", gone, mc.keep_missions)
        return Mosaic(self.store, mission_id, home, zoom, mc.levels, mc.cache_tiles)

    def mosaic_info(self) -> dict | None:
        """The mosaic the page draws: the one being built (from memory: this runs on the
        stream's event loop every second), else the newest stored one (read once)."""
        live = self.mosaic.newest() if self.mosaic else None
        if live is not None:
            return live.info()
        if self._stored_mosaic is None:
            try:
                found = self.store.mosaic_missions()
            except StoreUnavailable:
                return None
            self._stored_mosaic = {**found[0], "version": 0} if found else {}
        return self._stored_mosaic or None

    def _vehicle(self, key: str) -> VehicleLive | None:
        v = key.split("/")[1]
        live = self.vehicles.get(v)
        if live is None:
            try:
                tp.check_vehicle_id(v)
            except ValueError:
                return None
            with self.lock:
                live = self.vehicles.setdefault(v, VehicleLive(v))
        return live

    def _on_state(self, key: str, msg: m.VehicleStateMsg) -> None:
        live = self._vehicle(key)
        if live is None:
            return
        live.state, live.state_rx = msg, time.monotonic()
        live.state_n += 1
        lt = live.last_track
        x, y, z = msg.pos[0], msg.pos[1], msg.pos[2]
        if (lt is None or msg.stamp - lt[0] >= self.gs.track_sample_s and
                math.hypot(x - lt[1], y - lt[2]) >= self.gs.track_min_move_m):
            live.last_track = (msg.stamp, x, y)
            self._enqueue(("track", live.vehicle, (live.vehicle, msg.stamp, x, y, z)))

    def _on_autopilot(self, key, msg) -> None:
        live = self._vehicle(key)
        if live is not None:
            live.autopilot, live.autopilot_rx = msg, time.monotonic()

    def _on_mission_status(self, key, msg) -> None:
        live = self._vehicle(key)
        if live is not None:
            live.mission, live.mission_rx = msg, time.monotonic()
            self.broadcast({"type": "mission_status", "vehicle": live.vehicle,
                            **self.mission_status_dict(msg)})
            # with no mission (IDLE, mission_id ""): the watch may send the last start again
            self._enqueue(("mission_status", key, msg))

    def _on_fleet(self, key, msg: m.FleetStatusMsg) -> None:
        """The coordinator's picture: each vehicle's ground link (lost since, back), told to
        the page when it changes."""
        for v, info in (msg.vehicles or {}).items():
            live = self._vehicle(f"sar/{v}/x")
            if live is None or not isinstance(info, dict):
                continue
            was = (live.ground_link or {}).get("link")
            live.ground_link = {"link": str(info.get("link", "")),
                                "silent_s": info.get("silent_s"), "since": info.get("since")}
            if was != live.ground_link["link"]:
                self.broadcast({"type": "ground_link", "vehicle": v, **live.ground_link})

    def _on_plan(self, key, msg: m.MissionPlanMsg) -> None:
        live = self._vehicle(key)
        if live is not None:
            live.plan = plain({"mission_id": msg.mission_id, "altitude_m": msg.altitude_m,
                               "spacing_m": msg.spacing_m, "speed_mps": msg.speed_mps,
                               "trigger_distance_m": msg.trigger_distance_m,
                               "path": msg.path, "area": msg.area, "no_fly": msg.no_fly,
                               "lanes": msg.lanes, "home_lat": msg.home_lat,
                               "home_lon": msg.home_lon})
            self.broadcast({"type": "plan", "vehicle": live.vehicle, **live.plan})

    def _on_health(self, key: str, msg: m.ServiceHealthMsg) -> None:
        v = key.split("/")[1]
        if v == tp.FLEET:
            return
        live = self._vehicle(key)
        if live is not None:
            live.health[msg.service] = (msg, time.monotonic())

    def _enqueue(self, item) -> None:
        try:
            self._ingest.put_nowait(item)
        except queue.Full:
            self.ingest_dropped += 1

    # ------------------------------------------------------------------ ingest (own thread)
    def _ingest_loop(self) -> None:
        while not self._stop.is_set():
            try:
                first = self._ingest.get(timeout=0.2)
            except queue.Empty:
                continue
            batch = [first]
            deadline = time.monotonic() + self.gs.ingest_batch_s
            while time.monotonic() < deadline and len(batch) < 500:
                try:
                    batch.append(self._ingest.get(timeout=max(deadline - time.monotonic(), 0)))
                except queue.Empty:
                    break
            try:
                self._ingest_batch(batch)
            except Exception:  # never let one bad batch stop the relay
                log.exception("ingest batch failed")

    def _persist_failed(self, exc: StoreUnavailable) -> None:
        self.persist_failures += 1
        now = time.monotonic()
        if now - self._last_persist_log > 5.0:
            self._last_persist_log = now
            log.error("not persisted (%d so far): %s", self.persist_failures, exc)

    def _ingest_batch(self, batch: list) -> None:
        now = time.time()
        det_rows, det_meta, tracks = [], [], []
        for kind, key, msg in batch:
            if kind == "track":
                tracks.append(msg)
            elif kind == "det":
                v = key.split("/")[1]
                for d in msg.detections[:self.gs.max_detections_per_batch]:
                    det_rows.append((v, msg.frame_id, msg.stamp, now, d.label, float(d.score),
                                     json.dumps(plain(d.box_xyxy_px)), *map(float, d.world_pos[:3]),
                                     json.dumps(plain(d.cov_xy)), d.crop_jpeg or None))
                    det_meta.append((v, msg, d))
        if tracks:
            try:
                self.store.add_track_points(tracks)
            except StoreUnavailable as exc:
                self._persist_failed(exc)
            for v, t, x, y, z in tracks:
                self.broadcast({"type": "track", "vehicle": v, "t": t, "pos": [x, y, z]})
        if det_rows:
            try:
                ids = self.store.add_detections(det_rows)
            except StoreUnavailable as exc:
                self._persist_failed(exc)
                ids = [None] * len(det_rows)
            for did, (v, msg, d) in zip(ids, det_meta):
                self.broadcast({"type": "detection", "id": did, "vehicle": v,
                                "frame_id": msg.frame_id, "stamp": msg.stamp,
                                "label": d.label, "score": d.score, "world_pos": d.world_pos,
                                "has_crop": bool(d.crop_jpeg), "persisted": did is not None})
        for kind, key, msg in batch:
            if kind == "mission_status":
                if msg.mission_id:
                    self._track_mission(key.split("/")[1], msg)
                else:
                    self._planner_idle()
            elif kind == "person":
                self._ingest_person(key.split("/")[1], msg)
            elif kind == "event":
                self._record_event(level=msg.level, source=msg.source or "bus",
                                   actor=msg.source or "bus", action="bus.event", text=msg.text,
                                   command_id=msg.command_id, accepted=msg.accepted,
                                   stamp=msg.stamp)
            elif kind == "ack":
                v = key.split("/")[1]
                live = self.vehicles.get(v)
                if live:
                    live.last_ack = {"command": msg.command, "command_id": msg.command_id,
                                     "accepted": msg.accepted, "result": msg.result}
                self._record_event(level="info" if msg.accepted else "warning",
                                   source="mavlink_gateway", actor="mavlink_gateway",
                                   action="autopilot.ack", vehicle=v, command_id=msg.command_id,
                                   accepted=msg.accepted, stamp=msg.stamp,
                                   text=f"{msg.command}: {msg.result or ('accepted' if msg.accepted else 'refused')}")

    def _track_mission(self, vehicle: str, msg: m.MissionStatusMsg) -> None:
        """A stored mission is `complete` once every vehicle flying it is down and disarmed
        (planner state DONE) or lost, at least one DONE: the coordinator's list then says so
        without reading the event log."""
        with self._watch_lock:
            self.planner_watch.status(msg.mission_id, msg.state)
        states = self._mission_vehicles.setdefault(msg.mission_id, {})
        states[vehicle] = msg.state
        ended = set(states.values()) <= {"DONE", "LOST"} and "DONE" in states.values()
        if ended:
            with self._watch_lock:
                self.planner_watch.ended(msg.mission_id)
        if not ended:
            self._missions_complete.discard(msg.mission_id)   # (re)started: flying again
            return
        if msg.mission_id in self._missions_complete:
            return
        try:
            mis = self.store.get_mission(msg.mission_id)
            if mis is not None and mis["state"] in ("loaded", "started", "paused"):
                self.store.set_mission_state(msg.mission_id, "complete")
                self.broadcast({"type": "mission", "id": msg.mission_id, "state": "complete"})
            self._missions_complete.add(msg.mission_id)
        except StoreUnavailable as exc:
            self._persist_failed(exc)

    def _planner_idle(self) -> None:
        """The planner has no mission: carry out what the watch says (planner_watch.py)."""
        with self._watch_lock:
            what = self.planner_watch.planner_idle(time.monotonic())
        if what is None:
            return
        if isinstance(what, str):
            log.warning("%s", what)
            self._record_event(level="warning", source="ground_station", actor="ground_station",
                               action="mission.planner_lost", text=what, stamp=self.clock.now())
            return
        c = what.command
        try:
            mis = self.store.get_mission(c.mission_id)
        except StoreUnavailable as exc:
            self._persist_failed(exc)
            return
        if mis is None or mis["state"] not in ("loaded", "started"):
            return
        log.warning("planner reports no mission: %s of mission %s sent again (%d)",
                    c.command, c.mission_id, what.n)
        self.mission_command("ground_station", c.command, c.mission_id, c.vehicle, c.args,
                             note=f"resend {what.n}: the planner reported no mission")

    def _ingest_person(self, vehicle: str, p: m.ConfirmedPersonMsg) -> None:
        persisted = True
        key = f"{vehicle}/{p.person_id}"
        try:
            # merged by position (a re-found or twice-found person keeps one entry): the
            # broadcast then names the stored person, so the page does not show it twice
            key = self.store.upsert_person(vehicle, p, self.gs.person_merge_radius_m)
        except StoreUnavailable as exc:
            self._persist_failed(exc)
            persisted = False
        shown_vehicle, _, shown_id = key.partition("/")
        lat, lon = finite_or_none(p.lat), finite_or_none(p.lon)
        if lat is None:
            home = self.home()
            if home is not None:
                lat, lon = self.enu_to_latlon(p.world_pos[0], p.world_pos[1], home)
        self.broadcast({"type": "person", "vehicle": shown_vehicle, "person_id": shown_id,
                        "reported_as": f"{vehicle}/{p.person_id}", "verified": bool(p.verified),
                        "world_pos": p.world_pos, "lat": lat, "lon": lon, "score": p.score,
                        "n_detections": p.n_detections, "n_frames": p.n_frames,
                        "has_crop": bool(p.crop_jpeg), "persisted": persisted})

    def _record_event(self, **kw) -> dict:
        """Bus-originated event: stored if possible, always shown."""
        try:
            ev = self.store.add_event(**kw)
        except StoreUnavailable as exc:
            self._persist_failed(exc)
            ev = {**kw, "id": None, "wall": time.time(), "detail": {}}
        self.broadcast({"type": "event", **plain(ev)})
        return ev

    # ------------------------------------------------------------------ commands out
    def audit(self, **kw) -> dict:
        """Operator action: committed first (StoreUnavailable propagates -> 503, nothing sent)."""
        ev = self.store.add_event(source="ground_station", **kw)
        self.broadcast({"type": "event", **plain(ev)})
        return ev

    def audit_refusal(self, *, actor: str, reason: str, text: str, detail: dict) -> None:
        """A refused request: stored when the log can take it, never turned into a 503."""
        try:
            self.audit(level="warning", actor=actor, action="auth.refused", accepted=False,
                       text=text, detail={"reason": reason, **detail})
        except StoreUnavailable as exc:
            log.warning("refused request not audited (%s): %s", exc, text)

    def targets(self, vehicle: str) -> list[str]:
        if vehicle:
            return [vehicle]
        with self.lock:
            return sorted(self.vehicles)

    def mission_command(self, who: str, command: str, mission_id: str = "", vehicle: str = "",
                        args: dict | None = None, note: str = "") -> dict:
        if command not in MISSION_COMMANDS + AUTOPILOT_COMMANDS:
            raise ValueError(f"unknown mission command {command!r}")
        cid = uuid.uuid4().hex[:16]
        where = vehicle or "fleet"
        ev = self.audit(level="info", actor=who, action=f"mission.{command}", vehicle=vehicle,
                        command_id=cid, text=f"{who}: {command} mission {mission_id or '-'} "
                        f"on {where}" + (f" ({note})" if note else ""),
                        detail={"mission_id": mission_id}, stamp=self.clock.now())
        if command in MISSION_COMMANDS:
            with self._watch_lock:
                self.planner_watch.sent(mission_id, command, vehicle, args or {},
                                        time.monotonic())
        self.bus.publish("mission/command", m.MissionCommandMsg(
            command=command, mission_id=mission_id, vehicle=vehicle, issued_by=who,
            command_id=cid, args=args or {}))
        return {"command_id": cid, "command": command, "vehicle": vehicle,
                "mission_id": mission_id, "event_id": ev["id"]}

    def command_state(self, command_id: str) -> dict | None:
        """Where one of the operator's commands stands: `pending` (sent, no answer yet: the
        coordinator resends its orders until each vehicle's executor acknowledges them),
        `done`, `refused` or `expired` (an order no vehicle answered in time), from the answer
        the coordinator stored under its id; None for an id this station never sent."""
        events = self.store.events_of_command(command_id)
        sent = next((e for e in events if e["source"] == "ground_station"), None)
        if sent is None:
            return None
        answer = next((e for e in events if e["source"] == "coordinator"), None)
        if answer is None:
            state = "pending"
        elif answer["accepted"]:
            state = "done"
        else:
            state = "expired" if "expired:" in answer["text"] else "refused"
        return {"command_id": command_id, "state": state, "sent": sent,
                "answer": answer}

    def review_person(self, who: str, vehicle: str, person_id: str, verdict: str,
                      note: str = "") -> dict | None:
        """The operator's verdict on a person: stored and audited first, then shown and sent to
        the planner (mission command `review`); None when no such person is stored."""
        key = self.store.person_key(vehicle, person_id)
        if key is None:
            return None
        self.store.review_person(key, verdict, who, note)
        person = self.store.get_person(key)
        cid = uuid.uuid4().hex[:16]
        self.audit(level="warning" if verdict == "rejected" else "info", actor=who,
                   action=f"person.{verdict}", vehicle=person["vehicle"], command_id=cid,
                   text=f"{who}: person {key} {verdict}" + (f" ({note})" if note else ""),
                   detail={"person": key}, stamp=self.clock.now())
        self.bus.publish("mission/command", m.MissionCommandMsg(
            command="review", issued_by=who, command_id=cid, args={
                "vehicle": person["vehicle"], "person_id": person["person_id"],
                "world_pos": person["world_pos"], "verdict": verdict}))
        self.broadcast({"type": "person_review", "vehicle": person["vehicle"],
                        "person_id": person["person_id"], "review": verdict,
                        "reviewed_by": who, "note": note})
        return person

    def autopilot_command(self, who: str, command: str, vehicle: str = "") -> dict:
        """rtl / land / hold: to each target's autopilot (the gateway executes it even when the
        planner or controller is down) and, on the fleet key, to the planner so its mission
        follows (it must not fight the autopilot)."""
        if command not in AUTOPILOT_COMMANDS:
            raise ValueError(f"unknown autopilot command {command!r}")
        targets = self.targets(vehicle)
        cid = uuid.uuid4().hex[:16]
        ev = self.audit(level="warning", actor=who, action=f"autopilot.{command}",
                        vehicle=vehicle, command_id=cid,
                        text=f"{who}: {command} {', '.join(targets) or 'no vehicle'}",
                        detail={"targets": targets}, stamp=self.clock.now())
        for v in targets:
            self.bus.publish("autopilot/command", m.AutopilotCommandMsg(
                command=command, command_id=cid, issued_by=who), vehicle=v)
        self.bus.publish("mission/command", m.MissionCommandMsg(
            command=command, vehicle=vehicle, issued_by=who, command_id=cid))
        return {"command_id": cid, "command": command, "targets": targets, "event_id": ev["id"]}

    # ------------------------------------------------------------------ views
    def home(self) -> GeoPoint | None:
        with self.lock:
            lives = list(self.vehicles.values())
        for live in lives:
            ap = live.autopilot
            if ap is not None and math.isfinite(ap.home_lat) and math.isfinite(ap.home_lon):
                return GeoPoint(ap.home_lat, ap.home_lon,
                                ap.home_alt if math.isfinite(ap.home_alt) else 0.0)
        try:
            for mis in reversed(self.store.list_missions()):
                h = mis["summary"].get("home")
                if h:
                    return GeoPoint(h["lat"], h["lon"], h.get("alt", 0.0))
        except StoreUnavailable:
            pass
        if self.gs.home_lat is not None and self.gs.home_lon is not None:
            return GeoPoint(self.gs.home_lat, self.gs.home_lon, self.gs.home_alt)
        return None

    @staticmethod
    def enu_to_latlon(x: float, y: float, home: GeoPoint) -> tuple[float, float]:
        import pymap3d
        lat, lon, _ = pymap3d.enu2geodetic(x, y, 0.0, home.lat, home.lon, home.alt)
        return float(lat), float(lon)

    @staticmethod
    def mission_status_dict(s: m.MissionStatusMsg) -> dict:
        return plain({"mission_id": s.mission_id, "state": s.state, "lanes_done": s.lanes_done,
                      "lanes_total": s.lanes_total, "coverage": s.coverage,
                      "time_left_s": s.time_left_s, "energy_left_wh": s.energy_left_wh,
                      "persons_found": s.persons_found, "detail": s.detail})

    def telemetry(self, live: VehicleLive) -> dict | None:
        s = live.state
        if s is None:
            return None
        out = {"type": "state", "vehicle": live.vehicle, "stamp": s.stamp, "pos": s.pos,
               "vel": s.vel, "yaw": quat_to_yaw(s.q), "armed": s.armed, "landed": s.landed,
               "source": s.source, "age_s": time.monotonic() - live.state_rx}
        if s.pos[2] > 0.5:
            try:
                out["footprint"] = self.camera.footprint_polygon(s.pos, s.q).tolist()
            except (ValueError, FloatingPointError):
                pass
        return plain(out)

    def link(self, live: VehicleLive) -> dict:
        now = time.monotonic()
        ap = live.autopilot
        services = {name: {"alive": now - rx < HEALTH_STALE_S, "age_s": now - rx,
                           "drops": sum(h.drops.values()) if h.drops else 0}
                    for name, (h, rx) in live.health.items()}
        state_age = now - live.state_rx if live.state else None
        return plain({
            "state_age_s": state_age,
            "state_ok": state_age is not None and state_age < 1.0,
            "autopilot_connected": bool(ap and ap.connected and now - live.autopilot_rx < 3.0),
            "autopilot_age_s": now - live.autopilot_rx if ap else None,
            "mode": ap.mode if ap else "", "failsafe": ap.failsafe if ap else "",
            "battery_frac": ap.battery_frac if ap else None,
            "latency_ms": ap.latency_ms if ap else None,
            "setpoint_hz": ap.setpoint_hz if ap else None,
            "services": services, "last_ack": live.last_ack,
            "ground_link": live.ground_link})

    def vehicle_view(self, live: VehicleLive) -> dict:
        return plain({"vehicle": live.vehicle, "telemetry": self.telemetry(live),
                      "link": self.link(live),
                      "mission": self.mission_status_dict(live.mission) if live.mission else None,
                      "plan": live.plan})

    def snapshot(self) -> dict:
        with self.lock:
            lives = sorted(self.vehicles.values(), key=lambda v: v.vehicle)
        home = self.home()
        return {"type": "snapshot", "vehicles": [self.vehicle_view(v) for v in lives],
                "home": plain(home.__dict__) if home else None,
                "db": {"available": self.store.available, "error": self.store.error}}

    # ------------------------------------------------------------------ stream (event loop)
    def attach_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def broadcast(self, msg: dict) -> None:
        """Thread-safe: queue `msg` for every stream client."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        text = json.dumps(plain(msg), separators=(",", ":"))
        try:
            loop.call_soon_threadsafe(self._fanout, text)
        except RuntimeError:  # loop closing
            pass

    def _fanout(self, text: str) -> None:
        for c in list(self.clients):
            c.push(text)

    async def ticker(self) -> None:
        period = 1.0 / self.gs.stream_rate_hz
        next_t = time.monotonic()
        health_every = max(int(round(self.gs.stream_rate_hz)), 1)
        n = 0
        while True:
            next_t += period
            await asyncio.sleep(max(next_t - time.monotonic(), 0.0))
            if next_t < time.monotonic() - 1.0:
                next_t = time.monotonic()  # fell far behind: do not burst
            n += 1
            with self.lock:
                lives = list(self.vehicles.values())
            for live in lives:
                if live.state is None or live.state_n == live.state_sent_n:
                    continue
                live.state_sent_n = live.state_n
                t = self.telemetry(live)
                text = json.dumps(t, separators=(",", ":"))
                for c in list(self.clients):
                    c.push_telemetry(live.vehicle, text)
            if n % health_every == 0 and self.clients:
                links = {live.vehicle: self.link(live) for live in lives}
                home = self.home()
                text = json.dumps({"type": "link", "vehicles": links,
                                   "home": plain(home.__dict__) if home else None,
                                   "mosaic": plain(self.mosaic_info()) if self.mosaic else None,
                                   "db": {"available": self.store.available,
                                          "error": self.store.error}}, separators=(",", ":"))
                for c in list(self.clients):
                    c.push_telemetry("__link__", text)

    def add_client(self, name: str) -> StreamClient:
        c = StreamClient(name, self.gs.client_queue_len)
        self.clients.add(c)
        c.push(json.dumps(plain(self.snapshot()), separators=(",", ":")))
        return c

    def remove_client(self, c: StreamClient) -> None:
        if c in self.clients:
            self.clients.discard(c)
            if c.dropped:
                self.clients_dropped += 1
                log.warning("stream client %s dropped: %s", c.name, c.dropped)

    def stats(self) -> dict:
        return {"clients": len(self.clients), "clients_dropped": self.clients_dropped,
                "ingest_queue": self._ingest.qsize(), "ingest_dropped": self.ingest_dropped,
                "persist_failures": self.persist_failures,
                **(self.mosaic.stats() if self.mosaic else {})}

    def close(self) -> None:
        self._stop.set()
        self._ingest_thread.join(timeout=2)
        if self.mosaic is not None:
            self.mosaic.close()
        if self.basemap is not None:
            self.basemap.close()
        self.store.close()
