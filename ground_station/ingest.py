"""The station's ingest of bus data into the store, on a thread of its own: tracks, detections,
persons (merged by position), events and autopilot acks committed in batches (every
`ingest_batch_s`), and only then told to the stream clients (a detection a client was shown is
in the database); a stored mission marked complete once every vehicle flying it is down; the
planner watch's resends when the planner reports no mission.

Ingest is a part of ground_station.station.GroundStation (it uses the station's `gs` config,
`store`, `vehicles`, `planner_watch`, `broadcast`, `home`, `mission_command`).
"""
from __future__ import annotations

import json
import logging
import queue
import time

from ground_station.json_safe import finite_or_none, plain
from ground_station.store import StoreUnavailable
from services.common import messages as m

log = logging.getLogger("sar.ground_station")


class Ingest:
    """The ingest queue's producer side (`_enqueue`, any thread) and its thread's work."""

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
