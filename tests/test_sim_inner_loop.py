"""PX4-like attitude/rate loop and mixer of services/sim."""
import math

import numpy as np
import pytest

from services.common.flight import GRAVITY, AttitudeThrust
from services.common.frames import euler_to_quat
from services.shared.airframes import f450_jetson, px4_sih_quadx
from services.sim.config import InnerLoopConfig
from services.sim.inner_loop import (N_S_INNER, S_TAU, attitude_rate_setpoint, butterworth2,
                                     inner_loop_update, mix, pack_inner_params)
from services.sim.quadrotor import Quadrotor


def _step_response(af, roll=0.0, pitch=0.0, yaw=0.0, seconds=1.5, config=None):
    quad = Quadrotor(af, config=config)
    quad.reset(pos=(0, 0, 20), airborne=True)
    tilt = math.cos(roll) * math.cos(pitch)
    sp = AttitudeThrust(thrust_n=af.mass_kg * GRAVITY / tilt, q_d=euler_to_quat(roll, pitch, yaw))
    ts, eul = [], []
    for _ in range(int(seconds / 0.002)):
        quad.step(sp, 0.002)
        ts.append(quad.t)
        eul.append(quad.euler)
    return np.array(ts), np.array(eul)


@pytest.mark.parametrize("af", [f450_jetson(), px4_sih_quadx()], ids=lambda a: a.name)
def test_roll_step_has_px4_like_speed(af):
    target = math.radians(10)
    t, e = _step_response(af, roll=target, seconds=1.5)
    roll = e[:, 0]
    t90 = t[np.argmax(roll >= 0.9 * target)]
    t10 = t[np.argmax(roll >= 0.1 * target)]
    # MC_ROLL_P 6.5 -> attitude time constant ~ 1/6.5 s, slowed by the rate loop and motor lag
    assert 0.1 < t90 - t10 < 0.45
    assert roll.max() < 1.1 * target               # at most 10 % overshoot
    assert abs(roll[-1] - target) < math.radians(0.3)
    assert np.abs(e[:, 1]).max() < math.radians(1.0)  # no cross-coupling into pitch


def test_yaw_step_is_slower_and_reaches():
    af = f450_jetson()
    target = math.radians(30)
    t, e = _step_response(af, yaw=target, seconds=3.0)
    yaw = e[:, 2]
    t90 = t[np.argmax(yaw >= 0.9 * target)]
    t_roll90 = 0.45
    assert t_roll90 < t90 < 2.5
    assert abs(yaw[-1] - target) < math.radians(1.0)


def test_attitude_gains_small_angle():
    c = pack_inner_params(InnerLoopConfig())
    e = 0.01
    r = attitude_rate_setpoint(1, 0, 0, 0, *euler_to_quat(e, 0, 0), 0.0, c)
    assert r[0] == pytest.approx(6.5 * e, rel=1e-3) and abs(r[1]) < 1e-9
    r = attitude_rate_setpoint(1, 0, 0, 0, *euler_to_quat(0, 0, e), 0.0, c)
    # yaw weight 0.4 with the gain compensated: small-angle yaw gain is MC_YAW_P
    assert r[2] == pytest.approx(2.8 * e, rel=1e-2)
    r = attitude_rate_setpoint(1, 0, 0, 0, *euler_to_quat(0, 0, 0), 0.5, c)
    assert r[2] == pytest.approx(0.5)              # yaw-rate feed-forward
    r = attitude_rate_setpoint(1, 0, 0, 0, *euler_to_quat(1.2, 0, 0), 0.0, c)
    assert r[0] == pytest.approx(math.radians(220))  # MC_ROLLRATE_MAX


def test_tilt_is_prioritised_over_yaw():
    """Large combined error: the reduced (tilt) attitude is corrected first, so the rate
    setpoint points mostly at the tilt error, not at the yaw error."""
    c = pack_inner_params(InnerLoopConfig())
    r = attitude_rate_setpoint(1, 0, 0, 0, *euler_to_quat(0.3, 0.0, 1.5), 0.0, c)
    full_yaw = 2 * math.sin(1.5 / 2) * 2.8 / 0.4   # what unweighted full-attitude control gives
    assert abs(r[2]) < 0.5 * full_yaw
    # the tilt error (0.3 rad, about an axis turned by the yaw error) gets the full roll/pitch gain
    assert math.hypot(r[0], r[1]) == pytest.approx(2 * math.sin(0.15) * 6.5, rel=0.02)


def test_mixer_unsaturated_is_exact():
    u, un = mix(0.5, 0.05, -0.03, 0.02)
    assert np.allclose(un, 0.0)
    # PX4's normalised quad-X allocation: +-1/sqrt(2) per rotor for roll and pitch, +-1 for yaw
    k = 1 / math.sqrt(2)
    assert np.allclose(u, 0.5 + 0.05 * k * np.array([-1, 1, 1, -1])
                       - 0.03 * k * np.array([-1, 1, -1, 1]) + 0.02 * np.array([-1, -1, 1, 1]))


def test_gyro_lowpass_is_px4s_butterworth():
    """IMU_GYRO_CUTOFF: unit gain at DC, -3 dB at the cutoff, pass-through at 0 or at and
    above half the sample rate (PX4 disables the filter there)."""
    fs, fc = 250.0, 40.0
    b0, b1, b2, a1, a2 = butterworth2(fs, fc)
    assert (b0 + b1 + b2) / (1 + a1 + a2) == pytest.approx(1.0)
    z = np.exp(-1j * 2 * np.pi * fc / fs)
    h = (b0 + b1 * z + b2 * z * z) / (1 + a1 * z + a2 * z * z)
    assert abs(h) == pytest.approx(1 / math.sqrt(2), rel=1e-6)
    assert butterworth2(fs, 0.0) == (1.0, 0.0, 0.0, 0.0, 0.0)
    assert butterworth2(fs, 125.0) == (1.0, 0.0, 0.0, 0.0, 0.0)


def test_gyro_lowpass_is_in_the_rate_loop():
    """Gyro noise above the cutoff reaches the torque setpoint much weaker with the filter on."""
    def torque_swing(cutoff_hz):
        c = pack_inner_params(InnerLoopConfig(gyro_cutoff_hz=cutoff_hz))
        S = np.zeros(N_S_INNER)
        sp = np.array([1.0, 0.0, 0.0, 0.0, 0.5, 0.0])
        dt, taus = 1 / 250, []
        for k in range(500):
            g = 0.2 * math.sin(2 * math.pi * 100.0 * k * dt)   # 100 Hz vibration on roll
            inner_loop_update(S, c, 1.0, 0.0, 0.0, 0.0, g, 0.0, 0.0, sp, dt, False)
            taus.append(S[S_TAU])
        return np.ptp(taus[250:])
    assert torque_swing(40.0) < 0.3 * torque_swing(0.0)


def test_mixer_gives_up_yaw_first():
    u, un = mix(0.85, 0.1, 0.05, 0.4)
    assert np.all((u >= 0) & (u <= 1))
    assert abs(un[1]) < 1e-6 and abs(un[2]) < 1e-6     # roll and pitch kept
    assert un[3] > 0.1                                 # yaw not delivered
    # near the floor too
    u, un = mix(0.1, 0.05, 0.0, -0.5)
    assert abs(un[1]) < 1e-6 and un[3] < -0.1


def test_mixer_lowers_thrust_to_keep_roll():
    u, un = mix(0.95, 0.2, 0.0, 0.0)
    assert abs(un[1]) < 1e-6         # full roll delivered
    # by giving up collective thrust (never raising it): the top rotor ends at exactly 1
    assert un[0] == pytest.approx(0.95 + 0.2 / math.sqrt(2) - 1.0)
    assert u.max() == pytest.approx(1.0)
    u, un = mix(0.05, 0.2, 0.0, 0.0)  # at the floor, thrust is not raised (airmode off)
    assert un[0] >= -1e-9 and un[1] > 0.0


def test_mixer_rejects_nan():
    with pytest.raises(ValueError, match="roll"):
        mix(0.5, float("nan"), 0, 0)
