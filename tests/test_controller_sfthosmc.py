"""SFTHOSMC (CONTROL-NOTES eq. 8-17): leakage bound on w, finite-time convergence, anti-windup."""
import math

import numpy as np
import pytest

from services.common.flight import GRAVITY, Reference, VehicleLimits, VehicleState
from services.controller.config import SfthosmcGains
from services.controller.plant import PointMassParams, PointMassQuad
from services.controller.sfthosmc import Sfthosmc, eq17_bound

LIM = VehicleLimits(mass_kg=1.5, thrust_max_n=34.0, thrust_min_n=4.08, tilt_max_rad=math.radians(45))


def test_alpha_is_the_one_exponent_parameter():
    law = Sfthosmc(LIM, SfthosmcGains(alpha=0.78, time_scale=1.0))  # printed gains
    assert law.alpha1 == pytest.approx(0.78 / 1.22)
    assert law.alpha2 == pytest.approx(0.78)
    np.testing.assert_allclose(law.w_bound, 6.4 / 0.7)


def test_w_stays_within_k2_over_k3():
    rng = np.random.default_rng(1)
    law = Sfthosmc(LIM, SfthosmcGains(anti_windup="none"))  # integrate even while saturated
    bound = law.w_bound
    worst = 0.0
    for k in range(3000):
        # wild, sign-persistent states drive w towards its bound; large dt too
        st = VehicleState(pos=rng.normal(0, 5, 3) + (20 if k < 1500 else -20),
                          vel=rng.normal(0, 3, 3))
        law.update(st, Reference(), float(rng.uniform(0.001, 0.2)))
        worst = max(worst, float(np.max(np.abs(law.w) / bound)))
        assert np.all(np.abs(law.w) <= bound + 1e-12)
    assert worst > 0.99  # it did get pushed to the bound, so the check meant something


def test_saturation_binding_is_counted_per_level_and_axis():
    law = Sfthosmc(LIM, SfthosmcGains())
    g = law.gains
    # far off in x only, at rest: eq. 8's e1 term binds on x, nothing binds on y (exact)
    for _ in range(10):
        law.update(VehicleState(pos=np.array([50.0, 0.0, 0.0])), Reference(), 0.01)
    b = law.binding()
    assert set(b) == {"e1", "e2", "s", "limiter"}
    assert b["e1"][0] == 1.0 and b["e1"][1] == 0.0 and b["e2"][1] == 0.0
    # near the reference nothing binds
    fresh = Sfthosmc(LIM, g)
    for _ in range(10):
        fresh.update(VehicleState(pos=np.array([1e-4, 0.0, 0.0])), Reference(), 0.01)
    assert all(v == [0.0, 0.0, 0.0] for k, v in fresh.binding().items() if k != "limiter")


def test_eq17_bound_formula():
    g = SfthosmcGains(time_scale=1.0)  # the paper's printed gains
    b = eq17_bound(g, [1.0, 2.0, 0.5])
    assert b[0] == pytest.approx((7.5 + 3.2) * 4 + 3.65 * 5.8 + 6.4 / 0.7 + 1.0)
    assert b[2] == pytest.approx((4 + 1.7) * 4 + 3.65 * 5.8 + 6.4 / 0.7 + 0.5)


def _first_entry_and_stay(t, err_norm, radius):
    outside = np.nonzero(err_norm > radius)[0]
    if len(outside) == len(t):
        return math.inf
    return t[outside[-1] + 1] if len(outside) else t[0]


def test_finite_time_convergence_double_integrator_with_disturbance():
    """xi_ddot = F_d + d (eq. 4 with the virtual control applied exactly), 2 m offset per axis,
    a constant lumped disturbance well inside what w can cancel (|d| < k2/k3). The paper's
    printed gains (time_scale 1): on an ideal plant they converge without limit-cycling."""
    law = Sfthosmc(LIM, SfthosmcGains(time_scale=1.0))
    dt = 0.01
    p = np.array([2.0, -2.0, 12.0])
    v = np.zeros(3)
    d = np.array([1.5, -1.0, 0.8])
    ref = Reference(pos=np.array([0.0, 0.0, 10.0]))
    ts, errs = [], []
    for k in range(1200):
        law.set_integration_enabled(True)
        f = law.desired_acceleration(VehicleState(pos=p, vel=v), ref, dt)
        law.after_limits(np.zeros(3, bool), dt)
        v = v + (f + d) * dt
        p = p + v * dt
        ts.append((k + 1) * dt)
        errs.append(np.linalg.norm(p - ref.pos))
    t_in = _first_entry_and_stay(np.array(ts), np.array(errs), 0.05)
    assert t_in < 8.0, f"entered the 5 cm ball for good only at {t_in}"
    assert errs[-1] < 0.01


def test_finite_time_convergence_on_lagged_quadrotor():
    """The full law (limiter + extraction) on the point-mass quadrotor with attitude and thrust
    lag, drag, +15 % unmodelled mass, and a 4 m/s wind (printed gains, time_scale 1)."""
    v = PointMassQuad(PointMassParams(mass_kg=1.5, thrust_max_n=34.0, mass_factor=1.15,
                                      wind_mps=(4.0, -2.0, 0.0)))
    law = Sfthosmc(v.limits, SfthosmcGains(time_scale=1.0))
    target = np.array([0.0, 0.0, 10.0])
    v.reset(target + [2.0, 0.0, 0.0])
    v.thrust = 1.15 * 1.5 * GRAVITY
    ref = Reference(pos=target)
    ts, errs = [], []
    for k in range(1500):
        v.step(law.update(v.measured(), ref, 0.01), 0.01)
        ts.append(v.t)
        errs.append(np.linalg.norm(v.pos - target))
    t_in = _first_entry_and_stay(np.array(ts), np.array(errs), 0.05)
    assert t_in < 12.0, f"entered the 5 cm ball for good only at {t_in}"


def test_anti_windup_freezes_saturated_axes_and_reset_zeroes():
    # printed gains (time_scale 1): 200 m away they saturate x from the first step
    law = Sfthosmc(LIM, SfthosmcGains(time_scale=1.0))
    far = Reference(pos=np.array([200.0, 0.0, 10.0]))
    st = VehicleState(pos=np.array([0.0, 0.0, 10.0]))
    for _ in range(100):
        sp = law.update(st, far, 0.01)
    assert sp.saturated
    assert law.sigma[0] == 0.0 and law.w[0] == 0.0   # x cut by the tilt limit: held
    law.set_integration_enabled(False)
    near = Reference(pos=np.array([0.5, 0.0, 10.2]))
    law.update(st, near, 0.01)
    assert np.all(law.sigma == 0.0)                    # on the ground / mode change: held
    law.set_integration_enabled(True)
    law.update(st, near, 0.01)
    assert law.sigma[0] != 0.0
    law.reset()
    assert np.all(law.sigma == 0.0) and np.all(law.w == 0.0)


def test_finite_time_convergence_on_the_simulator():
    """2 m offset per horizontal axis and 1 m in z on the 6-DOF simulator with its PX4-like
    inner loop (nominal profile). time_scale 2: the paper's gains, homogeneously slowed to fit
    PX4's default attitude loop (with the printed gains hover limit-cycles at about +-0.3 m)."""
    from services.shared.airframes import f450_jetson
    from services.sim.closed_loop import simulate
    from services.sim.quadrotor import Quadrotor
    quad = Quadrotor(f450_jetson(), seed=0, disturbances="nominal")
    target = np.array([0.0, 0.0, 10.0])
    quad.reset(target + [2.0, -2.0, 1.0], 0.0, airborne=True)
    law = Sfthosmc(quad.limits, SfthosmcGains(time_scale=2.0))
    log = simulate(quad, law, lambda t: Reference(t=t, pos=target), 15.0)
    err = np.linalg.norm(log.pos - target, axis=1)
    t_in = _first_entry_and_stay(log.t - log.t[0], err, 0.05)
    assert t_in < 10.0, f"entered the 5 cm ball for good only at {t_in}"


def test_d_hat_is_the_nominal_drag_at_the_reference_velocity():
    """On the reference (zero error, fresh law) F_d is xi_d_ddot minus d_hat, where d_hat is the
    airframe's drag at the reference velocity; off, F_d is xi_d_ddot alone."""
    lim = VehicleLimits(mass_kg=2.0, thrust_max_n=60.0, thrust_min_n=2.0,
                        drag_lin=(1.0, 1.0, 0.5), drag_quad=(0.1, 0.1, 0.0))
    v = np.array([4.0, -2.0, 1.0])
    ref = Reference(t=0.0, pos=np.zeros(3), vel=v, acc=np.array([0.5, 0.0, 0.0]))
    st = VehicleState(t=0.0, pos=np.zeros(3), vel=v.copy())
    f = Sfthosmc(lim).desired_acceleration(st, ref, 0.01)
    drag = -(np.array([1.0, 1.0, 0.5]) * v + np.array([0.1, 0.1, 0.0]) * np.abs(v) * v) / 2.0
    assert np.allclose(lim.drag_acceleration(v), drag)
    assert np.allclose(f, ref.acc - drag)
    off = Sfthosmc(lim, SfthosmcGains(drag_feedforward=False)).desired_acceleration(st, ref, 0.01)
    assert np.allclose(off, ref.acc)


def test_d_hat_removes_most_of_the_drag_error_on_the_sih_airframe():
    """PX4 SIH's 1 N/(m/s) drag on 1 kg dominates the figure-8's error; d_hat takes it out."""
    from sar_app.bench.tracking import run_trajectory_bench
    from services.controller.config import ControllerConfig
    with_ff = run_trajectory_bench(["figure8"], ("sfthosmc",))["trajectories"]["figure8"]
    cfg = ControllerConfig(sfthosmc=SfthosmcGains(drag_feedforward=False))
    without = run_trajectory_bench(["figure8"], ("sfthosmc",), cfg=cfg)["trajectories"]["figure8"]
    assert with_ff["sfthosmc"]["rmse_3d"] < 0.25 * without["sfthosmc"]["rmse_3d"]
