"""The ONE place where MAVLink's NED/FRD meets the project's ENU/FLU (both directions), and the
hover-thrust model that maps newtons to PX4's normalised thrust. Used by the gateway and by the
sim's MAVLink endpoint; every conversion goes through services.common.frames.

Hover-thrust model. PX4 takes SET_ATTITUDE_TARGET.thrust normalised 0..1 and feeds it to the
mixer; its position controller scales acceleration by MPC_THR_HOVER / g (PX4-FACTS). The gateway
therefore maps the controller's collective thrust F [N] linearly through the hover point:

    thrust_norm = clamp(F / (m g) * MPC_THR_HOVER, 0, 1)

with m the nominal mass and MPC_THR_HOVER read from the autopilot (PARAM_REQUEST_READ). It is
exact for a linear thrust curve (PX4 THR_MDL_FAC compensated ESCs; the sim's rotors, where
normalised 1 = T_max) with MPC_THR_HOVER = m g / T_max, which is what the sim's endpoint reports;
on a real vehicle PX4's hover-thrust estimator keeps MPC_THR_HOVER at the true hover point, so
F = m g still maps to hover even if T_max is not known.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.flight import GRAVITY
from services.common import frames
from services.shared.mavlink import px4


class HoverThrustModel:
    def __init__(self, mass_kg: float, thr_hover: float):
        if not (math.isfinite(mass_kg) and mass_kg > 0.0):
            raise ValueError(f"mass_kg must be a finite number > 0, got {mass_kg!r}")
        if not (math.isfinite(thr_hover) and 0.0 < thr_hover < 1.0):
            raise ValueError(f"MPC_THR_HOVER must be in (0, 1), got {thr_hover!r}")
        self.mass_kg, self.thr_hover = float(mass_kg), float(thr_hover)
        self._scale = self.thr_hover / (self.mass_kg * GRAVITY)

    def to_normalised(self, thrust_n: float) -> float:
        if not math.isfinite(thrust_n):
            raise ValueError(f"thrust must be finite, got {thrust_n!r}")
        return min(max(thrust_n * self._scale, 0.0), 1.0)

    def to_newtons(self, thrust_norm: float) -> float:
        return float(thrust_norm) / self._scale


# ---------------------------------------------------------------- state (autopilot -> project)

def position_to_enu(ned_xyz, home_ned=None) -> np.ndarray:
    """LOCAL_POSITION_NED position (EKF origin) -> ENU from home (HOME_POSITION x, y, z)."""
    p = np.asarray(ned_xyz, dtype=float)
    if home_ned is not None:
        p = p - np.asarray(home_ned, dtype=float)
    return frames.ned_to_enu(p)


def velocity_to_enu(ned_v) -> np.ndarray:
    return frames.ned_to_enu(ned_v)


def attitude_to_enu_flu(q_ned_frd) -> np.ndarray:
    """ATTITUDE_QUATERNION q (FRD body -> NED, [w, x, y, z]) -> FLU body -> ENU."""
    return frames.quat_ned_frd_to_enu_flu(q_ned_frd)


def rates_to_flu(rates_frd) -> np.ndarray:
    return frames.frd_to_flu(rates_frd)


def euler_ned_to_quat_enu(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ATTITUDE (roll, pitch, yaw of FRD in NED) -> FLU -> ENU quaternion."""
    return frames.quat_ned_frd_to_enu_flu(frames.euler_to_quat(roll, pitch, yaw))


# ---------------------------------------------------------------- state (sim -> MAVLink)

def state_to_ned(pos_enu, vel_enu, q_enu_flu, omega_flu, home_ned=(0.0, 0.0, 0.0)):
    """Project state -> (position NED relative to the EKF origin, velocity NED, q FRD->NED,
    body rates FRD). home_ned is the home point's position in that local frame."""
    pos = frames.enu_to_ned(pos_enu) + np.asarray(home_ned, dtype=float)
    return (pos, frames.enu_to_ned(vel_enu), frames.quat_enu_flu_to_ned_frd(q_enu_flu),
            frames.flu_to_frd(omega_flu))


# ---------------------------------------------------------------- setpoints

def attitude_setpoint_to_mavlink(q_d_enu, thrust_n: float, yaw_rate_ff: float,
                                 model: HoverThrustModel) -> tuple[list, float, float]:
    """Controller setpoint -> SET_ATTITUDE_TARGET (q FRD->NED, thrust 0..1, body yaw rate).
    The project's yaw-rate feed-forward is about world up; PX4's body_yaw_rate is about body
    down: the sign flips (exact when level, the feed-forward's use)."""
    q = frames.quat_enu_flu_to_ned_frd(q_d_enu)
    return [float(v) for v in q], model.to_normalised(thrust_n), -float(yaw_rate_ff)


def attitude_target_from_mavlink(q_ned_frd, thrust_norm: float, body_yaw_rate: float,
                                 thrust_max_n: float) -> tuple[np.ndarray, float, float]:
    """SET_ATTITUDE_TARGET -> (q FLU->ENU, thrust [N], yaw-rate ff about world up). PX4 feeds
    the normalised thrust to the mixer: newtons = thrust_norm * T_max of the airframe."""
    q = frames.quat_ned_frd_to_enu_flu(q_ned_frd)
    thr = min(max(float(thrust_norm), 0.0), 1.0)
    return q, thr * float(thrust_max_n), -float(body_yaw_rate)


def position_target_to_ned(pos_enu=None, vel_enu=None, acc_enu=None, yaw_enu=None,
                           yaw_rate_enu=None) -> tuple[int, list, list, list, float, float]:
    """ENU position/velocity/acceleration/yaw setpoint -> SET_POSITION_TARGET_LOCAL_NED fields
    (type_mask, xyz, v, a, yaw, yaw_rate); None parts are masked out."""
    mask = 0
    out = []
    for part, bits in ((pos_enu, px4.MASK_IGNORE_POS), (vel_enu, px4.MASK_IGNORE_VEL),
                       (acc_enu, px4.MASK_IGNORE_ACC)):
        if part is None:
            mask |= bits
            out.append([0.0, 0.0, 0.0])
        else:
            out.append([float(v) for v in frames.enu_to_ned(part)])
    yaw = 0.0
    if yaw_enu is None:
        mask |= px4.MASK_IGNORE_YAW
    else:
        yaw = frames.yaw_enu_to_ned(float(yaw_enu))
    yaw_rate = 0.0
    if yaw_rate_enu is None:
        mask |= px4.MASK_IGNORE_YAW_RATE
    else:
        yaw_rate = -float(yaw_rate_enu)
    return mask, out[0], out[1], out[2], yaw, yaw_rate


def position_target_from_ned(type_mask: int, xyz, v, a, yaw: float, yaw_rate: float) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED -> dict of ENU parts (None where masked or not finite)."""
    def part(vals, bits):
        if type_mask & bits:
            return None
        arr = np.asarray(vals, dtype=float)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            return None
        return frames.ned_to_enu(arr)
    out = {"pos": part(xyz, px4.MASK_IGNORE_POS), "vel": part(v, px4.MASK_IGNORE_VEL),
           "acc": part(a, px4.MASK_IGNORE_ACC), "yaw": None, "yaw_rate": None}
    if not (type_mask & px4.MASK_IGNORE_YAW) and math.isfinite(yaw):
        out["yaw"] = frames.yaw_ned_to_enu(float(yaw))
    if not (type_mask & px4.MASK_IGNORE_YAW_RATE) and math.isfinite(yaw_rate):
        out["yaw_rate"] = -float(yaw_rate)
    return out


# ---------------------------------------------------------------- geodesy

def enu_to_geodetic(pos_enu, home_lat: float, home_lon: float, home_alt: float):
    """ENU from home -> (lat deg, lon deg, alt m AMSL), WGS-84 (pymap3d)."""
    import pymap3d
    e, n, u = (float(v) for v in pos_enu)
    return pymap3d.enu2geodetic(e, n, u, home_lat, home_lon, home_alt)
