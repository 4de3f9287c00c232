"""A replica of PX4's multicopter position controller (mc_pos_control's PositionControl class),
written from its documented structure, in ENU (z up) instead of PX4's NED; PX4 default gains
(shared/paper/PX4-FACTS.md). The loop, per control step:

1. P position:  v_sp = v_ff + MPC_XY_P/MPC_Z_P * (p_sp - p); the horizontal part limited to
   MPC_XY_VEL_MAX giving priority to the position-error part over the feed-forward; vertical
   clamped to [-MPC_Z_VEL_MAX_DN, MPC_Z_VEL_MAX_UP].
2. PID velocity: a_sp = a_ff + K_p (v_sp - v) + i - K_d v_dot, where v_dot is the derivative of
   the measured velocity low-passed at MPC_VELD_LP (the D term acts on the state, not the error).
3. Acceleration -> normalised thrust vector: thrust direction from (a_x, a_y, g) (horizontal and
   vertical decoupled), tilt limited to MPC_TILTMAX_AIR; collective = (a_z + g) * hover/g divided
   by cos(tilt) so the vertical acceleration is kept; floor MPC_THR_MIN.
4. Saturation: vertical priority up to MPC_THR_MAX while keeping min(|thr_xy|, MPC_THR_XY_MARG)
   for horizontal; horizontal scaled into what is left.
5. Anti-windup: vertical integrator stops when thrust is at its floor/ceiling and the error
   pushes further; horizontal "tracking" anti-windup (Rundqwist 1990) feeds back the part of the
   acceleration the saturation removed with gain 2/K_p; vertical integral clamped to +-g.
6. Hover thrust (MPC_USE_HTE = 1, PX4's default): PX4's hover-thrust estimator
   (services/shared/hover_thrust.py) learns the hover thrust in the air from the measured
   vertical acceleration and the thrust that produced it; once its estimate is valid the
   controller takes it, moving the vertical integrator so the thrust does not jump
   (PositionControl::updateHoverThrust). Both inputs go through the same MPC_VELD_LP low-pass,
   so the acceleration (a filtered velocity derivative) is compared with the thrust of its time.

Normalised thrust 1.0 = the airframe's max thrust (VehicleLimits.thrust_max_n), so newtons =
normalised * thrust_max_n, and the hover thrust is m g / thrust_max_n unless MPC_THR_HOVER is
given. The thrust vector in newtons then goes through the project's one attitude extraction.
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.common.flight import GRAVITY, AttitudeThrust, Reference, VehicleLimits, VehicleState
from services.shared.hover_thrust import HoverThrustEstimator, HoverThrustParams
from services.shared.position_law import PositionLaw, check_update_args, thrust_vector_to_setpoint



class PidGains(BaseModel):
    """PX4 mc_pos_control defaults as read off PX4 SITL (PX4-FACTS.md). *_ACC gains map velocity
    error [m/s] to acceleration [m/s^2]; thrust is acceleration * MPC_THR_HOVER / g."""
    model_config = ConfigDict(extra="forbid")
    mpc_xy_p: float = Field(0.95, ge=0.0)
    mpc_z_p: float = Field(1.0, ge=0.0)
    mpc_xy_vel_p_acc: float = Field(1.8, gt=0.0)
    mpc_xy_vel_i_acc: float = Field(0.4, ge=0.0)
    mpc_xy_vel_d_acc: float = Field(0.2, ge=0.0)
    mpc_z_vel_p_acc: float = Field(4.0, gt=0.0)
    mpc_z_vel_i_acc: float = Field(2.0, ge=0.0)
    mpc_z_vel_d_acc: float = Field(0.0, ge=0.0)
    mpc_thr_min: float = Field(0.12, ge=0.0, le=1.0, description="normalised thrust floor")
    mpc_thr_max: float = Field(1.0, gt=0.0, le=1.0, description="normalised thrust ceiling")
    mpc_thr_xy_marg: float = Field(0.3, ge=0.0, le=1.0, description="horizontal thrust margin")
    mpc_tiltmax_air_deg: float = Field(45.0, gt=0.0, lt=90.0)
    mpc_xy_vel_max: float = Field(12.0, gt=0.0, description="m/s")
    mpc_z_vel_max_up: float = Field(3.0, gt=0.0, description="m/s")
    mpc_z_vel_max_dn: float = Field(1.5, gt=0.0, description="m/s")
    mpc_veld_lp_hz: float = Field(5.0, gt=0.0, description="low-pass on the velocity derivative (D term)")
    # None: the initial hover thrust from the airframe (m g / thrust_max), the nominal vehicle's
    # true value. A number: MPC_THR_HOVER (0..1).
    mpc_thr_hover: float | None = Field(None, gt=0.0, lt=1.0)
    mpc_use_hte: bool = Field(True, description="MPC_USE_HTE: learn the hover thrust in flight")
    # Not a PX4 parameter: the tuning comparison's one knob, as SFTHOSMC's time_scale. c > 1
    # makes the position and velocity loops c times faster with the same shape (P gains x c,
    # I gains x c^2, D unchanged). 1 = PX4's defaults, the paper's stock-PX4 baseline.
    gain_scale: float = Field(1.0, gt=0.0, le=10.0)
    hte: HoverThrustParams = Field(default_factory=HoverThrustParams)


def constrain_xy(v0: np.ndarray, v1: np.ndarray, max_norm: float) -> np.ndarray:
    """Limit |v0 + v1| to max_norm keeping as much of v0 (priority) as possible: the longest
    v0 + s v1 (0 <= s <= 1) inside the circle, or v0 cut to the circle if v0 alone is outside."""
    total = v0 + v1
    if np.linalg.norm(total) <= max_norm:
        return total
    n0 = np.linalg.norm(v0)
    if n0 >= max_norm:
        return v0 / n0 * max_norm
    if np.linalg.norm(v1) < 1e-3:
        return v0 / n0 * max_norm if n0 > 1e-9 else total
    if n0 < 1e-3:
        return v1 / np.linalg.norm(v1) * max_norm
    # |v0 + s v1|^2 = max^2  ->  a s^2 + b s + c = 0, take the positive root.
    a = float(v1 @ v1)
    b = 2.0 * float(v0 @ v1)
    c = float(v0 @ v0) - max_norm * max_norm
    s = (-b + math.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
    return v0 + s * v1


def limit_tilt(unit: np.ndarray, max_angle: float) -> np.ndarray:
    """Rotate a unit vector towards +z until its angle from +z is at most max_angle."""
    dot = float(np.clip(unit[2], -1.0, 1.0))
    angle = min(math.acos(dot), max_angle)
    rejection = unit - dot * np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(rejection)
    if n * n < 1e-7:
        rejection, n = np.array([1.0, 0.0, 0.0]), 1.0
    return math.cos(angle) * np.array([0.0, 0.0, 1.0]) + math.sin(angle) * rejection / n


class Px4PositionControl(PositionLaw):
    name = "pid"

    def __init__(self, limits: VehicleLimits, gains: PidGains | None = None, **takeoff):
        g = gains or PidGains()
        super().__init__(limits, g.mpc_thr_xy_marg, **takeoff)
        self.gains = g
        c = g.gain_scale
        self.kp_pos = c * np.array([g.mpc_xy_p, g.mpc_xy_p, g.mpc_z_p])
        self.kp_vel = c * np.array([g.mpc_xy_vel_p_acc, g.mpc_xy_vel_p_acc, g.mpc_z_vel_p_acc])
        self.ki_vel = c * c * np.array([g.mpc_xy_vel_i_acc, g.mpc_xy_vel_i_acc, g.mpc_z_vel_i_acc])
        self.kd_vel = np.array([g.mpc_xy_vel_d_acc, g.mpc_xy_vel_d_acc, g.mpc_z_vel_d_acc])
        # The same physical limits as every law: PX4's parameters, never looser than the airframe.
        self.thr_max = min(g.mpc_thr_max, 1.0)
        self.thr_min = max(g.mpc_thr_min, limits.thrust_min_n / limits.thrust_max_n, 1e-3)
        self.tilt_max = min(math.radians(g.mpc_tiltmax_air_deg), limits.tilt_max_rad)
        # PX4 uses MPC_TILTMAX_LND until the land detector reports "in air"
        self.tilt_max_takeoff = min(self.tilt_max, self.limits_takeoff.tilt_max_rad)
        self.hover_thrust_initial = (g.mpc_thr_hover if g.mpc_thr_hover is not None
                                     else limits.mass_kg * GRAVITY / limits.thrust_max_n)
        self.hte = (HoverThrustEstimator(self.hover_thrust_initial, g.hte) if g.mpc_use_hte
                    else None)
        self.hover_thrust = self.hover_thrust_initial
        self.reset()

    def reset(self) -> None:
        """The loop's states. The hover thrust in use and its estimator are kept, as PX4 keeps
        them across mode switches; the estimator starts over whenever the vehicle is not in the
        air (PX4: disarmed), while the last learnt value stays in use until a new one is valid."""
        self._thrust_up_lpf: float | None = None
        self.vel_int = np.zeros(3)
        self._vel_prev: np.ndarray | None = None
        self.vel_dot = np.zeros(3)
        self.vel_sp = np.zeros(3)
        self.acc_sp = np.zeros(3)
        self.thr_sp = np.zeros(3)

    def desired_acceleration(self, state: VehicleState, ref: Reference, dt: float) -> np.ndarray:
        raise NotImplementedError("the PX4 replica applies its own limits: call update()")

    def _velocity_derivative(self, vel: np.ndarray, dt: float) -> np.ndarray:
        # PX4's BlockDerivative: finite difference, then a first-order low-pass at MPC_VELD_LP.
        if self._vel_prev is None:
            self._vel_prev = vel.copy()
            return self.vel_dot
        raw = (vel - self._vel_prev) / dt
        self._vel_prev = vel.copy()
        rc = 1.0 / (2.0 * math.pi * self.gains.mpc_veld_lp_hz)
        self.vel_dot = self.vel_dot + dt / (dt + rc) * (raw - self.vel_dot)
        return self.vel_dot

    def _learn_hover_thrust(self, state: VehicleState, vel_dot: np.ndarray, dt: float,
                            in_air: bool) -> None:
        """Feed the estimator the vertical thrust the last setpoint asked for (along the body
        z axis the vehicle has now) and take its estimate once valid."""
        q = np.asarray(state.q, float)
        r33 = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
        thrust_up = float(np.linalg.norm(self.thr_sp)) * r33
        a = dt / (dt + 1.0 / (2.0 * math.pi * self.gains.mpc_veld_lp_hz))
        prev = self._thrust_up_lpf
        self._thrust_up_lpf = thrust_up if prev is None else prev + a * (thrust_up - prev)
        if not in_air:
            self.hte.reset()
            return
        if self.hte.update(float(vel_dot[2]), self._thrust_up_lpf, state.vel, dt, state.t):
            h_old, h_new = self.hover_thrust, self.hte.hover_thrust
            # the same thrust with the new hover thrust: move the integrator by the difference
            self.vel_int[2] += (self.acc_sp[2] + GRAVITY) * h_old / h_new - GRAVITY - self.acc_sp[2]
            self.hover_thrust = h_new

    def update(self, state: VehicleState, ref: Reference, dt: float) -> AttitudeThrust:
        check_update_args(state, ref, dt)
        g = self.gains
        pos = np.asarray(state.pos, float)
        vel = np.asarray(state.vel, float)
        vel_dot = self._velocity_derivative(vel, dt)
        low = self.taking_off(state)
        tilt_max = self.tilt_max_takeoff if low else self.tilt_max
        if self.hte is not None:
            self._learn_hover_thrust(state, vel_dot, dt, self.integration_enabled and not low)

        # 1. P position control with velocity feed-forward and velocity limits.
        vel_sp_pos = self.kp_pos * (np.asarray(ref.pos, float) - pos)
        vel_ff = np.asarray(ref.vel, float)
        vel_sp = vel_sp_pos + vel_ff
        vel_sp[:2] = constrain_xy(vel_sp_pos[:2], vel_ff[:2], g.mpc_xy_vel_max)
        vel_sp[2] = min(max(vel_sp[2], -g.mpc_z_vel_max_dn), g.mpc_z_vel_max_up)
        self.vel_sp = vel_sp

        # 2. PID velocity control with acceleration feed-forward.
        vel_err = vel_sp - vel
        acc_sp = np.asarray(ref.acc, float) + self.kp_vel * vel_err + self.vel_int - self.kd_vel * vel_dot
        self.acc_sp = acc_sp

        # 3. Acceleration -> normalised thrust vector (PX4's _accelerationControl).
        body_z = np.array([acc_sp[0], acc_sp[1], GRAVITY])
        body_z = body_z / np.linalg.norm(body_z)
        tilt_hit = body_z[2] < math.cos(tilt_max)
        body_z = limit_tilt(body_z, tilt_max)
        collective = (acc_sp[2] + GRAVITY) * (self.hover_thrust / GRAVITY) / body_z[2]
        floor_hit = collective < self.thr_min
        collective = max(collective, self.thr_min)
        thr = body_z * collective

        # 5a. Vertical anti-windup: no integration further into the floor or the ceiling.
        if (thr[2] <= self.thr_min and vel_err[2] <= 0.0) or (thr[2] >= self.thr_max and vel_err[2] >= 0.0):
            vel_err[2] = 0.0

        # 4. Vertical priority with a horizontal margin, then horizontal saturation.
        thr_xy_norm = math.hypot(thr[0], thr[1])
        allocated_xy = min(thr_xy_norm, g.mpc_thr_xy_marg)
        thr_z_max = math.sqrt(max(self.thr_max ** 2 - allocated_xy ** 2, 0.0))
        z_hit = thr[2] > thr_z_max
        thr[2] = min(thr[2], thr_z_max)
        thr_xy_max = math.sqrt(max(self.thr_max ** 2 - thr[2] ** 2, 0.0))
        xy_hit = thr_xy_norm > thr_xy_max
        if xy_hit:
            thr[:2] *= thr_xy_max / thr_xy_norm

        # 5b. Horizontal tracking anti-windup: feed back what the saturation removed.
        acc_xy_produced = thr[:2] * (GRAVITY / self.hover_thrust)
        arw_gain = 2.0 / self.kp_vel[0]
        acc_xy = acc_sp[:2]
        acc_xy_limited = acc_xy_produced if acc_xy @ acc_xy > acc_xy_produced @ acc_xy_produced else acc_xy
        vel_err[:2] = vel_err[:2] - arw_gain * (acc_xy - acc_xy_limited)
        if self.integration_enabled:
            vel_err = np.nan_to_num(vel_err)
            if low:  # taking off: horizontal integrators held (as every law here)
                vel_err[:2] = 0.0
            self.vel_int = self.vel_int + vel_err * self.ki_vel * dt
            self.vel_int[2] = math.copysign(min(abs(self.vel_int[2]), GRAVITY), self.vel_int[2])
        self.thr_sp = thr

        return thrust_vector_to_setpoint(
            thr * self.limits.thrust_max_n, ref.yaw, self.limits.mass_kg, yaw_rate_ff=ref.yaw_rate,
            acc_cmd=acc_sp, saturated=bool(floor_hit or tilt_hit or z_hit or xy_hit))
