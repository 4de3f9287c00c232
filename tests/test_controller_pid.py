"""The PX4 PositionControl replica: step-response character and its limits binding as PX4's do."""
import math

import numpy as np
import pytest
from scipy import signal

from services.common.flight import GRAVITY, Reference, VehicleState
from services.common.frames import quat_to_rotmat
from services.shared.px4_pid import PidGains
from services.controller.plant import PointMassParams, PointMassQuad
from services.shared.px4_pid import Px4PositionControl, constrain_xy


def _step(axis: int, size: float, seconds: float = 15.0):
    v = PointMassQuad(PointMassParams(mass_kg=1.5, thrust_max_n=34.0, attitude_tau_s=0.02,
                                      thrust_tau_s=0.02, physics_hz=1000, drag_n_per_mps=(0, 0, 0)))
    law = Px4PositionControl(v.limits)
    start = np.array([0.0, 0.0, 20.0])
    v.reset(start)
    target = start.copy()
    target[axis] += size
    ref = Reference(pos=target)
    xs, sps = [], []
    for _ in range(int(seconds * 100)):
        sp = law.update(v.measured(), ref, 0.01)
        v.step(sp, 0.01)
        xs.append(v.pos[axis] - start[axis])
        sps.append(sp)
    return np.arange(1, len(xs) + 1) * 0.01, np.array(xs) / size, sps, law


def _rise_overshoot(t, y):
    return t[np.argmax(y >= 0.9)] - t[np.argmax(y >= 0.1)], y.max() - 1.0


def _linear_cascade(kp, kv, ki, kd):
    """P position -> PID velocity (D on the measured acceleration) on a double integrator:
    (1 + kd) s^3 X = (kv s + ki)(kp (R - X) - s X)."""
    num = [kv * kp, ki * kp]
    den = [1 + kd, kv, kv * kp + ki, ki * kp]
    t, y = signal.step(signal.TransferFunction(num, den), T=np.linspace(0, 15, 1501))
    return _rise_overshoot(t, y)


@pytest.mark.parametrize("axis,gains", [(0, (0.95, 1.8, 0.4, 0.2)), (2, (1.0, 4.0, 2.0, 0.0))])
def test_small_step_matches_px4_cascade_character(axis, gains):
    t, y, sps, _ = _step(axis, 0.5)
    rise, over = _rise_overshoot(t, y)
    rise_lin, over_lin = _linear_cascade(*gains)
    # the replica behaves as PX4's cascade: same rise time and overshoot as its linear analysis
    assert rise == pytest.approx(rise_lin, rel=0.15)
    assert over == pytest.approx(over_lin, abs=0.04)
    assert abs(y[-1] - 1.0) < 0.02
    assert not any(sp.saturated for sp in sps)
    # PX4 default character: horizontal about 1.5 s rise with about 10 % overshoot (the
    # velocity integrator), vertical faster
    if axis == 0:
        assert 1.0 < rise < 2.0 and 0.03 < over < 0.2
    else:
        assert rise < 1.5


def test_tilt_limit_binds_at_45_deg_and_velocity_limit_holds():
    t, y, sps, law = _step(0, 60.0, seconds=8.0)
    tilts = [math.degrees(math.acos(quat_to_rotmat(sp.q_d)[2, 2])) for sp in sps]
    assert max(tilts) == pytest.approx(45.0, abs=1e-6)
    assert max(tilts) <= 45.0 + 1e-6
    assert any(sp.saturated for sp in sps)
    assert law.vel_sp[0] <= 12.0 + 1e-9       # MPC_XY_VEL_MAX
    # tracking anti-windup: the integrator stays small while the tilt limit binds
    assert abs(law.vel_int[0]) < 3.0


def test_vertical_velocity_and_thrust_limits_bind():
    _, _, sps, law = _step(2, 30.0, seconds=2.0)
    assert law.vel_sp[2] == pytest.approx(3.0)   # MPC_Z_VEL_MAX_UP
    assert max(sp.thrust_n for sp in sps) <= 34.0 * (1 + 1e-9)
    _, _, sps, law = _step(2, -15.0, seconds=2.0)
    assert law.vel_sp[2] == pytest.approx(-1.5)  # MPC_Z_VEL_MAX_DN
    # thrust floor MPC_THR_MIN: never less than 12 % of full thrust
    assert min(sp.thrust_n for sp in sps) >= 0.12 * 34.0 * (1 - 1e-9)


def test_thrust_ceiling_keeps_horizontal_margin_and_stops_vertical_integrator():
    law = Px4PositionControl(PointMassQuad(PointMassParams(mass_kg=1.5, thrust_max_n=34.0)).limits)
    st = VehicleState(pos=np.array([0.0, 0.0, 10.0]), vel=np.array([0.0, 0.0, -5.0]))
    ref = Reference(pos=np.array([3.0, 0.0, 10.0]), acc=np.array([0.0, 0.0, 20.0]))
    for _ in range(50):
        sp = law.update(st, ref, 0.01)
    assert sp.saturated
    assert np.linalg.norm(law.thr_sp) == pytest.approx(1.0, abs=1e-9)   # at MPC_THR_MAX
    assert math.hypot(*law.thr_sp[:2]) >= 0.3 - 1e-9 or math.hypot(*law.acc_sp[:2]) < 3.0
    assert law.vel_int[2] == 0.0    # vertical anti-windup: no integration into the ceiling
    # hover-thrust scaling: at rest on the reference it asks for m g
    law.reset()
    sp = law.update(VehicleState(pos=np.array([0, 0, 5.0])), Reference(pos=np.array([0, 0, 5.0])), 0.01)
    assert sp.thrust_n == pytest.approx(1.5 * GRAVITY)


def test_constrain_xy_prioritises_the_first_vector():
    v0, v1 = np.array([3.0, 0.0]), np.array([0.0, 10.0])
    out = constrain_xy(v0, v1, 5.0)
    assert np.linalg.norm(out) == pytest.approx(5.0)
    assert out[0] == pytest.approx(3.0)          # all of v0 kept, v1 cut
    np.testing.assert_allclose(constrain_xy(np.array([8.0, 0.0]), v1, 5.0), [5.0, 0.0])
    np.testing.assert_allclose(constrain_xy(np.array([1.0, 0.0]), np.array([1.0, 1.0]), 5.0), [2.0, 1.0])


def test_gains_come_from_config():
    lim = PointMassQuad().limits
    law = Px4PositionControl(lim, PidGains(mpc_xy_p=0.5, mpc_tiltmax_air_deg=30.0))
    assert law.kp_pos[0] == 0.5 and law.tilt_max == pytest.approx(math.radians(30))


def test_gain_scale_is_p_times_c_and_i_times_c_squared():
    from services.common.flight import Reference, VehicleState
    from services.shared.airframes import f450_jetson
    from services.shared.px4_pid import PidGains, Px4PositionControl
    lim = f450_jetson().limits()
    g = PidGains()
    explicit = PidGains(mpc_xy_p=2 * g.mpc_xy_p, mpc_z_p=2 * g.mpc_z_p,
                        mpc_xy_vel_p_acc=2 * g.mpc_xy_vel_p_acc,
                        mpc_z_vel_p_acc=2 * g.mpc_z_vel_p_acc,
                        mpc_xy_vel_i_acc=4 * g.mpc_xy_vel_i_acc,
                        mpc_z_vel_i_acc=4 * g.mpc_z_vel_i_acc)
    a = Px4PositionControl(lim, PidGains(gain_scale=2.0))
    b = Px4PositionControl(lim, explicit)
    for k in range(50):
        st = VehicleState(t=0.01 * k, pos=np.array([0.3, -0.2, 10.0]), vel=np.array([0.1, 0, 0]))
        ref = Reference(t=0.01 * k, pos=np.array([0.0, 0.0, 10.5]))
        sa, sb = a.update(st, ref, 0.01), b.update(st, ref, 0.01)
        assert sa.thrust_n == pytest.approx(sb.thrust_n) and np.allclose(sa.q_d, sb.q_d)
