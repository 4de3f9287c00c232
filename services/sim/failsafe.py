"""Setpoint-loss failsafe, in sim time (PX4: COM_OF_LOSS_T = 1 s without offboard setpoints
triggers the failsafe; the vehicle holds position, then lands at MPC_LAND_SPEED).

    fs = SetpointLossFailsafe(loss_timeout_s=1.0, hold_s=5.0, land_speed_m_s=0.7)
    fs.setpoint_received(t)                   # every setpoint that arrives
    mode = fs.update(t, pos, on_ground)       # every sim tick
    if mode != FailsafeMode.NORMAL: sp = hold_law.update(state, fs.reference(t), dt)

Modes: NORMAL -> HOLD (no setpoint for loss_timeout_s; holds the position it had then) ->
LAND (after hold_s; descends from there at land_speed_m_s) -> LANDED (on the ground).
A setpoint arriving in HOLD or LAND returns to NORMAL when `resume_on_setpoint` (the default:
a restarted controller takes over again); PX4 itself leaves that decision to the pilot.

`HoldLandLaw` is the small position controller the sim flies itself with meanwhile: PX4's
cascade (P position, PI velocity, PX4 default gains) without feed-forward.
"""
from __future__ import annotations

import enum
import math

import numpy as np

from services.common.flight import GRAVITY, AttitudeThrust, Reference, VehicleLimits, VehicleState
from services.common.frames import euler_to_quat, quat_to_euler


class FailsafeMode(str, enum.Enum):
    NORMAL = "normal"
    HOLD = "hold"
    LAND = "land"
    LANDED = "landed"


class SetpointLossFailsafe:
    def __init__(self, loss_timeout_s: float = 1.0, hold_s: float = 5.0,
                 land_speed_m_s: float = 0.7, resume_on_setpoint: bool = True):
        for name, v, lo in (("loss_timeout_s", loss_timeout_s, 0.0), ("hold_s", hold_s, -1e-12),
                            ("land_speed_m_s", land_speed_m_s, 0.0)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > lo):
                raise ValueError(f"{name} must be a finite number > {max(lo, 0)}, got {v!r}")
        self.loss_timeout_s = float(loss_timeout_s)
        self.hold_s = float(hold_s)
        self.land_speed_m_s = float(land_speed_m_s)
        self.resume_on_setpoint = resume_on_setpoint
        self.reset()

    @classmethod
    def from_config(cls, cfg) -> "SetpointLossFailsafe":
        """From services.sim.config.FailsafeConfig."""
        return cls(cfg.loss_timeout_s, cfg.hold_s, cfg.land_speed_m_s)

    def reset(self, t: float = 0.0) -> None:
        self.mode = FailsafeMode.NORMAL
        self.last_setpoint_t = float(t)
        self.t_trigger = math.nan
        self.t_land = math.nan
        self.hold_pos = np.zeros(3)
        self.hold_yaw = 0.0
        self._got_new = False

    def setpoint_received(self, t: float) -> None:
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        self.last_setpoint_t = max(self.last_setpoint_t, float(t))
        self._got_new = True

    def update(self, t: float, pos, on_ground: bool = False, yaw: float = 0.0) -> FailsafeMode:
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        got_new, self._got_new = self._got_new, False
        if self.mode is FailsafeMode.NORMAL:
            if t - self.last_setpoint_t > self.loss_timeout_s:
                self.mode = FailsafeMode.HOLD
                self.t_trigger = t
                self.hold_pos = np.array(pos, dtype=float)
                self.hold_yaw = float(yaw)
        elif got_new and self.resume_on_setpoint and t - self.last_setpoint_t <= self.loss_timeout_s:
            self.mode = FailsafeMode.NORMAL
            return self.mode
        if self.mode is FailsafeMode.HOLD and t - self.t_trigger >= self.hold_s:
            self.mode = FailsafeMode.LAND
            self.t_land = t
        if self.mode is FailsafeMode.LAND and on_ground:
            self.mode = FailsafeMode.LANDED
        return self.mode

    def reference(self, t: float) -> Reference:
        """Where the failsafe wants the vehicle: the hold point, or the point descending from
        it at land speed (pushing slightly below the ground so the vehicle settles)."""
        p = self.hold_pos.copy()
        v = np.zeros(3)
        if self.mode in (FailsafeMode.LAND, FailsafeMode.LANDED):
            z = self.hold_pos[2] - self.land_speed_m_s * (t - self.t_land)
            if z > 0.0:
                v[2] = -self.land_speed_m_s
            p[2] = max(z, -0.5)
            if self.mode is FailsafeMode.LANDED:
                v[2] = 0.0
        return Reference(t=t, pos=p, vel=v, acc=np.zeros(3), yaw=self.hold_yaw)


class HoldLandLaw:
    """PX4-style P position / PI velocity cascade (MPC_XY_P 0.95, MPC_Z_P 1.0, velocity P/I
    1.8/0.4 xy, 4.0/2.0 z), tilt and thrust limits from VehicleLimits. Small and self-contained:
    the simulator's own fallback, not the project's PID baseline (services.shared.px4_pid)."""

    def __init__(self, limits: VehicleLimits, xy_p: float = 0.95, z_p: float = 1.0,
                 vxy_p: float = 1.8, vxy_i: float = 0.4, vz_p: float = 4.0, vz_i: float = 2.0,
                 vel_max_xy: float = 5.0, vel_max_up: float = 3.0, vel_max_dn: float = 1.5):
        self.limits = limits
        self.kp = np.array([xy_p, xy_p, z_p])
        self.kv = np.array([vxy_p, vxy_p, vz_p])
        self.ki = np.array([vxy_i, vxy_i, vz_i])
        self.vel_max_xy, self.vel_max_up, self.vel_max_dn = vel_max_xy, vel_max_up, vel_max_dn
        self.reset()

    def reset(self) -> None:
        self._int = np.zeros(3)

    def update(self, state: VehicleState, ref: Reference, dt: float) -> AttitudeThrust:
        lim = self.limits
        v_sp = self.kp * (np.asarray(ref.pos) - state.pos) + np.asarray(ref.vel)
        n = math.hypot(v_sp[0], v_sp[1])
        if n > self.vel_max_xy:
            v_sp[:2] *= self.vel_max_xy / n
        v_sp[2] = min(max(v_sp[2], -self.vel_max_dn), self.vel_max_up)
        ev = v_sp - state.vel
        acc = self.kv * ev + self._int + np.asarray(ref.acc)
        t_w = lim.mass_kg * (acc + np.array([0.0, 0.0, GRAVITY]))
        t_w[2] = max(t_w[2], lim.thrust_min_n)
        txy = math.hypot(t_w[0], t_w[1])
        txy_max = t_w[2] * math.tan(lim.tilt_max_rad)
        sat = False
        if txy > txy_max:
            t_w[:2] *= txy_max / txy
            sat = True
        mag = float(np.linalg.norm(t_w))
        if mag > lim.thrust_max_n:
            t_w *= lim.thrust_max_n / mag
            sat = True
        if not sat:  # PX4-like anti-windup: integrate only when unsaturated
            self._int += self.ki * ev * dt
        # attitude from the thrust direction and the reference yaw
        f = t_w / lim.mass_kg - np.array([0.0, 0.0, GRAVITY])
        c, s = math.cos(ref.yaw), math.sin(ref.yaw)
        u = lim.mass_kg * math.sqrt(f[0] ** 2 + f[1] ** 2 + (f[2] + GRAVITY) ** 2)
        phi = math.asin(max(-1.0, min(1.0, lim.mass_kg * (f[0] * s - f[1] * c) / u)))
        theta = math.atan2(f[0] * c + f[1] * s, f[2] + GRAVITY)
        return AttitudeThrust(thrust_n=u, q_d=euler_to_quat(phi, theta, ref.yaw), acc_cmd=acc,
                              saturated=sat)


def current_yaw(state: VehicleState) -> float:
    return quat_to_euler(state.q)[2]
