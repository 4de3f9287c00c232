"""The sim's lockstep loop (run.clock = "lockstep"): time moves a tick only when the gates open
(services/sim/lockstep_gates.py: LockstepGates, TickWait's stall policy, CeilingPacer).
LockstepWiring is the bus side of the gates: acks and liveliness in, this sim's own ack and
(the owner's) clock out."""
from __future__ import annotations

import threading
import time

from services.common import topics as tp
from services.common.messages import ClockMsg, EventMsg, LockstepAckMsg
from services.common.service import ServiceContext
from services.sim.lockstep_gates import CeilingPacer, LockstepGates, TickWait
from services.sim.service_loops import TickOutputs


# the services a setpoint passes through on its way to the sim
CHAIN_SERVICES = ("controller", "mavlink_gateway")


class LockstepWiring:
    """The bus side of the gates: acks and liveliness in, this sim's own ack and the clock
    out. Callbacks run on zenoh's threads; the gates are guarded by `lock`."""

    def __init__(self, ctx: ServiceContext, gates: LockstepGates, owner: bool):
        self.ctx, self.gates, self.owner = ctx, gates, owner
        self.lock = threading.Lock()
        self.changed = threading.Event()
        self.t_now = 0.0
        bus = ctx.bus
        bus.subscribe_topic("lockstep/ack", self._on_ack, None if owner else ctx.vehicle)
        self.ack_pub = bus.publisher("lockstep/ack")
        self.clock_pub = bus.publisher("clock") if owner else None
        watch = [tp.alive_key(ctx.vehicle, "detector"), tp.alive_key(ctx.vehicle, "executor"),
                 *(tp.alive_key(ctx.vehicle, s) for s in CHAIN_SERVICES)]
        if owner:
            watch.append("sar/*/alive/sim")
        self._live = []
        for key in watch:
            self._live.append(bus.session.liveliness().declare_subscriber(
                key, self._on_alive, history=True))

    def _member_name(self, vehicle: str, service: str) -> str | None:
        if service == "sim":
            return None if vehicle == self.ctx.vehicle or not self.owner else f"sim/{vehicle}"
        if vehicle != self.ctx.vehicle:
            return None
        return service

    def _on_ack(self, key: str, msg: LockstepAckMsg) -> None:
        name = self._member_name(key.split("/")[1], msg.service)
        if name is None:
            return
        with self.lock:
            self.gates.ack(name, msg.stamp, msg.period_s, msg.frame_id, t_now=self.t_now,
                           pending=msg.pending, holding=msg.holding)
        self.changed.set()

    def _on_alive(self, sample) -> None:
        import zenoh
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4:
            return
        vehicle, service = parts[1], parts[3]
        if vehicle == self.ctx.vehicle and service in CHAIN_SERVICES:
            with self.lock:
                self.gates.chain_liveliness(service, sample.kind != zenoh.SampleKind.DELETE)
            self.changed.set()
            return
        name = (self._member_name(vehicle, service) if vehicle != tp.FLEET else service)
        if name is None or sample.kind != zenoh.SampleKind.DELETE:
            return
        with self.lock:
            self.gates.gone(name)
        self.changed.set()

    def publish_clock(self, t: float, dt: float, speed: float) -> None:
        self.ctx.clock.advance(t)
        if self.clock_pub is not None:
            self.clock_pub.put(ClockMsg(tick_s=dt, speed_ceiling=speed), stamp=t)

    def publish_ack(self, t: float) -> None:
        self.ack_pub.put(LockstepAckMsg(service="sim", period_s=0.0), stamp=t)

    def close(self) -> None:
        for sub in self._live:
            try:
                sub.undeclare()
            except Exception:
                pass


def loop_lockstep(ctx, wc, quad, link, trigger, dt) -> None:
    """Lockstep: time moves a tick only when the gates open (services/sim/lockstep_gates.py).
    The owner paces the run to at most run.speed and publishes the clock; every other sim
    follows the clock and reports each tick it finished."""
    sim = ctx.cfg.sim
    lc = sim.lockstep
    owner = ctx.vehicle == lc.owner
    gates = LockstepGates.from_config(lc, dt)
    wiring = LockstepWiring(ctx, gates, owner)
    ceiling = ctx.cfg.run.speed
    pacer = CeilingPacer(ceiling, lc.max_behind_s)
    # nobody's answers pace the ticks: free_speed, never above the ceiling
    free_pacer = CeilingPacer(min(lc.free_speed, ceiling) if ceiling > 0 else lc.free_speed,
                              lc.max_behind_s)
    clock = ctx.clock
    out = TickOutputs(ctx, link, wc, trigger, 0.0)
    wc.worker_lossless()
    events = ctx.bus.publisher("events")
    clock_every = max(1, int(round(1.0 / (lc.clock_hz * dt))))
    k = 0           # tick k at run sim time k * dt (= physics time in lockstep)
    t = 0.0
    ticks = 0
    w0 = time.monotonic()
    t_win = t
    info_w = w0
    try:
        while not ctx.stopping.is_set():
            if not owner:
                # a follower's tick t comes with the owner's clock
                while not clock.wait_until(t - 1e-9, ctx.stopping, 0.05):
                    link.pump(0.0)   # keep answering MAVLink commands while time stands
                    link.keepalive()
                    if ctx.stopping.is_set():
                        return
            sp = link.decide(t, dt)                  # telemetry of state(t) goes out here
            with wiring.lock:
                wiring.t_now = t
                gates.state_sent(link.lockstep_marks()[0])
                gates.setpoints_wanted(link.setpoints_wanted())
                in_sync = gates.controller_in_sync
            if owner:
                wait = (pacer if in_sync else free_pacer).wait_s(t)
                if wait > 0:
                    ctx.stopping.wait(wait)
                with wiring.lock:
                    due = gates.due_at(t)
                if due or k % clock_every == 0:
                    wiring.publish_clock(t, dt, ceiling)
            quad.step(sp, dt)
            ticks += 1
            shot = out.after_tick(quad, t + dt)
            with wiring.lock:
                if shot is not None:
                    gates.frame(shot, t + dt)
            _wait_gates(ctx, gates, wiring, link, wc, t, events)
            if not owner:
                wiring.publish_ack(t)
            k += 1
            t = k * dt
            w_now = time.monotonic()
            if w_now - info_w >= 1.0:
                wall = max(w_now - w0, 1e-6)
                with wiring.lock:
                    g = gates.info()
                ctx.bus.info.update(
                    link=sim.link, clock="lockstep", owner=owner, sim_t=round(t, 3),
                    rtf=round((t - t_win) / wall, 3), ticks=ticks,
                    ceiling=ceiling, late_ticks=pacer.late_ticks,
                    max_late_ms=round(pacer.max_late_s * 1e3, 1), on_ground=quad.on_ground,
                    camera_trigger=trigger.describe(), **g, **link.info(), **wc.stats())
                w0, t_win, info_w = w_now, t, w_now
    finally:
        wiring.close()


def _wait_gates(ctx, gates: LockstepGates, wiring: LockstepWiring, link, wc, t: float,
                events) -> None:
    """Hold the tick at t until nobody blocks it (or the blocker stalls out: TickWait's policy)."""
    wait = TickWait(gates, t, time.monotonic(), wiring.owner)
    while not ctx.stopping.is_set():
        with wiring.lock:
            sent, answered = link.lockstep_marks()
            gates.state_sent(sent)
            if answered > gates.answer_t:
                gates.answered(answered)
            gates.rendered(wc.frames_done() - 1)
            who = gates.blocker(t)
            if who is None:
                break
            step = wait.step(who, time.monotonic())
        if step.stall is not None:
            stall = step.stall
            text = (f"lockstep: {stall.who} held t={t:.2f} s for {stall.waited_s:.1f} s "
                    f"({stall.detail}); going on without it until it catches up")
            ctx.log.warning("%s", text)
            events.put(EventMsg(level="warning", source=f"sim/{ctx.vehicle}", text=text),
                       stamp=t)
            continue
        link.keepalive()              # a HEARTBEAT per wall second while time stands
        if step.publish_clock:
            wiring.publish_clock(t, 0.0, 0.0)
        if step.resend_state:
            link.resend_state()       # a state or its answer lost on the way: ask again
        if who == "controller":
            link.pump(0.002)          # wakes at once when the answer's datagram comes
        else:
            link.pump(0.0)            # commands still get answered while time stands
            wiring.changed.wait(0.002)
            wiring.changed.clear()
    with wiring.lock:
        wait.done(time.monotonic())
