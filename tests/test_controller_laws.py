"""Shared parts of the position laws: sig/sat, the one attitude extraction, the one limiter."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.flight import GRAVITY, Reference, VehicleLimits, VehicleState
from services.common.frames import quat_to_euler, quat_to_rotmat
from services.controller.config import ControllerConfig
from services.controller.laws import make_law
from services.shared.position_law import (extract_thrust_attitude, limit_thrust_vector, sat_sig, sig,
                                          thrust_vector_to_setpoint)

LIM = VehicleLimits(mass_kg=1.5, thrust_max_n=34.0, thrust_min_n=0.12 * 34.0, tilt_max_rad=math.radians(45))


def test_sig_is_signed_power():
    x = np.array([-4.0, -0.25, 0.0, 0.25, 4.0])
    np.testing.assert_allclose(sig(x, 0.5), [-2.0, -0.5, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(sig(x, 1.0), x)
    # odd function, monotone
    xs = np.linspace(-3, 3, 101)
    assert np.all(np.diff(sig(xs, 0.639)) > 0)
    np.testing.assert_allclose(sig(-xs, 0.78), -sig(xs, 0.78))


def test_sat_sig_bounded_by_eps_and_exact_inside():
    xs = np.linspace(-100, 100, 2001)
    y = sat_sig(xs, 0.639, 4.0)
    assert np.max(np.abs(y)) <= 4.0 + 1e-12
    inside = np.abs(xs) ** 0.639 < 4.0
    np.testing.assert_allclose(y[inside], sig(xs[inside], 0.639))
    assert sat_sig(1e6, 0.5, 5.8) == pytest.approx(5.8)
    assert sat_sig(-1e6, 0.5, 5.8) == pytest.approx(-5.8)


def _model_acc(u_z, phi, theta, psi, m):
    """CONTROL-NOTES translational model (eq. 2-5, z up), zero drag and disturbance."""
    cph, sph, cth, sth, cps, sps = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                                    math.cos(psi), math.sin(psi))
    return np.array([(cph * sth * cps + sph * sps) * u_z / m,
                     (cph * sth * sps - sph * cps) * u_z / m,
                     (cph * cth) * u_z / m - GRAVITY])


@settings(max_examples=300, deadline=None)
@given(fx=st.floats(-8, 8), fy=st.floats(-8, 8), fz=st.floats(-9, 12), psi=st.floats(-math.pi, math.pi),
       m=st.floats(0.3, 5.0))
def test_extraction_round_trip(fx, fy, fz, psi, m):
    f = np.array([fx, fy, fz])
    u_z, phi, theta = extract_thrust_attitude(f, psi, m)
    np.testing.assert_allclose(_model_acc(u_z, phi, theta, psi, m), f, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(fx=st.floats(-8, 8), fy=st.floats(-8, 8), fz=st.floats(-5, 8), psi=st.floats(-3, 3))
def test_setpoint_quaternion_carries_the_extraction(fx, fy, fz, psi):
    m = LIM.mass_kg
    thrust_w = m * (np.array([fx, fy, fz]) + [0, 0, GRAVITY])
    sp = thrust_vector_to_setpoint(thrust_w, psi, m)
    # the body z axis of q_d scaled by the thrust is the requested thrust vector
    np.testing.assert_allclose(quat_to_rotmat(sp.q_d)[:, 2] * sp.thrust_n, thrust_w, atol=1e-9)
    assert quat_to_euler(sp.q_d)[2] == pytest.approx(psi, abs=1e-9)


def test_extraction_rejects_bad_input():
    with pytest.raises(ValueError, match="non-finite"):
        extract_thrust_attitude([math.nan, 0, 0], 0.0, 1.0)
    with pytest.raises(ValueError, match="mass"):
        extract_thrust_attitude([0, 0, 0], 0.0, 0.0)


@settings(max_examples=300, deadline=None)
@given(tx=st.floats(-80, 80), ty=st.floats(-80, 80), tz=st.floats(-40, 80))
def test_limiter_honours_every_limit(tx, ty, tz):
    t, sat_xy, sat_z = limit_thrust_vector([tx, ty, tz], LIM, 0.3)
    assert np.linalg.norm(t) <= LIM.thrust_max_n * (1 + 1e-9)
    assert t[2] >= LIM.thrust_min_n * (1 - 1e-9) or np.linalg.norm(t) >= LIM.thrust_max_n * (1 - 1e-9)
    tilt = math.atan2(math.hypot(t[0], t[1]), t[2])
    assert tilt <= LIM.tilt_max_rad + 1e-9
    if not (sat_xy or sat_z):
        np.testing.assert_allclose(t, [tx, ty, tz])
    # direction of the horizontal part is kept
    if math.hypot(tx, ty) > 1e-6 and math.hypot(t[0], t[1]) > 1e-6:
        assert np.dot(t[:2], [tx, ty]) > 0


def test_limiter_vertical_priority_keeps_margin():
    # asks for far more than max thrust both ways: z keeps priority, xy keeps its 30 % margin
    t, sat_xy, sat_z = limit_thrust_vector([40.0, 0.0, 60.0], LIM, 0.3)
    assert sat_xy and sat_z
    assert t[0] == pytest.approx(0.3 * LIM.thrust_max_n, rel=1e-9)
    assert t[2] == pytest.approx(math.sqrt(1 - 0.09) * LIM.thrust_max_n, rel=1e-9)


def test_make_law_names_and_errors():
    for name in ("sfthosmc", "pid", "smc"):
        law = make_law(name, LIM, ControllerConfig())
        assert law.name == name
        sp = law.update(VehicleState(pos=np.array([0, 0, 5.0])), Reference(pos=np.array([0, 0, 5.0])), 0.01)
        # at rest on the reference every law asks for hover thrust, level
        assert sp.thrust_n == pytest.approx(LIM.mass_kg * GRAVITY, rel=1e-6)
        np.testing.assert_allclose(quat_to_euler(sp.q_d), [0, 0, 0], atol=1e-9)
    with pytest.raises(ValueError, match="unknown law"):
        make_law("lqr", LIM)
    law = make_law("sfthosmc", LIM)
    with pytest.raises(ValueError, match="dt"):
        law.update(VehicleState(), Reference(), 0.0)
    with pytest.raises(ValueError, match="state.pos"):
        law.update(VehicleState(pos=np.array([np.nan, 0, 0])), Reference(), 0.01)
    with pytest.raises(ValueError, match="cannot hover"):
        make_law("smc", VehicleLimits(mass_kg=5.0, thrust_max_n=30.0, thrust_min_n=1.0))


def test_config_validates_gains():
    with pytest.raises(ValueError):
        ControllerConfig.model_validate({"sfthosmc": {"alpha": 1.2}})
    with pytest.raises(ValueError, match="3 values"):
        ControllerConfig.model_validate({"sfthosmc": {"k1": [1.0, 2.0]}})
    with pytest.raises(ValueError, match="mpc_thr_min"):
        ControllerConfig.model_validate({"pid": {"mpc_thr_min": 0.9, "mpc_thr_max": 0.5}})


def test_takeoff_tilt_limit_and_horizontal_integrators_held():
    """On the skids (below takeoff_alt_m) every law tilts at most MPC_TILTMAX_LND (12 deg) and
    holds its horizontal integrators."""
    for name in ("sfthosmc", "pid", "smc"):
        law = make_law(name, LIM, ControllerConfig())
        st = VehicleState(pos=np.array([0.0, 0.0, 0.05]))
        ref = Reference(pos=np.array([3.0, -2.0, 1.0]))
        for _ in range(50):
            sp = law.update(st, ref, 0.01)
        tilt = math.degrees(math.acos(quat_to_rotmat(sp.q_d)[2, 2]))
        assert tilt <= 12.0 + 1e-6, name
        if name == "sfthosmc":
            assert law.sigma[0] == 0.0 and law.w[0] == 0.0 and law.sigma[2] != 0.0
        if name == "pid":
            assert law.vel_int[0] == 0.0 and law.vel_int[2] != 0.0
        # airborne the takeoff limit is gone
        sp = law.update(VehicleState(pos=np.array([0.0, 0.0, 5.0])), Reference(pos=np.array([30.0, 0, 5.0])), 0.01)
        assert math.degrees(math.acos(quat_to_rotmat(sp.q_d)[2, 2])) > 15.0, name
