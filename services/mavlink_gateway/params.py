"""Autopilot parameters: reading them by name with PARAM_REQUEST_READ, re-sent with backoff
until a deadline (as MAVSDK and QGroundControl do), and decoding PARAM_VALUE.

ParamBackoff is the pure schedule; ParamReader does the waiting on the gateway's condition
variable, with the sending given to it (a function of the parameter's name); ParamsSide is the
gateway's parameter side: the configuration round after the autopilot connects (MPC_THR_HOVER,
message rates, failsafe parameters).
"""
from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable, Iterable

from services.shared.mavlink import convert, px4
from services.shared.mavlink.link import mavlink


def param_value(m) -> tuple[str, float]:
    """(name, value) of a PARAM_VALUE. PX4 sends an INT32 parameter's bytes in the float.

    Small integers are float32 denormals (7 is 9.8e-45), which a thread with denormals
    flushed to zero (after a numeric library set its FPU mode) reads as 0.0: the int is taken
    from the wire bytes (the payload's first field; MAVLink 2 drops trailing zero bytes), and
    from the float only for a message that was never packed."""
    value = m.param_value
    if m.param_type == mavlink.MAV_PARAM_TYPE_INT32:
        value = float(struct.unpack("<i", _first_payload_field(m) or struct.pack("<f", value))[0])
    return px4.param_id_str(m.param_id), float(value)


# the bytes before the payload, by the start marker (MAVLink 2, MAVLink 1)
_HEADER_LEN = {mavlink.PROTOCOL_MARKER_V2: mavlink.HEADER_LEN_V2,
               mavlink.PROTOCOL_MARKER_V1: mavlink.HEADER_LEN_V1}


def _first_payload_field(m) -> bytes | None:
    """The 4 bytes of a message's first payload field as sent (None: it was never packed)."""
    buf = m.get_msgbuf()
    if not buf or buf[0] not in _HEADER_LEN or len(buf) < 2:
        return None
    start = _HEADER_LEN[buf[0]]
    return bytes(buf[start:start + min(4, buf[1])]).ljust(4, b"\0")


class ParamBackoff:
    """Rounds of requests: the first waits timeout_s, each next one twice the last (at most
    retry_max_s), and none goes past the deadline (wall seconds from `now`)."""

    def __init__(self, timeout_s: float, retry_max_s: float, deadline_s: float, now: float):
        self.wait_s = timeout_s
        self.retry_max_s = retry_max_s
        self.deadline = now + deadline_s

    def round_end(self, now: float) -> float:
        """When the round that starts now stops waiting."""
        return min(now + self.wait_s, self.deadline)

    def next_round(self, now: float) -> bool:
        """After a round with answers missing: False when the deadline has passed, else True
        (and the next round waits longer)."""
        if now >= self.deadline:
            return False
        self.wait_s = min(self.wait_s * 2, self.retry_max_s)
        return True


class ParamReader:
    """The autopilot's parameters as read so far (values), and blocking reads of more."""

    def __init__(self, cv: threading.Condition, request: Callable[[str], object],
                 stopping: threading.Event, timeout_s: float, retry_max_s: float,
                 deadline_s: float):
        self.cv, self.request, self.stopping = cv, request, stopping
        self.timeout_s, self.retry_max_s, self.deadline_s = timeout_s, retry_max_s, deadline_s
        self.values: dict[str, float] = {}

    def on_value(self, m) -> None:
        """A PARAM_VALUE from the autopilot."""
        name, value = param_value(m)
        with self.cv:
            self.values[name] = value
            self.cv.notify_all()

    def read(self, names: Iterable[str], deadline_s: float | None = None) -> dict[str, float]:
        """Request each name not answered yet, round after round (ParamBackoff), until all
        are read or deadline_s (wall, default the configured one) runs out. {name: value}."""
        names = list(names)
        backoff = ParamBackoff(self.timeout_s, self.retry_max_s,
                               self.deadline_s if deadline_s is None else deadline_s,
                               time.monotonic())
        with self.cv:
            for name in names:
                self.values.pop(name, None)   # a value from before this read does not count
        missing = names
        while missing and not self.stopping.is_set():
            for name in missing:
                self.request(name)
            round_end = backoff.round_end(time.monotonic())
            with self.cv:
                self.cv.wait_for(lambda: all(n in self.values for n in missing)
                                 or self.stopping.is_set(),
                                 max(round_end - time.monotonic(), 0.0))
                missing = [n for n in missing if n not in self.values]
            if not missing or not backoff.next_round(time.monotonic()):
                break
        with self.cv:
            return {n: self.values[n] for n in names if n in self.values}


class ParamsSide:
    """The Gateway's parameter methods (a mixin: they use its link, ParamReader, thrust model,
    events and commands)."""

    def _request_param(self, name: str) -> None:
        self._send(mavlink.MAVLink_param_request_read_message(
            self.target_system, 1, name.encode(), -1))

    def read_params(self, names, deadline_s: float | None = None) -> dict[str, float]:
        """Read parameters by name: PARAM_REQUEST_READ for each one not answered yet, re-sent
        after param_timeout_s, 2x that, ... (at most param_retry_max_s apart) until all are
        read or deadline_s (wall, default param_deadline_s) runs out. {name: value} read."""
        return self._params.read(names, deadline_s)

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

    def check_failsafe_params(self) -> list[str]:
        missing = [p for p in px4.FAILSAFE_PARAMS if p not in self.params]
        if missing:
            self.read_params(missing)
        warnings = px4.failsafe_warnings(self.params, self.cfg.setpoint_hz)
        for w in warnings:
            self.on_event("warning", f"PX4 failsafe parameters: {w}")
        return warnings
