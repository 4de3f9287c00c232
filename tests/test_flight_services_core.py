"""The flight services' logic without the bus: the controller's ControlCore (mode changes,
staleness, idle, extrapolation) and the sim runtime's parts (setpoint validation, the zenoh-link
autopilot's failsafe on the real simulator, the real-time pacer, rate divider, camera worker)."""
import math
import threading

import numpy as np
import pytest

from sar_app.config import SarConfig
from services.common.messages import AttitudeSetpointMsg, ReferenceMsg, VehicleStateMsg
from services.controller.core import ControlCore, reference_at, vehicle_limits
from services.sim.failsafe import FailsafeMode
from services.sim.sim_runtime import (CameraWorker, PoseSnapshot, RateDivider, RealTimePacer,
                                      ZenohLinkAutopilot, setpoint_from_msg, start_position,
                                      vehicle_index)

from conftest import wait_until

CFG = SarConfig()


def _core(law="sfthosmc"):
    return ControlCore(law, vehicle_limits(CFG.shared), CFG.controller)


def _state(z=5.0, armed=True, landed=False, stamp=1.0):
    return VehicleStateMsg(stamp=stamp, pos=[0.0, 0.0, z], armed=armed, landed=landed)


def _ref(mode="track", z=6.0, stamp=1.0, **kw):
    return ReferenceMsg(stamp=stamp, pos=[0.5, 0.0, z], mode=mode, **kw)


def test_core_publishes_nothing_without_reference_or_with_stale_inputs():
    core = _core()
    assert core.tick(None, math.inf, _ref(), 0.0).setpoint is None
    assert core.tick(_state(), 0.0, None, math.inf).setpoint is None
    d = core.tick(_state(), 0.0, _ref(), 0.0)
    assert d.setpoint is not None and d.mode == "track"
    assert d.setpoint.ref_stamp == 1.0 and d.setpoint.law == "sfthosmc"
    assert d.setpoint.thrust_n > 0 and len(d.setpoint.q_d) == 4
    stale = core.tick(_state(), CFG.controller.state_timeout_s + 0.01, _ref(), 0.0)
    assert stale.setpoint is None and stale.mode == "stale" and stale.reset
    old_ref = core.tick(_state(), 0.0, _ref(), CFG.controller.reference_timeout_s + 0.01)
    assert old_ref.setpoint is None and old_ref.mode == "none"


def test_core_resets_integrators_on_mode_changes_but_not_on_lift_off():
    core = _core()
    core.tick(_state(), 0.0, _ref(), 0.0)
    for _ in range(50):
        d = core.tick(_state(), 0.0, _ref(), 0.0)
        assert not d.reset
    wound = np.linalg.norm(core.law.sigma)
    assert wound > 0.1                                   # integrating in track
    assert core.tick(_state(), 0.0, _ref("hold"), 0.0).reset   # track -> hold
    assert np.linalg.norm(core.law.sigma) < 0.05 * wound  # fresh: one step's worth only
    assert core.tick(_state(), 0.0, _ref("track"), 0.0).reset  # hold -> track
    # touch-down after a flight resets; lift-off does not (the z integrator lifts the
    # payload), nor does the landed flag flickering as the skids leave the ground
    assert core.tick(_state(z=0.0, landed=True), 0.0, _ref(), 0.0).reset
    assert not core.tick(_state(z=0.0, landed=True), 0.0, _ref(), 0.0).reset
    for z, landed in ((0.02, False), (0.0, True), (0.05, False), (0.0, True), (0.3, False),
                      (0.8, False), (2.0, False)):
        assert not core.tick(_state(z=z, landed=landed), 0.0, _ref(), 0.0).reset, (z, landed)
    assert core.tick(_state(z=0.0, landed=True), 0.0, _ref(), 0.0).reset
    # disarmed: reset, and held at zero while disarmed
    assert core.tick(_state(armed=False, landed=True, z=0.0), 0.0, _ref(), 0.0).reset
    for _ in range(20):
        core.tick(_state(armed=False, landed=True, z=0.0), 0.0, _ref(), 0.0)
    assert np.all(core.law.sigma == 0.0) and np.all(core.law.w == 0.0)


def test_core_idle_keeps_vehicle_on_ground_and_stays_silent_in_the_air():
    core = _core("pid")
    d = core.tick(_state(z=0.0, landed=True), 0.0, _ref("idle"), 0.0)
    assert d.setpoint is not None
    assert d.setpoint.thrust_n == pytest.approx(vehicle_limits(CFG.shared).thrust_min_n)
    assert d.setpoint.q_d == pytest.approx([1.0, 0.0, 0.0, 0.0])
    assert core.tick(_state(z=5.0, landed=False), 0.0, _ref("idle"), 0.0).setpoint is None


def test_core_rejects_bad_inputs_without_raising():
    core = _core()
    bad = _ref()
    bad.pos = [float("nan"), 0.0, 1.0]
    d = core.tick(_state(), 0.0, bad, 0.0)
    assert d.setpoint is None and d.mode == "invalid" and "reference.pos" in core.last_reason
    d = core.tick(_state(), 0.0, _ref(mode="circle"), 0.0)
    assert d.setpoint is None and "mode" in core.last_reason
    with pytest.raises(ValueError, match="unknown law"):
        _core("lqr")


def test_reference_extrapolation_is_clamped():
    msg = ReferenceMsg(stamp=10.0, pos=[0.0, 0.0, 5.0], vel=[2.0, 0.0, 0.0], acc=[1.0, 0.0, 0.0],
                       yaw=0.1, yaw_rate=0.5)
    r = reference_at(msg, 10.04, 0.1)
    assert r.pos[0] == pytest.approx(2.0 * 0.04 + 0.5 * 0.04 ** 2)
    assert r.vel[0] == pytest.approx(2.04) and r.yaw == pytest.approx(0.12)
    r = reference_at(msg, 12.0, 0.1)   # far ahead: only max_dt
    assert r.pos[0] == pytest.approx(0.2 + 0.005)


def test_setpoint_validation_names_the_bad_field():
    ok = setpoint_from_msg(AttitudeSetpointMsg(thrust_n=10.0, q_d=[2.0, 0.0, 0.0, 0.0]))
    assert ok.q_d == pytest.approx([1.0, 0, 0, 0])
    for msg, what in ((AttitudeSetpointMsg(thrust_n=float("nan")), "thrust_n"),
                      (AttitudeSetpointMsg(thrust_n=-1.0), "thrust_n"),
                      (AttitudeSetpointMsg(q_d=[1.0, 0.0, 0.0]), "q_d"),
                      (AttitudeSetpointMsg(q_d=[0.0, 0.0, 0.0, 0.0]), "q_d"),
                      (AttitudeSetpointMsg(q_d=[1.0, float("inf"), 0.0, 0.0]), "q_d"),
                      (AttitudeSetpointMsg(yaw_rate_ff=float("nan")), "yaw_rate_ff")):
        with pytest.raises(ValueError, match=what):
            setpoint_from_msg(msg)


def test_start_positions_per_vehicle():
    sim = CFG.sim.model_copy(update={"home_offset_m": (5.0, -2.0, 0.0)})
    assert vehicle_index("v0") == 0 and vehicle_index("v12") == 12 and vehicle_index("lead") == 0
    np.testing.assert_allclose(start_position(sim, 2), [11.0, -2.0, 0.0])
    with pytest.raises(ValueError, match="home_offset_m"):
        SarConfig.model_validate({"sim": {"home_offset_m": [0, 0, 3]}})


def test_zenoh_link_autopilot_arms_holds_then_lands_on_the_simulator():
    """Fly a hover setpoint stream on the real Quadrotor, cut it: HOLD after COM_OF_LOSS_T
    (position kept), LAND after hold_s, disarmed once on the ground; a new stream re-arms."""
    from services.sim.quadrotor import Quadrotor
    cfg = SarConfig.model_validate({"sim": {"failsafe": {"hold_s": 2.0}}})
    quad = Quadrotor(cfg.sim.airframe, cfg.sim, seed=1)
    quad.reset((0.0, 0.0, 4.0), 0.0, airborne=True)
    ap = ZenohLinkAutopilot(quad, cfg.sim.failsafe)
    core = _core("pid")
    dt = 0.01
    t = 0.0
    assert ap.decide(t, dt).thrust_n == 0.0 and not ap.armed   # no stream: idle, unarmed
    ref = ReferenceMsg(pos=[0.0, 0.0, 4.0])
    modes = []
    for k in range(1200):
        if k < 300:   # 3 s of setpoints, then silence
            tr = quad.measured()
            st = VehicleStateMsg(stamp=t, pos=list(tr.pos), vel=list(tr.vel), q=list(tr.q),
                                 armed=True, landed=quad.on_ground)
            ap.setpoint_arrived(t, setpoint_from_msg(core.tick(st, 0.0, ref, 0.0).setpoint))
        sp = ap.decide(t, dt)
        quad.step(sp, dt)
        t = quad.t
        modes.append((t, ap.mode, quad.truth.pos[2], ap.armed))
    first = {}
    for tt, m, z, armed in modes:
        first.setdefault(m, (tt, z))
    assert FailsafeMode.HOLD in first and FailsafeMode.LAND in first
    t_hold, z_hold = first[FailsafeMode.HOLD]
    assert 3.9 < t_hold < 4.2 and abs(z_hold - 4.0) < 0.3
    t_land, _ = first[FailsafeMode.LAND]
    assert t_land - t_hold == pytest.approx(2.0, abs=0.05)
    assert quad.on_ground and not ap.armed and quad.truth.pos[2] < 0.05
    ap.setpoint_arrived(t, setpoint_from_msg(AttitudeSetpointMsg(thrust_n=1.0)))
    ap.decide(t, dt)
    assert ap.armed and ap.mode is FailsafeMode.NORMAL


def test_pacer_catches_up_then_drops_long_lags():
    p = RealTimePacer(100.0, 0.01, 0.25)
    assert p.owed(100.0, 0.0) == 0
    assert p.owed(100.055, 0.0) == 5            # a short stall: catch up
    assert p.owed(101.0, 0.0) == 25 and p.overruns == 1   # 1 s behind: only 0.25 s kept
    assert p.dropped_s == pytest.approx(0.75)
    assert p.next_due(0.0) == pytest.approx(100.76)


def test_rate_divider_skips_missed_periods():
    d = RateDivider(10.0)
    assert d.due(0.0) and not d.due(0.05) and d.due(0.1)
    assert d.due(0.55) and not d.due(0.58) and d.due(0.6)


class _GatedCamera:
    """A camera whose captures wait for `gate` (a render slower than the trigger)."""

    def __init__(self):
        self.gate = threading.Event()
        self.index = 0
        self.started = threading.Event()

    def capture(self, t, pos, q, body_rates, velocity):
        self.started.set()
        self.gate.wait(5.0)
        return (self.index, t)


def _snap(t=0.0):
    return PoseSnapshot(t, np.array([0.0, 0.0, 15.0]), np.array([1.0, 0, 0, 0]), np.zeros(3),
                        np.zeros(3))


def test_camera_worker_on_a_wall_clock_skips_instead_of_queueing():
    published = []
    w = CameraWorker(published.append, camera=None)
    assert w.offer(_snap()) is None and w.skipped == 0   # no world yet: nothing rendered or counted
    cam = w.camera = _GatedCamera()
    assert w.offer(_snap()) == 0
    assert cam.started.wait(5.0)
    for _ in range(5):
        assert w.offer(_snap()) is None
    assert w.skipped == 5 and w.backlog == 1
    cam.gate.set()
    assert wait_until(lambda: len(published) == 1, 5)
    assert published == [(0, 0.0)] and w.stats()["frames"] == 1
    assert wait_until(lambda: w.backlog == 0, 5)
    w.close()


def test_camera_worker_in_lockstep_renders_every_shot_in_order():
    published = []
    w = CameraWorker(published.append, camera=None, lossless=True)
    cam = w.camera = _GatedCamera()
    numbers = [w.offer(_snap(0.1 * k)) for k in range(4)]
    assert numbers == [0, 1, 2, 3] and w.skipped == 0 and w.backlog == 4
    cam.gate.set()
    assert wait_until(lambda: w.done == 4, 5)
    # each frame carries its shot's number, whatever the camera counted before
    assert published == [(k, pytest.approx(0.1 * k)) for k in range(4)]
    low = PoseSnapshot(0.0, np.array([0.0, 0.0, 0.5]), np.array([1.0, 0, 0, 0]), np.zeros(3),
                       np.zeros(3))
    assert w.offer(low) is None and w.offered == 4      # on the ground: no shot at all
    w.close()
