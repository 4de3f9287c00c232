"""The sim's PX4-compatible MAVLink endpoint: the simulated vehicle speaks MAVLink 2 over UDP the
way PX4 SITL does, so the gateway (or MAVSDK, QGroundControl, MAVProxy) cannot tell it from PX4.

    ep = SimMavlinkEndpoint(quad, cfg, vehicle_index)
    sp = ep.step(t_sim, dt)      # each control tick: receive (non-blocking), mode logic,
    quad.step(sp, dt)            # due telemetry; sp goes to the PX4-like inner loop
    ep.close()

Links, as PX4 SITL's: the onboard link binds host:(autopilot_port + i) (14580 + i) and sends to
host:(gateway_port + i) (14540 + i); the ground link binds host:(gcs_bind_port + i) (18570 + i)
and sends to host:(gcs_port + i) (14550 + i), which QGroundControl / MAVProxy listen on. A link
streams to its configured port and also to the last other address that sent it a HEARTBEAT
(a client on another port, e.g. MAVSDK); a spoofed HEARTBEAT can add a listener, never take
the configured one away. Both links take commands.
System id system_id + i, component 1 (MAV_COMP_ID_AUTOPILOT1), MAV_AUTOPILOT_PX4.

Telemetry uses the sim's MEASURED state (what PX4's estimator would report). Local NED origin
(the EKF origin) is the vehicle's position when the endpoint starts; HOME_POSITION is set there
and again at arming, as PX4 does. GLOBAL_POSITION_INT / HOME_POSITION lat/lon come from the
world's origin [sim.px4] home_lat/home_lon/home_alt_m (the ENU world origin). The clock
(time_boot_ms, TIMESYNC) is sim time. Mode logic: services.sim.px4_autopilot.

Lockstep (run.clock = "lockstep"): `pump(timeout)` receives and handles what came in without
advancing time (the sim calls it while it waits for the controller's answer);
`state_sent_ms` / `answered_ms` are the time_boot_ms of the newest LOCAL_POSITION_NED sent
and of the newest state a setpoint answered (SET_ATTITUDE_TARGET / SET_POSITION_TARGET_LOCAL_NED
time_boot_ms, which the gateway fills with the state's). The camera trigger
(services.common.camera_trigger, `ep.camera_trigger`) takes MAV_CMD_DO_SET_CAM_TRIGG_DIST and
MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, as PX4's camera_trigger does. HEARTBEAT stays at 1 Hz: a
SET_MESSAGE_INTERVAL for it is denied (the link's presence depends on it).

Signing, as PX4's (docs.px4.io, MAVLink message signing): the key is the stored one
([sim.px4] signing_key_store, PX4's SD card) or else the one [mavlink_gateway] configures for
both ends; none: everything is accepted. SETUP_SIGNING sets the key on every link: on any link
while no key is active, and only signed with the active key once one is (an unsigned
SETUP_SIGNING is refused, as every unsigned message then is). An all-zero key with timestamp 0,
signed, turns signing off. Replays are refused by the signature timestamps (pymavlink keeps
the newest per stream). Unlike PX4 no unsigned message is exempt.
"""
from __future__ import annotations

import collections
import logging
import math
import os
import select
import time

import numpy as np

from services.common.flight import AttitudeThrust
from services.shared.mavlink import convert, px4
from services.shared.mavlink.link import (FrameStats, load_signing_key_file, mavlink,
                                           parse_datagram, resolve_signing_key, setup_signing,
                                           signing_timestamp_now, write_signing_key_file)
from services.common.camera_trigger import CameraTrigger
from services.sim.mavlink_telemetry import TelemetryBuilder
from services.sim.mavlink_udp import UdpLink
from services.sim.px4_autopilot import (FORCE_MAGIC, LANDED_ON_GROUND, RESULT_ACCEPTED,
                                        RESULT_DENIED, RESULT_UNSUPPORTED, Px4LikeAutopilot)

log = logging.getLogger("sar.sim.mavlink")

TELEMETRY = ("ATTITUDE_QUATERNION", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
             "HOME_POSITION", "SYS_STATUS", "BATTERY_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME")
_MSG_ID = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in TELEMETRY + (
    "HEARTBEAT", "AUTOPILOT_VERSION", "STATUSTEXT")}
_NAME_BY_ID = {v: k for k, v in _MSG_ID.items()}
class SimMavlinkEndpoint(TelemetryBuilder):
    def __init__(self, quad, cfg, vehicle_index: int = 0, *, gcs_link: bool = True,
                 record_setpoints: bool = False, wall_clock: bool | None = None):
        if not isinstance(vehicle_index, int) or vehicle_index < 0:
            raise ValueError(f"vehicle_index must be an int >= 0, got {vehicle_index!r}")
        g = cfg.shared.mavlink   # the link's addresses and key, as the gateway's section sets them
        self.cfg, self.quad, self.index = cfg, quad, vehicle_index
        self.sysid = g.system_id + vehicle_index
        # between ticks sim time moves on at run.speed on a wall clock; in lockstep it stands
        if wall_clock is None:
            wall_clock = cfg.run.clock == "wall"
        self.speed = cfg.run.speed if wall_clock else 0.0
        self.px4cfg = cfg.sim.px4
        self.ap = Px4LikeAutopilot(quad, cfg.sim)
        self.stats = FrameStats()
        self._key_store = cfg.sim.px4.signing_key_store
        if self._key_store and vehicle_index:
            self._key_store = f"{self._key_store}.{vehicle_index}"   # one store per vehicle
        key = (load_signing_key_file(self._key_store)
               if self._key_store and os.path.exists(self._key_store)
               else resolve_signing_key(g.signing_key, g.signing_key_file))
        i = vehicle_index
        self.links = [UdpLink("onboard", (g.host, g.autopilot_port + i), (g.host, g.gateway_port + i),
                            self.sysid, key, 0, self.stats)]
        if gcs_link:
            try:
                self.links.append(UdpLink("gcs", (g.host, g.gcs_bind_port + i),
                                        (g.host, g.gcs_port + i), self.sysid, key, 1, self.stats))
            except OSError:
                self.close()
                raise
        # telemetry intervals [sim s] (0 / inf = off), from [mavlink_gateway.rates]
        rates = g.rates
        self.default_interval = {n: (1.0 / rates[n] if rates.get(n, 0) > 0 else math.inf)
                                 for n in TELEMETRY}
        self.default_interval["HEARTBEAT"] = 1.0
        self.interval = dict(self.default_interval)
        self.next_due = {n: 0.0 for n in self.interval}
        self.next_due_gcs: dict[str, float] = {}
        self._gcs_interval = 1.0 / self.px4cfg.gcs_max_hz
        self._t = 0.0
        self._t_wall = time.monotonic()
        self._origin_world = np.asarray(quad.measured().pos, dtype=float).copy()
        self._home_world = self._origin_world.copy()
        self._requested: collections.deque = collections.deque(maxlen=32)   # one-shot messages
        self.counters = collections.Counter()
        self.record_setpoints = record_setpoints
        self.setpoint_log: list[tuple[float, int]] = []    # (wall recv, time_boot_ms) if recorded
        self.sent_state_wall: dict[int, float] = {}         # time_boot_ms -> wall, if recorded
        self.state_sent_ms = -1        # time_boot_ms of the newest LOCAL_POSITION_NED sent
        self.answered_ms = -1          # newest state time_boot_ms a setpoint answered
        self.camera_trigger = CameraTrigger()   # the sim service shares its own
        self._heartbeat_wall = -math.inf
        self._ned_key = None
        self._ned = None
        self._closed = False

    # ------------------------------------------------------------------ the tick
    def step(self, t_sim: float, dt: float) -> AttitudeThrust:
        """Process incoming MAVLink, run the autopilot's logic for this tick, send due telemetry,
        and return the setpoint for the inner loop."""
        self._t, self._t_wall = float(t_sim), time.monotonic()
        for link in self.links:
            self._receive(link)
        was_armed = self.ap.armed
        sp = self.ap.update(self._t, dt)
        if self.ap.armed and not was_armed:
            self._set_home()
        self._send_telemetry()
        return sp

    def pump(self, timeout_s: float = 0.0) -> bool:
        """Wait up to timeout_s (wall) for datagrams and handle them, time standing still.
        True if anything came in."""
        socks = [link.sock for link in self.links]
        try:
            ready, _, _ = select.select(socks, [], [], max(timeout_s, 0.0))
        except (OSError, ValueError):
            return False
        for link in self.links:
            if link.sock in ready:
                self._receive(link)
        if ready:
            self._send_pending()
        return bool(ready)

    def resend_state(self) -> None:
        """Send the state of this tick again (attitude, then position: what the gateway builds
        a VehicleState from), time standing still: a lockstep tick whose answer is late asks
        again, in case a message on the way was lost."""
        for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
            if math.isfinite(self.interval.get(name, math.inf)):
                self._send_all(self._build(name))
                self.counters["state_resent"] += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for link in self.links:
            link.sock.close()

    def now_sim(self) -> float:
        """Sim time now, between ticks (for TIMESYNC)."""
        return self._t + (time.monotonic() - self._t_wall) * self.speed

    def info(self) -> dict:
        d = self.stats.snapshot()
        d.update(self.counters)
        d.update(mode=self.ap.mode, armed=self.ap.armed, failsafe=self.ap.failsafe)
        return d

    # ------------------------------------------------------------------ receive
    def _receive(self, link: UdpLink, max_datagrams: int = 2000) -> None:
        for _ in range(max_datagrams):
            try:
                data, addr = link.sock.recvfrom(65535)
            except BlockingIOError:
                return
            except OSError:
                return   # ICMP errors surface here on Linux: ignore
            msgs = parse_datagram(link.mav, data, self.stats)
            if addr != link.remote and any(m.get_type() == "HEARTBEAT" for m in msgs):
                link.peer = addr   # a client on another port (MAVSDK): stream to it as well
            for m in msgs:
                try:
                    self._handle(link, m)
                except Exception as exc:   # a hostile but well-formed message must not kill the sim
                    self.counters["handler_errors"] += 1
                    log.debug("handling %s failed: %s", m.get_type(), exc)

    def _for_us(self, target_system: int) -> bool:
        return target_system in (0, self.sysid)

    def _handle(self, link: UdpLink, m) -> None:
        kind = m.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            if not self._for_us(m.target_system):
                return
            self.counters["attitude_setpoints"] += 1
            self.answered_ms = max(self.answered_ms, int(m.time_boot_ms))
            if self.record_setpoints:
                self.setpoint_log.append((time.monotonic(), int(m.time_boot_ms)))
            if m.type_mask & px4.ATT_IGNORE_ATTITUDE:
                self.counters["rate_setpoints_ignored"] += 1
                return
            q, thrust_n, yaw_rate = convert.attitude_target_from_mavlink(
                list(m.q), m.thrust if math.isfinite(m.thrust) else math.nan,
                m.body_yaw_rate if not (m.type_mask & px4.ATT_IGNORE_YAW_RATE) else 0.0,
                self.ap.thrust_max_n)
            self.ap.attitude_setpoint(self._t, q, thrust_n, yaw_rate)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_us(m.target_system):
                return
            if m.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
                self.counters["position_setpoints_bad_frame"] += 1
                return
            self.counters["position_setpoints"] += 1
            self.answered_ms = max(self.answered_ms, int(m.time_boot_ms))
            parts = convert.position_target_from_ned(
                m.type_mask, self._local_to_home_ned([m.x, m.y, m.z]), [m.vx, m.vy, m.vz],
                [m.afx, m.afy, m.afz], m.yaw, m.yaw_rate)
            if parts["pos"] is not None:
                parts["pos"] = parts["pos"] + self._home_world
            self.ap.position_setpoint(self._t, parts)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(m.target_system):
                return
            if kind == "COMMAND_INT":
                p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
            else:
                p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
            result, why = self._command(link, m.command, p)
            if why:
                self.ap.text(4 if result else 6, why)
            link.send(mavlink.MAVLink_command_ack_message(
                m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
            self.counters["commands"] += 1
        elif kind == "PARAM_REQUEST_READ":
            if not self._for_us(m.target_system):
                return
            self._param_request(link, px4.param_id_str(m.param_id), m.param_index)
        elif kind == "PARAM_REQUEST_LIST":
            if self._for_us(m.target_system):
                for i in range(len(self.ap.params)):
                    self._param_request(link, "", i)
        elif kind == "TIMESYNC":
            if m.tc1 == 0:   # a request: answer with our clock
                link.send(mavlink.MAVLink_timesync_message(int(self.now_sim() * 1e9), m.ts1))
        elif kind == "HEARTBEAT":
            self.counters[f"heartbeats_{link.name}"] += 1
        elif kind == "SETUP_SIGNING":
            if self._for_us(m.target_system):
                self._setup_signing(m)

    def _setup_signing(self, m) -> None:
        # with a key active the parser admitted this only because it is signed with it
        key = bytes(m.secret_key)
        active = self.links[0].mav.signing.secret_key is not None
        if not any(key) and m.initial_timestamp == 0:
            if not active:
                return
            for link in self.links:
                setup_signing(link.mav, None, link.link_id, self.stats)
            if self._key_store and os.path.exists(self._key_store):
                os.remove(self._key_store)
            self.counters["signing_disabled"] += 1
            log.warning("MAVLink signing turned off by SETUP_SIGNING from %d/%d",
                        m.get_srcSystem(), m.get_srcComponent())
            return
        for link in self.links:
            setup_signing(link.mav, key, link.link_id, self.stats)
            link.mav.signing.timestamp = max(int(m.initial_timestamp), signing_timestamp_now())
        if self._key_store:
            write_signing_key_file(self._key_store, key, force=True)
        self.counters["signing_setups"] += 1
        log.info("MAVLink signing key set by SETUP_SIGNING from %d/%d%s", m.get_srcSystem(),
                 m.get_srcComponent(), f" (stored in {self._key_store})" if self._key_store else "")

    # ------------------------------------------------------------------ commands
    def _command(self, link: UdpLink, cmd: int, p: list[float]) -> tuple[int, str]:
        ap, t = self.ap, self._t
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return ap.command_arm(t, p[0] > 0.5, force=abs(p[1] - FORCE_MAGIC) < 0.5)
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt_rel = p[6] - self._home_alt_amsl() if math.isfinite(p[6]) else math.nan
            return ap.command_takeoff(t, alt_rel)
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return ap.command_land(t)
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.command_rtl(t)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not (int(p[0]) & px4.BASE_CUSTOM):
                return RESULT_UNSUPPORTED, "DO_SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED"
            return ap.request_mode(t, int(p[1]), int(p[2]))
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _NAME_BY_ID.get(int(p[0]))
            if name is None or name not in self.interval:
                return RESULT_UNSUPPORTED, f"message {int(p[0])} not streamed by this sim"
            if name == "HEARTBEAT":
                return RESULT_DENIED, "HEARTBEAT stays at 1 Hz"
            if not math.isfinite(p[1]):
                return RESULT_DENIED, "message interval must be a finite number of us"
            us = p[1]
            self.interval[name] = (self.default_interval[name] if us == 0 else
                                   math.inf if us < 0 else max(us * 1e-6, 0.002))
            self.next_due[name] = self._t
            return RESULT_ACCEPTED, ""
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            name = _NAME_BY_ID.get(int(p[0]))
            if name is None and int(p[0]) != mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                return RESULT_UNSUPPORTED, f"message {int(p[0])} cannot be requested here"
            self._requested.append((link, int(p[0])))
            return RESULT_ACCEPTED, ""
        if cmd in (mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST, mavlink.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL) \
                and self.camera_trigger.refusal():
            return RESULT_DENIED, self.camera_trigger.refusal()
        if cmd == mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
            if not (math.isfinite(p[0]) and p[0] >= 0):
                return RESULT_DENIED, "trigger distance must be >= 0 m"
            self.camera_trigger.set_distance(p[0], self.quad.measured().pos[:2], t,
                                             now=p[2] > 0.5)
            log.info("camera trigger %s at t=%.3f s", self.camera_trigger.describe(), t)
            return RESULT_ACCEPTED, ""
        if cmd == mavlink.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL:
            if not math.isfinite(p[0]):
                return RESULT_DENIED, "trigger interval must be a number of ms"
            if p[0] <= 0:
                self.camera_trigger.off()
            else:
                self.camera_trigger.set_interval(p[0] * 1e-3, t)
            log.info("camera trigger %s at t=%.3f s", self.camera_trigger.describe(), t)
            return RESULT_ACCEPTED, ""
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._requested.append((link, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            return RESULT_ACCEPTED, ""
        return RESULT_UNSUPPORTED, ""

    def _param_request(self, link: UdpLink, name: str, index: int) -> None:
        names = list(self.ap.params)
        if not name:
            if not (0 <= index < len(names)):
                return
            name = names[index]
        if name not in self.ap.params:
            self.counters["unknown_param_requests"] += 1
            return   # PX4 stays silent on an unknown parameter
        ptype = (mavlink.MAV_PARAM_TYPE_INT32 if name in self.ap.int_params
                 else mavlink.MAV_PARAM_TYPE_REAL32)
        value = self.ap.params[name]
        if ptype == mavlink.MAV_PARAM_TYPE_INT32:   # PX4 sends ints bytewise in the float field
            import struct
            value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        link.send(mavlink.MAVLink_param_value_message(name.encode(), value, ptype, len(names),
                                                      names.index(name)))

    # ------------------------------------------------------------------ frames
    def _home_alt_amsl(self) -> float:
        return self.px4cfg.home_alt_m + float(self._home_world[2])

    def _local_to_home_ned(self, local_ned) -> np.ndarray:
        """A local-NED position setpoint (EKF origin) -> NED from home."""
        home_local = convert.state_to_ned(self._home_world - self._origin_world, np.zeros(3),
                                          [1.0, 0, 0, 0], np.zeros(3))[0]
        return np.asarray(local_ned, dtype=float) - home_local

    def _set_home(self) -> None:
        self._home_world = np.asarray(self.quad.measured().pos, dtype=float).copy()
        self._requested.append((None, _MSG_ID["HOME_POSITION"]))

    # ------------------------------------------------------------------ telemetry
    def _send_all(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def _send_telemetry(self) -> None:
        """Each stream on the grid of its interval in sim time (multiples of it, whenever the
        interval was set): which ticks carry a state is then the same in every run, not a
        matter of float sums or of when a SET_MESSAGE_INTERVAL came in."""
        t = self._t
        budget = self.px4cfg.max_messages_per_step
        for name, interval in self.interval.items():
            if not math.isfinite(interval):
                continue
            due = self.next_due[name]
            if t + 1e-9 < due:
                continue
            # a faster stream than the tick rate sends several per tick, up to the budget
            n = min(int((t + 1e-9 - due) / interval) + 1, budget)
            msg = self._build(name)
            gcs = max(interval, self._gcs_interval)
            to_gcs = t + 1e-9 >= self.next_due_gcs.get(name, 0.0)
            if to_gcs:
                self.next_due_gcs[name] = (math.floor((t + 1e-9) / gcs) + 1) * gcs
            for _ in range(n):
                for link in self.links:
                    if link.name == "onboard" or to_gcs:
                        link.send(msg)
                to_gcs = False
            self.counters["telemetry_sent"] += n
            self.next_due[name] = (math.floor((t + 1e-9) / interval) + 1) * interval
            if name == "HEARTBEAT":
                self._heartbeat_wall = time.monotonic()
        self._send_pending()

    def keepalive(self, period_wall_s: float = 1.0) -> None:
        """While lockstep time stands (the sim waiting for a member, seconds of wall time on
        a loaded machine), a HEARTBEAT every period_wall_s: the link is alive, and a peer
        that times its link in wall seconds (the gateway, a ground station) must not call it
        lost. It carries no time, so the run's result does not depend on it."""
        now = time.monotonic()
        if now - self._heartbeat_wall >= period_wall_s and \
                math.isfinite(self.interval.get("HEARTBEAT", math.inf)):
            self._send_all(self._build("HEARTBEAT"))
            self._heartbeat_wall = now
            self.counters["keepalive_heartbeats"] += 1

    def _send_pending(self) -> None:
        """One-shot messages (requested ones, STATUSTEXT): at once, also between ticks."""
        while self._requested:
            link, msg_id = self._requested.popleft()
            name = _NAME_BY_ID.get(msg_id)
            msg = self._build(name) if name else None
            if msg is not None:
                (link.send(msg) if link is not None else self._send_all(msg))
        while self.ap.statustexts:
            sev, text = self.ap.statustexts.popleft()
            self._send_all(mavlink.MAVLink_statustext_message(sev, text.encode()[:50]))

__all__ = ["SimMavlinkEndpoint", "LANDED_ON_GROUND", "RESULT_DENIED"]
