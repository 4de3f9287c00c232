"""The station's live picture of the fleet: each vehicle's newest state, autopilot status,
mission status, plan, services' health and ground link (VehicleLive), recorded from the bus by
callbacks that only assign (they run on the bus's threads: nothing waits for a client or the
disk), and the views of it the API and the stream send (telemetry, link, snapshot).

LivePicture is a part of ground_station.station.GroundStation (it uses the station's `gs`
config, `lock`, `store`, `camera`, `broadcast` and `_enqueue`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from ground_station.json_safe import plain
from ground_station.store import StoreUnavailable
from services.common import messages as m
from services.common import topics as tp
from services.common.frames import quat_to_yaw
from services.shared.planning.areas import GeoPoint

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


class LivePicture:
    """The bus callbacks that record the picture, and its views."""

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
