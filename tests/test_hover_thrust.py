"""PX4's hover-thrust estimator (services/shared/hover_thrust.py) and its use by the PID replica."""
import numpy as np
import pytest

from services.common.flight import GRAVITY
from services.shared.hover_thrust import HoverThrustEstimator


def _fly(est, true_h, seconds, t0=0.0, noise=0.5, seed=0, thrust=None):
    rng = np.random.default_rng(seed)
    dt = 0.01
    for k in range(int(seconds / dt)):
        T = true_h if thrust is None else thrust
        acc = GRAVITY * T / true_h - GRAVITY + rng.normal(0.0, noise)
        est.update(acc, T, (0.0, 0.0, 0.0), dt, t0 + k * dt)
    return t0 + seconds


def test_learns_a_heavier_vehicle_and_becomes_valid_after_the_hysteresis():
    est = HoverThrustEstimator(0.43)
    t = _fly(est, 0.50, 1.0)
    assert not est.valid                       # 2 s of a small variance before it counts
    _fly(est, 0.50, 5.0, t0=t)
    assert est.valid
    assert est.hover_thrust == pytest.approx(0.50, abs=0.005)


def test_a_lasting_change_is_followed_and_outliers_are_not():
    est = HoverThrustEstimator(0.43)
    t = _fly(est, 0.43, 10.0)
    assert est.hover_thrust == pytest.approx(0.43, abs=0.005)
    # one wild sample (a bump on landing gear, a gust) moves it little
    est.update(40.0, 0.43, (0, 0, 0), 0.01, t)
    assert est.hover_thrust == pytest.approx(0.43, abs=0.01)
    # a payload dropped: the vehicle is lighter for good; with PX4's small process noise the
    # estimate follows in tens of seconds
    _fly(est, 0.36, 30.0, t0=t + 0.01, seed=1)
    assert est.hover_thrust == pytest.approx(0.36, abs=0.01)


def test_the_estimate_stays_in_the_allowed_range():
    est = HoverThrustEstimator(0.43)
    _fly(est, 0.95, 20.0, thrust=0.9)         # asks for more than HTE_THR_RANGE allows
    assert est.hover_thrust <= 0.43 + 0.2 + 1e-9


def test_rejects_a_bad_initial_value():
    with pytest.raises(ValueError, match="hover thrust"):
        HoverThrustEstimator(1.2)


def test_pid_replica_learns_the_outdoor_mass_in_flight():
    """+15 % mass (the outdoor profile): the replica starts from the nominal hover thrust and
    takes the learnt one; with MPC_USE_HTE off it keeps the nominal one."""
    from services.controller.laws import make_law
    from services.controller.trajectories import bench_trajectory
    from services.shared.airframes import f450_jetson
    from services.sim.closed_loop import simulate
    from services.sim.quadrotor import Quadrotor
    ref = bench_trajectory()
    quad = Quadrotor(f450_jetson(), seed=0, disturbances="outdoor")
    quad.reset(ref(0.0).pos, 0.0)
    law = make_law("pid", quad.limits)
    simulate(quad, law, ref, 30.0, control_hz=100)
    true_h = quad.true_airframe.mass_kg * GRAVITY / quad.airframe.thrust_max_n
    assert law.hover_thrust_initial == pytest.approx(true_h / 1.15, rel=0.01)
    assert law.hte.valid
    assert law.hover_thrust == pytest.approx(true_h, abs=0.01)
    from services.controller.config import ControllerConfig
    from services.shared.px4_pid import PidGains
    quad = Quadrotor(f450_jetson(), seed=0, disturbances="outdoor")
    quad.reset(ref(0.0).pos, 0.0)
    fixed = make_law("pid", quad.limits, ControllerConfig(pid=PidGains(mpc_use_hte=False)))
    simulate(quad, fixed, ref, 30.0, control_hz=100)
    assert fixed.hte is None and fixed.hover_thrust == law.hover_thrust_initial
