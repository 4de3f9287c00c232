"""The sim's wall-clock loop (run.clock = "wall") and what every loop publishes after a tick
(TickOutputs: state, truth, status at their rates, the camera's shots). The lockstep loop is in
services/sim/service_lockstep.py."""
from __future__ import annotations

import time

from services.common.service import ServiceContext
from services.sim.bus_messages import state_msg
from services.sim.service_world import WorldAndCamera
from services.sim.sim_runtime import PoseSnapshot, RateDivider, RealTimePacer


class TickOutputs:
    """What the physics loop publishes after each tick, in sim time."""

    def __init__(self, ctx: ServiceContext, link, wc: WorldAndCamera, trigger, t0: float):
        sim = ctx.cfg.sim
        self.link, self.wc, self.trigger = link, wc, trigger
        self.truth_pub = ctx.bus.publisher("truth")
        self.state_div = RateDivider(sim.state_pub_hz, t0)
        self.truth_div = RateDivider(sim.truth_pub_hz, t0)
        self.status_div = RateDivider(sim.status_pub_hz, t0)

    def after_tick(self, quad, t: float) -> int | None:
        """Publish what is due at t; returns the frame number of a shot taken, else None."""
        link = self.link
        if self.state_div.due(t):
            link.publish_state(quad, t)
        if self.truth_div.due(t):
            self.truth_pub.put(state_msg(quad.truth, t, link.armed, quad.on_ground), stamp=t)
        if self.status_div.due(t):
            link.publish_status(quad, t)
        if self.trigger.mode != "off" and self.trigger.due(t, quad.position):
            tr = quad.truth
            return self.wc.offer(PoseSnapshot(t, tr.pos, tr.q, tr.omega, tr.vel), 0)
        return None


def loop_wall(ctx, wc, quad, link, trigger, dt) -> None:
    """Real time x run.speed: catch up after a stall, drop (and count) a lag beyond max_lag_s."""
    sim = ctx.cfg.sim
    clock = ctx.clock
    # Physics starts at run sim time 0 when the run's epoch lies ahead (a bench sets it so:
    # then the physics' own time is the run's sim time), else right away.
    pacer = RealTimePacer(max(0.0, clock.now()), dt, sim.max_lag_s)
    out = TickOutputs(ctx, link, wc, trigger, pacer.t_base)
    info_div = RateDivider(1.0 / clock.speed, pacer.t_base)   # every ~1 s wall
    ticks = 0
    busy_wall = 0.0
    w0 = time.monotonic()
    t_win = quad.t
    while not ctx.stopping.is_set():
        now = clock.now()
        n = pacer.owed(now, quad.t)
        if n == 0:
            wait = (pacer.next_due(quad.t) - clock.now()) / clock.speed
            if wait > 0:
                ctx.stopping.wait(min(wait, 0.05))
            continue
        tb = time.perf_counter()
        for _ in range(n):
            t = pacer.t_base + quad.t          # run sim time at the start of this tick
            sp = link.decide(t, dt)
            quad.step(sp, dt)
            ticks += 1
            out.after_tick(quad, pacer.t_base + quad.t)
        busy_wall += time.perf_counter() - tb
        if info_div.due(pacer.t_base + quad.t):
            # figures over the window since the last report
            w_now = time.monotonic()
            wall = max(w_now - w0, 1e-6)
            rtf = (quad.t - t_win) / wall
            ctx.bus.info.update(
                link=sim.link, clock="wall", sim_t=round(quad.t, 3), t_base=round(pacer.t_base, 4),
                tick_hz_sim=round(ticks / (wall * clock.speed), 1),
                rtf=round(rtf, 3), busy_frac=round(busy_wall / wall, 3),
                lag_ms=round((clock.now() - pacer.t_base - quad.t) * 1e3, 1),
                max_lag_ms=round(pacer.max_lag_seen_s * 1e3, 1), overruns=pacer.overruns,
                dropped_s=round(pacer.dropped_s, 3), on_ground=quad.on_ground,
                camera_trigger=trigger.describe(), **link.info(), **wc.stats())
            pacer.max_lag_seen_s = 0.0
            w0, t_win, ticks, busy_wall = w_now, quad.t, 0, 0.0
