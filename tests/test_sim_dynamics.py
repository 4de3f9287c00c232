"""Rigid-body dynamics, motors and ground contact of services/sim."""
import dataclasses
import math

import numpy as np
import pytest

from services.common.flight import GRAVITY, AttitudeThrust
from services.shared.airframes import f450_jetson, get_airframe, px4_sih_quadx
from services.sim.config import SimConfig
from services.sim.quadrotor import Quadrotor

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def sp(thrust, q=LEVEL):
    return AttitudeThrust(thrust_n=float(thrust), q_d=np.asarray(q, dtype=float))


def run(quad, setpoint, seconds, dt=0.01):
    for _ in range(int(round(seconds / dt))):
        quad.step(setpoint, dt)


@pytest.mark.parametrize("af", [f450_jetson(), px4_sih_quadx()], ids=lambda a: a.name)
def test_hover_equilibrium_at_hover_thrust(af):
    quad = Quadrotor(af)
    quad.reset(pos=(1.0, 2.0, 5.0), airborne=True)
    run(quad, sp(af.mass_kg * GRAVITY), 5.0)
    s = quad.truth
    assert np.allclose(s.pos, [1.0, 2.0, 5.0], atol=1e-3)
    assert np.linalg.norm(s.vel) < 1e-3
    assert np.allclose(quad.rotor_commands, af.hover_throttle, atol=1e-3)
    assert np.allclose(quad.imu_accel, [0.0, 0.0, GRAVITY], atol=1e-3)


def test_hover_throttle_of_presets():
    assert px4_sih_quadx().hover_throttle == pytest.approx(GRAVITY / 20.0)  # ~ MPC_THR_HOVER 0.5
    assert 0.35 < f450_jetson().hover_throttle < 0.5
    lim = px4_sih_quadx().limits()
    assert lim.thrust_max_n == pytest.approx(20.0)
    assert lim.thrust_min_n == pytest.approx(0.12 * 20.0)
    assert lim.tilt_max_rad == pytest.approx(math.radians(45))


def test_free_fall_is_g():
    af = dataclasses.replace(f450_jetson(), drag_lin=(0, 0, 0), drag_quad=(0, 0, 0))
    quad = Quadrotor(af)
    quad.reset(pos=(0, 0, 200.0), airborne=True)
    run(quad, sp(0.0), 1.0)          # rotors spin down (tau 0.05 s)
    v0, t0 = quad.truth.vel[2], quad.t
    run(quad, sp(0.0), 2.0)
    a = (quad.truth.vel[2] - v0) / (quad.t - t0)
    assert a == pytest.approx(-GRAVITY, rel=1e-6)
    assert quad.imu_accel == pytest.approx([0, 0, 0], abs=1e-6)  # free fall: no specific force


def test_drag_gives_terminal_velocity():
    af = dataclasses.replace(f450_jetson(), drag_quad=(0, 0, 0))
    quad = Quadrotor(af)
    quad.reset(pos=(0, 0, 2000.0), airborne=True)
    run(quad, sp(0.0), 40.0)
    v_term = -af.mass_kg * GRAVITY / af.drag_lin[2]
    assert quad.truth.vel[2] == pytest.approx(v_term, rel=1e-3)


def test_rk4_converges_with_step_size():
    """500 Hz and 2 kHz physics agree closely on an attitude manoeuvre."""
    from services.common.frames import euler_to_quat
    out = []
    for hz in (500.0, 2000.0):
        quad = Quadrotor(f450_jetson(), SimConfig(physics_hz=hz))
        quad.reset(pos=(0, 0, 10), airborne=True)
        run(quad, sp(16.0, euler_to_quat(0.3, -0.2, 0.5)), 1.0)
        run(quad, sp(14.0, euler_to_quat(-0.2, 0.1, 0.0)), 1.0)
        out.append(quad.state_vector())
    assert np.allclose(out[0][:13], out[1][:13], atol=2e-3)


def test_ground_resting_takeoff_and_landing():
    af = f450_jetson()
    w = af.mass_kg * GRAVITY
    quad = Quadrotor(af)
    quad.reset(pos=(3.0, -2.0, 0.0), yaw=0.7)
    assert quad.on_ground
    run(quad, sp(0.6 * w), 2.0)                       # not enough to lift: stays put
    s = quad.truth
    assert quad.on_ground and np.allclose(s.pos, [3.0, -2.0, 0.0]) and np.allclose(s.vel, 0)
    assert quad.euler[2] == pytest.approx(0.7)
    assert quad.imu_accel == pytest.approx([0, 0, GRAVITY], abs=1e-9)  # the ground holds it
    run(quad, sp(1.3 * w), 1.5)                       # take off
    assert not quad.on_ground and quad.truth.pos[2] > 0.5
    run(quad, sp(w), 1.0)
    zs = []
    for _ in range(600):                               # descend onto the ground
        quad.step(sp(0.85 * w), 0.01)
        zs.append(quad.truth.pos[2])
    zs = np.array(zs)
    assert zs.min() >= 0.0
    touch = int(np.argmax(zs <= 0.0))
    assert touch > 0 and np.all(zs[touch:] == 0.0)   # stays down: no bounce, no sinking
    assert quad.on_ground and len(quad.touchdowns) == 1
    assert 0.3 < quad.touchdowns[0][1] < 5.0


def test_motor_lag_time_constant():
    af = f450_jetson()
    quad = Quadrotor(af)
    quad.reset(pos=(0, 0, 50), airborne=True)
    w0 = quad.rotor_speeds.mean()
    thrust1 = 1.4 * af.mass_kg * GRAVITY
    w1 = math.sqrt(thrust1 / 4 / af.k_thrust)
    ts, ws = [], []
    for _ in range(100):
        quad.step(sp(thrust1), 0.002)
        ts.append(quad.t)
        ws.append(quad.rotor_speeds.mean())
    frac = (np.array(ws) - w0) / (w1 - w0)
    t63 = float(np.interp(1 - math.exp(-1), frac, ts))
    # tau plus at most one rate-loop period (4 ms) before the command changes
    assert af.motor_tau_s <= t63 <= af.motor_tau_s + 0.006
    assert frac[-1] == pytest.approx(1 - math.exp(-0.2 / af.motor_tau_s), abs=0.02)


def test_bad_inputs_raise_value_error():
    quad = Quadrotor("f450_jetson")
    with pytest.raises(ValueError, match="dt"):
        quad.step(sp(10.0), 0.0031)
    with pytest.raises(ValueError, match="thrust"):
        quad.step(sp(float("nan")), 0.01)
    with pytest.raises(ValueError, match="q_d"):
        quad.step(sp(10.0, [0, 0, 0, 0]), 0.01)
    with pytest.raises(ValueError, match="pos"):
        quad.reset(pos=(0, 0, -1))
    with pytest.raises(ValueError, match="unknown airframe"):
        get_airframe("nope")
    with pytest.raises(ValueError, match="profile"):
        Quadrotor("f450_jetson", disturbances="hurricane")
    with pytest.raises(ValueError):
        SimConfig(physics_hz=600, rate_loop_hz=250)
