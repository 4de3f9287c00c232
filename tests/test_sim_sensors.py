"""The paper's sensors (M8N GPS, TF02-Pro lidar, IMU) and the estimator of services/sim."""
import math

import numpy as np
import pytest

from services.common.flight import GRAVITY, AttitudeThrust, Reference
from services.sim.config import DisturbanceProfile, SensorNoiseConfig
from services.sim.failsafe import HoldLandLaw
from services.sim.closed_loop import simulate
from services.sim.quadrotor import Quadrotor
from services.sim.sensors import SensorSuite

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def _static_run(cfg, seconds=60.0, pos=(0.0, 0.0, 10.0), vel=(0.0, 0.0, 0.0), dt=0.01):
    sens = SensorSuite(cfg, np.random.SeedSequence(11), dt)
    p0, v = np.array(pos), np.array(vel)
    sens.init_estimate(p0, v)
    fixes, ranges, est = [], [], []
    last_fix = None
    for k in range(1, int(seconds / dt) + 1):
        t = k * dt
        p = p0 + v * t
        sens.env_tick(dt)
        sens.estimate(t, p, v, LEVEL, LEVEL, np.array([0.0, 0.0, GRAVITY]), 5, dt)
        if sens.last_gps is not None and sens.last_gps is not last_fix:
            last_fix = sens.last_gps
            fixes.append((t,) + last_fix)
        if sens.last_lidar is not None and sens.last_lidar[0] == t:
            ranges.append(sens.last_lidar[1])
        est.append(np.concatenate([sens.pos - p, sens.vel - v]))
    return sens, np.array(fixes), np.array(ranges), np.array(est)


def test_gps_rate_latency_and_noise():
    cfg = SensorNoiseConfig(perfect=False)
    v = (2.0, -1.0, 0.0)
    sens, fixes, _, _ = _static_run(cfg, 60.0, vel=v)
    assert len(fixes) == pytest.approx(60 * cfg.gps_rate_hz, abs=3)
    # each fix is delivered gps_latency_s after its time of validity
    assert np.allclose(fixes[:, 0] - fixes[:, 1], cfg.gps_latency_s, atol=0.011)
    # error against the truth at the time of validity: white (fix to fix) + slow drift
    err = fixes[:, 2:4] - (np.array(v[:2]) * fixes[:, 1:2])
    d = np.diff(err, axis=0)
    assert d.std() == pytest.approx(math.sqrt(2) * cfg.gps_white_m, rel=0.1)
    assert np.abs(err).max() < 5 * math.hypot(cfg.gps_white_m, cfg.gps_walk_m)


def test_lidar_noise_level():
    cfg = SensorNoiseConfig(perfect=False)
    _, _, ranges, _ = _static_run(cfg, 30.0)
    assert len(ranges) == pytest.approx(30 * cfg.lidar_rate_hz, rel=0.02)
    true_range = 10.0 + cfg.lidar_mount_height_m
    assert ranges.mean() == pytest.approx(true_range, abs=0.01)
    assert ranges.std() == pytest.approx(cfg.lidar_white_m + cfg.lidar_white_frac * true_range,
                                         rel=0.1)


def test_lidar_out_of_range_gives_no_height_fix():
    cfg = SensorNoiseConfig(perfect=False, lidar_range_max_m=5.0)
    _, _, ranges, _ = _static_run(cfg, 2.0)
    assert len(ranges) == 0


def test_estimator_fuses_to_good_height_and_bounded_xy():
    cfg = SensorNoiseConfig(perfect=False)
    _, _, _, est = _static_run(cfg, 60.0, vel=(3.0, 0.0, 0.0))
    e = est[500:]
    assert np.abs(e[:, 2]).max() < 0.1          # lidar height, cm-level noise
    assert e[:, 2].std() < 0.03
    assert np.abs(e[:, :2]).max() < 3.0         # GPS: drift-limited
    assert e[:, 3:5].std() < 0.1                # Doppler + IMU velocity


def test_gyro_noise_level():
    cfg = SensorNoiseConfig(perfect=False, gyro_white_rad_s=0.004)
    sens = SensorSuite(cfg, np.random.SeedSequence(1), 0.01)
    g = np.concatenate([sens.gyro_noise(5) for _ in range(4000)])
    assert g.std() == pytest.approx(0.004, rel=0.05)


def test_controller_sees_measured_not_truth():
    prof = DisturbanceProfile(sensors=SensorNoiseConfig(perfect=False))
    quad = Quadrotor("f450_jetson", disturbances=prof, seed=4)
    quad.reset(pos=(0, 0, 10), airborne=True)
    log = simulate(quad, HoldLandLaw(quad.limits), lambda t: Reference(t=t, pos=np.array([0, 0, 10.0])), 20.0)
    e = log.meas_pos - log.pos
    assert np.abs(e).max() > 0.01                 # noise is there ...
    assert np.abs(e[:, 2]).max() < 0.2            # ... at the sensors' levels
    assert np.abs(e[:, :2]).max() < 2.5
    m = quad.measured()
    assert not np.allclose(m.q, quad.truth.q)     # attitude estimate error
    assert not np.allclose(m.omega, quad.truth.omega)


def test_nominal_sensors_are_perfect():
    quad = Quadrotor("f450_jetson", disturbances="nominal")
    quad.reset(pos=(0, 0, 5), airborne=True)
    quad.step(AttitudeThrust(thrust_n=16.0, q_d=LEVEL), 0.1)
    m, s = quad.measured(), quad.truth
    assert np.array_equal(m.pos, s.pos) and np.array_equal(m.vel, s.vel)
    assert np.array_equal(m.q, s.q)
