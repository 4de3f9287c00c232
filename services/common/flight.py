"""Flight-core data shared by the simulator, the position controllers and their adapters.

Pure data, no I/O. Frames as in `services.common.frames` (ENU world, FLU body, q = [w,x,y,z]
body->world). Every position law takes a `VehicleState` and a `Reference` and returns an
`AttitudeThrust` setpoint, which is what PX4's attitude loop takes in OFFBOARD mode.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRAVITY = 9.80665  # m/s^2


def _vec3() -> np.ndarray:
    return np.zeros(3)


@dataclass
class VehicleState:
    """Rigid-body state. t: sim time [s]. pos [m], vel [m/s] in ENU world; q body->world;
    omega body FLU rates [rad/s]."""
    t: float = 0.0
    pos: np.ndarray = field(default_factory=_vec3)
    vel: np.ndarray = field(default_factory=_vec3)
    q: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    omega: np.ndarray = field(default_factory=_vec3)


@dataclass
class Reference:
    """Desired trajectory sample: pos [m], vel [m/s], acc [m/s^2] ENU; yaw [rad] (ENU, from
    east CCW) and yaw_rate [rad/s]."""
    t: float = 0.0
    pos: np.ndarray = field(default_factory=_vec3)
    vel: np.ndarray = field(default_factory=_vec3)
    acc: np.ndarray = field(default_factory=_vec3)
    yaw: float = 0.0
    yaw_rate: float = 0.0


@dataclass
class AttitudeThrust:
    """Attitude + collective-thrust setpoint. thrust_n: total thrust along body +z [N];
    q_d: desired attitude body->world; yaw_rate_ff [rad/s] optional feed-forward.
    acc_cmd: the law's desired acceleration (ENU, m/s^2, before limits), for logging/metrics."""
    thrust_n: float
    q_d: np.ndarray
    yaw_rate_ff: float = 0.0
    acc_cmd: np.ndarray = field(default_factory=_vec3)
    saturated: bool = False


@dataclass(frozen=True)
class VehicleLimits:
    """Physical limits every law honours the same way: max total thrust [N], min thrust [N]
    (PX4 MPC_THR_MIN scaled), tilt limit [rad] (MPC_TILTMAX_AIR); and what the laws may know of
    the nominal airframe: its mass and its drag per axis (linear [N/(m/s)], quadratic
    [N/(m/s)^2], against the air), which a law may use as a disturbance estimate."""
    mass_kg: float
    thrust_max_n: float
    thrust_min_n: float
    tilt_max_rad: float = np.deg2rad(45.0)
    drag_lin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drag_quad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def drag_acceleration(self, vel) -> np.ndarray:
        """The nominal drag's acceleration [m/s^2] at air-relative velocity vel (opposes it)."""
        v = np.asarray(vel, float)
        return -(np.asarray(self.drag_lin) * v + np.asarray(self.drag_quad) * np.abs(v) * v) \
            / self.mass_kg
