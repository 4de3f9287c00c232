"""Seeded disturbances of services/sim: reproducibility and statistics."""
import math

import numpy as np
import pytest

from services.common.flight import GRAVITY, AttitudeThrust
from services.shared.airframes import f450_jetson
from services.sim.config import DisturbanceProfile, GustConfig, SimConfig, WindConfig
from services.sim.disturbances import Disturbances, DrydenTurbulence, GustTrain, dryden_scales
from services.sim.quadrotor import Quadrotor

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def _fly(seed, profile="outdoor", seconds=3.0):
    quad = Quadrotor(f450_jetson(), seed=seed, disturbances=profile)
    quad.reset(pos=(0, 0, 15), airborne=True)
    sp = AttitudeThrust(thrust_n=1.5 * 1.15 * GRAVITY, q_d=LEVEL)
    rows = []
    for _ in range(int(seconds / 0.01)):
        quad.step(sp, 0.01)
        rows.append(np.concatenate([quad.state_vector(), quad.measured().pos, quad.wind]))
    return np.array(rows)


def test_reproducible_by_seed():
    a, b, c = _fly(7), _fly(7), _fly(8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_reset_repeats_the_run():
    quad = Quadrotor(f450_jetson(), seed=3, disturbances="outdoor")
    sp = AttitudeThrust(thrust_n=17.0, q_d=LEVEL)
    runs = []
    for _ in range(2):
        quad.reset(pos=(0, 0, 10), airborne=True)
        for _ in range(100):
            quad.step(sp, 0.01)
        runs.append(quad.state_vector())
    assert np.array_equal(runs[0], runs[1])


def test_dryden_scales_mil_f_8785c():
    h = 15.0
    h_ft = h / 0.3048
    lu, lv, lw, su, sv, sw = dryden_scales(h, 4.0)
    assert lw == pytest.approx(h)
    assert lu == pytest.approx(h_ft / (0.177 + 0.000823 * h_ft) ** 1.2 * 0.3048)
    assert sw == pytest.approx(0.4)
    assert su == pytest.approx(0.4 / (0.177 + 0.000823 * h_ft) ** 0.4) and sv == su
    assert dryden_scales(0.0, 4.0)[2] == pytest.approx(10 * 0.3048)  # clamped at 10 ft


def test_dryden_standard_deviation_and_correlation():
    rng = np.random.default_rng(42)
    turb = DrydenTurbulence(rng)
    V, h, w20, dt = 10.0, 5.0, 6.0, 0.05
    lu, lv, lw, su, sv, sw = dryden_scales(h, w20)
    out = np.array([turb.step(dt, V, h, w20) for _ in range(60000)])
    assert out.std(axis=0) == pytest.approx([su, sv, sw], rel=0.08)
    assert abs(out.mean(axis=0)).max() < 0.15 * su
    # u: exponential autocorrelation with time constant L_u / V
    lag = int(round(lu / V / dt))
    u = out[:, 0] - out[:, 0].mean()
    rho = float(np.dot(u[:-lag], u[lag:]) / np.dot(u, u))
    assert rho == pytest.approx(math.exp(-1), abs=0.1)
    # v, w: Dryden's transverse autocorrelation R(tau) = sigma^2 (1 - tau / 2T) exp(-tau / T)
    for col, length in ((1, lv), (2, lw)):
        x = out[:, col] - out[:, col].mean()
        T = length / V
        for k in (1, max(1, int(round(T / dt)))):
            rho = float(np.dot(x[:-k], x[k:]) / np.dot(x, x))
            tau = k * dt
            assert rho == pytest.approx((1 - tau / (2 * T)) * math.exp(-tau / T), abs=0.06)


def test_gusts_are_poisson_and_bounded():
    cfg = GustConfig(rate_per_min=6.0, amplitude_min_m_s=1.0, amplitude_max_m_s=2.0,
                     duration_min_s=1.0, duration_max_s=2.0)
    train = GustTrain(cfg, np.random.default_rng(1), 0.0)
    ts = np.arange(0.0, 3600.0, 0.1)
    g = np.array([train.at(t) for t in ts])
    speed = np.hypot(g[:, 0], g[:, 1])
    starts = np.sum((speed[1:] > 1e-9) & (speed[:-1] <= 1e-9))
    assert abs(starts - 360) < 4 * math.sqrt(360) + 30   # overlaps merge a few
    assert speed.max() <= 2 * 2.0 + 1e-9
    assert np.mean(speed > 0) == pytest.approx(6.0 * 1.5 / 60.0, rel=0.3)
    assert np.all(np.abs(np.arctan2(g[speed > 0.1, 1], g[speed > 0.1, 0])) < math.radians(31))


def test_steady_wind_pushes_through_drag():
    prof = DisturbanceProfile(wind=WindConfig(speed_min_m_s=4.0, speed_max_m_s=4.0,
                                              direction_deg=90.0))
    quad = Quadrotor(f450_jetson(), disturbances=prof)
    quad.reset(pos=(0, 0, 10), airborne=True)
    sp = AttitudeThrust(thrust_n=1.5 * GRAVITY, q_d=LEVEL)
    for _ in range(3000):
        quad.step(sp, 0.01)
    v = quad.truth.vel
    # level, so horizontal drag alone acts: the vehicle drifts to the wind's speed (north)
    assert v[1] == pytest.approx(4.0, rel=0.02) and abs(v[0]) < 0.05
    assert np.allclose(quad.wind, [0, 4.0, 0], atol=1e-9)


def test_mass_uncertainty_is_hidden_from_the_controller():
    quad = Quadrotor(f450_jetson(), disturbances="outdoor")
    assert quad.true_airframe.mass_kg == pytest.approx(1.15 * 1.5)
    assert quad.limits.mass_kg == pytest.approx(1.5)
    nominal = DisturbanceProfile(mass_factor=1.15)
    quad = Quadrotor(f450_jetson(), disturbances=nominal)
    quad.reset(pos=(0, 0, 10), airborne=True)
    sp = AttitudeThrust(thrust_n=1.5 * GRAVITY, q_d=LEVEL)   # nominal hover thrust
    for _ in range(100):
        quad.step(sp, 0.01)
    assert quad.truth.vel[2] < -0.5                          # too heavy: it sinks


def _hover_signals(imbalance):
    prof = DisturbanceProfile(imbalance_force_n=imbalance)
    quad = Quadrotor(f450_jetson(), disturbances=prof, seed=2)
    quad.reset(pos=(0, 0, 10), airborne=True)
    sp = AttitudeThrust(thrust_n=1.5 * GRAVITY, q_d=LEVEL)
    acc, gyro, eul = [], [], []
    for _ in range(1000):
        quad.step(sp, 0.002)
        acc.append(quad.imu_accel_inst)
        gyro.append(quad.truth.omega)
        eul.append(quad.euler)
    return np.array(acc), np.array(gyro), np.array(eul)


def test_rotor_imbalance_vibration_shows_in_imu_and_attitude():
    a0, g0, e0 = _hover_signals(0.0)
    a1, g1, e1 = _hover_signals(1.5)
    assert a0[:, :2].std() < 1e-9 and g0.std() < 1e-9
    # 4 rotors x 1.5 N x (w/w_max)^2 ~ 0.44, random phases, on 1.5 kg: ~0.4 m/s^2 rms
    assert 0.15 < a1[:, :2].std() < 1.5
    assert g1[:, :2].std() > 1e-3          # rates shake (rotor plane above the CoM)
    assert np.abs(e1[:, :2]).max() > 1e-5  # and so does the attitude, a little


def test_disturbances_reject_bad_profile():
    with pytest.raises(ValueError):
        Disturbances("outdoor", 0)
    with pytest.raises(ValueError):
        WindConfig(speed_min_m_s=5.0, speed_max_m_s=3.0)


def test_outdoor_wind_is_3_to_5_m_s():
    speeds = [Disturbances(SimConfig().profiles["outdoor"], s).wind_speed for s in range(30)]
    assert min(speeds) >= 3.0 and max(speeds) <= 5.0 and np.std(speeds) > 0.2
