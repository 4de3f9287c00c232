"""The project's one frame convention, and the conversions to PX4's at the MAVLink boundary.

Convention (used everywhere inside the project):
- World frame: local ENU, metres, origin at the home point on the ground:
  x = east, y = north, z = up.
- Body frame: FLU: x = forward, y = left, z = up.
- Attitude: unit quaternion q = [w, x, y, z] rotating body vectors into the world frame
  (v_world = R(q) v_body). Euler angles are ZYX (yaw psi about z-up, then pitch theta about the
  new y, then roll phi about the new x); yaw 0 = facing east, positive counter-clockwise.
- Angular rates: body FLU, rad/s.

PX4 uses NED world / FRD body. Only `services/mavlink_gateway` and the sim's MAVLink endpoint
call the *_ned / *_frd helpers below.
"""
from __future__ import annotations

import math

import numpy as np

# ENU <-> NED is a swap of x/y and a sign flip of z; the matrix is its own inverse.
_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU <-> FRD flips y and z; also its own inverse.
_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v) -> np.ndarray:
    return _ENU_NED @ np.asarray(v, dtype=float)


ned_to_enu = enu_to_ned


def flu_to_frd(v) -> np.ndarray:
    return _FLU_FRD @ np.asarray(v, dtype=float)


frd_to_flu = flu_to_frd


def quat_normalize(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q)
    if n == 0.0 or not np.isfinite(n):
        raise ValueError(f"cannot normalize quaternion {q!r}")
    return q / n


def quat_multiply(a, b) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_conjugate(q) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]], dtype=float)


def quat_to_rotmat(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_quat(r) -> np.ndarray:
    r = np.asarray(r, dtype=float)
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX Euler angles (rad) -> quaternion [w, x, y, z]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_to_yaw(q) -> float:
    """Quaternion [w, x, y, z] -> the ZYX Euler yaw (heading, rad), quat_to_euler's third."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_to_euler(q) -> tuple[float, float, float]:
    """Quaternion [w, x, y, z] -> ZYX Euler (roll, pitch, yaw) in rad."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    return roll, pitch, quat_to_yaw(q)


# Rotation taking FRD-body/NED-world attitude to FLU-body/ENU-world attitude:
# R_enu_flu = C_enu_ned @ R_ned_frd @ C_frd_flu. As quaternions: C_enu_ned is the half turn
# about (x + y)/sqrt(2), C_frd_flu the half turn about x, so q_enu_flu = c (x) q (x) f with
# c = [0, s, s, 0] (s = 1/sqrt(2)) and f = [0, 1, 0, 0]; multiplied out by hand (these run for
# every MAVLink state and setpoint). Sign: w >= 0, as rotmat_to_quat gives.
_S = math.sqrt(0.5)


def _swap_frames(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0 or not math.isfinite(n):
        raise ValueError(f"cannot normalize quaternion {q!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    # (c (x) q) (x) f = -[s (w + z), s (x + y), s (x - y), s (w - z)]: the same rotation
    out = [_S * (w + z), _S * (x + y), _S * (x - y), _S * (w - z)]
    if out[0] < 0:
        out = [-v for v in out]
    return np.array(out)


def quat_ned_frd_to_enu_flu(q_ned) -> np.ndarray:
    return _swap_frames(q_ned)


def quat_enu_flu_to_ned_frd(q_enu) -> np.ndarray:
    return _swap_frames(q_enu)


def yaw_enu_to_ned(yaw_enu: float) -> float:
    """ENU yaw (from east, CCW) -> NED yaw / heading (from north, CW), wrapped to (-pi, pi]."""
    return wrap_pi(math.pi / 2 - yaw_enu)


yaw_ned_to_enu = yaw_enu_to_ned


def wrap_pi(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))
