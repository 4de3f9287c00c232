"""The position-controller service: state + reference in, attitude + thrust setpoints out.

    python -m sar_app.service services.controller.service --vehicle v0 [--law sfthosmc|pid|smc]

Subscribes its vehicle's `state` (VehicleState) and `reference` (Reference), runs the law
(services.controller.laws.make_law; default controller.law) at controller.control_hz in SIM time
(ctx.clock, services/common/clock.py) and publishes `setpoint/attitude` with ref_stamp = the
stamp of the state it answers. With controller.sync_to_state (default) each tick runs as soon as
a new state arrives, at that state's stamp (at most control_hz; a sim-time timer notices when
states stop), so the setpoint answers the newest state without waiting up to a period: in
lockstep the sim holds the next tick until this answer arrives. Otherwise a free-running timer.

The logic is `ControlCore` (services/controller/core.py), which holds everything but the bus;
this module is its adapter: subscriptions, the loop and its timing, the health report.
Health info: loop rate achieved, publish rate, compute time per update, overruns, mode.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from typing import Callable

from services.common.messages import AttitudeSetpointMsg, ReferenceMsg, VehicleStateMsg
from services.common.service import ServiceContext
from services.controller.core import ControlCore, vehicle_limits
from services.controller.laws import LAW_NAMES


NAME = "controller"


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
        self.ref_period = 1.0 / ctx.cfg.shared.reference_hz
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
    core = ControlCore(law_name, vehicle_limits(cfg.shared), cfg.controller)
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
