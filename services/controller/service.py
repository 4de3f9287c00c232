"""The position-controller service: state + reference in, attitude + thrust setpoints out.

    python -m sar_app.service services.controller.service --vehicle v0 [--law sfthosmc|pid|smc]

Subscribes its vehicle's `state` (VehicleState) and `reference` (Reference), runs the law
(services.controller.laws.make_law; default controller.law) at controller.control_hz in SIM time
(ctx.clock, services/common/clock.py) and publishes `setpoint/attitude` with ref_stamp = the
stamp of the state it answers. With controller.sync_to_state (default) each tick runs as soon as
a new state arrives, at that state's stamp (at most control_hz; a sim-time timer notices when
states stop), so the setpoint answers the newest state without waiting up to a period: in
lockstep the sim holds the next tick until this answer arrives. Otherwise a free-running timer.

`ControlCore` holds everything but the bus, so it can be driven directly:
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
Health info: loop rate achieved, publish rate, compute time per update, overruns, mode.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from services.common.flight import AttitudeThrust, Reference, VehicleState
from services.common.frames import euler_to_quat, quat_to_euler
from services.common.messages import AttitudeSetpointMsg, ReferenceMsg, VehicleStateMsg
from services.common.service import ServiceContext
from services.controller.laws import LAW_NAMES, make_law


NAME = "controller"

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


def vehicle_limits(cfg):
    """The NOMINAL airframe's limits (the controller does not know the true mass)."""
    from services.shared.airframes import get_airframe
    return get_airframe(cfg.sim.airframe).limits(cfg.sim.thr_min, cfg.sim.tilt_max_deg)


def add_args(parser) -> None:
    parser.add_argument("--law", choices=LAW_NAMES, default=None,
                        help="position law (default: controller.law from the config)")


# lockstep: how long (wall s) a state waits for the reference it must be answered with. It is
# on its way (the planner ticked before the sim moved on); a loaded machine can delay it by tens
# of ms, and an answer with an older reference would make the run depend on the machine. After
# one such wait ran out (a planner gone) no state waits again until a reference comes.
REF_WAIT_WALL_S = 1.0


class ControllerLoop:
    """The service's timing around ControlCore: when to tick, with which inputs, and the
    health figures. With controller.sync_to_state each new state is answered at once on the
    bus's receive thread (as PX4's position loop runs on each new estimate; in lockstep the
    sim holds the next tick until this answer arrives), at the state's own stamp, no closer
    than 0.9 periods (a faster state stream is thinned to control_hz); the same state again
    (the sim asking once more after a lost message) gets the same answer again, the law not
    stepped twice. A sim-time timer on the main thread notices when states stop. Without
    sync_to_state a free-running sim-time timer ticks."""

    def __init__(self, ctx: ServiceContext, core: ControlCore, sync: bool):
        self.ctx, self.core = ctx, core
        self.clock = ctx.clock
        self.dt = core.dt
        self.sync = sync
        self.lock = threading.Lock()
        self.window_t0: float | None = None   # sim time the rate window began (report)
        self.state_msg: VehicleStateMsg | None = None
        # the last few references: in lockstep a state at T is answered with the newest one
        # stamped before T (the planner's tick at T may or may not have arrived: a race)
        self.refs: collections.deque = collections.deque(maxlen=4)
        self.ref_cv = threading.Condition()
        self.ref_late = False   # a reference wait ran out (see REF_WAIT_WALL_S)
        self.waiting: tuple | None = None   # (state, wall) held for its reference
        self.lockstep = bool(ctx.clock.lockstep)
        self.ref_period = 1.0 / ctx.cfg.planner.service.tick_hz
        ctx.bus.subscribe_topic("reference", self.on_reference, ctx.vehicle)
        self.pub = ctx.bus.publisher("setpoint/attitude")
        self.last_tick = -math.inf
        self.last_sp: AttitudeSetpointMsg | None = None
        self.ticks = self.published = self.overruns = 0
        self.comp_sum = self.comp_max = 0.0
        self.comp_n = 0
        self.last_mode = None
        self.state_age = math.inf

    def on_reference(self, _key, ref: ReferenceMsg) -> None:
        with self.ref_cv:
            self.refs.append(ref)
            self.ref_late = False
        with self.lock:
            w = self.waiting
            if w is not None and self._reference_ready(w[0].stamp):
                self.waiting = None
                self._answer(w[0])

    def _reference_ready(self, stamp: float) -> bool:
        """Lockstep: the planner's tick just before the state's stamp has arrived (it was
        sent before that state, but the bus may deliver the two in either order), or none
        is coming (no planner yet, one that stopped, a wait that ran out)."""
        with self.ref_cv:
            if not self.lockstep or not self.refs or self.ref_late:
                return True
            needed = math.floor((stamp - 1e-6) / self.ref_period) * self.ref_period
            return self.refs[-1].stamp >= needed - 1e-6 or stamp - self.refs[-1].stamp >= 1.0

    def _reference_for(self, stamp: float) -> ReferenceMsg | None:
        """Wall clock: the newest reference. Lockstep: the newest one stamped before the
        state (the planner's tick before it)."""
        with self.ref_cv:
            if not self.refs:
                return None
            if not self.lockstep:
                return self.refs[-1]
            older = [r for r in self.refs if r.stamp < stamp - 1e-6]
            return older[-1] if older else self.refs[0]

    def on_state(self, _key, st: VehicleStateMsg) -> None:
        with self.lock:
            self.state_msg = st
            if not self.sync:
                return
            if st.stamp == self.last_tick and self.last_sp is not None:
                self.pub.put(self.last_sp, stamp=st.stamp)
                return
            if st.stamp < self.last_tick + 0.9 * self.dt:
                return
            if not self._reference_ready(st.stamp):
                # answered when its reference comes (on_reference), never by blocking this
                # thread: the bus delivers the reference on it too
                self.waiting = (st, time.monotonic())
                return
            self.waiting = None
            self._answer(st)

    def _answer(self, st: VehicleStateMsg) -> None:
        if st.stamp - self.last_tick > 5 * self.dt and self.last_tick > -math.inf:
            self.overruns += 1
        self.last_tick = st.stamp
        self._tick(max(st.stamp, self.clock.now()), st)

    def check_stale(self) -> None:
        """Main thread: a state whose reference did not come within REF_WAIT_WALL_S is
        answered with the one there is; a tick when states have stopped for 1.5 periods of
        sim time."""
        with self.lock:
            w = self.waiting
            if w is not None:
                if time.monotonic() - w[1] > REF_WAIT_WALL_S:
                    with self.ref_cv:
                        self.ref_late = True
                    self.waiting = None
                    self._answer(w[0])
                return
            now = self.clock.now()
            if now >= self.last_tick + 1.5 * self.dt:
                self.last_tick = now
                self._tick(now, self.state_msg)

    def timer_tick(self) -> None:
        with self.lock:
            now = self.clock.now()
            if now < self.last_tick + self.dt:
                return
            if now - self.last_tick > 5 * self.dt and self.last_tick > -math.inf:
                self.overruns += 1   # stall: skip, don't burst
                self.last_tick = now
            else:
                self.last_tick += self.dt
            self._tick(now, self.state_msg)

    def _tick(self, now: float, st) -> None:
        self.ticks += 1
        r = self._reference_for(st.stamp if st is not None else now)
        # ages in sim seconds, from the messages' own stamps (the run's clock)
        self.state_age = max(0.0, now - st.stamp) if st is not None else math.inf
        ref_age = max(0.0, now - r.stamp) if r is not None else math.inf
        d = self.core.tick(st, self.state_age, r, ref_age)
        self.last_sp = d.setpoint
        if d.setpoint is not None:
            self.pub.put(d.setpoint, stamp=now)
            self.published += 1
            self.comp_sum += d.compute_s
            self.comp_max = max(self.comp_max, d.compute_s)
            self.comp_n += 1
        if d.mode != self.last_mode:
            self.ctx.log.info("mode %s -> %s%s", self.last_mode, d.mode,
                              f" ({self.core.last_reason})" if d.mode == "invalid" else "")
            self.last_mode = d.mode

    def report(self, sim_now: Callable[[], float]) -> None:
        """Publish the window's rates. The window's end and the counters are read and reset
        under the lock in one step: a state answered between the two would count a tick in
        one window and its sim time in the next."""
        with self.lock:
            t = sim_now()
            if self.window_t0 is None or not math.isfinite(self.window_t0):
                self.window_t0 = t     # the first window starts now, its counts from zero
                self.ticks = self.published = self.comp_n = 0
                self.comp_sum = self.comp_max = 0.0
                return
            span_sim = max(t - self.window_t0, 1e-9)
            self.window_t0 = t
            cfg, core = self.ctx.cfg, self.core
            self.ctx.bus.info.update(
                law=core.law_name, mode=self.last_mode,
                loop_hz=round(self.ticks / span_sim, 1),
                publish_hz=round(self.published / span_sim, 1),
                target_hz=cfg.controller.control_hz,
                compute_us_mean=round(self.comp_sum / max(self.comp_n, 1) * 1e6, 1),
                compute_us_max=round(self.comp_max * 1e6, 1), overruns=self.overruns,
                resets=core.resets, invalid_inputs=core.invalid,
                state_age_ms=round(self.state_age * 1e3, 1)
                if math.isfinite(self.state_age) else None)
            self.ticks = self.published = self.comp_n = 0
            self.comp_sum = self.comp_max = 0.0


def run(ctx: ServiceContext) -> None:
    cfg = ctx.cfg
    law_name = getattr(ctx.args, "law", None) or cfg.controller.law
    core = ControlCore(law_name, vehicle_limits(cfg), cfg.controller)
    sync = cfg.controller.sync_to_state
    loop = ControllerLoop(ctx, core, sync)
    clock = ctx.clock
    ctx.log.info("law %s at %g Hz (sim), %s clock", law_name, cfg.controller.control_hz,
                 cfg.run.clock)
    ctx.bus.subscribe_topic("state", loop.on_state, ctx.vehicle)
    w_last = time.monotonic()

    def sim_now() -> float:
        # answering states: the last state's stamp is exact; the lockstep clock's last tick
        # may trail it by a whole publish period
        return loop.last_tick if sync and math.isfinite(loop.last_tick) else clock.now()
    while not ctx.stopping.is_set():
        if sync:
            ctx.stopping.wait(0.5 * loop.dt / max(clock.speed, 1.0) if not clock.lockstep
                              else 0.02)
            loop.check_stale()
        else:
            clock.wait_until(loop.last_tick + loop.dt, ctx.stopping)
            loop.timer_tick()
        w = time.monotonic()
        if w - w_last >= 1.0:
            loop.report(sim_now)
            w_last = w
