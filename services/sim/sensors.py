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


class _AxisKF:
    """Constant-acceleration-input Kalman filter for one axis: state (p, v)."""
    __slots__ = ("p", "v", "P00", "P01", "P11")

    def __init__(self, p: float, v: float, sp: float, sv: float):
        self.p, self.v = p, v
        self.P00, self.P01, self.P11 = sp * sp, 0.0, sv * sv

    def predict(self, a: float, dt: float, q: float):
        self.p += self.v * dt + 0.5 * a * dt * dt
        self.v += a * dt
        P00, P01, P11 = self.P00, self.P01, self.P11
        self.P00 = P00 + 2 * dt * P01 + dt * dt * P11 + q * dt ** 3 / 3.0
        self.P01 = P01 + dt * P11 + q * dt * dt / 2.0
        self.P11 = P11 + q * dt

    def update_pos(self, innov: float, r: float):
        s = self.P00 + r
        k0, k1 = self.P00 / s, self.P01 / s
        self.p += k0 * innov
        self.v += k1 * innov
        P00, P01, P11 = self.P00, self.P01, self.P11
        self.P00, self.P01, self.P11 = (1 - k0) * P00, (1 - k0) * P01, P11 - k1 * P01

    def update_vel(self, innov: float, r: float):
        s = self.P11 + r
        k0, k1 = self.P01 / s, self.P11 / s
        self.p += k0 * innov
        self.v += k1 * innov
        P00, P01, P11 = self.P00, self.P01, self.P11
        self.P00, self.P01, self.P11 = P00 - k0 * P01, (1 - k1) * P01, (1 - k1) * P11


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
        self.kf = [_AxisKF(float(pos[i]), float(vel[i]), 0.5 if i < 2 else 0.05, 0.1)
                   for i in range(3)]
        self._hist.clear()
        self._gps_queue.clear()

    def gyro_noise(self, n: int) -> np.ndarray:
        return self.gyro_noise_bank.take3(n) * self.cfg.gyro_white_rad_s

    def env_tick(self, dt: float):
        """Advance the attitude-estimate error (before the physics of this env step)."""
        a = math.exp(-dt / self.cfg.att_err_tau_s)
        b = math.sqrt(1.0 - a * a)
        n = self._att_rng.standard_normal(3)
        self.att_err = a * self.att_err + b * self._att_sig * n
        self._set_qerr()

    def estimate(self, t: float, pos, vel, q_true, q_meas, f_body_mean: np.ndarray,
                 n_samples: int, dt: float):
        """One estimator step at time t (end of an env step) given the truth for the sensor
        models, the estimated attitude, and the mean body specific force over the step."""
        cfg = self.cfg
        noise = self._imu_rng.standard_normal(3) * (cfg.accel_white_m_s2 / math.sqrt(max(n_samples, 1)))
        f = f_body_mean + self.accel_bias + noise
        self.accel_meas[:] = f
        qw, qx, qy, qz = q_meas
        r00 = 1 - 2 * (qy * qy + qz * qz); r01 = 2 * (qx * qy - qw * qz); r02 = 2 * (qx * qz + qw * qy)
        r10 = 2 * (qx * qy + qw * qz); r11 = 1 - 2 * (qx * qx + qz * qz); r12 = 2 * (qy * qz - qw * qx)
        r20 = 2 * (qx * qz - qw * qy); r21 = 2 * (qy * qz + qw * qx); r22 = 1 - 2 * (qx * qx + qy * qy)
        aw = (r00 * f[0] + r01 * f[1] + r02 * f[2],
              r10 * f[0] + r11 * f[1] + r12 * f[2],
              r20 * f[0] + r21 * f[1] + r22 * f[2] - GRAVITY)
        kf = self.kf
        qpsd = cfg.est_accel_psd
        for i in range(3):
            kf[i].predict(aw[i], dt, qpsd)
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
        self._hist.append((t, kf[0].p, kf[1].p, kf[0].v, kf[1].v))
        while self._gps_queue and self._gps_queue[0][0] <= t + 1e-9:
            _, tv, px, py, vx, vy = self._gps_queue.popleft()
            h = self._lookup(tv)
            r_p = cfg.gps_white_m ** 2 + 1e-4
            r_v = cfg.gps_vel_white_m_s ** 2 + 1e-4
            kf[0].update_pos(px - h[1], r_p)
            kf[1].update_pos(py - h[2], r_p)
            kf[0].update_vel(vx - h[3], r_v)
            kf[1].update_vel(vy - h[4], r_v)
            self.last_gps = (tv, px, py)
        # --- lidar: range along body -z to the ground, tilt-compensated
        if t >= self._next_lidar_t:
            self._next_lidar_t += 1.0 / cfg.lidar_rate_hz
            if self._next_lidar_t < t:
                self._next_lidar_t = t + 1.0 / cfg.lidar_rate_hz
            cos_tilt_true = max(0.2, 1.0 - 2.0 * (float(q_true[1]) ** 2 + float(q_true[2]) ** 2))
            rng = (max(float(pos[2]), 0.0) + cfg.lidar_mount_height_m) / cos_tilt_true
            sig = cfg.lidar_white_m + cfg.lidar_white_frac * rng
            rng += sig * self._lidar_rng.standard_normal()
            if cfg.lidar_range_min_m <= rng <= cfg.lidar_range_max_m:
                z = rng * max(0.2, r22) - cfg.lidar_mount_height_m
                kf[2].update_pos(z - kf[2].p, sig * sig)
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
        return np.array([self.kf[0].p, self.kf[1].p, self.kf[2].p])

    @property
    def vel(self) -> np.ndarray:
        return np.array([self.kf[0].v, self.kf[1].v, self.kf[2].v])
