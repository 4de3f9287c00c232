"""The MAVLink gateway library (MAVROS's role): one autopilot, pure of Zenoh.

    gw = Gateway(cfg.mavlink_gateway, vehicle_index=0, clock=WallClock(),
                 mass_kg=1.5, on_state=..., on_status=..., on_event=...)
    gw.start(); gw.wait_connected(30)
    gw.set_attitude_setpoint(AttitudeSetpointMsg(...))   # from the controller, any rate
    ack = gw.command("arm")                               # CommandAckMsg, blocking
    gw.close()

The parts, each its own module: link.py (the connection, sending, receiving, the receive
side's health), telemetry.py (NED/FRD to ENU/FLU, TIMESYNC, the status), stream.py (the setpoint
stream's policy and messages), commands.py (commands and their retries), params.py (parameter
reads). This class holds them together with three threads, so that no side can starve another:
- receive: drains the link, keeps the telemetry, publishes states, answers TIMESYNC, hands
  COMMAND_ACK / PARAM_VALUE to waiting callers;
- setpoint streamer: the stream's sends and re-sends (stream.py says when), whatever the
  receive side is doing;
- housekeeping: own HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER), TIMESYNC requests, link-loss
  detection (no autopilot HEARTBEAT for heartbeat_timeout_s), status at status_hz and at once
  on a change of mode, armed flag, failsafe, landed or link.
The protocol's timeouts are wall seconds whatever the sim speed; the stream's timing (controller
silence, OFFBOARD pre-stream) is sim time on the run's clock (services.common.clock), so in
lockstep a busy machine slows the run instead of tripping the failsafe. After a lost link comes
back (an autopilot reboot), rates and parameters are configured again.
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time

import numpy as np

from services.common.clock import WallClock
from services.common.messages import AttitudeSetpointMsg, AutopilotStatusMsg, CommandAckMsg
from services.mavlink_gateway import telemetry
from services.mavlink_gateway.commands import (COMMANDS, HANDOVER_COMMANDS, CommandRefused,
                                               CommandRetry, ack_result, command_long)
from services.mavlink_gateway.config import GatewayConfig
from services.mavlink_gateway.link import Link, RxHealth, connection_string
from services.mavlink_gateway.params import ParamReader, ParamsSide
from services.mavlink_gateway.stream import StreamPolicy, setpoint_message, stop_event
from services.shared.mavlink import convert, px4
from services.shared.mavlink.link import FrameStats, mavlink

log = logging.getLogger("sar.mavlink_gateway")

__all__ = ["COMMANDS", "HANDOVER_COMMANDS", "Gateway", "connection_string"]


class Gateway(ParamsSide):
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
        self.home_offset = telemetry.HomeOffset(origin)
        self.on_state = on_state or (lambda msg: None)
        self.on_status = on_status or (lambda msg: None)
        self.on_event = on_event or (lambda level, text: None)
        self.stats = FrameStats()
        self.tel = telemetry.Telemetry()
        self.thrust_model: convert.HoverThrustModel | None = None
        if cfg.thr_hover is not None:
            self.thrust_model = convert.HoverThrustModel(self.mass_kg, cfg.thr_hover)
        self.link = Link(cfg, self.conn_str, self.target_system, self.stats)
        self.rx = RxHealth(self.target_system, cfg.health_window_s)
        self._cv = threading.Condition()        # acks, params, heartbeat
        self._acks: dict[int, tuple[int, float]] = {}
        self._texts: collections.deque = collections.deque(maxlen=20)   # (wall, severity, text)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._params = ParamReader(self._cv, self._request_param, self._stop, cfg.param_timeout_s,
                                   cfg.param_retry_max_s, cfg.param_deadline_s)
        # setpoint stream
        self._sp_lock = threading.Lock()
        self._sp: tuple | None = None           # ("attitude", fields) | ("position", fields)
        self._sp_new = threading.Event()
        self._stream_lock = threading.Lock()    # one sender at a time (caller or stream thread)
        self.stream = StreamPolicy(cfg.setpoint_hz, cfg.setpoint_max_hz, cfg.controller_timeout_s,
                                   cfg.health_window_s, self.lockstep)
        # time
        self.timesync = telemetry.TimeSync(self.lockstep)
        self._state_tb: collections.OrderedDict = collections.OrderedDict()   # stamp -> time_boot_ms
        self._connected = False
        self._link_lost = False                 # heartbeat lost since the last configuration
        self.configured = threading.Event()     # set when a configuration round has ended
        self._configuring = threading.Lock()

    # ------------------------------------------------------------------ life cycle
    def start(self) -> "Gateway":
        self.link.open()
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
        self.link.close()

    @property
    def conn(self):
        return self.link.conn

    @property
    def params(self) -> dict[str, float]:
        return self._params.values

    @property
    def offset_s(self) -> float:
        """Local sim time - autopilot time [s]."""
        return self.timesync.offset_s

    @property
    def rtt_s(self) -> float:
        return self.timesync.rtt_s

    @property
    def setpoints_sent(self) -> int:
        return self.stream.sent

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

    def _send(self, msg) -> bool:
        return self.link.send(msg)

    # ------------------------------------------------------------------ receive side
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            msgs = self.link.receive(0.1)
            if not msgs:
                continue
            self.rx.note(msgs, time.monotonic())
            for m in msgs:
                try:
                    self._handle(m)
                except Exception:
                    self.stats.bad("handler error")
                    log.exception("handling %s failed", m.get_type())

    def rx_figures(self, window_s: float | None = None) -> dict:
        return self.rx.figures(time.monotonic(), window_s)

    def _handle(self, m) -> None:
        kind = m.get_type()
        src = m.get_srcSystem()
        if src != self.target_system:
            return
        why = telemetry.rejection(m)
        if why:
            self.stats.bad(why)
            return
        tel = self.tel
        if telemetry.update(tel, m, time.monotonic()):
            return
        if kind == "HEARTBEAT":
            self._heartbeat(m)
        elif kind == "LOCAL_POSITION_NED":
            self._publish_state(m)
        elif kind == "STATUSTEXT":
            level, text = telemetry.status_text(m)
            self._texts.append((time.monotonic(), m.severity, text))
            self.on_event(level, f"autopilot: {text}")
        elif kind == "COMMAND_ACK":
            with self._cv:
                self._acks[m.command] = (m.result, time.monotonic())
                self._cv.notify_all()
        elif kind == "PARAM_VALUE":
            self._params.on_value(m)
        elif kind == "TIMESYNC":
            if m.tc1 == 0:   # the autopilot asks: answer with our clock
                self._send(mavlink.MAVLink_timesync_message(int(self.sim_now() * 1e9), m.ts1))
            else:
                self.timesync.on_reply(m.tc1, m.ts1, time.monotonic(), self.sim_now())

    def _heartbeat(self, m) -> None:
        if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return   # a GCS or another companion, not the autopilot
        tel = self.tel
        tel.armed = bool(m.base_mode & px4.BASE_ARMED)   # the armed flag, never the mode
        tel.custom_mode, tel.base_mode, tel.system_status = m.custom_mode, m.base_mode, m.system_status
        first = not self._connected
        back = self._link_lost and not self.connected
        tel.last_heartbeat = time.monotonic()
        if first or back:
            self._connected, self._link_lost = True, False
            self.on_event("info", f"autopilot {m.get_srcSystem()} "
                                  f"{'connected' if first else 'back'} "
                                  f"({px4.mode_name(m.custom_mode)})")
            threading.Thread(target=self._configure, name="mav-configure", daemon=True).start()
        with self._cv:
            self._cv.notify_all()

    def _publish_state(self, m) -> None:
        remote_s = m.time_boot_ms * 1e-3
        if self.lockstep:
            self._ap_time_s = max(self._ap_time_s, remote_s)
        stamp = self.timesync.local_stamp(remote_s, self.sim_now())
        msg = telemetry.vehicle_state(self.tel, m, stamp, self.home_offset.enu(self.tel.home_geo))
        self._state_tb[round(stamp, 6)] = m.time_boot_ms
        while len(self._state_tb) > 500:
            self._state_tb.popitem(last=False)
        self.on_state(msg)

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
            now_at_once = self.stream.setpoint_arrived(self.sim_now())
        if now_at_once:
            self._send_setpoint()
        else:
            self._sp_new.set()

    def controller_alive(self) -> bool:
        return self.stream.controller_alive(self.sim_now())

    def stream_age_s(self) -> float:
        """Sim seconds the current setpoint stream has been running (0 if none)."""
        return self.stream.age_s(self.sim_now())

    def _send_setpoint(self) -> bool:
        """Send the newest setpoint (any thread); stop the stream when the controller went
        silent. True if one was sent."""
        with self._stream_lock:
            now = time.monotonic()
            send, stopped_now = self.stream.check(self.sim_now())
            if not send:
                if stopped_now:
                    self.on_event(*stop_event(px4.mode_name(self.tel.custom_mode),
                                              self._handed_over))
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
            self.stream.sent_one(now, self.sim_now())
            return True

    def _stream_loop(self) -> None:
        """Re-send the newest setpoint at least every 1/setpoint_hz (wall), send one deferred
        by setpoint_max_hz, and notice a silent controller."""
        while not self._stop.is_set():
            woke = self._sp_new.wait(self.stream.wait_s(time.monotonic()))
            self._sp_new.clear()
            if self._stop.is_set():
                return
            delay = self.stream.after_wake(woke, time.monotonic(), self.sim_now())
            if delay is None:
                continue
            if delay > 0:
                time.sleep(delay / max(self.clock.speed, 1e-3))
            if self._sp is not None:
                self._send_setpoint()

    def _setpoint_message(self, kind: str, sp):
        return setpoint_message(kind, sp, self.target_system,
                                self.timesync.remote_ms(self.sim_now()), self.thrust_model,
                                self.tel.home_local_ned, self.home_offset.enu(self.tel.home_geo),
                                self._state_tb)

    def stream_figures(self, window_s: float | None = None) -> dict:
        """Measured outgoing setpoint rate [Hz] and largest gap [ms] over the window (wall)."""
        return self.stream.figures(time.monotonic(), window_s)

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
                self.timesync.request(ts1, now, self.sim_now())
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
        return telemetry.status_message(self.tel, self.sim_now(), self.connected,
                                        self._connected, self.stream_figures(), self.rtt_s)

    def health_info(self) -> dict:
        fig = self.stream_figures()
        loss = self.params.get("COM_OF_LOSS_T", math.nan)
        d = {"connected": self.connected, "mode": px4.mode_name(self.tel.custom_mode),
             "armed": self.tel.armed, "setpoint_hz": round(fig["setpoint_hz"], 1),
             "max_gap_ms": round(fig["max_gap_ms"], 1) if math.isfinite(fig["max_gap_ms"]) else None,
             "com_of_loss_t_ms": loss * 1e3 if math.isfinite(loss) else None,
             "latency_ms": round(self.rtt_s * 500, 2) if math.isfinite(self.rtt_s) else None,
             "streaming": self.stream.streaming, "setpoints_sent": self.stream.sent,
             "signing": bool(self.cfg.signing_key or self.cfg.signing_key_file)}
        d.update(self.stats.snapshot())
        d.update(self.rx_figures())
        return d

    # ------------------------------------------------------------------ commands
    def _command_long(self, cmd: int, params: list[float], retries: int | None = None,
                      timeout_s: float | None = None) -> tuple[int | None, int]:
        """Send COMMAND_LONG until a COMMAND_ACK for it arrives (commands.CommandRetry):
        (MAV_RESULT or None on timeout, tries). Waits are wall seconds."""
        retry = CommandRetry(self.cfg.command_retries if retries is None else retries,
                             timeout_s or self.cfg.command_timeout_s)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        while (attempt := retry.next_attempt(time.monotonic())) is not None:
            self._send(mavlink.MAVLink_command_long_message(self.target_system, 1, cmd, attempt, *p))
            with self._cv:
                while True:
                    ack = self._acks.get(cmd)
                    if ack is not None and retry.on_ack(ack[0], ack[1], time.monotonic()):
                        self._acks.pop(cmd, None)
                        if retry.done:
                            return retry.result, retry.tries
                    left = retry.left_s(time.monotonic())
                    if left <= 0 or self._stop.is_set():
                        break
                    self._cv.wait(left)
        return None, retry.tries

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
        elif name == "offboard":
            why = self._wait_prestream()
            if why:
                ack.result = why
                return ack
        elif name == "camera_trigger" and self._camera_unanswered:
            ack.result = ("UNSUPPORTED: the autopilot left an earlier camera trigger "
                          "unanswered (no camera trigger module): not sent again")
            return ack
        try:
            cmd, p = command_long(name, params, takeoff_alt_m=self.cfg.takeoff_alt_m,
                                  home_alt_m=self.tel.home_geo[2])
        except CommandRefused as exc:
            ack.result = str(exc)
            return ack
        result, tries = self._command_long(cmd, p)
        ack.stamp = self.sim_now()
        text = ""
        if result is not None and result != mavlink.MAV_RESULT_ACCEPTED:
            time.sleep(0.05)   # the autopilot's STATUSTEXT explaining it may trail the ack
            text = self._refusal_text(t0)
        ack.accepted, ack.result = ack_result(name, result, tries, text)
        if result is None and name == "camera_trigger":
            self._camera_unanswered = True
        if ack.accepted and name in HANDOVER_COMMANDS:
            # the autopilot flies on its own now; its HEARTBEAT (1 Hz) may still say OFFBOARD
            self._handed_over = True
        elif ack.accepted and name == "offboard":
            self._handed_over = False
        return ack

    def _wait_prestream(self) -> str:
        """OFFBOARD needs a setpoint stream running for > offboard_prestream_s (sim) first.
        While MPC_THR_HOVER is still being read (attitude setpoints are withheld until it is
        known) the request waits for it, up to the read's deadline (wall), instead of being
        refused at once: the planner's OFFBOARD attempts must not run out while a loaded
        machine reads a parameter."""
        need = self.cfg.offboard_prestream_s
        limit = time.monotonic() + self.cfg.param_deadline_s
        position = lambda: self._sp is not None and self._sp[0] == "position"  # noqa: E731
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
