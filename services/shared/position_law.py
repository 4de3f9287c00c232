"""The position laws' common interface and the parts every law shares: the controller's laws
(services/controller) and the sim's PX4 position loop (services/shared/px4_pid.py) build on it.

A law maps (VehicleState, Reference, dt) to an AttitudeThrust setpoint, which is what PX4's
attitude loop takes in OFFBOARD mode. Every law shares:

- ONE physical limiter (`limit_thrust_vector`): thrust floor (MPC_THR_MIN), tilt limit
  (MPC_TILTMAX_AIR), and the thrust ceiling with vertical priority and a horizontal margin
  (MPC_THR_XY_MARG), applied to the world-frame thrust vector in newtons, from VehicleLimits;
- ONE thrust/attitude extraction (`extract_thrust_attitude`, CONTROL-NOTES "Thrust and attitude
  extraction", the equation after eq. 16, written z up):
      u_z     = m * sqrt(Fx^2 + Fy^2 + (Fz + g)^2)
      phi_d   = asin( m * (Fx s_psi - Fy c_psi) / u_z )
      theta_d = atan2( Fx c_psi + Fy s_psi, Fz + g )
  which inverts the translational model (eq. 2-5) with zero drag and disturbance.

Frames: ENU world, FLU body, z up (services.common.frames). Accelerations in m/s^2 exclude
gravity (F_d is the desired acceleration; the thrust supplies F_d + g e_z).
"""
from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod

import numpy as np

from services.common.flight import GRAVITY, AttitudeThrust, Reference, VehicleLimits, VehicleState
from services.common.frames import euler_to_quat

_EZ = np.array([0.0, 0.0, 1.0])


def sig(x, a: float) -> np.ndarray:
    """Signed power sig(x)^a = |x|^a sign(x), element-wise (CONTROL-NOTES notation)."""
    x = np.asarray(x, dtype=float)
    return np.abs(x) ** a * np.sign(x)


def sat_sig(x, a: float, eps: float) -> np.ndarray:
    """sat_eps(sig(x)^a) = sign(x) min(|x|^a, eps): each saturated term is bounded by eps, which
    is what makes the eq. 17 bound hold."""
    x = np.asarray(x, dtype=float)
    return np.sign(x) * np.minimum(np.abs(x) ** a, eps)


def extract_thrust_attitude(f_d, yaw_d: float, mass_kg: float) -> tuple[float, float, float]:
    """Desired acceleration F_d (ENU, m/s^2, without gravity) + yaw -> (u_z [N], phi_d, theta_d)
    [rad] (ZYX roll, pitch). The inverse of eq. 2-5 with zero drag/disturbance."""
    fx, fy, fz = (float(v) for v in f_d)
    if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz) and math.isfinite(yaw_d)):
        raise ValueError(f"non-finite desired acceleration {f_d!r} or yaw {yaw_d!r}")
    if mass_kg <= 0.0:
        raise ValueError(f"mass must be > 0, got {mass_kg}")
    u_z = mass_kg * math.sqrt(fx * fx + fy * fy + (fz + GRAVITY) ** 2)
    if u_z <= 1e-9:
        return 0.0, 0.0, 0.0  # free fall asked for: no thrust direction to infer, stay level
    c, s = math.cos(yaw_d), math.sin(yaw_d)
    phi = math.asin(max(-1.0, min(1.0, mass_kg * (fx * s - fy * c) / u_z)))
    theta = math.atan2(fx * c + fy * s, fz + GRAVITY)
    return u_z, phi, theta


def thrust_vector_to_setpoint(thrust_w, yaw_d: float, mass_kg: float, *, yaw_rate_ff: float = 0.0,
                              acc_cmd=None, saturated: bool = False) -> AttitudeThrust:
    """World thrust vector [N] -> AttitudeThrust through the one extraction above."""
    f = np.asarray(thrust_w, dtype=float) / mass_kg - GRAVITY * _EZ
    u_z, phi, theta = extract_thrust_attitude(f, yaw_d, mass_kg)
    return AttitudeThrust(
        thrust_n=u_z, q_d=euler_to_quat(phi, theta, yaw_d), yaw_rate_ff=float(yaw_rate_ff),
        acc_cmd=np.array(f if acc_cmd is None else acc_cmd, dtype=float), saturated=bool(saturated))


def limit_thrust_vector(thrust_w, limits: VehicleLimits, xy_margin_frac: float
                        ) -> tuple[np.ndarray, bool, bool]:
    """The physical limits every law honours, the way PX4's PositionControl applies them, in
    newtons. Returns (limited thrust vector, xy_saturated, z_saturated).

    1. vertical thrust >= thrust_min (a multicopter cannot pull down; MPC_THR_MIN);
    2. tilt <= tilt_max: the horizontal part is cut, the vertical part kept (PX4 keeps the
       vertical acceleration by dividing collective thrust by cos(tilt));
    3. |T| <= thrust_max with vertical priority, keeping min(|T_xy|, margin) for horizontal
       control (MPC_THR_XY_MARG), then the horizontal part scaled into what is left.
    """
    t = np.array(thrust_w, dtype=float)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"thrust vector must be 3 finite values, got {thrust_w!r}")
    sat_xy = sat_z = False
    t_max = limits.thrust_max_n
    if t[2] < limits.thrust_min_n:
        t[2] = limits.thrust_min_n
        sat_z = True
    txy = math.hypot(t[0], t[1])
    txy_tilt = t[2] * math.tan(limits.tilt_max_rad)
    if txy > txy_tilt:
        t[:2] *= txy_tilt / txy
        txy = txy_tilt
        sat_xy = True
    margin = min(txy, xy_margin_frac * t_max)
    tz_max = math.sqrt(max(t_max * t_max - margin * margin, 0.0))
    if t[2] > tz_max:
        t[2] = tz_max
        sat_z = True
    txy_max = math.sqrt(max(t_max * t_max - t[2] * t[2], 0.0))
    if txy > txy_max:
        t[:2] *= txy_max / txy
        sat_xy = True
    return t, sat_xy, sat_z


def check_update_args(state: VehicleState, ref: Reference, dt: float) -> None:
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a finite number > 0 s, got {dt!r}")
    for name, v in (("state.pos", state.pos), ("state.vel", state.vel), ("ref.pos", ref.pos),
                    ("ref.vel", ref.vel), ("ref.acc", ref.acc)):
        a = np.asarray(v, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be 3 finite values, got {v!r}")
    if not math.isfinite(ref.yaw):
        raise ValueError(f"ref.yaw must be finite, got {ref.yaw!r}")


class PositionLaw(ABC):
    """Common interface. Subclasses give `desired_acceleration`; the base class applies the one
    limiter and the one extraction, then tells the law which axes were cut (`after_limits`) so
    it can hold its integrators (anti-windup)."""

    name: str = "law"

    def __init__(self, limits: VehicleLimits, xy_margin_frac: float = 0.3, takeoff_alt_m: float = 0.5,
                 tilt_max_takeoff_deg: float = 12.0):
        if limits.mass_kg <= 0 or limits.thrust_max_n <= limits.thrust_min_n or limits.thrust_min_n < 0:
            raise ValueError(f"inconsistent vehicle limits {limits!r}")
        if limits.mass_kg * GRAVITY >= limits.thrust_max_n:
            raise ValueError(f"vehicle cannot hover: m g = {limits.mass_kg * GRAVITY:.2f} N >= "
                             f"thrust_max {limits.thrust_max_n:.2f} N")
        self.limits = limits
        self.xy_margin_frac = float(xy_margin_frac)
        self.integration_enabled = True
        self.takeoff_alt_m = float(takeoff_alt_m)
        self.limits_takeoff = dataclasses.replace(
            limits, tilt_max_rad=min(limits.tilt_max_rad, math.radians(tilt_max_takeoff_deg)))

    def taking_off(self, state: VehicleState) -> bool:
        """On the ground or just above it (measured height below takeoff_alt_m)."""
        return float(state.pos[2]) < self.takeoff_alt_m

    def set_integration_enabled(self, enabled: bool) -> None:
        """Hold (False) or run (True) the law's integrators, for mode changes and while landed."""
        self.integration_enabled = bool(enabled)

    @abstractmethod
    def reset(self) -> None:
        """Zero the integrators (call on every mode change into position control)."""

    @abstractmethod
    def desired_acceleration(self, state: VehicleState, ref: Reference, dt: float) -> np.ndarray:
        """F_d (ENU, m/s^2, without gravity) before limits."""

    def after_limits(self, sat_axes: np.ndarray, dt: float) -> None:
        """Advance integrators once the limiter has run; sat_axes[i] True where axis i was cut."""

    def update(self, state: VehicleState, ref: Reference, dt: float) -> AttitudeThrust:
        check_update_args(state, ref, dt)
        f_d = self.desired_acceleration(state, ref, dt)
        m = self.limits.mass_kg
        low = self.taking_off(state)
        t_lim, sat_xy, sat_z = limit_thrust_vector(m * (f_d + GRAVITY * _EZ),
                                                   self.limits_takeoff if low else self.limits,
                                                   self.xy_margin_frac)
        # Taking off, the horizontal integrators are held (GPS noise on the skids must not wind
        # them up); the vertical ones run, they are what lifts an unknown payload.
        self.after_limits(np.array([sat_xy or low, sat_xy or low, sat_z]), dt)
        return thrust_vector_to_setpoint(t_lim, ref.yaw, m, yaw_rate_ff=ref.yaw_rate,
                                         acc_cmd=f_d, saturated=sat_xy or sat_z)
