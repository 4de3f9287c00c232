"""The autopilot's telemetry, pure of sockets: what the gateway keeps of each message (NED/FRD
converted to the project's ENU/FLU by services.shared.mavlink.convert), the checks a message
must pass to be used, the vehicle state it publishes, and the clock offset TIMESYNC measures.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.messages import AutopilotStatusMsg, VehicleStateMsg
from services.shared.mavlink import convert, px4
from services.shared.mavlink.link import mavlink

# telemetry that must be finite to be used (a NaN position would reach every controller)
FINITE_FIELDS = {
    "ATTITUDE_QUATERNION": ("q1", "q2", "q3", "q4", "rollspeed", "pitchspeed", "yawspeed"),
    "ATTITUDE": ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
    "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vy", "vz"),
    "HOME_POSITION": ("x", "y", "z"),
}
ATTITUDE_FALLBACK_S = 0.5   # ATTITUDE (Euler) is used only when no quaternion came this long


@dataclass
class Telemetry:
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


def rejection(m) -> str | None:
    """Why a telemetry message must not be used (counted as a bad frame), or None."""
    kind = m.get_type()
    if kind in FINITE_FIELDS and not all(math.isfinite(getattr(m, f)) for f in FINITE_FIELDS[kind]):
        return "non-finite telemetry"
    if kind == "ATTITUDE_QUATERNION" and \
            abs(math.sqrt(m.q1 ** 2 + m.q2 ** 2 + m.q3 ** 2 + m.q4 ** 2) - 1.0) > 0.1:
        return "non-unit attitude quaternion"
    return None


def update(tel: Telemetry, m, now: float) -> bool:
    """Keep what an attitude, position, home, battery or landed-state message says (now: wall
    monotonic). True if the message was one of those."""
    kind = m.get_type()
    if kind == "ATTITUDE_QUATERNION":
        tel.q = convert.attitude_to_enu_flu([m.q1, m.q2, m.q3, m.q4])
        tel.omega = convert.rates_to_flu([m.rollspeed, m.pitchspeed, m.yawspeed])
        tel.att_quat_t = now
    elif kind == "ATTITUDE":
        if now - tel.att_quat_t > ATTITUDE_FALLBACK_S:
            tel.q = convert.euler_ned_to_quat_enu(m.roll, m.pitch, m.yaw)
            tel.omega = convert.rates_to_flu([m.rollspeed, m.pitchspeed, m.yawspeed])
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
    else:
        return False
    return True


def status_text(m) -> tuple[str, str]:
    """(event level, text) of a STATUSTEXT."""
    text = m.text if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
    text = text.split("\x00", 1)[0]
    level = "error" if m.severity <= 3 else "warning" if m.severity == 4 else "info"
    return level, text


def vehicle_state(tel: Telemetry, m, stamp: float, home_offset_enu: np.ndarray) -> VehicleStateMsg:
    """The VehicleState of a LOCAL_POSITION_NED, in the project's ENU frame (home_offset_enu:
    where the autopilot's home is from the project's origin)."""
    pos = convert.position_to_enu([m.x, m.y, m.z], tel.home_local_ned) + home_offset_enu
    return VehicleStateMsg(stamp=stamp, pos=pos.tolist(),
                           vel=convert.velocity_to_enu([m.vx, m.vy, m.vz]).tolist(),
                           q=[float(v) for v in tel.q], omega=[float(v) for v in tel.omega],
                           armed=tel.armed, landed=tel.landed, source="px4")


def status_message(tel: Telemetry, stamp: float, connected: bool, ever_connected: bool,
                   stream_figures: dict, rtt_s: float) -> AutopilotStatusMsg:
    """The AutopilotStatus the gateway publishes: link, mode, armed (only while linked),
    failsafe, battery, home, and the setpoint stream's figures."""
    failsafe = ""
    if tel.system_status == mavlink.MAV_STATE_CRITICAL:
        failsafe = "autopilot failsafe"
    if not connected and ever_connected:
        failsafe = "link lost"
    home = tel.home_geo
    return AutopilotStatusMsg(
        stamp=stamp, connected=connected, armed=tel.armed and connected,
        mode=px4.mode_name(tel.custom_mode) if ever_connected else "", failsafe=failsafe,
        landed=tel.landed, battery_v=tel.battery_v, battery_frac=tel.battery_frac,
        setpoint_hz=float(stream_figures["setpoint_hz"]),
        max_gap_ms=float(stream_figures["max_gap_ms"]), latency_ms=rtt_s * 500.0,
        home_lat=home[0], home_lon=home[1], home_alt=home[2])


class HomeOffset:
    """Where the vehicle's home is in the project's ENU frame (origin: (lat, lon, alt) or None);
    computed again only when the home moves."""

    def __init__(self, origin: tuple | None):
        self.origin = origin
        self._home: tuple | None = None
        self._enu = np.zeros(3)

    def enu(self, home_geo: tuple) -> np.ndarray:
        if self.origin is None or not math.isfinite(home_geo[0]):
            return np.zeros(3)
        if self._home != home_geo:
            import pymap3d
            self._home = home_geo
            self._enu = np.array(pymap3d.geodetic2enu(*home_geo, *self.origin))
        return self._enu


class TimeSync:
    """Local sim time minus the autopilot's time (offset_s) and the link's round trip (rtt_s),
    from TIMESYNC. In lockstep the sim's autopilot keeps the run's own sim time, so the offset
    is exactly 0 and TIMESYNC only measures the link."""

    PENDING_S = 5.0   # a request unanswered this long is forgotten

    def __init__(self, lockstep: bool):
        self.lockstep = lockstep
        self.offset_s = 0.0 if lockstep else math.nan
        self.rtt_s = math.nan
        self.pending: dict[int, tuple[float, float]] = {}   # ts1 -> (wall, sim) sent

    def request(self, ts1: int, wall_now: float, sim_now: float) -> None:
        """A TIMESYNC request with tc1 = 0, ts1 is going out now."""
        self.pending = {k: v for k, v in self.pending.items()
                        if wall_now - v[0] < self.PENDING_S}
        self.pending[ts1] = (wall_now, sim_now)

    def on_reply(self, tc1: int, ts1: int, wall_now: float, sim_now: float) -> None:
        """The autopilot's answer (tc1: its clock [ns]) to our request ts1."""
        sent = self.pending.pop(ts1, None)
        if sent is None:
            return
        sent_wall, sent_sim = sent
        rtt = wall_now - sent_wall
        offset = (sent_sim + sim_now) / 2.0 - tc1 * 1e-9
        if not self.lockstep and (math.isnan(self.offset_s) or rtt < 0.05):
            a = 1.0 if math.isnan(self.offset_s) else 0.2
            self.offset_s = offset if math.isnan(self.offset_s) else \
                (1 - a) * self.offset_s + a * offset
        self.rtt_s = rtt if math.isnan(self.rtt_s) else 0.8 * self.rtt_s + 0.2 * rtt

    def local_stamp(self, remote_s: float, sim_now: float) -> float:
        """The local sim time of an autopilot time stamp (until TIMESYNC answered, the first
        stamp fixes the offset)."""
        if math.isnan(self.offset_s):
            self.offset_s = sim_now - remote_s
        return remote_s + self.offset_s

    def remote_ms(self, sim_now: float) -> int:
        """The autopilot's time_boot_ms for local sim time sim_now."""
        off = 0.0 if math.isnan(self.offset_s) else self.offset_s
        return max(int((sim_now - off) * 1000), 0) & 0xFFFFFFFF
