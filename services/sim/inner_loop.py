"""A PX4-like inner loop: what PX4 does with an attitude + thrust setpoint (OFFBOARD
SET_ATTITUDE_TARGET), written from PX4's documented algorithms:

1. Attitude P control on quaternions (mc_att_control, AttitudeControl::update): the reduced
   attitude (tilt only: the shortest rotation taking the current body z axis to the desired
   one) is tracked first, and yaw is blended in with weight MC_YAW_WEIGHT (the yaw gain is
   divided by that weight so the small-angle yaw gain stays MC_YAW_P). The error quaternion
   qe = q^-1 * qd gives the rate setpoint 2 * sign(qe_w) * imag(qe) .* [P_roll, P_pitch, P_yaw],
   plus the yaw-rate feed-forward along body z of the world z axis, clipped to MC_*RATE_MAX.
2. Gyro filtering (sensors/vehicle_angular_velocity): the rate controller sees the gyro through
   a second-order Butterworth low-pass at IMU_GYRO_CUTOFF (math::LowPassFilter2p, direct form
   II, bilinear transform); its angular acceleration is the backward difference of that filtered
   rate through a first-order low-pass at IMU_DGYRO_CUTOFF (an AlphaFilter in the PX4 tree
   flown beside this sim: first order, although the parameter's text says Butterworth).
3. Body-rate PID (mc_rate_control, RateControl::update): torque = P e + I + FF - D * filtered
   angular acceleration (D on the measurement), integrator frozen while landed, not wound up
   in a direction the mixer reports saturated, gain cut for large errors
   (factor max(0, 1 - (e / 400 deg/s)^2)), clamped to MC_*R_INT_LIM.
4. Quad-X mixer with PX4's sequential desaturation, airmode off
   (ControlAllocationSequentialDesaturation::mixAirmodeDisabled): mix thrust + roll + pitch;
   desaturate by lowering thrust only, then by scaling back roll, then pitch; then add yaw,
   desaturate with yaw alone (allowing 15 % headroom above full output), and finally lower
   thrust only. Thrust, roll and pitch are kept; yaw authority is given up first.

Units: torques are PX4's normalised ones. PX4's allocator (ControlAllocationPseudoInverse,
normalised roll/pitch) scales the pseudo-inverse's roll and pitch columns so that their squared
norm is half the number of rotors they use: on a quad X each rotor gets +-1/sqrt(2) of a unit
roll or pitch torque; yaw's column is scaled to a largest entry of 1. Collective thrust is
normalised by the total maximum thrust; rotor commands u in [0, 1] map to thrust u * T_max per
rotor.

All functions here are scalar code compiled by numba (`services.sim._jit`); the physics kernel
in `dynamics.py` calls `inner_loop_update` at the rate-loop rate.
"""
from __future__ import annotations

import math

import numpy as np

from services.sim._jit import njit

# ---- mixer geometry: PX4 quad-X order in FLU body (1 FR CCW, 2 RL CCW, 3 FL CW, 4 RR CW) ----
_RP = 1.0 / math.sqrt(2.0)
MIX_ROLL = _RP * np.array([-1.0, 1.0, 1.0, -1.0])    # sign of rotor y (left +)
MIX_PITCH = _RP * np.array([-1.0, 1.0, -1.0, 1.0])   # minus sign of rotor x (nose down positive)
MIX_YAW = np.array([-1.0, -1.0, 1.0, 1.0])           # CCW rotors push the body clockwise (-z)

# ---- controller parameter vector (see pack_inner_params) ----
C_ATT_P = 0        # 3: roll, pitch, yaw P (yaw already divided by the yaw weight)
C_YAW_W = 3
C_RATE_MAX = 4     # 3 [rad/s]
C_RATE_P = 7       # 3
C_RATE_I = 10      # 3
C_RATE_D = 13      # 3
C_INT_LIM = 16
C_DGYRO_FC = 17    # [Hz]
C_YAW_HEAD = 18
C_GYRO_FC = 19     # [Hz], 0: no gyro low-pass
N_C = 20

# ---- inner-loop state, the first slots of the kernel's state vector S ----
S_INT = 0          # 3 rate integrators
S_GPREV = 3        # 3 previous filtered gyro sample
S_DGF = 6          # 3 filtered angular acceleration
S_SATP = 9         # 3 mixer saturated positive (1.0 / 0.0)
S_SATN = 12        # 3 saturated negative
S_U = 15           # 4 rotor commands [0, 1]
S_TAU = 19         # 3 torque setpoint (normalised)
S_RATESP = 22      # 3 rate setpoint [rad/s]
S_MIXSAT = 25      # mixer could not allocate the demand (1.0 / 0.0)
S_THR_ALLOC = 26   # allocated collective thrust (normalised)
S_GINIT = 27       # gyro history valid
S_GLP = 28         # 6 gyro low-pass delay elements (2 per axis)
N_S_INNER = 34


def pack_inner_params(cfg) -> np.ndarray:
    """InnerLoopConfig -> the numeric vector the compiled loop reads."""
    c = np.zeros(N_C)
    yaw_w = min(max(cfg.yaw_weight, 0.0), 1.0)
    yaw_p = cfg.yaw_p / yaw_w if yaw_w > 1e-4 else cfg.yaw_p  # PX4 setProportionalGain
    c[C_ATT_P:C_ATT_P + 3] = (cfg.roll_p, cfg.pitch_p, yaw_p)
    c[C_YAW_W] = yaw_w
    c[C_RATE_MAX:C_RATE_MAX + 3] = np.radians(
        [cfg.roll_rate_max_deg_s, cfg.pitch_rate_max_deg_s, cfg.yaw_rate_max_deg_s])
    c[C_RATE_P:C_RATE_P + 3] = (cfg.roll_rate_p, cfg.pitch_rate_p, cfg.yaw_rate_p)
    c[C_RATE_I:C_RATE_I + 3] = (cfg.roll_rate_i, cfg.pitch_rate_i, cfg.yaw_rate_i)
    c[C_RATE_D:C_RATE_D + 3] = (cfg.roll_rate_d, cfg.pitch_rate_d, cfg.yaw_rate_d)
    c[C_INT_LIM] = cfg.rate_int_lim
    c[C_DGYRO_FC] = cfg.dgyro_cutoff_hz
    c[C_YAW_HEAD] = cfg.yaw_headroom
    c[C_GYRO_FC] = cfg.gyro_cutoff_hz
    return c


@njit
def butterworth2(fs, fc):
    """PX4 LowPassFilter2p coefficients (b0, b1, b2, a1, a2) for sample rate fs and cutoff fc;
    b0 = 1 and the rest 0 (no filtering) when fc is 0 or not below fs / 2."""
    if fc <= 0.0 or fc >= 0.5 * fs:
        return 1.0, 0.0, 0.0, 0.0, 0.0
    ohm = math.tan(math.pi * fc / fs)
    k = 2.0 * math.cos(math.pi / 4.0) * ohm
    c = 1.0 + k + ohm * ohm
    b0 = ohm * ohm / c
    return b0, 2.0 * b0, b0, 2.0 * (ohm * ohm - 1.0) / c, (1.0 - k + ohm * ohm) / c


@njit
def quat_mul(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@njit
def attitude_rate_setpoint(qw, qx, qy, qz, dw, dx, dy, dz, yaw_rate_ff, C):
    """PX4 AttitudeControl::update: current q and desired qd (body->world) -> body rate
    setpoint (3-tuple) [rad/s]."""
    # body z axes in world (third column of R(q))
    ezx = 2.0 * (qx * qz + qw * qy)
    ezy = 2.0 * (qy * qz - qw * qx)
    ezz = 1.0 - 2.0 * (qx * qx + qy * qy)
    edx = 2.0 * (dx * dz + dw * dy)
    edy = 2.0 * (dy * dz - dw * dx)
    edz = 1.0 - 2.0 * (dx * dx + dy * dy)
    # shortest rotation taking e_z to e_z_d (PX4 Quaternion(src, dst))
    cx = ezy * edz - ezz * edy
    cy = ezz * edx - ezx * edz
    cz = ezx * edy - ezy * edx
    dot = ezx * edx + ezy * edy + ezz * edz
    rw = dot + math.sqrt((ezx * ezx + ezy * ezy + ezz * ezz) * (edx * edx + edy * edy + edz * edz))
    rn = math.sqrt(rw * rw + cx * cx + cy * cy + cz * cz)
    if rn < 1e-9 or abs(cx / rn) > 1.0 - 1e-5 or abs(cy / rn) > 1.0 - 1e-5:
        # thrust axes opposite: full attitude control (PX4's corner case)
        rw, rx, ry, rz = dw, dx, dy, dz
    else:
        rw, rx, ry, rz = quat_mul(rw / rn, cx / rn, cy / rn, cz / rn, qw, qx, qy, qz)
    # q_mix = qd_red^-1 * qd, canonical, then blend the yaw part with the yaw weight
    mw, mx, my, mz = quat_mul(rw, -rx, -ry, -rz, dw, dx, dy, dz)
    if mw < 0.0:
        mw, mz = -mw, -mz
    mw = min(max(mw, -1.0), 1.0)
    mz = min(max(mz, -1.0), 1.0)
    yw = C[C_YAW_W]
    bw = math.cos(yw * math.acos(mw))
    bz = math.sin(yw * math.asin(mz))
    tw, tx, ty, tz = quat_mul(rw, rx, ry, rz, bw, 0.0, 0.0, bz)
    # error qe = q^-1 * qd, rate setpoint = 2 * canonical imag .* P
    ew, ex, ey, ez = quat_mul(qw, -qx, -qy, -qz, tw, tx, ty, tz)
    if ew < 0.0:
        ex, ey, ez = -ex, -ey, -ez
    r0 = 2.0 * ex * C[C_ATT_P]
    r1 = 2.0 * ey * C[C_ATT_P + 1]
    r2 = 2.0 * ez * C[C_ATT_P + 2]
    # yaw-rate feed-forward: world z expressed in body = third row of R(q)
    r0 += yaw_rate_ff * 2.0 * (qx * qz - qw * qy)
    r1 += yaw_rate_ff * 2.0 * (qy * qz + qw * qx)
    r2 += yaw_rate_ff * (1.0 - 2.0 * (qx * qx + qy * qy))
    m0, m1, m2 = C[C_RATE_MAX], C[C_RATE_MAX + 1], C[C_RATE_MAX + 2]
    return (min(max(r0, -m0), m0), min(max(r1, -m1), m1), min(max(r2, -m2), m2))


@njit
def _desat_gain(v, u, umax):
    k_min = 0.0
    k_max = 0.0
    for i in range(4):
        if abs(v[i]) < 1e-7:
            continue
        if u[i] < 0.0:
            k = (0.0 - u[i]) / v[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
        if u[i] > umax:
            k = (umax - u[i]) / v[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
    return k_min + k_max


@njit
def _desaturate(u, v, umax, reduce_only):
    """PX4 desaturateActuators: move u along v to bring outputs into [0, umax] (two passes, the
    second by half the gain). reduce_only: only a negative move along v is allowed."""
    g = _desat_gain(v, u, umax)
    if reduce_only and g > 0.0:
        return
    for i in range(4):
        u[i] += g * v[i]
    g = _desat_gain(v, u, umax)
    if reduce_only and g > 0.0:
        return
    for i in range(4):
        u[i] += 0.5 * g * v[i]


@njit
def mix_quad_x(thrust, roll, pitch, yaw, yaw_headroom, u, unalloc):
    """Normalised (thrust, roll, pitch, yaw) -> rotor commands u[4] in [0, 1], PX4 sequential
    desaturation with airmode off. unalloc[4] receives demand - allocated (thrust, roll, pitch,
    yaw) after clipping."""
    ones = np.ones(4)
    for i in range(4):
        u[i] = thrust + roll * MIX_ROLL[i] + pitch * MIX_PITCH[i]
    _desaturate(u, ones, 1.0, True)
    _desaturate(u, MIX_ROLL, 1.0, False)
    _desaturate(u, MIX_PITCH, 1.0, False)
    for i in range(4):
        u[i] += yaw * MIX_YAW[i]
    _desaturate(u, MIX_YAW, 1.0 + yaw_headroom, False)
    _desaturate(u, ones, 1.0, True)
    t_a = 0.0
    r_a = 0.0
    p_a = 0.0
    y_a = 0.0
    for i in range(4):
        u[i] = min(max(u[i], 0.0), 1.0)
        t_a += u[i]
        r_a += MIX_ROLL[i] * u[i]
        p_a += MIX_PITCH[i] * u[i]
        y_a += MIX_YAW[i] * u[i]
    # allocated = the mixer's least-squares inverse (its columns are orthogonal)
    unalloc[0] = thrust - 0.25 * t_a
    unalloc[1] = roll - 0.5 * r_a
    unalloc[2] = pitch - 0.5 * p_a
    unalloc[3] = yaw - 0.25 * y_a


@njit
def inner_loop_update(S, C, qw, qx, qy, qz, g0, g1, g2, sp, dt, landed):
    """One rate-loop tick: measured attitude q and gyro g, setpoint sp = [qd(4), thrust_norm,
    yaw_rate_ff] -> rotor commands in S[S_U:S_U+4]. S holds the integrators and filters."""
    r0, r1, r2 = attitude_rate_setpoint(qw, qx, qy, qz, sp[0], sp[1], sp[2], sp[3], sp[5], C)
    S[S_RATESP] = r0
    S[S_RATESP + 1] = r1
    S[S_RATESP + 2] = r2
    # gyro low-pass (IMU_GYRO_CUTOFF), direct form II; reset to the first sample as PX4 does
    b0, b1, b2, a1, a2 = butterworth2(1.0 / dt, C[C_GYRO_FC])
    graw = (g0, g1, g2)
    gs = np.empty(3)
    if S[S_GINIT] < 0.5:
        for i in range(3):
            d = graw[i] / (1.0 + a1 + a2)
            S[S_GLP + 2 * i] = d
            S[S_GLP + 2 * i + 1] = d
    for i in range(3):
        d1 = S[S_GLP + 2 * i]
        d2 = S[S_GLP + 2 * i + 1]
        d0 = graw[i] - d1 * a1 - d2 * a2
        gs[i] = d0 * b0 + d1 * b1 + d2 * b2
        S[S_GLP + 2 * i + 1] = d1
        S[S_GLP + 2 * i] = d0
    # D term on the filtered derivative of the filtered rate (IMU_DGYRO_CUTOFF low-pass)
    alpha = dt / (dt + 1.0 / (2.0 * math.pi * C[C_DGYRO_FC]))
    rs = (r0, r1, r2)
    if S[S_GINIT] < 0.5:
        for i in range(3):
            S[S_GPREV + i] = gs[i]
        S[S_GINIT] = 1.0
    tau = np.empty(3)
    for i in range(3):
        acc = (gs[i] - S[S_GPREV + i]) / dt
        S[S_DGF + i] += alpha * (acc - S[S_DGF + i])
        S[S_GPREV + i] = gs[i]
        err = rs[i] - gs[i]
        tau[i] = C[C_RATE_P + i] * err + S[S_INT + i] - C[C_RATE_D + i] * S[S_DGF + i]
        if not landed:
            e = err
            if S[S_SATP + i] > 0.5:
                e = min(e, 0.0)
            if S[S_SATN + i] > 0.5:
                e = max(e, 0.0)
            f = e / math.radians(400.0)
            f = max(0.0, 1.0 - f * f)
            lim = C[C_INT_LIM]
            S[S_INT + i] = min(max(S[S_INT + i] + f * C[C_RATE_I + i] * e * dt, -lim), lim)
        S[S_TAU + i] = tau[i]
    u = np.empty(4)
    un = np.empty(4)
    thrust = min(max(sp[4], 0.0), 1.0)
    mix_quad_x(thrust, tau[0], tau[1], tau[2], C[C_YAW_HEAD], u, un)
    sat = 0.0
    for i in range(4):
        S[S_U + i] = u[i]
        if abs(un[i]) > 1e-4:
            sat = 1.0
    for i in range(3):
        S[S_SATP + i] = 1.0 if un[i + 1] > 1e-4 else 0.0
        S[S_SATN + i] = 1.0 if un[i + 1] < -1e-4 else 0.0
    S[S_MIXSAT] = sat
    S[S_THR_ALLOC] = thrust - un[0]


def mix(thrust: float, roll: float, pitch: float, yaw: float, yaw_headroom: float = 0.15
        ) -> tuple[np.ndarray, np.ndarray]:
    """Python entry to the mixer: returns (u[4], unallocated [thrust, roll, pitch, yaw])."""
    for name, v in (("thrust", thrust), ("roll", roll), ("pitch", pitch), ("yaw", yaw)):
        if not math.isfinite(v):
            raise ValueError(f"mixer {name} must be finite, got {v!r}")
    u = np.empty(4)
    un = np.empty(4)
    mix_quad_x(float(thrust), float(roll), float(pitch), float(yaw), float(yaw_headroom), u, un)
    return u, un
