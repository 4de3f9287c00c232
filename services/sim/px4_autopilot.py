"""A PX4-like autopilot for the simulated quadrotor (commander + navigator + position control),
pure of any I/O: the sim's MAVLink endpoint (services.sim.mavlink_endpoint) feeds it decoded
setpoints and commands and steps it once per control tick.

    ap = Px4LikeAutopilot(quad, sim_cfg)
    ap.attitude_setpoint(t, q_enu, thrust_n, yaw_rate)     # SET_ATTITUDE_TARGET, decoded
    result = ap.command_arm(t, True)                       # MAV_RESULT value
    sp = ap.update(t, dt)                                  # AttitudeThrust for the inner loop

Behaviour modelled on PX4 (commander / navigator / mc_pos_control):
- modes: HOLD (AUTO.LOITER, the boot mode), TAKEOFF, LAND, RTL, POSCTL (no RC: flies as HOLD),
  OFFBOARD. Armed state is its own flag (HEARTBEAT's SAFETY_ARMED bit).
- OFFBOARD is accepted only while an offboard setpoint stream is alive (last setpoint younger
  than COM_OF_LOSS_T) and has been running for offboard_min_stream_s; arming in OFFBOARD needs
  the same stream.
- offboard loss: no setpoint for COM_OF_LOSS_T in OFFBOARD -> the COM_OBL_RC_ACT action (0, 1, 2,
  5: HOLD; 3 RTL; 4 LAND; 6 terminate; 7 disarm); HOLD lasts sim.failsafe.hold_s then LAND.
  Setpoints coming back while holding clear the failsafe (back to OFFBOARD); once landing, the
  mode stays LAND until commanded otherwise (PX4 leaves that to the pilot).
- arming checks: battery above BAT_CRIT_THR, a mode that can arm, the offboard stream in
  OFFBOARD; disarm refused in the air unless forced (21196). Auto-disarm COM_DISARM_LAND after
  landing and COM_DISARM_PRFLT when armed but never taking off.
- position-type flight (HOLD, TAKEOFF, LAND, RTL, failsafe, SET_POSITION_TARGET_LOCAL_NED) is flown
  by the PX4 position-controller replica services.shared.px4_pid with PX4's default gains;
  auto modes move a carrot at MPC_XY_CRUISE-like speed.
- a simple battery: energy drawn at idle + hover power x (thrust / hover)^1.5.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from services.common.flight import AttitudeThrust, Reference, VehicleState
from services.common.frames import euler_to_quat, quat_to_euler
from services.shared.px4_pid import PidGains
from services.shared.px4_pid import Px4PositionControl
from services.shared.mavlink import px4
from services.sim.config import SimConfig

RESULT_ACCEPTED, RESULT_TEMP_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED = 0, 1, 2, 3, 4
FORCE_MAGIC = 21196.0

LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4
_CRUISE_XY = 5.0      # m/s, MPC_XY_CRUISE default
_CRUISE_UP = 1.5      # m/s, MPC_Z_V_AUTO_UP (takeoff / RTL climb; PX4 default 3, gentler here)
_ARRIVED_M = 0.3      # navigator acceptance radius for takeoff / RTL legs


class Px4LikeAutopilot:
    def __init__(self, quad, sim_cfg: SimConfig | None = None):
        self.quad = quad
        self.cfg = sim_cfg or quad.config
        self.p = self.cfg.px4
        fs = self.cfg.failsafe
        self.of_loss_t = float(fs.loss_timeout_s)
        self.hold_s = float(fs.hold_s)
        self.land_speed = float(fs.land_speed_m_s)
        af = quad.airframe
        self.thrust_max_n = af.thrust_max_n
        self.thr_hover = (self.p.mpc_thr_hover if self.p.mpc_thr_hover is not None
                          else af.hover_throttle)
        self.pos_ctl = Px4PositionControl(quad.limits, PidGains(mpc_thr_hover=self.thr_hover))
        self.params = {
            "MPC_THR_HOVER": float(self.thr_hover), "COM_OF_LOSS_T": self.of_loss_t,
            "COM_OBL_RC_ACT": float(self.p.com_obl_rc_act),
            "COM_RCL_EXCEPT": float(self.p.com_rcl_except), "NAV_DLL_ACT": float(self.p.nav_dll_act),
            "GF_ACTION": float(self.p.gf_action), "COM_LOW_BAT_ACT": float(self.p.com_low_bat_act),
            "MIS_TAKEOFF_ALT": float(self.p.mis_takeoff_alt_m),
            "RTL_RETURN_ALT": float(self.p.rtl_return_alt_m),
            "MPC_LAND_SPEED": self.land_speed, "COM_DISARM_LAND": float(self.p.com_disarm_land_s),
            "COM_DISARM_PRFLT": float(self.p.com_disarm_prflt_s),
            "MPC_THR_MIN": float(self.cfg.thr_min), "MPC_TILTMAX_AIR": float(self.cfg.tilt_max_deg),
        }
        # params that are integers in PX4 (sent as MAV_PARAM_TYPE_INT32)
        self.int_params = {"COM_OBL_RC_ACT", "COM_RCL_EXCEPT", "NAV_DLL_ACT", "GF_ACTION",
                           "COM_LOW_BAT_ACT"}
        self.statustexts: deque = deque(maxlen=64)   # (severity, text) to send
        self.reset(0.0)

    # ------------------------------------------------------------------ life cycle
    def reset(self, t: float) -> None:
        self.armed = False
        self.main, self.sub = px4.MAIN_AUTO, px4.SUB_AUTO_LOITER
        self.failsafe = ""
        self.t_armed = math.nan
        self.t_landed = t
        self.taken_off = False
        self.battery_wh = self.p.battery_capacity_wh * self.p.battery_start_frac
        self._bat_warned = 0
        self._last_thrust = 0.0
        self._sp_att: AttitudeThrust | None = None
        self._sp_pos: dict | None = None
        self._sp_kind = ""
        self._stream_first = -math.inf
        self._sp_last = -math.inf
        self._fs_t = math.nan
        self._nav_target = None
        self._carrot = None
        self._nav_stage = ""
        self._mode_entry(t)

    # ------------------------------------------------------------------ inputs
    def _setpoint_arrived(self, t: float) -> None:
        if t - self._sp_last > min(self.of_loss_t, 0.5):   # PX4 wants > 2 Hz: a new stream
            self._stream_first = t
        self._sp_last = t
        if self.failsafe == "offboard_loss" and self._is_mode("HOLD"):
            self.failsafe = ""
            self._set_mode(t, px4.MAIN_OFFBOARD, 0)
            self.text(6, "Offboard signal regained: back in OFFBOARD")

    def attitude_setpoint(self, t: float, q_enu, thrust_n: float, yaw_rate: float) -> None:
        q = np.asarray(q_enu, dtype=float)
        if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6 and math.isfinite(thrust_n)
                and math.isfinite(yaw_rate)):
            return  # PX4 drops a non-finite setpoint (counted by the endpoint)
        self._sp_att = AttitudeThrust(thrust_n=max(float(thrust_n), 0.0), q_d=q / np.linalg.norm(q),
                                      yaw_rate_ff=float(yaw_rate))
        self._sp_kind = "attitude"
        self._setpoint_arrived(t)

    def position_setpoint(self, t: float, parts: dict) -> None:
        if parts.get("pos") is None and parts.get("vel") is None and parts.get("acc") is None:
            return
        self._sp_pos = parts
        self._sp_kind = "position"
        self._setpoint_arrived(t)

    def offboard_stream_ok(self, t: float) -> bool:
        return (t - self._sp_last <= self.of_loss_t
                and self._sp_last - self._stream_first >= self.p.offboard_min_stream_s)

    def text(self, severity: int, text: str) -> None:
        self.statustexts.append((severity, text[:50]))

    # ------------------------------------------------------------------ modes
    @property
    def custom_mode(self) -> int:
        return px4.encode_custom_mode(self.main, self.sub)

    @property
    def mode(self) -> str:
        return px4.mode_name(self.custom_mode)

    def _is_mode(self, name: str) -> bool:
        return self.mode == name

    def _set_mode(self, t: float, main: int, sub: int) -> None:
        if (main, sub) != (self.main, self.sub):
            self.main, self.sub = main, sub
            self._mode_entry(t)

    def _mode_entry(self, t: float) -> None:
        m = self.truth_pos()
        self.pos_ctl.reset()
        self._carrot = m.copy()
        self._hold_yaw = self.yaw()
        self._nav_stage = ""
        name = self.mode
        if name == "TAKEOFF":
            self._nav_target = np.array([m[0], m[1], self._takeoff_alt])
        elif name == "RTL":
            self._nav_stage = "climb"
            self._nav_target = np.array([m[0], m[1], max(m[2], self.p.rtl_return_alt_m)])
        else:
            self._nav_target = m.copy()

    def request_mode(self, t: float, main: int, sub: int) -> tuple[int, str]:
        """DO_SET_MODE: the MAV_RESULT and, when refused, why."""
        key = (main, sub if main == px4.MAIN_AUTO else 0)
        name = px4.MODE_NAMES.get(key)
        if name is None or name in ("MANUAL", "ACRO", "STABILIZED", "ALTCTL", "MISSION", "READY",
                                    "PRECLAND"):
            return RESULT_UNSUPPORTED, f"mode {name or f'{main}.{sub}'} not available in this sim"
        if name == "OFFBOARD" and not self.offboard_stream_ok(t):
            self.text(4, "Switching to Offboard is currently not available")
            return RESULT_TEMP_REJECTED, "no offboard setpoint stream (stream > 1 s first)"
        if name == "TAKEOFF":
            return self.command_takeoff(t, math.nan)
        self.failsafe = "" if name != "HOLD" or self.failsafe != "offboard_loss" else self.failsafe
        self._set_mode(t, *key)
        return RESULT_ACCEPTED, ""

    def command_arm(self, t: float, arm: bool, force: bool = False) -> tuple[int, str]:
        if arm:
            if self.armed:
                return RESULT_ACCEPTED, ""
            why = ""
            if self.battery_frac() < self.p.bat_crit_thr and not force:
                why = "battery critically low"
            elif self.mode in ("LAND", "RTL") and not force:
                why = f"cannot arm in {self.mode}"
            elif self.mode == "OFFBOARD" and not self.offboard_stream_ok(t) and not force:
                why = "no offboard setpoint stream"
            if why:
                self.text(3, f"Arming denied: {why}")
                return RESULT_DENIED, why
            self.armed, self.t_armed, self.taken_off = True, t, False
            self.pos_ctl.reset()
            self.text(6, "Armed by external command")
            return RESULT_ACCEPTED, ""
        if not self.armed:
            return RESULT_ACCEPTED, ""
        if not self.quad.on_ground and not force:
            self.text(3, "Disarming denied: not landed")
            return RESULT_DENIED, "not landed"
        self._disarm(t, "Disarmed by external command")
        return RESULT_ACCEPTED, ""

    def _disarm(self, t: float, why: str) -> None:
        self.armed = False
        self.t_armed = math.nan
        self.text(6, why)
        if self.mode in ("LAND", "RTL", "TAKEOFF"):
            self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LOITER)
        self.failsafe = ""

    @property
    def _takeoff_alt(self) -> float:
        return getattr(self, "_takeoff_alt_req", self.p.mis_takeoff_alt_m)

    def command_takeoff(self, t: float, alt_rel_m: float) -> tuple[int, str]:
        if not self.armed:
            self.text(3, "Takeoff denied: disarmed")
            return RESULT_DENIED, "disarmed"
        self._takeoff_alt_req = (float(alt_rel_m) if math.isfinite(alt_rel_m) and alt_rel_m > 0
                                 else self.p.mis_takeoff_alt_m)
        if self._is_mode("TAKEOFF"):
            self._mode_entry(t)
        self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_TAKEOFF)
        return RESULT_ACCEPTED, ""

    def command_land(self, t: float) -> tuple[int, str]:
        self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LAND)
        return RESULT_ACCEPTED, ""

    def command_rtl(self, t: float) -> tuple[int, str]:
        self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_RTL)
        return RESULT_ACCEPTED, ""

    # ------------------------------------------------------------------ observation helpers
    def measured(self) -> VehicleState:
        return self.quad.measured()

    def truth_pos(self) -> np.ndarray:
        return np.asarray(self.quad.measured().pos, dtype=float).copy()

    def yaw(self) -> float:
        return quat_to_euler(self.quad.measured().q)[2]

    def battery_frac(self) -> float:
        return max(self.battery_wh / self.p.battery_capacity_wh, 0.0)

    def battery_voltage(self) -> float:
        # resting LiPo curve 3.3..4.2 V per cell, 0.1 V sag at hover current
        frac = self.battery_frac()
        sag = 0.1 * (self._last_thrust / max(self.thr_hover, 1e-3)) if self.armed else 0.0
        return self.p.battery_cells * (3.3 + 0.9 * frac - sag)

    def battery_current(self) -> float:
        return self._power_w() / max(self.battery_voltage(), 1.0)

    def _power_w(self) -> float:
        p = self.p.battery_idle_w
        if self.armed:
            p += self.p.battery_hover_w * (max(self._last_thrust, 0.0) / self.thr_hover) ** 1.5
        return p

    def landed_state(self) -> int:
        if self.quad.on_ground:
            return LANDED_ON_GROUND
        if self.mode == "TAKEOFF":
            return LANDED_TAKEOFF
        if self.mode == "LAND":
            return LANDED_LANDING
        return LANDED_IN_AIR

    # ------------------------------------------------------------------ the tick
    def update(self, t: float, dt: float) -> AttitudeThrust:
        on_ground = self.quad.on_ground
        # offboard loss
        if self.armed and self._is_mode("OFFBOARD") and t - self._sp_last > self.of_loss_t:
            self._offboard_lost(t)
        # hold -> land after hold_s
        if self.failsafe == "offboard_loss" and self._is_mode("HOLD") and t - self._fs_t >= self.hold_s:
            self.text(4, "Failsafe: offboard lost, landing")
            self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LAND)
        # land detector and auto disarm
        if not on_ground:
            self.t_landed = math.nan
            if self.armed:
                self.taken_off = True
        elif math.isnan(self.t_landed):
            self.t_landed = t
        if self.armed:
            if (self.taken_off and on_ground and self.p.com_disarm_land_s > 0
                    and t - self.t_landed >= self.p.com_disarm_land_s):
                self._disarm(t, "Disarmed by landing")
            elif (not self.taken_off and self.p.com_disarm_prflt_s > 0
                  and t - self.t_armed >= self.p.com_disarm_prflt_s):
                self._disarm(t, "Disarmed by auto preflight disarming")
        self._battery(t, dt)
        sp = self._setpoint(t, dt, on_ground)
        self._last_thrust = sp.thrust_n / self.thrust_max_n
        return sp

    def _offboard_lost(self, t: float) -> None:
        act = self.p.com_obl_rc_act
        self.failsafe = "offboard_loss"
        self._fs_t = t
        if act == 3:
            self.text(4, "Failsafe: offboard lost, returning")
            self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_RTL)
        elif act == 4:
            self.text(4, "Failsafe: offboard lost, landing")
            self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LAND)
        elif act in (6, 7):
            self.text(2, "Failsafe: offboard lost, disarming")
            self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LOITER)
            self.armed = False
        else:
            self.text(4, "Failsafe: offboard lost, holding")
            self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LOITER)

    def _battery(self, t: float, dt: float) -> None:
        self.battery_wh = max(self.battery_wh - self._power_w() * dt / 3600.0, 0.0)
        frac = self.battery_frac()
        for level, thr, text in ((2, self.p.bat_crit_thr, "Critical battery level!"),
                                 (1, self.p.bat_low_thr, "Low battery level!")):
            if frac < thr and self._bat_warned < level:
                self._bat_warned = level
                self.text(2 if level == 2 else 4, text)
                break

    def _idle(self) -> AttitudeThrust:
        return AttitudeThrust(thrust_n=0.0, q_d=euler_to_quat(0.0, 0.0, self.yaw()))

    def _setpoint(self, t: float, dt: float, on_ground: bool) -> AttitudeThrust:
        if not self.armed:
            return self._idle()
        mode = self.mode
        if mode == "OFFBOARD":
            if self._sp_kind == "attitude" and self._sp_att is not None:
                return self._sp_att
            if self._sp_kind == "position" and self._sp_pos is not None:
                return self._fly_position_target(dt)
            return self._idle()
        if mode == "TAKEOFF":
            ref = self._move_carrot(self._nav_target, dt, _CRUISE_UP)
            if np.linalg.norm(self.truth_pos() - self._nav_target) < _ARRIVED_M:
                self.text(6, "Takeoff complete: holding")
                self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LOITER)
            return self.pos_ctl.update(self.measured(), ref, dt)
        if mode == "LAND":
            if on_ground:
                return self._idle()
            p = self.truth_pos()
            ref = Reference(t=t, pos=np.array([self._nav_target[0], self._nav_target[1], p[2]]),
                            vel=np.array([0.0, 0.0, -self.land_speed]), yaw=self._hold_yaw)
            ref.pos[2] = p[2] - 0.0  # pure velocity control vertically (no position error)
            return self.pos_ctl.update(self.measured(), ref, dt)
        if mode == "RTL":
            return self._fly_rtl(t, dt)
        # HOLD / POSCTL
        if on_ground and not self.taken_off:
            return self._idle()
        return self.pos_ctl.update(self.measured(), Reference(t=t, pos=self._nav_target.copy(),
                                                              yaw=self._hold_yaw), dt)

    def _move_carrot(self, target: np.ndarray, dt: float, v_z: float) -> Reference:
        d = target - self._carrot
        step = np.zeros(3)
        dxy = math.hypot(d[0], d[1])
        if dxy > 1e-9:
            step[:2] = d[:2] / dxy * min(dxy, _CRUISE_XY * dt)
        step[2] = math.copysign(min(abs(d[2]), v_z * dt), d[2])
        self._carrot = self._carrot + step
        vel = step / dt
        return Reference(pos=self._carrot.copy(), vel=vel, yaw=self._hold_yaw)

    def _fly_rtl(self, t: float, dt: float) -> AttitudeThrust:
        p = self.truth_pos()
        if self._nav_stage == "climb" and abs(p[2] - self._nav_target[2]) < _ARRIVED_M * 2:
            self._nav_stage = "return"
            self._nav_target = np.array([0.0, 0.0, self._nav_target[2]])
        elif self._nav_stage == "return" and math.hypot(*(p[:2] - self._nav_target[:2])) < _ARRIVED_M * 3:
            self.text(6, "RTL: landing at home")
            self._set_mode(t, px4.MAIN_AUTO, px4.SUB_AUTO_LAND)
            self._nav_target = np.array([0.0, 0.0, p[2]])
            return self._setpoint(t, dt, self.quad.on_ground)
        ref = self._move_carrot(self._nav_target, dt, _CRUISE_UP)
        return self.pos_ctl.update(self.measured(), ref, dt)

    def _fly_position_target(self, dt: float) -> AttitudeThrust:
        s = self.measured()
        parts = self._sp_pos
        pos = parts.get("pos")
        vel = parts.get("vel")
        acc = parts.get("acc")
        ref = Reference(t=s.t,
                        pos=np.asarray(pos if pos is not None else s.pos, dtype=float),
                        vel=np.asarray(vel if vel is not None else (np.zeros(3) if pos is not None else s.vel), dtype=float),
                        acc=np.asarray(acc if acc is not None else np.zeros(3), dtype=float),
                        yaw=parts.get("yaw") if parts.get("yaw") is not None else self._hold_yaw,
                        yaw_rate=parts.get("yaw_rate") or 0.0)
        if pos is None and vel is None:
            # acceleration only: no velocity feedback either
            ref.vel = np.asarray(s.vel, dtype=float)
        sp = self.pos_ctl.update(s, ref, dt)
        return sp
