"""The ground station's core, independent of HTTP and of zenoh: the live picture of the fleet,
the ingest of bus data into the store, operator commands and their audit, the mosaic feed and
the fan-out to stream clients, over a bus port (ground_station.bus_port.StationBus: the real
services.common.bus.Bus, or InMemoryBus in tests).

Its parts, one module each: live.py (LivePicture), ingest.py (Ingest), commands.py (Commands),
mosaic_feed.py (MosaicFeed), fanout.py (Fanout, StreamClient); GroundStation holds their state.

Threads and rates:
- Bus callbacks (zenoh's threads) only record: the newest state per vehicle (100 Hz in, an
  O(1) assignment), status/health messages, and detections/persons/events onto the ingest queue.
  Nothing on that path waits for a client or for the disk, so no client can slow the bus.
- The ingest thread commits bus data in batches (every `ingest_batch_s`) and only then tells the
  stream clients about it (a detection a client was shown is in the database).
- The stream ticker (on the web server's event loop) sends each vehicle's newest telemetry at
  `stream_rate_hz` (fanout.py says how a slow client is treated).
"""
from __future__ import annotations

import asyncio
import collections
import queue
import threading
from typing import Any

from ground_station.bus_port import StationBus
from ground_station.commands import AUTOPILOT_COMMANDS, MISSION_COMMANDS, Commands
from ground_station.fanout import Fanout, StreamClient
from ground_station.ingest import Ingest
from ground_station.live import HEALTH_STALE_S, LivePicture, VehicleLive
from ground_station.mosaic_feed import MosaicFeed
from ground_station.planner_watch import PlannerMissionWatch
from ground_station.store import Store
from services.common import messages as m
from services.common import topics as tp
from services.common.clock import Clock
from services.shared.planning.camera import Camera

__all__ = ["AUTOPILOT_COMMANDS", "HEALTH_STALE_S", "MISSION_COMMANDS", "GroundStation",
           "PreviewCache", "StreamClient", "VehicleLive"]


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


class GroundStation(LivePicture, Ingest, Commands, MosaicFeed, Fanout):
    def __init__(self, cfg: Any, bus: StationBus, clock: Clock | None = None):
        """`cfg`: the station's view of the run's config (run, ground_station, planner: the
        service's ServiceConfig, or the whole SarConfig)."""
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
