"""The position controller's logic without the bus: `ControlCore.tick(state, state_age_s, ...)`
once per control period, what the controller service (services/controller/service.py) runs.

ControlCore holds everything but the bus, so it can be driven directly:
- no reference yet, or none for controller.reference_timeout_s: nothing is published (the
  autopilot's own failsafe / hold applies);
- state older than controller.state_timeout_s: integrators reset, nothing published;
- integrators reset on every mode change: reference.mode switching between idle / hold /
  track, the vehicle disarming, and touch-down after a flight (not lift-off: the vertical
  integrators lift the payload); while disarmed they are held at zero;
- mode "idle": on the ground, an idle setpoint (thrust floor, level, present yaw) keeps the
  stream alive without lifting off; airborne, nothing (the autopilot holds and lands);
- the 50 Hz reference is extrapolated to the state's stamp (pos + vel dt + acc dt^2/2, |dt| <=
  controller.reference_extrapolate_max_s).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from services.common.flight import AttitudeThrust, Reference, VehicleState
from services.common.frames import euler_to_quat, quat_to_euler
from services.common.messages import AttitudeSetpointMsg, ReferenceMsg, VehicleStateMsg
from services.controller.laws import LAW_NAMES, make_law

MODES = ("idle", "hold", "track")


def state_from_msg(msg: VehicleStateMsg) -> VehicleState:
    return VehicleState(t=msg.stamp, pos=np.array(msg.pos, float), vel=np.array(msg.vel, float),
                        q=np.array(msg.q, float), omega=np.array(msg.omega, float))


def reference_at(msg: ReferenceMsg, t: float, max_dt: float) -> Reference:
    """The reference sample extrapolated from its stamp to t (|t - stamp| clamped to max_dt)."""
    dt = min(max(t - msg.stamp, -max_dt), max_dt)
    p, v, a = (np.array(x, float) for x in (msg.pos, msg.vel, msg.acc))
    return Reference(t=t, pos=p + v * dt + 0.5 * a * dt * dt, vel=v + a * dt, acc=a,
                     yaw=msg.yaw + msg.yaw_rate * dt, yaw_rate=msg.yaw_rate)


def _check_msgs(state: VehicleStateMsg, ref: ReferenceMsg) -> str | None:
    """Why these messages cannot be flown (None when they can)."""
    for name, v, n in (("state.pos", state.pos, 3), ("state.vel", state.vel, 3),
                       ("state.q", state.q, 4), ("reference.pos", ref.pos, 3),
                       ("reference.vel", ref.vel, 3), ("reference.acc", ref.acc, 3)):
        if len(v) != n or not all(math.isfinite(x) for x in v):
            return f"{name} must be {n} finite values, got {v!r}"
    if not (math.isfinite(ref.yaw) and math.isfinite(ref.yaw_rate)):
        return f"reference yaw/yaw_rate must be finite, got {ref.yaw!r}, {ref.yaw_rate!r}"
    if ref.mode not in MODES:
        return f"reference.mode must be one of {', '.join(MODES)}, got {ref.mode!r}"
    return None


@dataclass
class Decision:
    setpoint: AttitudeSetpointMsg | None
    mode: str          # what the core did: none | stale | invalid | idle | hold | track
    reset: bool        # integrators were reset this tick
    compute_s: float = 0.0


class ControlCore:
    """The service's logic, no bus: tick(...) once per control period."""

    def __init__(self, law_name: str, limits, ctrl_cfg):
        if law_name not in LAW_NAMES:
            raise ValueError(f"unknown law {law_name!r}; choose one of {', '.join(LAW_NAMES)}")
        self.cfg = ctrl_cfg
        self.law_name = law_name
        self.law = make_law(law_name, limits, ctrl_cfg)
        self.limits = limits
        self.dt = 1.0 / ctrl_cfg.control_hz
        self._phase: tuple | None = None
        self._flew = False   # airborne above takeoff_alt_m since the last touch-down
        self.resets = 0
        self.invalid = 0
        self.last_reason = ""

    def _reset(self) -> bool:
        self.law.reset()
        self.resets += 1
        return True

    def tick(self, state: VehicleStateMsg | None, state_age_s: float,
             ref: ReferenceMsg | None, ref_age_s: float) -> Decision:
        """state/ref: newest messages (None if none yet); ages in sim seconds since receipt."""
        cfg = self.cfg
        if state is None or state_age_s > cfg.state_timeout_s:
            reset = self._phase != ("stale",) and self._reset()
            self._phase = ("stale",)
            return Decision(None, "stale", reset)
        if ref is None or ref_age_s > cfg.reference_timeout_s:
            reset = self._phase != ("none",) and self._reset()
            self._phase = ("none",)
            return Decision(None, "none", reset)
        why = _check_msgs(state, ref)
        if why is not None:
            self.invalid += 1
            self.last_reason = why
            reset = self._phase != ("invalid",) and self._reset()
            self._phase = ("invalid",)
            return Decision(None, "invalid", reset)
        # A change of reference mode, disarming or touch-down is a mode change: fresh
        # integrators. Lift-off is not (the vertical integrators are lifting the payload), and
        # touch-down counts only after a flight above takeoff_alt_m: the landed flag flickers
        # as the skids leave the ground, and a reset there would drop the payload's integral.
        if not state.armed:
            vehicle, self._flew = "disarmed", False
        else:
            if state.landed and self._flew:
                self._flew = False                                   # touch-down
            elif not state.landed and state.pos[2] > cfg.takeoff_alt_m:
                self._flew = True
            vehicle = "air" if self._flew else "ground"
        phase = (ref.mode, vehicle)
        reset = False
        if phase != self._phase:
            lift_off = self._phase == (ref.mode, "ground") and vehicle == "air"
            if not lift_off:
                reset = self._reset()
            self._phase = phase
        self.law.set_integration_enabled(state.armed and ref.mode != "idle")
        t0 = time.perf_counter()
        st = state_from_msg(state)
        if ref.mode == "idle":
            if not state.landed:
                return Decision(None, "idle", reset)
            yaw = quat_to_euler(st.q)[2]
            sp = AttitudeThrust(thrust_n=self.limits.thrust_min_n, q_d=euler_to_quat(0.0, 0.0, yaw))
        else:
            r = reference_at(ref, state.stamp, cfg.reference_extrapolate_max_s)
            if ref.mode == "hold":   # hold: the point, at rest
                r.vel = np.zeros(3)
                r.acc = np.zeros(3)
                r.yaw_rate = 0.0
                r.pos = np.array(ref.pos, float)
                r.yaw = ref.yaw
            sp = self.law.update(st, r, self.dt)
        msg = AttitudeSetpointMsg(thrust_n=float(sp.thrust_n), q_d=[float(x) for x in sp.q_d],
                                  yaw_rate_ff=float(sp.yaw_rate_ff),
                                  acc_cmd=[float(x) for x in sp.acc_cmd], law=self.law_name,
                                  saturated=bool(sp.saturated), ref_stamp=float(state.stamp))
        return Decision(msg, ref.mode, reset, time.perf_counter() - t0)


def vehicle_limits(facts):
    """The NOMINAL airframe's limits (the controller does not know the true mass), from the
    run's shared facts (services.common.config.SharedFacts: airframe, thr_min, tilt_max_deg)."""
    from services.shared.airframes import get_airframe
    return get_airframe(facts.airframe).limits(facts.thr_min, facts.tilt_max_deg)
