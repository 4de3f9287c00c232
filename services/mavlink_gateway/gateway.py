"""The MAVLink gateway library (MAVROS's role): one autopilot, pure of Zenoh.

    gw = Gateway(cfg.mavlink_gateway, vehicle_index=0, clock=WallClock(),
                 mass_kg=1.5, on_state=..., on_status=..., on_event=...)
    gw.start(); gw.wait_connected(30)
    gw.set_attitude_setpoint(AttitudeSetpointMsg(...))   # from the controller, any rate
    ack = gw.command("arm")                               # CommandAckMsg, blocking
    gw.close()

Threads, so that no side can starve another:
- receive: drains the link, decodes telemetry (NED/FRD -> ENU/FLU via convert), answers
  TIMESYNC, hands COMMAND_ACK / PARAM_VALUE to waiting callers;
- setpoint streamer: sends the newest setpoint at once when the controller publishes one (at
  most setpoint_max_hz of sim time) and re-sends it at least every 1/setpoint_hz wall seconds,
  whatever the receive side is doing; if the controller has been silent for
  controller_timeout_s of sim time it STOPS sending, so PX4's own offboard-loss failsafe takes
  over (a replayed stale command would hide a dead controller);
- housekeeping: own HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER), TIMESYNC requests, link-loss
  detection (no autopilot HEARTBEAT for heartbeat_timeout_s), status at status_hz and at once
  on a change of mode, armed flag, failsafe, landed or link.
Commands: COMMAND_LONG with COMMAND_ACK, re-sent (confirmation + 1) on timeout; refusals carry
the MAV_RESULT and the autopilot's STATUSTEXT. Parameters: PARAM_REQUEST_READ re-sent with
backoff until a deadline (as MAVSDK and QGroundControl do). The protocol's timeouts are wall
seconds whatever the sim speed; the stream's timing (controller silence, OFFBOARD pre-stream)
is sim time on the run's clock (services.common.clock), so in lockstep a busy machine slows
the run instead of tripping the failsafe. After a lost link comes back (an autopilot reboot),
rates and parameters are configured again.
"""
from __future__ import annotations

import collections
import logging
import math
import os
import select
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from services.common.clock import WallClock
from services.common.messages import (AttitudeSetpointMsg, AutopilotStatusMsg, CommandAckMsg,
                                      VehicleStateMsg)
from services.shared.mavlink import convert, px4
from services.mavlink_gateway.config import GatewayConfig
from services.shared.mavlink.link import (FrameStats, grow_rx_buffer, mavlink, parse_datagram,
                                           resolve_signing_key, setup_signing)

log = logging.getLogger("sar.mavlink_gateway")

COMMANDS = ("arm", "disarm", "offboard", "takeoff", "land", "rtl", "hold", "camera_trigger")
_RESULT_NAMES = {v.name: k for k, v in mavlink.enums["MAV_RESULT"].items()}
RESULT_NAME = {k: v.name.replace("MAV_RESULT_", "") for k, v in mavlink.enums["MAV_RESULT"].items()}


def connection_string(cfg: GatewayConfig, vehicle_index: int) -> str:
    if cfg.connection:
        return cfg.connection.replace("{port}", str(cfg.gateway_port + vehicle_index))
    return f"udpin:{cfg.host}:{cfg.gateway_port + vehicle_index}"


# telemetry that must be finite to be used (a NaN position would reach every controller)
_FINITE_FIELDS = {
    "ATTITUDE_QUATERNION": ("q1", "q2", "q3", "q4", "rollspeed", "pitchspeed", "yawspeed"),
    "ATTITUDE": ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
    "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vy", "vz"),
    "HOME_POSITION": ("x", "y", "z"),
}


@dataclass
class _Telemetry:
    armed: bool = False
    custom_mode: int = 0
    base_mode: int = 0
    system_status: int = 0
    last_heartbeat: float = -math.inf      # wall monotonic
    q: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))
    att_quat_t: float = -math.inf
    landed: bool = True
    landed_state: int = 0
    home_local_ned: np.ndarray | None = None
    home_geo: tuple = (math.nan, math.nan, math.nan)
    global_pos: tuple = (math.nan, math.nan, math.nan)
    battery_v: float = math.nan
    battery_frac: float = math.nan


# accepted, these leave the controller's setpoints unused: a stream stopping after them is intended
HANDOVER_COMMANDS = ("land", "rtl", "hold")


class Gateway:
    def __init__(self, cfg: GatewayConfig, vehicle_index: int = 0, *, clock=None,
                 mass_kg: float = 1.5, origin: tuple | None = None,
                 on_state=None, on_status=None, on_event=None, connection: str | None = None):
        if not (isinstance(vehicle_index, int) and vehicle_index >= 0):
            raise ValueError(f"vehicle_index must be an int >= 0, got {vehicle_index!r}")
        self.cfg, self.index = cfg, vehicle_index
        self.clock = clock if clock is not None else WallClock()
        # In lockstep the sim's autopilot keeps the run's own sim time (its time_boot_ms is
        # run time), so the offset is exactly 0 and TIMESYNC only measures the link.
        self.lockstep = bool(getattr(self.clock, "lockstep", False))
        self._ap_time_s = -math.inf     # lockstep: the newest state's time_boot_ms [s]
        self._handed_over = False       # a land / rtl / hold accepted since the last offboard
        # the autopilot left a camera trigger command unanswered (PX4 SITL has no camera): later
        # ones are answered here at once instead of blocking the command path for every retry
        self._camera_unanswered = False
        self.mass_kg = float(cfg.mass_kg or mass_kg)
        self.target_system = cfg.system_id + vehicle_index
        self.conn_str = connection or connection_string(cfg, vehicle_index)
        self.origin = origin        # (lat, lon, alt) of the project's ENU origin, or None
        self._home_offset: tuple = (None, np.zeros(3))
        self.on_state = on_state or (lambda msg: None)
        self.on_status = on_status or (lambda msg: None)
        self.on_event = on_event or (lambda level, text: None)
        self.stats = FrameStats()
        self.tel = _Telemetry()
        self.params: dict[str, float] = {}
        self.thrust_model: convert.HoverThrustModel | None = None
        if cfg.thr_hover is not None:
            self.thrust_model = convert.HoverThrustModel(self.mass_kg, cfg.thr_hover)
        self._send_lock = threading.Lock()
        self._cv = threading.Condition()        # acks, params, heartbeat
        self._acks: dict[int, tuple[int, float]] = {}
        self._texts: collections.deque = collections.deque(maxlen=20)   # (wall, severity, text)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.conn = None
        # setpoint stream
        self._sp_lock = threading.Lock()
        self._sp: tuple | None = None           # ("attitude", fields) | ("position", fields)
        self._sp_sim = -math.inf                # sim time the controller's last setpoint arrived
        self._sp_new = threading.Event()
        self._stream_start = math.nan           # sim time the current stream began
        self._send_times: collections.deque = collections.deque(maxlen=20000)
        self._stream_lock = threading.Lock()    # one sender at a time (caller or stream thread)
        self._last_send_wall = -math.inf
        self._last_send_sim = -math.inf
        self._streaming = False
        self.setpoints_sent = 0
        # time
        self.offset_s = 0.0 if self.lockstep else math.nan   # local sim time - autopilot time [s]
        self.rtt_s = math.nan
        self._ts_pending: dict[int, float] = {}
        self._state_tb: collections.OrderedDict = collections.OrderedDict()   # stamp -> time_boot_ms
        self._connected = False
        self._link_lost = False                 # heartbeat lost since the last configuration
        self.configured = threading.Event()     # set when a configuration round has ended
        self._configuring = threading.Lock()
        # receive-side link health: arrival times and MAVLink sequence gaps of the autopilot's
        # messages (what a lossy or delaying link shows on this side)
        self._rx_times: collections.deque = collections.deque(maxlen=20000)
        self._rx_seq: dict[tuple[int, int], int] = {}
        self.rx_received = 0
        self.rx_lost = 0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> "Gateway":
        from pymavlink import mavutil
        key = resolve_signing_key(self.cfg.signing_key, self.cfg.signing_key_file)
        try:
            self.conn = mavutil.mavlink_connection(
                self.conn_str, source_system=self.target_system,
                source_component=self.cfg.component_id, dialect="common", autoreconnect=True)
        except Exception as exc:
            raise ConnectionError(f"cannot open MAVLink connection {self.conn_str!r}: {exc}") from None
        self._datagram = self.conn_str.startswith(("udp", "udpin", "udpout", "udpbcast"))
        self._udp_server = bool(getattr(self.conn, "udp_server", False))
        if self._datagram:
            grow_rx_buffer(getattr(self.conn, "port", None))
        self.conn.mav.robust_parsing = True
        setup_signing(self.conn.mav, key, self.cfg.signing_link_id, self.stats)
        for target, name in ((self._rx_loop, "mav-rx"), (self._stream_loop, "mav-setpoints"),
                             (self._house_loop, "mav-house")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def close(self) -> None:
        self._stop.set()
        self._sp_new.set()
        for th in self._threads:
            th.join(timeout=2)
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass

    def sim_now(self) -> float:
        """The run's time. In lockstep also the autopilot's own (its states' time_boot_ms):
        with the bus down the clock topic stands, yet the sim's time goes on once it stops
        waiting, and a silent controller must still be noticed."""
        t = self.clock.now()
        return max(t, self._ap_time_s) if self.lockstep else t

    @property
    def connected(self) -> bool:
        return time.monotonic() - self.tel.last_heartbeat < self.cfg.heartbeat_timeout_s

    def wait_connected(self, timeout_s: float | None = None) -> bool:
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.cfg.connect_timeout_s)
        with self._cv:
            while not self.connected:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return False
                self._cv.wait(min(left, 0.1))
        return True

    # ------------------------------------------------------------------ sending
    def _send(self, msg) -> bool:
        if self.conn is None:
            return False
        try:
            with self._send_lock:
                self.conn.mav.send(msg)
            return True
        except Exception as exc:   # udpin before the first packet has no peer yet
            log.debug("send %s failed: %s", msg.get_type(), exc)
            return False

    # ------------------------------------------------------------------ receive side
    def _rx_loop(self) -> None:
        fd = getattr(self.conn, "fd", None)
        while not self._stop.is_set():
            try:
                if fd is not None:
                    r, _, _ = select.select([fd], [], [], 0.1)
                    if not r:
                        continue
                addr = None
                if self._udp_server:
                    # read the socket ourselves: mavutil would point its replies at whoever sent
                    # the last datagram, junk included; we follow only the autopilot
                    data, addr = self.conn.port.recvfrom(65535)
                else:
                    data = self.conn.recv()
            except BlockingIOError:
                continue
            except Exception as exc:
                log.debug("receive failed: %s", exc)
                time.sleep(0.05)
                continue
            if not data:
                if fd is None:
                    time.sleep(0.005)
                continue
            msgs = parse_datagram(self.conn.mav, data, self.stats, datagram=self._datagram)
            if addr is not None and any(m.get_srcSystem() == self.target_system
                                        and m.get_type() == "HEARTBEAT" for m in msgs):
                if self.conn.clients != {addr}:
                    self.conn.clients_last_alive[addr] = time.time()
                    self.conn.clients = {addr}   # replies go to the autopilot alone
                self.conn.clients_last_alive[addr] = time.time()
            self._rx_note(msgs)
            for m in msgs:
                try:
                    self._handle(m)
                except Exception:
                    self.stats.bad("handler error")
                    log.exception("handling %s failed", m.get_type())

    def _rx_note(self, msgs) -> None:
        """Count the autopilot's messages, and those its sequence numbers say went missing."""
        now = time.monotonic()
        for m in msgs:
            if m.get_srcSystem() != self.target_system:
                continue
            src = (m.get_srcSystem(), m.get_srcComponent())
            seq = m.get_seq()
            last = self._rx_seq.get(src)
            if last is not None:
                missing = (seq - last - 1) % 256
                if missing < 128:      # a larger jump is a reordered or repeated frame
                    self.rx_lost += missing
            self._rx_seq[src] = seq
            self.rx_received += 1
            _append_windowed(self._rx_times, now, self.cfg.health_window_s)

    def rx_figures(self, window_s: float | None = None) -> dict:
        """Largest gap [ms] between the autopilot's messages over the window (the silence now
        included), and the fraction of its messages lost so far (MAVLink sequence gaps)."""
        window = window_s or self.cfg.health_window_s
        now = time.monotonic()
        ts = [t for t in list(self._rx_times) if now - t <= window]
        gap = max([*(np.diff(ts) if len(ts) > 1 else []), now - ts[-1]]) if ts else math.nan
        total = self.rx_received + self.rx_lost
        return {"rx_max_gap_ms": float(gap * 1e3) if math.isfinite(gap) else None,
                "rx_lost": self.rx_lost,
                "rx_loss_frac": round(self.rx_lost / total, 4) if total else 0.0}

    def _handle(self, m) -> None:
        kind = m.get_type()
        src = m.get_srcSystem()
        if src != self.target_system:
            return
        if kind in _FINITE_FIELDS and not all(math.isfinite(getattr(m, f)) for f in _FINITE_FIELDS[kind]):
            self.stats.bad("non-finite telemetry")
            return
        tel = self.tel
        if kind == "HEARTBEAT":
            if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return   # a GCS or another companion, not the autopilot
            tel.armed = bool(m.base_mode & px4.BASE_ARMED)   # the armed flag, never the mode
            tel.custom_mode, tel.base_mode, tel.system_status = m.custom_mode, m.base_mode, m.system_status
            first = not self._connected
            back = self._link_lost and not self.connected
            tel.last_heartbeat = time.monotonic()
            if first or back:
                self._connected, self._link_lost = True, False
                self.on_event("info", f"autopilot {src} {'connected' if first else 'back'} "
                                      f"({px4.mode_name(m.custom_mode)})")
                threading.Thread(target=self._configure, name="mav-configure", daemon=True).start()
            with self._cv:
                self._cv.notify_all()
        elif kind == "ATTITUDE_QUATERNION":
            if abs(math.sqrt(m.q1 ** 2 + m.q2 ** 2 + m.q3 ** 2 + m.q4 ** 2) - 1.0) > 0.1:
                self.stats.bad("non-unit attitude quaternion")
                return
            tel.q = convert.attitude_to_enu_flu([m.q1, m.q2, m.q3, m.q4])
            tel.omega = convert.rates_to_flu([m.rollspeed, m.pitchspeed, m.yawspeed])
            tel.att_quat_t = time.monotonic()
        elif kind == "ATTITUDE":
            if time.monotonic() - tel.att_quat_t > 0.5:   # only if no quaternion stream
                tel.q = convert.euler_ned_to_quat_enu(m.roll, m.pitch, m.yaw)
                tel.omega = convert.rates_to_flu([m.rollspeed, m.pitchspeed, m.yawspeed])
        elif kind == "LOCAL_POSITION_NED":
            self._publish_state(m)
        elif kind == "GLOBAL_POSITION_INT":
            tel.global_pos = (m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
        elif kind == "HOME_POSITION":
            tel.home_local_ned = np.array([m.x, m.y, m.z], dtype=float)
            tel.home_geo = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        elif kind == "SYS_STATUS":
            if m.voltage_battery != 65535:
                tel.battery_v = m.voltage_battery * 1e-3
            if m.battery_remaining >= 0:
                tel.battery_frac = m.battery_remaining / 100.0
        elif kind == "BATTERY_STATUS":
            if m.battery_remaining >= 0:
                tel.battery_frac = m.battery_remaining / 100.0
        elif kind == "EXTENDED_SYS_STATE":
            tel.landed_state = m.landed_state
            tel.landed = m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        elif kind == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
            text = text.split("\x00", 1)[0]
            self._texts.append((time.monotonic(), m.severity, text))
            level = "error" if m.severity <= 3 else "warning" if m.severity == 4 else "info"
            self.on_event(level, f"autopilot: {text}")
        elif kind == "COMMAND_ACK":
            with self._cv:
                self._acks[m.command] = (m.result, time.monotonic())
                self._cv.notify_all()
        elif kind == "PARAM_VALUE":
            name = px4.param_id_str(m.param_id)
            value = m.param_value
            if m.param_type == mavlink.MAV_PARAM_TYPE_INT32:   # PX4: int bytes in the float
                import struct
                value = float(struct.unpack("<i", struct.pack("<f", value))[0])
            with self._cv:
                self.params[name] = float(value)
                self._cv.notify_all()
        elif kind == "TIMESYNC":
            self._timesync(m)

    def _timesync(self, m) -> None:
        now_wall = time.monotonic()
        if m.tc1 == 0:   # the autopilot asks: answer with our clock
            self._send(mavlink.MAVLink_timesync_message(int(self.sim_now() * 1e9), m.ts1))
            return
        sent = self._ts_pending.pop(m.ts1, None)
        if sent is None:
            return
        sent_wall, sent_sim = sent
        rtt = now_wall - sent_wall
        local_mid = (sent_sim + self.sim_now()) / 2.0
        offset = local_mid - m.tc1 * 1e-9
        if self.lockstep:
            pass
        elif math.isnan(self.offset_s) or rtt < 0.05:
            a = 1.0 if math.isnan(self.offset_s) else 0.2
            self.offset_s = offset if math.isnan(self.offset_s) else (1 - a) * self.offset_s + a * offset
        self.rtt_s = rtt if math.isnan(self.rtt_s) else 0.8 * self.rtt_s + 0.2 * rtt

    def _publish_state(self, m) -> None:
        tel = self.tel
        remote_s = m.time_boot_ms * 1e-3
        if self.lockstep:
            self._ap_time_s = max(self._ap_time_s, remote_s)
        if math.isnan(self.offset_s):   # until TIMESYNC has answered
            self.offset_s = self.sim_now() - remote_s
        stamp = remote_s + self.offset_s
        pos = convert.position_to_enu([m.x, m.y, m.z], tel.home_local_ned) + self._home_offset_enu()
        msg = VehicleStateMsg(stamp=stamp, pos=pos.tolist(),
                              vel=convert.velocity_to_enu([m.vx, m.vy, m.vz]).tolist(),
                              q=[float(v) for v in tel.q], omega=[float(v) for v in tel.omega],
                              armed=tel.armed, landed=tel.landed, source="px4")
        self._state_tb[round(stamp, 6)] = m.time_boot_ms
        while len(self._state_tb) > 500:
            self._state_tb.popitem(last=False)
        self.on_state(msg)

    def _home_offset_enu(self) -> np.ndarray:
        """Where this vehicle's home is in the project's ENU frame (origin: self.origin);
        computed again only when the home moves."""
        if self.origin is None or not math.isfinite(self.tel.home_geo[0]):
            return np.zeros(3)
        if self._home_offset[0] != self.tel.home_geo:
            import pymap3d
            lat, lon, alt = self.tel.home_geo
            self._home_offset = (self.tel.home_geo,
                                 np.array(pymap3d.geodetic2enu(lat, lon, alt, *self.origin)))
        return self._home_offset[1]

    # ------------------------------------------------------------------ setpoints
    def set_attitude_setpoint(self, sp: AttitudeSetpointMsg) -> None:
        """The controller's newest thrust + attitude setpoint (ENU/FLU, newtons)."""
        q = np.asarray(sp.q_d, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or not math.isfinite(sp.thrust_n):
            raise ValueError(f"bad attitude setpoint q={sp.q_d!r} thrust={sp.thrust_n!r}")
        self._new_setpoint(("attitude", sp))

    def set_position_setpoint(self, pos=None, vel=None, acc=None, yaw=None, yaw_rate=None) -> None:
        """Position / velocity / acceleration setpoint (ENU, from the project origin), streamed
        as SET_POSITION_TARGET_LOCAL_NED with the type mask of the parts given."""
        if pos is None and vel is None and acc is None:
            raise ValueError("a position setpoint needs pos, vel or acc")
        self._new_setpoint(("position", dict(pos=pos, vel=vel, acc=acc, yaw=yaw,
                                             yaw_rate=yaw_rate)))

    def _new_setpoint(self, item: tuple) -> None:
        """Store it and send it at once from the caller's thread (no hand-over to the stream
        thread: in lockstep the sim waits for exactly this message), unless that would exceed
        setpoint_max_hz (sim time): then the stream thread sends it when the gap allows."""
        with self._sp_lock:
            self._sp = item
            self._sp_sim = self.sim_now()
        if self.lockstep or self.sim_now() - self._last_send_sim >= 1.0 / self.cfg.setpoint_max_hz:
            self._send_setpoint()
        else:
            self._sp_new.set()

    def controller_alive(self) -> bool:
        return self.sim_now() - self._sp_sim <= self.cfg.controller_timeout_s

    def stream_age_s(self) -> float:
        """Sim seconds the current setpoint stream has been running (0 if none)."""
        if not self._streaming or math.isnan(self._stream_start):
            return 0.0
        return self.sim_now() - self._stream_start

    def _send_setpoint(self) -> bool:
        """Send the newest setpoint (any thread); stop the stream when the controller went
        silent. True if one was sent."""
        with self._stream_lock:
            now = time.monotonic()
            if not self.controller_alive():
                if self._streaming:
                    self._streaming = False
                    mode = px4.mode_name(self.tel.custom_mode)
                    if mode == "OFFBOARD" and not self._handed_over:
                        self.on_event("warning", "controller silent: setpoint stream stopped, "
                                                 "the autopilot's offboard-loss failsafe takes over")
                    else:   # a hand-over (the planner's land, RTL): nothing flies on them
                        self.on_event("info", "setpoint stream stopped: the controller is idle "
                                              "while the autopilot flies on its own ("
                                              f"{mode if mode != 'OFFBOARD' else 'handed over'})")
                return False
            with self._sp_lock:
                kind, sp = self._sp
            try:
                msg = self._setpoint_message(kind, sp)
            except Exception:   # never let one bad setpoint end the stream
                log.exception("cannot encode %s setpoint", kind)
                return False
            if msg is None or not self._send(msg):
                return False
            if not self._streaming:
                self._streaming = True
                self._stream_start = self.sim_now()
            _append_windowed(self._send_times, now, self.cfg.health_window_s)
            self.setpoints_sent += 1
            self._last_send_wall, self._last_send_sim = now, self.sim_now()
            return True

    def _stream_loop(self) -> None:
        """Re-send the newest setpoint at least every 1/setpoint_hz (wall), send one deferred
        by setpoint_max_hz, and notice a silent controller."""
        period = 1.0 / self.cfg.setpoint_hz
        min_gap = 1.0 / self.cfg.setpoint_max_hz     # sim seconds
        while not self._stop.is_set():
            # until the next re-send is due (a full period while nothing is being sent)
            since = time.monotonic() - self._last_send_wall
            woke = self._sp_new.wait(period - since if since < period else period)
            self._sp_new.clear()
            if self._stop.is_set():
                return
            if woke:
                gap = min_gap - (self.sim_now() - self._last_send_sim)
                if gap > 0:
                    time.sleep(min(gap, min_gap) / max(self.clock.speed, 1e-3))
            elif time.monotonic() - self._last_send_wall < period:
                continue
            if self._sp is not None:
                self._send_setpoint()

    def _setpoint_message(self, kind: str, sp):
        tb = self._remote_ms_now()
        if kind == "attitude":
            if self.thrust_model is None:
                return None   # MPC_THR_HOVER not read yet: sending a guess would be wrong
            q, thr, yaw_rate = convert.attitude_setpoint_to_mavlink(sp.q_d, sp.thrust_n,
                                                                   sp.yaw_rate_ff, self.thrust_model)
            # time_boot_ms: the autopilot-clock time of the state this setpoint answers (PX4
            # stamps setpoints on receipt and ignores it; it lets the other end time the loop)
            tb = self._state_tb.get(round(sp.ref_stamp, 6), tb)
            mask = px4.ATT_IGNORE_ROLL_RATE | px4.ATT_IGNORE_PITCH_RATE
            return mavlink.MAVLink_set_attitude_target_message(
                tb, self.target_system, 1, mask, q, 0.0, 0.0, yaw_rate, thr)
        home = self.tel.home_local_ned if self.tel.home_local_ned is not None else np.zeros(3)
        off = self._home_offset_enu()
        pos = None if sp["pos"] is None else np.asarray(sp["pos"], float) - off
        mask, xyz, v, a, yaw, yaw_rate = convert.position_target_to_ned(
            pos, sp["vel"], sp["acc"], sp["yaw"], sp["yaw_rate"])
        xyz = [float(c) for c in np.asarray(xyz) + (home if pos is not None else 0.0)]
        return mavlink.MAVLink_set_position_target_local_ned_message(
            tb, self.target_system, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *xyz, *v, *a, yaw, yaw_rate)

    def _remote_ms_now(self) -> int:
        off = 0.0 if math.isnan(self.offset_s) else self.offset_s
        return max(int((self.sim_now() - off) * 1000), 0) & 0xFFFFFFFF

    def stream_figures(self, window_s: float | None = None) -> dict:
        """Measured outgoing setpoint rate [Hz] and largest gap [ms] over the window (wall)."""
        window = window_s or self.cfg.health_window_s
        now = time.monotonic()
        ts = [t for t in list(self._send_times) if now - t <= window]
        if len(ts) < 2:
            gap = (now - ts[-1]) * 1e3 if ts else math.nan
            return {"setpoint_hz": 0.0 if not ts else 1.0 / window, "max_gap_ms": gap}
        gaps = np.diff(ts)
        # A stopped stream (controller silent) is a gap that is still growing, and a rate of 0:
        # the figures must flag it, not replay the window from before it stopped.
        tail = now - ts[-1]
        return {"setpoint_hz": (len(ts) - 1) / (ts[-1] - ts[0]) if self._streaming else 0.0,
                "max_gap_ms": float(max(gaps.max(), tail) * 1e3)}

    # ------------------------------------------------------------------ housekeeping
    def _house_loop(self) -> None:
        next_hb = next_ts = next_status = 0.0
        was_connected = False
        last_key = None
        while not self._stop.wait(0.05):
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                self._send(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink.MAV_STATE_ACTIVE, 3))
            if now >= next_ts and self._connected:
                next_ts = now + 1.0 / self.cfg.timesync_hz
                ts1 = time.monotonic_ns()
                self._ts_pending = {k: v for k, v in self._ts_pending.items()
                                    if now - v[0] < 5.0}
                self._ts_pending[ts1] = (now, self.sim_now())
                self._send(mavlink.MAVLink_timesync_message(0, ts1))
            conn = self.connected
            if was_connected and not conn:
                self._link_lost = True
                self.on_event("error", f"autopilot heartbeat lost for "
                                       f"{self.cfg.heartbeat_timeout_s:g} s: link lost")
            was_connected = conn
            # At status_hz, and at once when the mode, armed flag, failsafe or link changes: an
            # offboard-loss HOLD that the autopilot leaves again within half a second must still
            # reach the planner and the ground station.
            tel = self.tel
            key = (conn, tel.armed and conn, tel.custom_mode, tel.system_status, tel.landed)
            if now >= next_status or key != last_key:
                next_status = now + 1.0 / self.cfg.status_hz
                last_key = key
                try:
                    self.on_status(self.status())
                except Exception:
                    log.exception("status callback failed")

    def status(self) -> AutopilotStatusMsg:
        tel = self.tel
        fig = self.stream_figures()
        failsafe = ""
        if tel.system_status == mavlink.MAV_STATE_CRITICAL:
            failsafe = "autopilot failsafe"
        if not self.connected and self._connected:
            failsafe = "link lost"
        home = tel.home_geo
        return AutopilotStatusMsg(
            stamp=self.sim_now(), connected=self.connected, armed=tel.armed and self.connected,
            mode=px4.mode_name(tel.custom_mode) if self._connected else "", failsafe=failsafe,
            landed=tel.landed, battery_v=tel.battery_v, battery_frac=tel.battery_frac,
            setpoint_hz=float(fig["setpoint_hz"]), max_gap_ms=float(fig["max_gap_ms"]),
            latency_ms=self.rtt_s * 500.0, home_lat=home[0], home_lon=home[1], home_alt=home[2])

    def health_info(self) -> dict:
        fig = self.stream_figures()
        loss = self.params.get("COM_OF_LOSS_T", math.nan)
        d = {"connected": self.connected, "mode": px4.mode_name(self.tel.custom_mode),
             "armed": self.tel.armed, "setpoint_hz": round(fig["setpoint_hz"], 1),
             "max_gap_ms": round(fig["max_gap_ms"], 1) if math.isfinite(fig["max_gap_ms"]) else None,
             "com_of_loss_t_ms": loss * 1e3 if math.isfinite(loss) else None,
             "latency_ms": round(self.rtt_s * 500, 2) if math.isfinite(self.rtt_s) else None,
             "streaming": self._streaming, "setpoints_sent": self.setpoints_sent,
             "signing": bool(self.cfg.signing_key or self.cfg.signing_key_file)}
        d.update(self.stats.snapshot())
        d.update(self.rx_figures())
        return d

    # ------------------------------------------------------------------ parameters
    def _configure(self) -> None:
        if not self._configuring.acquire(blocking=False):
            return   # a configuration round is running already
        try:
            self._configure_once()
        finally:
            self._configuring.release()
            self.configured.set()

    def _configure_once(self) -> None:
        """After the first heartbeat (and after a lost link came back): MPC_THR_HOVER, message
        rates, failsafe parameters. MPC_THR_HOVER first: attitude setpoints are withheld until
        it is known, so an OFFBOARD request waits for it (_wait_prestream). When the read runs
        out of its deadline it goes on in the background until it succeeds: a busy machine
        must delay a mission, not keep it from ever starting."""
        self._camera_unanswered = False   # (another autopilot, or the same one restarted)
        if self.thrust_model is None:
            self._read_hover()
            if self.thrust_model is None:
                self.on_event("error", "could not read MPC_THR_HOVER within "
                                       f"{self.cfg.param_deadline_s:g} s: attitude setpoints "
                                       "withheld, still trying (or set mavlink_gateway.thr_hover)")
                threading.Thread(target=self._read_hover_until_known, name="mav-hover",
                                 daemon=True).start()
        for name, hz in self.cfg.rates.as_dict().items():
            if hz > 0:
                msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
                self._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                   [msg_id, 1e6 / hz, 0, 0, 0, 0, 0], retries=1)
        self.read_params([p for p in px4.GATEWAY_PARAMS if p not in self.params])
        self.check_failsafe_params()

    def _read_hover(self, deadline_s: float | None = None) -> bool:
        hover = self.read_params((px4.PARAM_MPC_THR_HOVER,), deadline_s).get(px4.PARAM_MPC_THR_HOVER)
        if hover is not None and 0.0 < hover < 1.0:
            self.thrust_model = convert.HoverThrustModel(self.mass_kg, hover)
            self.on_event("info", f"MPC_THR_HOVER {hover:.3f}: thrust_norm = F / "
                                  f"({self.mass_kg:g} kg g) * {hover:.3f}")
            return True
        if hover is not None:
            self.on_event("error", f"MPC_THR_HOVER {hover!r} is not in (0, 1): attitude "
                                   "setpoints withheld (set mavlink_gateway.thr_hover)")
        return False

    def _read_hover_until_known(self) -> None:
        while self.thrust_model is None and not self._stop.is_set():
            if self.connected and self._read_hover():
                return
            self._stop.wait(self.cfg.param_retry_max_s)

    def read_params(self, names, deadline_s: float | None = None) -> dict[str, float]:
        """Read parameters by name: PARAM_REQUEST_READ for each one not answered yet, re-sent
        after param_timeout_s, 2x that, ... (at most param_retry_max_s apart) until all are
        read or deadline_s (wall, default param_deadline_s) runs out. {name: value} read."""
        names = list(names)
        deadline = time.monotonic() + (self.cfg.param_deadline_s if deadline_s is None
                                       else deadline_s)
        with self._cv:
            for name in names:
                self.params.pop(name, None)   # a value from before this read does not count
        wait = self.cfg.param_timeout_s
        missing = names
        while missing and not self._stop.is_set():
            for name in missing:
                self._send(mavlink.MAVLink_param_request_read_message(
                    self.target_system, 1, name.encode(), -1))
            round_end = min(time.monotonic() + wait, deadline)
            with self._cv:
                self._cv.wait_for(lambda: all(n in self.params for n in missing)
                                  or self._stop.is_set(),
                                  max(round_end - time.monotonic(), 0.0))
                missing = [n for n in missing if n not in self.params]
            if time.monotonic() >= deadline:
                break
            wait = min(wait * 2, self.cfg.param_retry_max_s)
        with self._cv:
            return {n: self.params[n] for n in names if n in self.params}

    def check_failsafe_params(self) -> list[str]:
        missing = [p for p in px4.FAILSAFE_PARAMS if p not in self.params]
        if missing:
            self.read_params(missing)
        warnings = px4.failsafe_warnings(self.params, self.cfg.setpoint_hz)
        for w in warnings:
            self.on_event("warning", f"PX4 failsafe parameters: {w}")
        return warnings

    # ------------------------------------------------------------------ commands
    def _command_long(self, cmd: int, params: list[float], retries: int | None = None,
                      timeout_s: float | None = None) -> tuple[int | None, int]:
        """Send COMMAND_LONG until a COMMAND_ACK for it arrives: (MAV_RESULT or None on timeout,
        tries). Waits are wall seconds."""
        retries = self.cfg.command_retries if retries is None else retries
        wait = timeout_s or self.cfg.command_timeout_s
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        for attempt in range(retries + 1):
            t_sent = time.monotonic()
            self._send(mavlink.MAVLink_command_long_message(self.target_system, 1, cmd, attempt, *p))
            deadline = t_sent + wait
            with self._cv:
                while True:
                    ack = self._acks.get(cmd)
                    if ack is not None and ack[1] >= t_sent:
                        if ack[0] == mavlink.MAV_RESULT_IN_PROGRESS:
                            deadline = time.monotonic() + wait
                            self._acks.pop(cmd, None)
                        else:
                            self._acks.pop(cmd, None)
                            return ack[0], attempt + 1
                    left = deadline - time.monotonic()
                    if left <= 0 or self._stop.is_set():
                        break
                    self._cv.wait(left)
        return None, retries + 1

    def _refusal_text(self, since: float) -> str:
        texts = [t for (w, sev, t) in list(self._texts) if w >= since - 0.05 and sev <= 4]
        return texts[-1] if texts else ""

    def command(self, name: str, params: list[float] | None = None, command_id: str = "") -> CommandAckMsg:
        """Carry out one AutopilotCommand; blocks until acknowledged, refused or timed out."""
        params = list(params or [])
        ack = CommandAckMsg(stamp=self.sim_now(), command_id=command_id, command=name)
        if name not in COMMANDS:
            ack.result = f"unknown command {name!r}; known: {', '.join(COMMANDS)}"
            return ack
        if not self.connected:
            ack.result = "autopilot not connected (no HEARTBEAT)"
            return ack
        t0 = time.monotonic()
        if name == "arm":
            self.check_failsafe_params()
            cmd, p = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1]
        elif name == "disarm":
            force = bool(params and params[0] == 21196)
            cmd, p = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196 if force else 0]
        elif name == "offboard":
            why = self._wait_prestream()
            if why:
                ack.result = why
                return ack
            cmd, p = mavlink.MAV_CMD_DO_SET_MODE, [px4.BASE_CUSTOM, px4.MAIN_OFFBOARD, 0]
        elif name == "hold":
            cmd, p = mavlink.MAV_CMD_DO_SET_MODE, [px4.BASE_CUSTOM, px4.MAIN_AUTO, px4.SUB_AUTO_LOITER]
        elif name == "takeoff":
            rel = params[0] if params else self.cfg.takeoff_alt_m
            home_alt = self.tel.home_geo[2]
            alt = home_alt + rel if math.isfinite(home_alt) else math.nan
            cmd, p = mavlink.MAV_CMD_NAV_TAKEOFF, [-1, 0, 0, math.nan, math.nan, math.nan, alt]
        elif name == "land":
            cmd, p = mavlink.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan]
        elif name == "camera_trigger":
            # params [distance_m, interval_s]: distance > 0 -> PX4's distance mode (shoot once
            # at once), else interval > 0 -> time mode, else off (distance 0)
            if self._camera_unanswered:
                ack.result = ("UNSUPPORTED: the autopilot left an earlier camera trigger "
                              "unanswered (no camera trigger module): not sent again")
                return ack
            dist = float(params[0]) if params else 0.0
            interval = float(params[1]) if len(params) > 1 else 0.0
            if not (math.isfinite(dist) and math.isfinite(interval)) or dist < 0 or interval < 0:
                ack.result = f"refused: camera_trigger needs [distance_m >= 0, interval_s >= 0]"
                return ack
            if dist > 0 or interval <= 0:
                cmd, p = mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST, [dist, 0, 1 if dist > 0 else 0]
            else:
                cmd, p = mavlink.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, [interval * 1e3, -1]
        else:  # rtl
            cmd, p = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, []
        result, tries = self._command_long(cmd, p)
        ack.stamp = self.sim_now()
        if result is None:
            ack.result = f"TIMEOUT: no COMMAND_ACK after {tries} tries"
            if name == "camera_trigger":
                self._camera_unanswered = True
        elif result == mavlink.MAV_RESULT_ACCEPTED:
            ack.accepted, ack.result = True, "ACCEPTED"
            if name in HANDOVER_COMMANDS:
                # the autopilot flies on its own now; its HEARTBEAT (1 Hz) may still say OFFBOARD
                self._handed_over = True
            elif name == "offboard":
                self._handed_over = False
        else:
            time.sleep(0.05)   # the autopilot's STATUSTEXT explaining it may trail the ack
            text = self._refusal_text(t0)
            ack.result = RESULT_NAME.get(result, str(result)) + (f": {text}" if text else "")
        return ack

    def _wait_prestream(self) -> str:
        """OFFBOARD needs a setpoint stream running for > offboard_prestream_s (sim) first.
        While MPC_THR_HOVER is still being read (attitude setpoints are withheld until it is
        known) the request waits for it, up to the read's deadline (wall), instead of being
        refused at once: the planner's OFFBOARD attempts must not run out while a loaded
        machine reads a parameter."""
        need = self.cfg.offboard_prestream_s
        limit = time.monotonic() + self.cfg.param_deadline_s
        position = lambda: self._sp is not None and self._sp[0] == "position"
        while self.thrust_model is None and not position() and time.monotonic() < limit and \
                not self._stop.is_set():
            time.sleep(0.01)
        if self.thrust_model is None and not position():
            return "refused: MPC_THR_HOVER unknown, attitude setpoints withheld"
        # the stream's age is sim time; how long that takes in wall time is the clock's affair
        # (a lockstep run on a loaded machine runs slower): bounded in wall seconds only as a
        # last resort
        t_limit = self.sim_now() + need + 1.0
        w_limit = time.monotonic() + max(10.0, self.cfg.command_timeout_s)
        while self.sim_now() < t_limit and time.monotonic() < w_limit and \
                not self._stop.is_set():
            if self.controller_alive() and self.stream_age_s() >= need:
                return ""
            time.sleep(0.01)
        if not self.controller_alive():
            return "refused: controller silent, no setpoint stream to enter OFFBOARD with"
        return f"refused: setpoint stream not running for {need:g} s"


def _append_windowed(times: collections.deque, now: float, window_s: float) -> None:
    """Append a wall time stamp and forget those older than the figures' window."""
    times.append(now)
    while times and now - times[0] > window_s:
        times.popleft()


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "") not in ("", "0")
