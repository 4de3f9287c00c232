"""The telemetry the sim's PX4-like MAVLink endpoint sends, built from the simulated vehicle in
PX4's frames and units (HEARTBEAT, AUTOPILOT_VERSION, attitude, local and global position, home,
SYS_STATUS, battery, extended state, system time). TelemetryBuilder is a part of
services.sim.mavlink_endpoint.SimMavlinkEndpoint (it reads the endpoint's quad, ap, px4cfg,
sysid, origin and home, and marks the state it sent)."""
from __future__ import annotations

import math
import time

import numpy as np

from services.common.frames import quat_to_euler
from services.shared.mavlink import convert, px4
from services.shared.mavlink.link import mavlink

# SYS_STATUS sensor bits reported present/enabled/healthy (MAVSDK's health checks read them)
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)


class TelemetryBuilder:
    """One telemetry message by name, at the endpoint's current tick."""

    def _build(self, name: str):
        t, ap = self._t, self.ap
        tb = int(round(t * 1000)) & 0xFFFFFFFF
        s = self.quad.measured()
        if name == "HEARTBEAT":
            base = px4.BASE_CUSTOM | (px4.BASE_ARMED if ap.armed else 0)
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            if ap.mode in ("OFFBOARD", "HOLD", "TAKEOFF", "LAND", "RTL"):
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            status = (mavlink.MAV_STATE_CRITICAL if ap.failsafe else
                      mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY)
            return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                                     mavlink.MAV_AUTOPILOT_PX4, base,
                                                     ap.custom_mode, status, 3)
        if name == "AUTOPILOT_VERSION":
            return mavlink.MAVLink_autopilot_version_message(
                _CAPABILITIES, 0x010E0000, 0, 0, 0, b"\0" * 8, b"\0" * 8, b"\0" * 8, 0, 0,
                1000 + self.sysid)
        pos_n, vel_n, q_n, w_n = self._state_ned(s)
        if name == "ATTITUDE_QUATERNION":
            return mavlink.MAVLink_attitude_quaternion_message(tb, *[float(v) for v in q_n],
                                                               *[float(v) for v in w_n])
        if name == "ATTITUDE":
            from services.common.frames import quat_to_euler as q2e
            r, p, y = q2e(q_n)
            return mavlink.MAVLink_attitude_message(tb, r, p, y, *[float(v) for v in w_n])
        if name == "LOCAL_POSITION_NED":
            self.state_sent_ms = tb
            if self.record_setpoints:
                self.sent_state_wall[tb] = time.monotonic()
            return mavlink.MAVLink_local_position_ned_message(tb, *[float(v) for v in pos_n],
                                                              *[float(v) for v in vel_n])
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self._geodetic(s.pos)
            hdg = (math.degrees(-quat_to_euler(s.q)[2] + math.pi / 2)) % 360.0
            rel = float(s.pos[2] - self._home_world[2])
            return mavlink.MAVLink_global_position_int_message(
                tb, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round(rel * 1000)), *[int(round(float(v) * 100)) for v in vel_n],
                int(round(hdg * 100)) % 36000)
        if name == "HOME_POSITION":
            lat, lon, alt = self._geodetic(self._home_world)
            h = convert.state_to_ned(self._home_world - self._origin_world, np.zeros(3),
                                     [1.0, 0, 0, 0], np.zeros(3))[0]
            return mavlink.MAVLink_home_position_message(
                int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                float(h[0]), float(h[1]), float(h[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                int(t * 1e6))
        if name == "SYS_STATUS":
            v = ap.battery_voltage()
            # PX4 sets MAV_SYS_STATUS_PREARM_CHECK in health only (not present / enabled) while
            # the current mode could arm; MAVSDK's health.is_armable reads exactly that bit
            health = _SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if self._prearm_ok() else 0)
            return mavlink.MAVLink_sys_status_message(
                _SENSORS, _SENSORS, health, 250, int(v * 1000), int(ap.battery_current() * 100),
                int(round(ap.battery_frac() * 100)), 0, 0, 0, 0, 0, 0)
        if name == "BATTERY_STATUS":
            v = ap.battery_voltage()
            cell = int(v / self.px4cfg.battery_cells * 1000)
            cells = [cell] * self.px4cfg.battery_cells + [65535] * (10 - self.px4cfg.battery_cells)
            used_mah = int((self.px4cfg.battery_capacity_wh - ap.battery_wh) / 11.1 * 1000)
            return mavlink.MAVLink_battery_status_message(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500, cells,
                int(ap.battery_current() * 100), used_mah, -1, int(round(ap.battery_frac() * 100)))
        if name == "EXTENDED_SYS_STATE":
            return mavlink.MAVLink_extended_sys_state_message(
                mavlink.MAV_VTOL_STATE_MC, ap.landed_state())
        if name == "SYSTEM_TIME":
            return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), tb)
        raise ValueError(f"no builder for telemetry message {name}")

    def _state_ned(self, s):
        """The measured state in PX4's frames, once per tick (several messages carry it)."""
        key = (self._t, id(s))
        if self._ned_key != key:
            self._ned_key = key
            self._ned = convert.state_to_ned(s.pos - self._origin_world, s.vel, s.q, s.omega)
        return self._ned

    def _prearm_ok(self) -> bool:
        """Would an (unforced) arm be accepted now? The checks of Px4LikeAutopilot.command_arm."""
        ap = self.ap
        if ap.battery_frac() < self.px4cfg.bat_crit_thr or ap.mode in ("LAND", "RTL"):
            return False
        return ap.mode != "OFFBOARD" or ap.offboard_stream_ok(self._t)

    def _geodetic(self, pos_world) -> tuple[float, float, float]:
        c = self.px4cfg
        return convert.enu_to_geodetic(pos_world, c.home_lat, c.home_lon, c.home_alt_m)
