"""Setpoint-loss failsafe, lockstep simulate() and the sim bench of services/sim."""

import numpy as np
import pytest

from services.common.flight import Reference
from sar_app.bench.sim import bench_sim, figure_eight_reference
from services.sim.failsafe import FailsafeMode, HoldLandLaw, SetpointLossFailsafe
from services.sim.closed_loop import FlightLog, simulate
from services.sim.quadrotor import Quadrotor


def test_failsafe_timing_in_sim_time():
    fs = SetpointLossFailsafe(loss_timeout_s=1.0, hold_s=5.0, land_speed_m_s=0.7)
    modes = {}
    pos = np.array([1.0, 2.0, 10.0])
    for k in range(1, 1201):
        t = k * 0.01
        if t <= 2.0:
            fs.setpoint_received(t)
        m = fs.update(t, pos, on_ground=t > 11.0)
        modes.setdefault(m, t)
    assert FailsafeMode.NORMAL in modes
    assert modes[FailsafeMode.HOLD] == pytest.approx(3.0 + 0.01, abs=0.011)
    assert modes[FailsafeMode.LAND] == pytest.approx(modes[FailsafeMode.HOLD] + 5.0, abs=0.011)
    assert modes[FailsafeMode.LANDED] == pytest.approx(11.01, abs=0.011)
    assert np.allclose(fs.hold_pos, pos)
    r = fs.reference(9.0)
    assert r.vel[2] == 0.0 or r.vel[2] == pytest.approx(-0.7)


def test_failsafe_resumes_on_setpoints_and_rejects_bad_args():
    fs = SetpointLossFailsafe()
    fs.setpoint_received(0.0)
    assert fs.update(1.5, (0, 0, 5)) is FailsafeMode.HOLD
    fs.setpoint_received(1.6)
    assert fs.update(1.6, (0, 0, 5)) is FailsafeMode.NORMAL
    with pytest.raises(ValueError, match="loss_timeout_s"):
        SetpointLossFailsafe(loss_timeout_s=0.0)
    with pytest.raises(ValueError):
        fs.update(float("nan"), (0, 0, 0))


def test_failsafe_holds_then_lands_the_simulated_vehicle():
    quad = Quadrotor("f450_jetson")
    quad.reset(pos=(2.0, -1.0, 6.0), airborne=True)
    fs = SetpointLossFailsafe(loss_timeout_s=1.0, hold_s=2.0, land_speed_m_s=0.7)
    hold = HoldLandLaw(quad.limits)
    fs.setpoint_received(0.0)        # one setpoint, then silence
    dt = 0.01
    zs, modes = [], []
    for _ in range(int(20 / dt)):
        s = quad.measured()
        mode = fs.update(quad.t, s.pos, quad.on_ground)
        if mode is FailsafeMode.NORMAL:
            sp = hold.update(s, Reference(pos=np.array([2.0, -1.0, 6.0])), dt)
        else:
            sp = hold.update(s, fs.reference(quad.t), dt)
        quad.step(sp, dt)
        zs.append(quad.truth.pos[2])
        modes.append(mode)
    assert modes[-1] is FailsafeMode.LANDED and quad.on_ground
    assert np.allclose(quad.truth.pos[:2], [2.0, -1.0], atol=0.3)
    assert quad.touchdowns and quad.touchdowns[-1][1] < 1.2
    i_hold = modes.index(FailsafeMode.HOLD)
    assert i_hold * dt == pytest.approx(1.0, abs=0.02)


def test_simulate_logs_and_tracks():
    quad = Quadrotor("f450_jetson", seed=1)
    quad.reset()
    log = simulate(quad, HoldLandLaw(quad.limits), figure_eight_reference, 20.0, control_hz=100)
    assert isinstance(log, FlightLog) and len(log) == 2000
    assert np.allclose(np.diff(log.t), 0.01)
    for name in ("pos", "vel", "euler", "meas_pos", "ref_pos", "ref_vel", "ref_acc", "acc_cmd"):
        assert getattr(log, name).shape == (2000, 3)
    assert log.thrust.shape == (2000,) and log.saturated.dtype == bool
    assert np.array_equal(log.pos, log.meas_pos)     # nominal: perfect sensors
    assert log.on_ground[0] and not log.on_ground[-1]
    assert log.rmse()[2] < 0.5 and np.all(log.rmse() < 1.5)
    assert log.meta["physics_hz"] == 500.0


def test_simulate_rejects_bad_input():
    quad = Quadrotor("f450_jetson")
    law = HoldLandLaw(quad.limits)
    with pytest.raises(ValueError, match="duration"):
        simulate(quad, law, figure_eight_reference, -1.0)
    with pytest.raises(ValueError, match="control_hz"):
        simulate(quad, law, figure_eight_reference, 1.0, control_hz=300)
    with pytest.raises(ValueError, match="reference"):
        simulate(quad, law, "circle", 1.0)
    with pytest.raises(ValueError, match="law"):
        simulate(quad, object(), figure_eight_reference, 1.0)


def test_physics_rate_is_configurable_in_simulate():
    quad = Quadrotor("f450_jetson")
    quad.reset()
    log = simulate(quad, HoldLandLaw(quad.limits), figure_eight_reference, 2.0, physics_hz=1000)
    assert log.meta["physics_hz"] == 1000.0 and quad.physics_hz == 1000.0


def test_bench_sim_reports_rtf():
    res = bench_sim(duration_s=3.0, law_name="internal")
    assert res["rtf"] > 0 and res["physics_hz"] == 500.0 and res["control_hz"] == 100.0


def test_sim_config_in_the_one_config():
    from sar_app.config import load_config
    cfg = load_config(env={}, overrides=["sim.physics_hz=1000", "sim.disturbances=outdoor"])
    assert cfg.sim.physics_hz == 1000 and cfg.sim.profiles["outdoor"].mass_factor == 1.15
    with pytest.raises(ValueError, match="rate_loop_hz"):
        load_config(env={}, overrides=["sim.physics_hz=700"])
    with pytest.raises(ValueError, match="profile"):
        load_config(env={}, overrides=["sim.disturbances=storm"])
