"""The mission executor service (on board, one per vehicle): the bus adapter around
VehicleExecutor (services/planner/executor.py).

    in:  sar/<v>/executor/command (orders from the coordinator), state, autopilot/status,
         autopilot/ack, persons (this vehicle's detector), the vehicle's liveliness tokens,
         sar/fleet/mission/fleet (the coordinator's 1 Hz status: the ground link's heartbeat)
    out: reference (50 Hz sim), autopilot/command, mission/plan, mission/status (2 Hz sim),
         executor/ack, events (source "executor")

Everything here runs on the vehicle's own router: a lost ground link takes nothing away from the
control path. The flight is saved (planner.service.state_dir, default runs/executor, one JSON
file per vehicle, written atomically once a wall second and after each order) and taken over by
a restarted executor while the vehicle is still in the air.

In lockstep it reports each tick on `lockstep/ack` (service "executor") and holds the sim's
clock for an unanswered autopilot command, and time stands at first_mission_at_s until its
first mission is started (FirstMissionHold).

Frames: everything on the bus is in the run's world ENU frame, origin [sim.px4] home (ctx.cfg.shared).
"""
from __future__ import annotations

import collections
import json
import math
import os
import queue
import threading
import time
from pathlib import Path

import zenoh

from services.common import topics as tp
from services.common.messages import (AutopilotCommandMsg, CommandAckMsg, ConfirmedPersonMsg,
                                      LockstepAckMsg, VehicleStateMsg)
from services.common.service import ServiceContext
from services.planner.actions import (Actions, AutopilotRequest, EventOut, OrderAck, PlanOut,
                                      ReferenceOut, TickInputs, VehicleView)
from services.planner.executor import VehicleExecutor
from services.planner.flight import BusLinkWatch
from services.shared.planning.areas import GeoPoint

NAME = "executor"
CONFIG_SECTIONS = ("planner",)

# lockstep: how long (wall s) time stands for one unanswered autopilot command at most
PENDING_HOLD_WALL_S = 3.0
# lockstep: while time stands, mission status still goes out this often (wall s)
STANDING_STATUS_WALL_S = 1.0
# lockstep: how long (wall s) a tick waits for the vehicle's state of the sim tick before it (on
# its way: sent before the clock moved; a tick that went on without it would make the run
# depend on the machine). After one such wait ran out it is not waited for until the next state.
STATE_WAIT_WALL_S = 2.0
# at start: how long (wall s) to wait for the vehicle's state before deciding on a saved flight
RESTORE_WAIT_WALL_S = 3.0
SAVE_EVERY_WALL_S = 1.0


class ExecutorService:
    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.bus = ctx.bus
        self.cfg = ctx.cfg.planner
        self.s = self.cfg.service
        self.log = ctx.log
        self.vehicle = ctx.vehicle
        facts = ctx.cfg.shared
        self.world_origin = GeoPoint(facts.home_lat, facts.home_lon, facts.home_alt_m)
        self.lock = threading.Lock()
        self.state_cv = threading.Condition(self.lock)
        self.state: tuple[VehicleStateMsg, float] | None = None
        self.state_history: collections.deque = collections.deque(maxlen=8)
        self.state_late = False
        self.lockstep = bool(ctx.clock.lockstep)
        self.sim_dt = 1.0 / facts.control_hz
        self._t_tick = math.inf
        self.held_persons: list[tuple[float, ConfirmedPersonMsg]] = []
        self.latency_s = facts.detection_latency_s
        self.pending_cmds: dict[str, float] = {}
        self.pending_changed = threading.Event()
        self.status = None
        self.alive: set[str] = set()
        self.gone_since: float | None = None
        self.disconnected_since: float | None = None
        self.ground_heard: float | None = None
        self.orders: queue.Queue = queue.Queue()
        self.acks: queue.Queue = queue.Queue()
        self.persons_in: queue.Queue = queue.Queue()
        self.core = VehicleExecutor(self.cfg, self.world_origin, self.vehicle,
                                    lockstep=self.lockstep, log=self.log)
        self.bus_link = BusLinkWatch(self.s.bus_back_grace_wall_s, self.log)
        self._bus_checked = -math.inf
        self._info_wall = -math.inf
        self._saved_wall = -math.inf
        self._saved_lanes = 0
        self._dirty = False
        root = Path(self.s.state_dir or "runs/executor")
        self.state_file = root / f"{self.vehicle}.json"
        self._subscribe()

    # ------------------------------------------------------------------ inputs (zenoh threads)
    def _subscribe(self) -> None:
        b, v = self.bus, self.vehicle
        b.subscribe_topic("executor/command", lambda k, m: self.orders.put(m), v)
        b.subscribe_topic("state", self._on_state, v)
        b.subscribe_topic("autopilot/status", self._on_status, v)
        b.subscribe_topic("autopilot/ack", self._on_ack, v)
        # this vehicle's detector, on its own router: live samples only (a cached history
        # would bring back persons of earlier missions)
        b.subscribe(tp.TOPICS["persons"].key(v), ConfirmedPersonMsg,
                    lambda k, m: self.persons_in.put(m))
        b.subscribe_topic("mission/fleet", self._on_fleet)
        self._live_sub = b.session.liveliness().declare_subscriber(
            f"sar/{v}/alive/*", self._on_alive, history=True)

    def _on_state(self, key: str, msg: VehicleStateMsg) -> None:
        with self.lock:
            self.state = (msg, time.monotonic())
            if self.lockstep:
                self.state_history.append((msg, time.monotonic()))
                self.state_late = False
                self.state_cv.notify_all()

    def _await_state(self, t: float) -> None:
        """Lockstep: before the tick at t, the state of the sim tick before t (the bus may hand
        the clock and the state to their callbacks in either order)."""
        need = t - self.sim_dt - 1e-6
        deadline = time.monotonic() + STATE_WAIT_WALL_S
        with self.lock:
            hist = self.state_history
            if not hist or t - hist[-1][0].stamp > 1.0 or self.state_late:
                return
            while hist[-1][0].stamp < need:
                left = deadline - time.monotonic()
                if left <= 0 or not self.state_cv.wait(left):
                    if hist[-1][0].stamp < need:
                        self.state_late = True
                    break

    def _on_ack(self, key: str, msg: CommandAckMsg) -> None:
        self.acks.put(msg)
        with self.lock:
            if self.pending_cmds.pop(msg.command_id, None) is not None:
                self.pending_changed.set()

    def _on_status(self, key: str, msg) -> None:
        now = time.monotonic()
        with self.lock:
            self.status = (msg, now)
            if msg.connected:
                self.disconnected_since = None
            elif self.disconnected_since is None:
                self.disconnected_since = now

    def _on_fleet(self, key: str, msg) -> None:
        self.ground_heard = time.monotonic()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        svc = str(sample.key_expr).split("/")[-1]
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.alive.discard(svc)
            else:
                self.alive.add(svc)
            if any(x in self.alive for x in self.s.vehicle_services):
                self.gone_since = None
            elif self.gone_since is None:
                self.gone_since = time.monotonic()

    # ------------------------------------------------------------------ view
    def _state_item(self) -> tuple[VehicleStateMsg, float] | None:
        with self.lock:
            if self.lockstep:
                older = [it for it in self.state_history if it[0].stamp < self._t_tick - 1e-6]
                return older[-1] if older else (self.state_history[0] if self.state_history
                                                else None)
            return self.state

    def view(self, t: float, wall: float) -> VehicleView:
        """State age: sim seconds in lockstep (time stands while the sim waits, so a wall age
        would call a waiting vehicle stalled), wall seconds on a wall clock."""
        item = self._state_item()
        with self.lock:
            st = self.status
            services = frozenset(self.alive)
            gone, disc = self.gone_since, self.disconnected_since
        if item is None:
            age = math.inf
        elif self.lockstep:
            age = max(0.0, t - item[0].stamp)
        else:
            age = wall - item[1]
        fresh = st is not None and time.monotonic() - st[1] <= self.s.status_timeout_wall_s
        return VehicleView(state=item[0] if item else None, state_age=age,
                           status=st[0] if fresh else None, services=services,
                           gone_since=gone, disconnected_since=disc)

    def ground_link_up(self, wall: float) -> bool | None:
        heard = self.ground_heard
        if heard is None:
            return None
        return wall - heard <= self.s.ground_link_timeout_wall_s

    # ------------------------------------------------------------------ outputs
    def _apply(self, actions: Actions) -> None:
        for a in actions.items:
            if isinstance(a, EventOut):
                a.log_to(self.log)
                self.bus.publish("events", a.message(self.ctx.clock.now(), "executor"))
            elif isinstance(a, AutopilotRequest):
                req = a.request
                if self.lockstep:
                    with self.lock:
                        self.pending_cmds[req.command_id] = time.monotonic()
                self.bus.publish("autopilot/command", AutopilotCommandMsg(
                    stamp=self.ctx.clock.now(), command=req.command, command_id=req.command_id,
                    issued_by="executor", params=[float(x) for x in req.params]))
            elif isinstance(a, ReferenceOut):
                self.bus.publish("reference", a.msg)
            elif isinstance(a, PlanOut):
                self.bus.publish("mission/plan", a.msg)
                self._dirty = True
            elif isinstance(a, OrderAck):
                self.bus.publish("executor/ack", a.msg)
                self._dirty = True

    def _watch_bus(self, wall: float) -> None:
        if wall - self._bus_checked < 0.2:
            return
        self._bus_checked = wall
        info = self.bus.session.info
        self.bus_link.update(bool(info.routers_zid()) or bool(info.peers_zid()), wall)

    # ------------------------------------------------------------------ saved flight
    def save(self, wall: float, force: bool = False) -> None:
        f = self.core.flight
        lanes = len(f.mm.lanes_done) if f is not None else 0
        if lanes != self._saved_lanes:   # a lane flown: saved at once, not flown again after
            self._dirty = True           # a restart
        if not force and not self._dirty and wall - self._saved_wall < SAVE_EVERY_WALL_S:
            return
        self._saved_lanes = lanes
        snap = self.core.snapshot()
        self._saved_wall, self._dirty = wall, False
        try:
            if snap is None:
                return
            self.state_file.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.state_file.with_suffix(f".{os.getpid()}.tmp")   # its own, then renamed
            tmp.write_text(json.dumps(snap))
            os.replace(tmp, self.state_file)
        except OSError as exc:
            self.log.warning("could not save the flight to %s: %s", self.state_file, exc)

    def restore(self) -> None:
        """A saved flight of this vehicle: taken over if the vehicle is still flying it."""
        try:
            snap = json.loads(self.state_file.read_text())
        except FileNotFoundError:
            return
        except (OSError, ValueError) as exc:
            self.log.warning("saved flight %s unreadable (%s): ignored", self.state_file, exc)
            return
        # the vehicle's state and its autopilot's mode decide whether it still flies this
        deadline = time.monotonic() + RESTORE_WAIT_WALL_S
        while (self.state is None or self.status is None) and time.monotonic() < deadline \
                and not self.ctx.stopping.wait(0.05):
            pass
        t = self.ctx.clock.now()
        self._t_tick = t + self.sim_dt if self.lockstep else math.inf
        self._apply(self.core.restore(snap, t, self.view(t, time.monotonic())))

    # ------------------------------------------------------------------ tick
    def handle_order(self, cmd) -> None:
        t = self.ctx.clock.now()
        self._apply(self.core.order(cmd, t, self.view(t, time.monotonic())))

    def tick(self, t: float | None = None) -> None:
        t = self.ctx.clock.now() if t is None else t
        self._t_tick = t if self.lockstep else math.inf
        wall = time.monotonic()
        self._watch_bus(wall)
        inputs = TickInputs(wall=wall, view=self.view(t, wall), acks=_drain(self.acks),
                            persons=self._persons_due(t), ground_link_up=self.ground_link_up(wall),
                            bus_outage=self.bus_link.outage(wall))
        self._apply(self.core.tick(t, inputs))
        self.save(wall)
        if wall - self._info_wall >= 1.0:
            info = self.core.info()
            if info is not None:
                self._info_wall = wall
                self.bus.info = info

    def _persons_due(self, t: float) -> list:
        """In lockstep a person is taken when its stamp + detection_latency_s has come, in
        stamp order (the same tick whatever the machine); on a wall clock at once."""
        for p in _drain(self.persons_in):
            self.held_persons.append(((p.stamp + self.latency_s) if self.lockstep
                                      else -math.inf, p))
        due = sorted((h for h in self.held_persons if h[0] <= t + 1e-6),
                     key=lambda h: (h[0], h[1].person_id))
        self.held_persons = [h for h in self.held_persons if h[0] > t + 1e-6]
        return [p for _, p in due]

    def publish_status(self) -> None:
        self.bus.publish("mission/status", self.core.status(self.ctx.clock.now()))

    # ------------------------------------------------------------------ loop
    def _drain_orders(self) -> None:
        while True:
            try:
                cmd = self.orders.get_nowait()
            except queue.Empty:
                return
            self.handle_order(cmd)

    def run(self) -> None:
        try:
            self.restore()
            if self.ctx.clock.lockstep:
                self._run_lockstep()
            else:
                self._run_wall()
        finally:
            self.save(time.monotonic(), force=True)
            try:
                self._live_sub.undeclare()
            except Exception:
                pass

    def _run_wall(self) -> None:
        speed = self.ctx.clock.speed
        tick_dt = max(1.0 / (self.s.tick_hz * speed), 1.0 / self.s.max_tick_wall_hz)
        status_dt = max(1.0 / (self.s.status_hz * speed), 1.0 / self.s.max_status_wall_hz)
        next_status = time.monotonic()
        self.log.info("executor of %s up: tick every %.1f ms wall (%.1f Hz sim)", self.vehicle,
                      tick_dt * 1e3, 1.0 / (tick_dt * speed))
        while not self.ctx.stopping.is_set():
            t0 = time.monotonic()
            self._drain_orders()
            self.tick()
            if t0 >= next_status:
                self.publish_status()
                next_status = t0 + status_dt
            self.ctx.stopping.wait(max(0.0, tick_dt - (time.monotonic() - t0)))

    def _run_lockstep(self) -> None:
        """A tick at every 1/tick_hz of sim time, reported on `lockstep/ack`: the sim does not
        move past a tick time before this executor has done it, nor while a command it sent
        is unanswered (so it takes effect at the tick it was sent)."""
        clock = self.ctx.clock
        dt = 1.0 / self.s.tick_hz
        ack_pub = self.bus.publisher("lockstep/ack")
        status_dt = 1.0 / self.s.status_hz
        k_next = math.ceil(clock.now() / dt - 1e-6)
        t_next = k_next * dt
        next_status = t_next
        last_ack = -math.inf
        last_status_wall = time.monotonic()
        t_done = -math.inf
        hold = FirstMissionHold(self.s.first_mission_at_s)
        if self.core.flight is not None:
            hold.done = True      # took a flight over: never stand time for a first mission
        self.log.info("executor of %s up: lockstep ticks every %.0f ms sim", self.vehicle,
                      dt * 1e3)

        def ack(t: float) -> None:
            nonlocal last_ack
            with self.lock:
                stale = [c for c, w in self.pending_cmds.items()
                         if time.monotonic() - w > PENDING_HOLD_WALL_S]
                for c in stale:
                    del self.pending_cmds[c]
                pending = len(self.pending_cmds)
            ack_pub.put(LockstepAckMsg(service="executor", period_s=dt, pending=pending,
                                       holding=hold.holding), stamp=t)
            last_ack = time.monotonic()

        while not self.ctx.stopping.is_set():
            if not clock.wait_until(t_next - 1e-9, self.ctx.stopping, 0.02):
                if hold.takes_commands(standing=True):
                    self._drain_orders()     # orders are taken while time stands still too
                f = self.core.flight
                changed = hold.release(f is not None and f.started)
                if changed:
                    self.log.info("first mission taken at t=%.2f s: time goes on", t_done)
                self._watch_bus(time.monotonic())
                changed |= self.pending_changed.is_set()
                self.pending_changed.clear()
                if t_done > -math.inf and (changed or time.monotonic() - last_ack > 0.2):
                    ack(t_done)
                if time.monotonic() - last_status_wall > STANDING_STATUS_WALL_S:
                    self.publish_status()
                    last_status_wall = time.monotonic()
                self.save(time.monotonic())
                continue
            hold.tick(t_next)
            if hold.takes_commands(standing=False):
                self._drain_orders()
            self._await_state(t_next)
            self.tick(t_next)
            if t_next >= next_status - 1e-9:
                self.publish_status()
                next_status = t_next + status_dt
                last_status_wall = time.monotonic()
            t_done = t_next
            self.pending_changed.clear()
            if hold.ticked(t_done):
                self.log.info("time stands at t=%.2f s until the first mission is started",
                              t_done)
            ack(t_done)
            k_next = max(k_next + 1, math.ceil(clock.now() / dt - 1e-6))
            t_next = k_next * dt


class FirstMissionHold:
    """Lockstep: the executor takes its first mission only while time stands at `at_s` (orders
    that came earlier wait in the queue), so the flight starts at the same sim time in every
    run of a seed, whenever the operator (or the demo) posted it. An executor whose first tick
    is later (restarted mid-run) takes orders as they come: it must never stand time still for
    a mission it may not get again. at_s = 0: off."""

    def __init__(self, at_s: float):
        self.at_s = at_s
        self.done = at_s <= 0
        self.holding = False
        self._first_tick = True

    def tick(self, t: float) -> None:
        if self._first_tick and t > self.at_s + 1e-9:
            self.done = True
        self._first_tick = False

    def ticked(self, t: float) -> bool:
        """After the tick at t: whether time must stand from here (True once, when it starts)."""
        if self.done or self.holding or t < self.at_s - 1e-9:
            return False
        self.holding = True
        return True

    def takes_commands(self, standing: bool) -> bool:
        return self.done or (standing and self.holding)

    def release(self, mission_started: bool) -> bool:
        """Time goes on once the first mission started (True once, when it does)."""
        if self.holding and mission_started:
            self.holding, self.done = False, True
            return True
        return False


def _drain(q: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def run(ctx: ServiceContext) -> None:
    ExecutorService(ctx).run()
