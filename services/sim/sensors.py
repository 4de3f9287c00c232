"""The paper's sensors and a small estimator that fuses them (Section 4: "position (x, y) is
tracked using an M8N GPS module, altitude (z) with a Benewake TF02-Pro lidar, and attitude
through the Pixhawk's IMU").

- GPS (u-blox M8N-like): position fixes for x, y at gps_rate_hz, each `gps_latency_s` old when
  it arrives; error = Gauss-Markov drift (stationary sigma gps_walk_m, correlation time
  gps_walk_tau_s: the slow wander of a GNSS fix) + white noise; Doppler velocity with white noise.
- Lidar (TF02-Pro-like): range along body -z to flat ground at lidar_rate_hz,
  sigma = lidar_white_m + lidar_white_frac * range, valid only in [range_min, range_max].
- IMU: gyro = true rate + per-run bias + white noise (sampled by the rate loop inside the
  physics kernel), accelerometer = true specific force (incl. rotor-imbalance vibration) + bias
  + white noise. The attitude estimate is the true attitude times a slowly varying error
  rotation (Gauss-Markov, sigma att_err_tilt_deg / att_err_yaw_deg): a model of EKF2's output,
  not an attitude filter of its own.
- Estimator: per world axis a 2-state (position, velocity) Kalman filter predicted with the
  IMU's world-frame acceleration, corrected by the delayed GPS fixes (innovation formed against
  the estimate at the fix's time of validity, as EKF2 does with its delayed-horizon buffer) for
  x, y and by the tilt-compensated lidar height for z.
"""
from __future__ import annotations

import collections
import math

import numpy as np

from services.common.flight import GRAVITY
from services.sim._jit import njit
from services.sim.config import SensorNoiseConfig


class NoiseBank:
    """Standard normals drawn in big blocks from one Generator, handed out as views: far less
    per-call overhead than drawing a few numbers at a time."""

    def __init__(self, rng: np.random.Generator, block: int = 1 << 15):
        self._rng = rng
        self._block = block
        self._buf = rng.standard_normal((block, 3))
        self._i = 0

    def take3(self, n: int) -> np.ndarray:
        if n > self._block:
            return self._rng.standard_normal((n, 3))
        if self._i + n > self._block:
            self._buf = self._rng.standard_normal((self._block, 3))
            self._i = 0
        out = self._buf[self._i:self._i + n]
        self._i += n
        return out


# Per-axis (position, velocity) Kalman filters, one row per world axis:
# [p, v, P00, P01, P11]. Compiled: the estimator runs at 100 Hz inside lockstep benches.
KF_P, KF_V, KF_P00, KF_P01, KF_P11 = 0, 1, 2, 3, 4


@njit
def kf_predict_imu(kf, f, qm, dt, qpsd, g):
    """Predict all three axes with the IMU: world acceleration = R(qm) f - g e_z."""
    qw, qx, qy, qz = qm[0], qm[1], qm[2], qm[3]
    a0 = (1 - 2 * (qy * qy + qz * qz)) * f[0] + 2 * (qx * qy - qw * qz) * f[1] \
        + 2 * (qx * qz + qw * qy) * f[2]
    a1 = 2 * (qx * qy + qw * qz) * f[0] + (1 - 2 * (qx * qx + qz * qz)) * f[1] \
        + 2 * (qy * qz - qw * qx) * f[2]
    a2 = 2 * (qx * qz - qw * qy) * f[0] + 2 * (qy * qz + qw * qx) * f[1] \
        + (1 - 2 * (qx * qx + qy * qy)) * f[2] - g
    acc = (a0, a1, a2)
    for i in range(3):
        a = acc[i]
        kf[i, 0] += kf[i, 1] * dt + 0.5 * a * dt * dt
        kf[i, 1] += a * dt
        p00, p01, p11 = kf[i, 2], kf[i, 3], kf[i, 4]
        kf[i, 2] = p00 + 2 * dt * p01 + dt * dt * p11 + qpsd * dt ** 3 / 3.0
        kf[i, 3] = p01 + dt * p11 + qpsd * dt * dt / 2.0
        kf[i, 4] = p11 + qpsd * dt


@njit
def kf_update(kf, i, vel, innov, r):
    """Scalar measurement of axis i's position (vel=False) or velocity (vel=True)."""
    p00, p01, p11 = kf[i, 2], kf[i, 3], kf[i, 4]
    if vel:
        s = p11 + r
        k0, k1 = p01 / s, p11 / s
        kf[i, 2], kf[i, 3], kf[i, 4] = p00 - k0 * p01, (1 - k1) * p01, (1 - k1) * p11
    else:
        s = p00 + r
        k0, k1 = p00 / s, p01 / s
        kf[i, 2], kf[i, 3], kf[i, 4] = (1 - k0) * p00, (1 - k0) * p01, p11 - k1 * p01
    kf[i, 0] += k0 * innov
    kf[i, 1] += k1 * innov


@njit
def att_error_step(att_err, sig, a, n, q_err):
    """Gauss-Markov step of the attitude-estimate error angles, and its quaternion."""
    b = math.sqrt(1.0 - a * a)
    for i in range(3):
        att_err[i] = a * att_err[i] + b * sig[i] * n[i]
    rx, ry, rz = att_err[0], att_err[1], att_err[2]
    q_err[0] = math.sqrt(max(0.0, 1.0 - 0.25 * (rx * rx + ry * ry + rz * rz)))
    q_err[1] = 0.5 * rx
    q_err[2] = 0.5 * ry
    q_err[3] = 0.5 * rz


@njit
def lidar_fix(kf, z_true, qt, qm, n, mount, white, frac, rmin, rmax):
    """One lidar sample: range along body -z to flat ground, noisy; if in range, a height fix
    of the filter (tilt-compensated with the estimated attitude). Returns the range or -1."""
    cos_t = max(0.2, 1.0 - 2.0 * (qt[1] * qt[1] + qt[2] * qt[2]))
    rng = (max(z_true, 0.0) + mount) / cos_t
    sig = white + frac * rng
    rng += sig * n
    if rng < rmin or rng > rmax:
        return -1.0
    cos_m = max(0.2, 1.0 - 2.0 * (qm[1] * qm[1] + qm[2] * qm[2]))
    z = rng * cos_m - mount
    kf_update(kf, 2, False, z - kf[2, 0], sig * sig)
    return rng


class SensorSuite:
    """Sensor error states + the estimator. Python-side, updated every env step (10 ms)."""

    def __init__(self, cfg: SensorNoiseConfig, seed: np.random.SeedSequence, env_dt: float):
        self.cfg = cfg
        self.env_dt = env_dt
        imu_ss, gps_ss, lidar_ss, att_ss = seed.spawn(4)
        self._imu_rng = np.random.default_rng(imu_ss)
        self._gps_rng = np.random.default_rng(gps_ss)
        self._lidar_rng = np.random.default_rng(lidar_ss)
        self._att_rng = np.random.default_rng(att_ss)
        self.gyro_noise_bank = NoiseBank(np.random.default_rng(imu_ss.spawn(1)[0]))
        self._accel_bank = NoiseBank(self._imu_rng)
        self._att_bank = NoiseBank(self._att_rng)
        self._lidar_bank = NoiseBank(self._lidar_rng)
        self.gyro_bias = self._imu_rng.normal(0.0, cfg.gyro_bias_rad_s, 3)
        self.accel_bias = self._imu_rng.normal(0.0, cfg.accel_bias_m_s2, 3)
        self._att_sig = np.radians([cfg.att_err_tilt_deg, cfg.att_err_tilt_deg, cfg.att_err_yaw_deg])
        self.att_err = self._att_rng.standard_normal(3) * self._att_sig
        self.q_err = np.array([1.0, 0.0, 0.0, 0.0])
        self._set_qerr()
        self.gps_drift = self._gps_rng.standard_normal(2) * cfg.gps_walk_m
        self._next_gps_t = 0.0
        self._next_lidar_t = 0.0
        self._gps_queue: collections.deque = collections.deque()
        self._hist: collections.deque = collections.deque(maxlen=max(4, int(2.0 / env_dt)))
        self.kf = None
        self.last_gps = None   # (t_valid, x, y)
        self.last_lidar = None  # (t, range)
        self.accel_meas = np.zeros(3)

    def _set_qerr(self):
        rx, ry, rz = self.att_err
        w = math.sqrt(max(0.0, 1.0 - 0.25 * (rx * rx + ry * ry + rz * rz)))
        self.q_err[:] = (w, 0.5 * rx, 0.5 * ry, 0.5 * rz)

    def init_estimate(self, pos, vel):
        self.kf = np.zeros((3, 5))
        self.kf[:, KF_P] = pos
        self.kf[:, KF_V] = vel
        self.kf[:, KF_P00] = (0.25, 0.25, 0.0025)
        self.kf[:, KF_P11] = 0.01
        self._hist.clear()
        self._gps_queue.clear()

    def gyro_noise(self, n: int) -> np.ndarray:
        return self.gyro_noise_bank.take3(n) * self.cfg.gyro_white_rad_s

    def env_tick(self, dt: float):
        """Advance the attitude-estimate error (before the physics of this env step)."""
        a = math.exp(-dt / self.cfg.att_err_tau_s)
        att_error_step(self.att_err, self._att_sig, a, self._att_bank.take3(1)[0], self.q_err)

    def estimate(self, t: float, pos, vel, q_true, q_meas, f_body_mean: np.ndarray,
                 n_samples: int, dt: float):
        """One estimator step at time t (end of an env step) given the truth for the sensor
        models, the estimated attitude, and the mean body specific force over the step."""
        cfg = self.cfg
        noise = self._accel_bank.take3(1)[0] * (cfg.accel_white_m_s2 / math.sqrt(max(n_samples, 1)))
        f = self.accel_meas
        f[:] = f_body_mean + self.accel_bias + noise
        kf = self.kf
        kf_predict_imu(kf, f, q_meas, dt, cfg.est_accel_psd, GRAVITY)
        # --- GPS: generate fixes at their time of validity, deliver them after the latency
        while t >= self._next_gps_t:
            tv = self._next_gps_t
            gdt = 1.0 / cfg.gps_rate_hz
            a = math.exp(-gdt / cfg.gps_walk_tau_s)
            n = self._gps_rng.standard_normal(6)
            self.gps_drift = a * self.gps_drift + cfg.gps_walk_m * math.sqrt(1 - a * a) * n[:2]
            # truth at tv: pos now minus the motion since (tv is within one env step of t)
            back = t - tv
            px = float(pos[0]) - float(vel[0]) * back + self.gps_drift[0] + cfg.gps_white_m * n[2]
            py = float(pos[1]) - float(vel[1]) * back + self.gps_drift[1] + cfg.gps_white_m * n[3]
            vx = float(vel[0]) + cfg.gps_vel_white_m_s * n[4]
            vy = float(vel[1]) + cfg.gps_vel_white_m_s * n[5]
            self._gps_queue.append((tv + cfg.gps_latency_s, tv, px, py, vx, vy))
            self._next_gps_t += gdt
        self._hist.append((t, kf[0, 0], kf[1, 0], kf[0, 1], kf[1, 1]))
        while self._gps_queue and self._gps_queue[0][0] <= t + 1e-9:
            _, tv, px, py, vx, vy = self._gps_queue.popleft()
            h = self._lookup(tv)
            r_p = cfg.gps_white_m ** 2 + 1e-4
            r_v = cfg.gps_vel_white_m_s ** 2 + 1e-4
            kf_update(kf, 0, False, px - h[1], r_p)
            kf_update(kf, 1, False, py - h[2], r_p)
            kf_update(kf, 0, True, vx - h[3], r_v)
            kf_update(kf, 1, True, vy - h[4], r_v)
            self.last_gps = (tv, px, py)
        # --- lidar: range along body -z to the ground, tilt-compensated
        if t >= self._next_lidar_t:
            self._next_lidar_t += 1.0 / cfg.lidar_rate_hz
            if self._next_lidar_t < t:
                self._next_lidar_t = t + 1.0 / cfg.lidar_rate_hz
            r = lidar_fix(kf, float(pos[2]), q_true, q_meas, self._lidar_bank.take3(1)[0, 0],
                          cfg.lidar_mount_height_m, cfg.lidar_white_m, cfg.lidar_white_frac,
                          cfg.lidar_range_min_m, cfg.lidar_range_max_m)
            if r >= 0.0:
                rng = r
                self.last_lidar = (t, rng)

    def _lookup(self, tv: float):
        """Estimate stored closest to (and not after) time tv."""
        best = self._hist[0]
        for h in self._hist:
            if h[0] <= tv + 1e-9:
                best = h
            else:
                break
        return best

    @property
    def pos(self) -> np.ndarray:
        return self.kf[:, KF_P].copy()

    @property
    def vel(self) -> np.ndarray:
        return self.kf[:, KF_V].copy()
