"""6-DOF quadrotor rigid-body dynamics: RK4, quaternion attitude, first-order rotor lag,
rotor-speed limits, linear + quadratic drag on the air-relative velocity, rotor-imbalance
vibration, ground contact. Frames: ENU world, FLU body, q = [w, x, y, z] body->world
(services.common.frames).

State x (17): pos[0:3], vel[3:6], q[6:10], omega[10:13] (body), rotor speeds w[13:17].

    m dv/dt  = R(q) F_b + F_drag(v - wind) - m g e_z
    F_b      = (0, 0, sum k_f w_i^2) + sum_i F_imb,i          (body)
    I dw/dt  = tau_rotors + tau_imb - k_dw omega - omega x (I omega)
    dq/dt    = 1/2 q (x) (0, omega)
    dw_i/dt  = (w_cmd,i - w_i) / tau_motor,  w_cmd in [w_min, w_max]

tau_rotors follows PX4 SIH's quad-X: roll = a (-T1 + T2 + T3 - T4), pitch = a (-T1 + T2 - T3 + T4)
(FLU: positive pitch = nose down), yaw = -Q1 - Q2 + Q3 + Q4 (rotors 1, 2 spin CCW).
The paper's translational model (eq. 2-5) is the special case of no rotor dynamics and drag
k_x, k_y, k_z on the ground velocity.

The inner loop (services.sim.inner_loop) runs inside the same compiled kernel every
`rate_div` physics steps, so a whole control period is one call from Python.

Ground contact: flat ground at z = 0 (z is the height of the skids' bottom: the model puts the
centre of mass there). A step that ends below the ground is projected back onto it; a vehicle
whose rotors cannot lift it (vertical non-gravity acceleration <= g) rests: velocity and body
rates zeroed, attitude levelled keeping yaw. Landing is therefore perfectly inelastic (no bounce)
and the touchdown speed is recorded.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.flight import GRAVITY
from services.sim._jit import njit
from services.shared.airframes import Airframe
from services.sim.inner_loop import MIX_YAW, N_S_INNER, S_U, inner_loop_update

# ---- physical parameter vector ----
P_MASS = 0
P_I = 1          # 3
P_KF = 4
P_KM = 5
P_ARM = 6        # roll/pitch moment arm
P_H = 7          # rotor plane height above CoM
P_WMAX = 8
P_WMIN = 9
P_TAU = 10
P_KL = 11        # 3 linear drag
P_KQ = 14        # 3 quadratic drag
P_KDW = 17
P_G = 18
P_IMB = 19       # rotor-imbalance force amplitude at w_max [N]
N_P = 20

# ---- kernel state vector: inner-loop slots first, then these ----
S_PHASE = N_S_INNER        # 4 rotor angles (vibration phase)
S_ONGROUND = S_PHASE + 4
S_TOUCHDOWN = S_ONGROUND + 1  # speed of the last touchdown [m/s]
S_TDNEW = S_TOUCHDOWN + 1     # a touchdown happened since Python last cleared it
S_TICK = S_TDNEW + 1          # physics steps since the last rate-loop tick
S_FSUM = S_TICK + 1           # 3 sum of body specific force over the steps since last read
S_NF = S_FSUM + 3
S_GYRO = S_NF + 1             # 3 last gyro sample the rate loop used
S_FINST = S_GYRO + 3          # 3 specific force at the last step (body)
N_S = S_FINST + 3

N_X = 17
_SPIN = -MIX_YAW  # +1: rotor turns CCW seen from above (positive about body z)


def pack_params(af: Airframe, imbalance_force_n: float = 0.0) -> np.ndarray:
    p = np.zeros(N_P)
    p[P_MASS] = af.mass_kg
    p[P_I:P_I + 3] = (af.ixx, af.iyy, af.izz)
    p[P_KF] = af.k_thrust
    p[P_KM] = af.k_torque
    p[P_ARM] = af.moment_arm_m
    p[P_H] = af.rotor_height_m
    p[P_WMAX] = af.rotor_speed_max_rad_s
    p[P_WMIN] = af.rotor_speed_min_rad_s
    p[P_TAU] = af.motor_tau_s
    p[P_KL:P_KL + 3] = af.drag_lin
    p[P_KQ:P_KQ + 3] = af.drag_quad
    p[P_KDW] = af.ang_damping
    p[P_G] = GRAVITY
    p[P_IMB] = imbalance_force_n
    return p


@njit
def deriv(x, wcmd, wind, P, phase, c, out):
    """dx/dt into out[0:17]; out[17:20] = world non-gravity acceleration (for the IMU).
    c: time offset inside the step, for the vibration phase."""
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    p_, q_, r_ = x[10], x[11], x[12]
    kf = P[P_KF]
    km = P[P_KM]
    a = P[P_ARM]
    h = P[P_H]
    wmax = P[P_WMAX]
    imb = P[P_IMB]
    t_sum = 0.0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    fbx = 0.0
    fby = 0.0
    T = np.empty(4)
    for i in range(4):
        wi = x[13 + i]
        T[i] = kf * wi * wi
        t_sum += T[i]
        if imb > 0.0:
            # imbalance: in-plane force rotating with the rotor, amplitude ~ w^2
            f = imb * (wi / wmax) ** 2
            ang = phase[i] + _SPIN[i] * wi * c
            fx = f * math.cos(ang)
            fy = f * math.sin(ang)
            fbx += fx
            fby += fy
            # lever of the rotor hub r = (xr, yr, h):  r x F with F = (fx, fy, 0)
            xr = a if (i == 0 or i == 2) else -a
            yr = a if (i == 1 or i == 2) else -a
            tx += -h * fy
            ty += h * fx
            tz += xr * fy - yr * fx
        tz += -_SPIN[i] * km * wi * wi
    tx += a * (-T[0] + T[1] + T[2] - T[3])
    ty += a * (-T[0] + T[1] - T[2] + T[3])
    ixx, iyy, izz = P[P_I], P[P_I + 1], P[P_I + 2]
    kdw = P[P_KDW]
    # Euler's equations, diagonal inertia
    out[10] = (tx - kdw * p_ - (izz - iyy) * q_ * r_) / ixx
    out[11] = (ty - kdw * q_ - (ixx - izz) * r_ * p_) / iyy
    out[12] = (tz - kdw * r_ - (iyy - ixx) * p_ * q_) / izz
    # rotation matrix body->world
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    m = P[P_MASS]
    ax = r00 * fbx + r01 * fby + r02 * t_sum
    ay = r10 * fbx + r11 * fby + r12 * t_sum
    az = r20 * fbx + r21 * fby + r22 * t_sum
    vax = x[3] - wind[0]
    vay = x[4] - wind[1]
    vaz = x[5] - wind[2]
    ax -= P[P_KL] * vax + P[P_KQ] * abs(vax) * vax
    ay -= P[P_KL + 1] * vay + P[P_KQ + 1] * abs(vay) * vay
    az -= P[P_KL + 2] * vaz + P[P_KQ + 2] * abs(vaz) * vaz
    ax /= m
    ay /= m
    az /= m
    out[17] = ax
    out[18] = ay
    out[19] = az
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    out[3] = ax
    out[4] = ay
    out[5] = az - P[P_G]
    out[6] = 0.5 * (-qx * p_ - qy * q_ - qz * r_)
    out[7] = 0.5 * (qw * p_ + qy * r_ - qz * q_)
    out[8] = 0.5 * (qw * q_ - qx * r_ + qz * p_)
    out[9] = 0.5 * (qw * r_ + qx * q_ - qy * p_)
    tau = P[P_TAU]
    for i in range(4):
        out[13 + i] = (wcmd[i] - x[13 + i]) / tau


@njit
def advance(x, S, P, C, sp, wind, gbias, qerr, gnoise, n_sub, dt, rate_div):
    """Integrate n_sub physics steps of dt holding the attitude/thrust setpoint sp
    = [qd_w, qd_x, qd_y, qd_z, thrust_norm, yaw_rate_ff]. The inner loop runs every rate_div
    steps on the measured attitude q (x) qerr and gyro omega + gbias + gnoise[step]."""
    k1 = np.empty(20)
    k2 = np.empty(20)
    k3 = np.empty(20)
    k4 = np.empty(20)
    xt = np.empty(N_X)
    wcmd = np.empty(4)
    ph = np.empty(4)
    w_before = np.empty(4)
    q_before = np.empty(4)
    wmax = P[P_WMAX]
    wmin = P[P_WMIN]
    g = P[P_G]
    for step in range(n_sub):
        if S[S_TICK] < 0.5:
            qw, qx, qy, qz = x[6], x[7], x[8], x[9]
            ew, ex, ey, ez = qerr[0], qerr[1], qerr[2], qerr[3]
            mw = qw * ew - qx * ex - qy * ey - qz * ez
            mx = qw * ex + qx * ew + qy * ez - qz * ey
            my = qw * ey - qx * ez + qy * ew + qz * ex
            mz = qw * ez + qx * ey - qy * ex + qz * ew
            g0 = x[10] + gbias[0] + gnoise[step, 0]
            g1 = x[11] + gbias[1] + gnoise[step, 1]
            g2 = x[12] + gbias[2] + gnoise[step, 2]
            S[S_GYRO] = g0
            S[S_GYRO + 1] = g1
            S[S_GYRO + 2] = g2
            inner_loop_update(S, C, mw, mx, my, mz, g0, g1, g2, sp, dt * rate_div,
                              S[S_ONGROUND] > 0.5)
        S[S_TICK] += 1.0
        if S[S_TICK] >= rate_div - 0.5:
            S[S_TICK] = 0.0
        for i in range(4):
            wcmd[i] = max(math.sqrt(max(S[S_U + i], 0.0)) * wmax, wmin)
            ph[i] = S[S_PHASE + i]
        # RK4
        deriv(x, wcmd, wind, P, ph, 0.0, k1)
        for j in range(N_X):
            xt[j] = x[j] + 0.5 * dt * k1[j]
        deriv(xt, wcmd, wind, P, ph, 0.5 * dt, k2)
        for j in range(N_X):
            xt[j] = x[j] + 0.5 * dt * k2[j]
        deriv(xt, wcmd, wind, P, ph, 0.5 * dt, k3)
        for j in range(N_X):
            xt[j] = x[j] + dt * k3[j]
        deriv(xt, wcmd, wind, P, ph, dt, k4)
        for i in range(4):
            w_before[i] = x[13 + i]
        for j in range(4):
            q_before[j] = x[6 + j]
        for j in range(N_X):
            x[j] += dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        for i in range(4):
            x[13 + i] = min(max(x[13 + i], wmin), wmax)
            a = S[S_PHASE + i] + _SPIN[i] * 0.5 * (w_before[i] + x[13 + i]) * dt
            if a > 2.0 * math.pi:
                a -= 2.0 * math.pi
            elif a < -2.0 * math.pi:
                a += 2.0 * math.pi
            S[S_PHASE + i] = a
        n = math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
        for j in range(6, 10):
            x[j] /= n
        # non-gravity acceleration (world), for the IMU: mean of the RK4 stages
        fwx = (k1[17] + 2.0 * k2[17] + 2.0 * k3[17] + k4[17]) / 6.0
        fwy = (k1[18] + 2.0 * k2[18] + 2.0 * k3[18] + k4[18]) / 6.0
        fwz = (k1[19] + 2.0 * k2[19] + 2.0 * k3[19] + k4[19]) / 6.0
        # ground contact
        if x[2] <= 0.0:
            x[2] = 0.0
            if x[5] < 0.0:
                if S[S_ONGROUND] < 0.5:
                    S[S_TOUCHDOWN] = -x[5]
                    S[S_TDNEW] = 1.0
                x[5] = 0.0
            if k1[19] <= g:  # rotors cannot lift it: it rests on the skids
                for j in range(3, 6):
                    x[j] = 0.0
                for j in range(10, 13):
                    x[j] = 0.0
                if S[S_ONGROUND] > 0.5:  # was resting already: friction holds the heading
                    for j in range(4):
                        x[6 + j] = q_before[j]
                else:  # touchdown: the skids level it, keeping the heading
                    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
                    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                    x[6] = math.cos(0.5 * yaw)
                    x[7] = 0.0
                    x[8] = 0.0
                    x[9] = math.sin(0.5 * yaw)
                S[S_ONGROUND] = 1.0
                fwx = 0.0
                fwy = 0.0
                fwz = g  # the ground's reaction
            else:
                S[S_ONGROUND] = 0.0
        else:
            S[S_ONGROUND] = 0.0
        # specific force in body = R^T f_world
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        bx = (1.0 - 2.0 * (qy * qy + qz * qz)) * fwx + 2.0 * (qx * qy + qw * qz) * fwy \
            + 2.0 * (qx * qz - qw * qy) * fwz
        by = 2.0 * (qx * qy - qw * qz) * fwx + (1.0 - 2.0 * (qx * qx + qz * qz)) * fwy \
            + 2.0 * (qy * qz + qw * qx) * fwz
        bz = 2.0 * (qx * qz + qw * qy) * fwx + 2.0 * (qy * qz - qw * qx) * fwy \
            + (1.0 - 2.0 * (qx * qx + qy * qy)) * fwz
        S[S_FINST] = bx
        S[S_FINST + 1] = by
        S[S_FINST + 2] = bz
        S[S_FSUM] += bx
        S[S_FSUM + 1] += by
        S[S_FSUM + 2] += bz
        S[S_NF] += 1.0


def new_state() -> tuple[np.ndarray, np.ndarray]:
    """A fresh (x, S): level at the origin, rotors stopped."""
    x = np.zeros(N_X)
    x[6] = 1.0
    return x, np.zeros(N_S)
