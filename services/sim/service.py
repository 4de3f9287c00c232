"""The simulator service: one Quadrotor (services/sim/quadrotor.py) in real time x run.speed.

    python -m sar_app.service services.sim.service --vehicle v0      (the launcher starts it; config in
                                                      SAR_CONFIG_JSON)

Sim time comes from ctx.clock (shared by every process of the run). Physics advances in control
ticks of 1/sim.control_hz (each several RK4 steps); after a stall it catches up, but never by more
than sim.max_lag_s: a longer lag is dropped and counted (health info: overruns, dropped_s).

sim.link picks where the setpoints come from:
- "mavlink" (default, the paper's chain): services.sim.mavlink_endpoint.SimMavlinkEndpoint, a
  PX4-like autopilot on UDP, decides each tick's setpoint: `sp = ep.step(t_sim, dt)`;
  the gateway publishes `state` from its telemetry.
- "zenoh": `setpoint/attitude` straight from the bus (validated; a bad one is dropped and
  counted), the sim publishes the measured `state` at sim.state_pub_hz and `autopilot/status`,
  and flies PX4's setpoint-loss failsafe itself (hold after COM_OF_LOSS_T, then land).
- "camera_only": no physics; the camera renders from the `state` that an external autopilot's
  gateway publishes (a real PX4, SITL or hardware).
Always (with physics): `truth` (the true state, for metrics only) at sim.truth_pub_hz.
With sim.camera_enabled (default): `camera/frame` at sim.camera.rate_hz in sim time, rendered
from the TRUE pose on a thread of its own (frames are skipped, never queued, when rendering
cannot keep up), and the world's persons on `world/truth` once the world is built and on
request (zenoh get on its key).

Vehicle i starts on the ground at sim.home_offset_m + i * sim.vehicle_spacing_m in +x; positions
on the bus are in the run's world ENU frame (the frame of services/shared/world.py). Its
disturbances and sensors are seeded with run.seed + 1000 i (v0 = the in-process bench's vehicle).
Physics starts at run sim time 0 if the run's epoch is still ahead (benches use this to align
the physics' time with the run's), else at once.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np

from services.common import topics as tp
from services.common.frames import rotmat_to_quat
from services.common.messages import (AttitudeSetpointMsg, AutopilotStatusMsg, CameraFrameMsg,
                                      ClockMsg, CommandAckMsg, EventMsg, LockstepAckMsg,
                                      VehicleStateMsg, WorldTruthMsg)
from services.common.service import ServiceContext
from services.common.camera_trigger import CameraTrigger
from services.sim.lockstep_clock import CeilingPacer, LockstepGates
from services.sim.sim_runtime import (CameraWorker, PoseSnapshot, RateDivider, RealTimePacer,
                                      ZenohLinkAutopilot, idle_setpoint, setpoint_from_msg,
                                      start_position, state_to_fields, vehicle_index)


# ------------------------------------------------------------------------------ world, camera


NAME = "sim"

def world_truth_msg(world, stamp: float) -> WorldTruthMsg:
    persons = world.persons
    return WorldTruthMsg(stamp=stamp, world_seed=int(world.cfg.seed),
                         person_ids=[int(p.id) for p in persons],
                         persons=[[float(p.x), float(p.y), 0.0] for p in persons],
                         poses=[str(p.pose) for p in persons])


def camera_frame_msg(frame) -> CameraFrameMsg:
    """services.shared.camera.CapturedFrame -> CameraFrameMsg (stamp = capture sim time)."""
    pose = frame.pose
    return CameraFrameMsg(stamp=frame.sim_time, frame_id=int(frame.index), jpeg=frame.jpeg,
                          width=int(pose.width_px), height=int(pose.height_px),
                          K=[float(v) for v in np.asarray(pose.k).ravel()],
                          cam_pos=[float(v) for v in pose.t_world_cam],
                          cam_q=[float(v) for v in rotmat_to_quat(pose.r_world_cam)])


class WorldAndCamera:
    """Generates the seeded world on a background thread (seconds for the default 300 x 250 m),
    then serves the camera and the world's ground truth."""

    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.world = None
        self.ready = threading.Event()
        sim = ctx.cfg.sim
        self.frame_pub = ctx.bus.publisher("camera/frame")
        self.worker = CameraWorker(self._publish_frame) if sim.camera_enabled else None
        self._truth_pub = ctx.bus.publisher("world/truth")
        key = tp.TOPICS["world/truth"].key()
        self._queryable = ctx.bus.session.declare_queryable(key, self._on_query)
        # The world is the camera's: without a camera (benches) its seconds of CPU would only
        # compete with the physics loop for the GIL.
        if sim.camera_enabled:
            threading.Thread(target=self._build, daemon=True, name="world").start()

    def _build(self) -> None:
        from services.shared.camera import BodyCamera
        from services.shared.world import generate_world
        ctx = self.ctx
        t0 = time.perf_counter()
        # one world per run: every vehicle's sim builds the same one from run.seed
        wcfg = ctx.cfg.sim.world.model_copy(update={"seed": int(ctx.cfg.run.seed)})
        try:
            self.world = generate_world(wcfg)
        except Exception:
            ctx.log.exception("world generation failed: no camera, no world truth")
            return
        ctx.bus.info["world_s"] = round(time.perf_counter() - t0, 2)
        ctx.bus.info["world_persons"] = len(self.world.persons)
        if self.worker is not None:
            self.worker.camera = BodyCamera(ctx.cfg.sim.camera, self.world,
                                            seed=int(ctx.cfg.run.seed) + 1000 * vehicle_index(ctx.vehicle))
        self.ready.set()
        self._truth_pub.put(world_truth_msg(self.world, ctx.clock.now()), stamp=ctx.clock.now())
        ctx.log.info("world ready (%d persons, %.1f s)", len(self.world.persons),
                     time.perf_counter() - t0)

    def _on_query(self, query) -> None:
        if self.world is None:
            return   # not ready: no reply (the asker retries)
        try:
            msg = world_truth_msg(self.world, self.ctx.clock.now())
            msg.seq = 0
            query.reply(query.key_expr, msg.encode())
        except Exception:
            self.ctx.log.exception("world/truth query failed")

    def _publish_frame(self, frame) -> None:
        self.frame_pub.put(camera_frame_msg(frame), stamp=frame.sim_time)

    def offer(self, snap: PoseSnapshot, missed: int) -> int | None:
        return self.worker.offer(snap, missed) if self.worker is not None else None

    def worker_lossless(self) -> None:
        if self.worker is not None:
            self.worker.lossless = True

    def frames_done(self) -> int:
        """Shots finished (rendered and published, or failed)."""
        return self.worker.done if self.worker is not None else 0

    def stats(self) -> dict:
        return self.worker.stats() if self.worker is not None else {"camera": "off"}

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        try:
            self._queryable.undeclare()
        except Exception:
            pass


# ------------------------------------------------------------------------------ physics link

def _state_msg(state, stamp: float, armed: bool, landed: bool) -> VehicleStateMsg:
    return VehicleStateMsg(stamp=stamp, armed=armed, landed=landed, source="sim",
                           **state_to_fields(state))


def camera_trigger_command(trigger, params, t: float, pos_xy) -> str:
    """The bus form of the trigger commands (AutopilotCommand "camera_trigger", params
    [distance_m, interval_s]; both 0 = off), for the links that have no MAVLink autopilot.
    Returns '' or why it was refused."""
    dist = float(params[0]) if len(params) > 0 else 0.0
    interval = float(params[1]) if len(params) > 1 else 0.0
    if not (math.isfinite(dist) and math.isfinite(interval)) or dist < 0 or interval < 0:
        return f"camera_trigger needs [distance_m >= 0, interval_s >= 0], got {list(params)!r}"
    if trigger.refusal():
        return trigger.refusal()
    if dist > 0:
        trigger.set_distance(dist, pos_xy, t)
    elif interval > 0:
        trigger.set_interval(interval, t)
    else:
        trigger.off()
    return ""


class ZenohLink:
    """sim.link = "zenoh": setpoints from the bus, state out, failsafe in the sim."""

    def __init__(self, ctx: ServiceContext, quad, trigger):
        self.ctx = ctx
        self.quad = quad
        self.trigger = trigger
        self.autopilot = ZenohLinkAutopilot(quad, ctx.cfg.sim.failsafe)
        self.rejected = 0
        self._last_reject_log = 0.0
        self._clock = ctx.clock
        self._arrivals: list[float] = []     # sim receipt times in the last sim second
        self._max_gap = 0.0
        self._last_arrival = None
        self._lock = threading.Lock()
        self.arrived = threading.Event()
        self.state_sent_t = -math.inf        # stamp of the newest state published
        self.answered_t = -math.inf          # newest state stamp a setpoint answered
        self._last_state: VehicleStateMsg | None = None
        ctx.bus.subscribe_topic("setpoint/attitude", self._on_setpoint, ctx.vehicle)
        ctx.bus.subscribe_topic("autopilot/command", self._on_command, ctx.vehicle)
        self.state_pub = ctx.bus.publisher("state")
        self.status_pub = ctx.bus.publisher("autopilot/status")
        self.ack_pub = ctx.bus.publisher("autopilot/ack")

    def _on_setpoint(self, key: str, msg: AttitudeSetpointMsg) -> None:
        try:
            sp = setpoint_from_msg(msg)
        except ValueError as exc:
            self.rejected += 1
            now = time.monotonic()
            if now - self._last_reject_log > 1.0:
                self._last_reject_log = now
                self.ctx.log.warning("setpoint dropped (%d so far): %s", self.rejected, exc)
            return
        now_w = time.monotonic()
        with self._lock:
            if self._last_arrival is not None:
                self._max_gap = max(self._max_gap, now_w - self._last_arrival)
            self._last_arrival = now_w
            self._arrivals.append(self._clock.now())
            self.answered_t = max(self.answered_t, msg.ref_stamp)
        self.autopilot.setpoint_arrived(self._clock.now(), sp)
        self.arrived.set()

    def _on_command(self, key: str, msg) -> None:
        if msg.command != "camera_trigger":
            return   # arming is by stream on this link
        why = camera_trigger_command(self.trigger, msg.params, self._clock.now(),
                                     self.quad.measured().pos[:2])
        self.ack_pub.put(CommandAckMsg(command_id=msg.command_id, command=msg.command,
                                       accepted=not why, result=why or "ACCEPTED"),
                         stamp=self._clock.now())

    def decide(self, t: float, dt: float):
        return self.autopilot.decide(t, dt)

    def pump(self, timeout_s: float) -> None:
        self.arrived.wait(timeout_s)
        self.arrived.clear()

    def lockstep_marks(self) -> tuple[float, float]:
        """(newest state sent, newest state answered), sim seconds."""
        return self.state_sent_t, self.answered_t

    def setpoints_wanted(self) -> bool:
        return True   # the sim's failsafe goes back to NORMAL on the next setpoint

    def keepalive(self) -> None:
        pass          # liveliness on the bus is the bus's own

    def resend_state(self) -> None:
        if self._last_state is not None:
            self.state_pub.put(self._last_state, stamp=self._last_state.stamp)

    def publish_state(self, quad, stamp: float) -> None:
        msg = _state_msg(quad.measured(), stamp, self.autopilot.armed, quad.on_ground)
        self.state_pub.put(msg, stamp=stamp)
        self._last_state = msg
        self.state_sent_t = stamp

    def publish_status(self, quad, stamp: float) -> None:
        with self._lock:
            # setpoints per sim second over the last sim second (sim receipt times)
            window = [a for a in self._arrivals if stamp - a <= 1.0]
            self._arrivals = window
            hz = float(len(window))
            gap, self._max_gap = self._max_gap, 0.0
        mode = self.autopilot.mode.value
        ap_mode = {"normal": "OFFBOARD", "hold": "AUTO_LOITER", "land": "AUTO_LAND",
                   "landed": "AUTO_LAND"}[mode] if self.autopilot.armed or mode != "normal" else "MANUAL"
        self.status_pub.put(AutopilotStatusMsg(
            stamp=stamp, connected=True, armed=self.autopilot.armed, mode=ap_mode,
            failsafe="" if mode == "normal" else "offboard_loss", landed=quad.on_ground,
            setpoint_hz=float(hz), max_gap_ms=float(gap * 1e3)), stamp=stamp)

    @property
    def armed(self) -> bool:
        return self.autopilot.armed

    def info(self) -> dict:
        ap = self.autopilot
        return {"armed": ap.armed, "failsafe": ap.mode.value, "setpoints_used": ap.setpoints_used,
                "setpoints_rejected": self.rejected}

    def close(self) -> None:
        pass


class MavlinkLink:
    """sim.link = "mavlink": the PX4-like MAVLink endpoint decides the setpoint each tick."""

    def __init__(self, ctx: ServiceContext, quad, trigger):
        try:
            from services.sim.mavlink_endpoint import SimMavlinkEndpoint
        except ModuleNotFoundError as exc:
            if exc.name != "services.sim.mavlink_endpoint":
                raise
            raise RuntimeError(
                "sim.link = 'mavlink' needs services/sim/mavlink_endpoint.py (SimMavlinkEndpoint), "
                "which is not in this tree: set sim.link = 'zenoh' to take setpoints from the bus"
            ) from None
        try:
            self.ep = SimMavlinkEndpoint(quad, ctx.cfg, vehicle_index(ctx.vehicle))
        except OSError as exc:   # a port taken (another sim of the same vehicle?)
            raise RuntimeError(f"{exc}: set mavlink_gateway ports or stop the other run") from None
        self.ep.camera_trigger = trigger
        self.quad = quad
        self._has_armed = False

    @property
    def armed(self) -> bool:
        """The endpoint's autopilot owns arming (reported on `truth`)."""
        ap = getattr(self.ep, "ap", None)
        return bool(getattr(ap, "armed", True))

    def decide(self, t: float, dt: float):
        sp = self.ep.step(t, dt)
        return sp if sp is not None else idle_setpoint(self.quad.truth.q)

    def pump(self, timeout_s: float) -> None:
        self.ep.pump(timeout_s)

    def resend_state(self) -> None:
        self.ep.resend_state()

    def keepalive(self) -> None:
        self.ep.keepalive()

    def setpoints_wanted(self) -> bool:
        """PX4 ignores offboard setpoints when armed in an AUTO mode, and the stack needs none
        once disarmed after a flight (the mission is over, or a failsafe landed it: the
        controller may stop; a new arming is a new join). Before the first arming they count:
        the stream that precedes OFFBOARD is held in the lockstep too."""
        from services.shared.mavlink import px4
        ap = self.ep.ap
        if ap.armed:
            self._has_armed = True
            return ap.main != px4.MAIN_AUTO
        return not self._has_armed

    def lockstep_marks(self) -> tuple[float, float]:
        ep = self.ep
        return (ep.state_sent_ms * 1e-3 if ep.state_sent_ms >= 0 else -math.inf,
                ep.answered_ms * 1e-3 if ep.answered_ms >= 0 else -math.inf)

    def publish_state(self, quad, stamp: float) -> None:
        pass   # the gateway publishes state from the endpoint's telemetry

    def publish_status(self, quad, stamp: float) -> None:
        pass   # ... and autopilot/status

    def info(self) -> dict:
        return {}

    def close(self) -> None:
        self.ep.close()


# ------------------------------------------------------------------------------ loops

class _Outputs:
    """What the physics loop publishes after each tick, in sim time."""

    def __init__(self, ctx: ServiceContext, link, wc: "WorldAndCamera", trigger, t0: float):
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
            self.truth_pub.put(_state_msg(quad.truth, t, link.armed, quad.on_ground), stamp=t)
        if self.status_div.due(t):
            link.publish_status(quad, t)
        if self.trigger.mode != "off" and self.trigger.due(t, quad.position):
            tr = quad.truth
            return self.wc.offer(PoseSnapshot(t, tr.pos, tr.q, tr.omega, tr.vel), 0)
        return None


def _make_quad(ctx: ServiceContext):
    from services.sim.quadrotor import Quadrotor
    sim = ctx.cfg.sim
    index = vehicle_index(ctx.vehicle)
    # v0 flies exactly the in-process bench's vehicle for the same run.seed
    quad = Quadrotor(sim.airframe, sim, seed=int(ctx.cfg.run.seed) + 1000 * index)
    start = start_position(sim, index)
    # one throwaway step first: the physics kernel compiles on first use (a second or so),
    # which would otherwise be the loop's first overrun
    quad.reset(start, 0.0)
    quad.step(idle_setpoint(quad.truth.q), 1.0 / sim.control_hz)
    quad.reset(start, 0.0)
    dt = 1.0 / sim.control_hz
    steps = dt * quad.physics_hz
    if abs(steps - round(steps)) > 1e-6:
        raise ValueError(f"sim.control_hz {sim.control_hz} must divide sim.physics_hz "
                         f"{quad.physics_hz}")
    return quad, start, dt


def _run_physics(ctx: ServiceContext, wc: WorldAndCamera) -> None:
    sim = ctx.cfg.sim
    quad, start, dt = _make_quad(ctx)
    trigger = CameraTrigger.from_config(sim.camera)
    link = ZenohLink(ctx, quad, trigger) if sim.link == "zenoh" else MavlinkLink(ctx, quad, trigger)
    ctx.log.info("physics up: %s at %s, link %s, %g Hz ticks, %s clock, speed %s", sim.airframe,
                 start.tolist(), sim.link, sim.control_hz, ctx.cfg.run.clock,
                 f"x{ctx.cfg.run.speed:g}" if ctx.cfg.run.speed > 0 else "unlimited")
    try:
        if ctx.clock.lockstep:
            _loop_lockstep(ctx, wc, quad, link, trigger, dt)
        else:
            _loop_wall(ctx, wc, quad, link, trigger, dt)
    finally:
        link.close()


def _loop_wall(ctx, wc, quad, link, trigger, dt) -> None:
    """Real time x run.speed: catch up after a stall, drop (and count) a lag beyond max_lag_s."""
    sim = ctx.cfg.sim
    clock = ctx.clock
    # Physics starts at run sim time 0 when the run's epoch lies ahead (a bench sets it so:
    # then the physics' own time is the run's sim time), else right away.
    pacer = RealTimePacer(max(0.0, clock.now()), dt, sim.max_lag_s)
    out = _Outputs(ctx, link, wc, trigger, pacer.t_base)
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


# the services a setpoint passes through on its way to the sim
CHAIN_SERVICES = ("controller", "mavlink_gateway")


class _LockstepWiring:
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


def _loop_lockstep(ctx, wc, quad, link, trigger, dt) -> None:
    """Lockstep: time moves a tick only when the gates open (services/sim/lockstep_clock.py).
    The owner paces the run to at most run.speed and publishes the clock; every other sim
    follows the clock and reports each tick it finished."""
    sim = ctx.cfg.sim
    lc = sim.lockstep
    owner = ctx.vehicle == lc.owner
    gates = LockstepGates.from_config(lc, dt)
    wiring = _LockstepWiring(ctx, gates, owner)
    ceiling = ctx.cfg.run.speed
    pacer = CeilingPacer(ceiling, lc.max_behind_s)
    # nobody's answers pace the ticks: free_speed, never above the ceiling
    free_pacer = CeilingPacer(min(lc.free_speed, ceiling) if ceiling > 0 else lc.free_speed,
                              lc.max_behind_s)
    clock = ctx.clock
    out = _Outputs(ctx, link, wc, trigger, 0.0)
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


# A lockstep answer normally comes within a few ms; after this long (wall) the state is sent again
RESEND_STATE_S = 0.05


def _wait_gates(ctx, gates: LockstepGates, wiring: _LockstepWiring, link, wc, t: float,
                events) -> None:
    """Hold the tick at t until nobody blocks it (or the blocker stalls out)."""
    since = None
    who_prev = None
    last_clock = last_resend = time.monotonic()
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
        now = time.monotonic()
        if who != who_prev:
            if who_prev is not None and since is not None:
                gates.waited_s[who_prev] += now - since
            since, who_prev = now, who
        if now - since > gates.stall_limit(who):
            with wiring.lock:
                stall = gates.stall(who, t, now - since)
            gates.waited_s[who] += now - since
            since, who_prev = None, None
            text = (f"lockstep: {stall.who} held t={t:.2f} s for {stall.waited_s:.1f} s "
                    f"({stall.detail}); going on without it until it catches up")
            ctx.log.warning("%s", text)
            events.put(EventMsg(level="warning", source=f"sim/{ctx.vehicle}", text=text),
                       stamp=t)
            continue
        link.keepalive()              # a HEARTBEAT per wall second while time stands
        if now - last_clock > 0.1 and wiring.owner:
            # a late joiner learns the time while it stands (and a lost tick is sent again)
            wiring.publish_clock(t, 0.0, 0.0)
            last_clock = now
        if who == "controller" and now - max(since, last_resend) > RESEND_STATE_S:
            link.resend_state()       # a state or its answer lost on the way: ask again
            last_resend = now
        if who == "controller":
            link.pump(0.002)          # wakes at once when the answer's datagram comes
        else:
            link.pump(0.0)            # commands still get answered while time stands
            wiring.changed.wait(0.002)
            wiring.changed.clear()
    if who_prev is not None and since is not None:
        gates.waited_s[who_prev] += time.monotonic() - since


def _run_camera_only(ctx: ServiceContext, wc: WorldAndCamera) -> None:
    """Render from the state an external autopilot's gateway publishes (wall clock only)."""
    sim = ctx.cfg.sim
    offset = start_position(sim, vehicle_index(ctx.vehicle)) if sim.external_state_from_home \
        else np.zeros(3)
    latest = ctx.bus.latest("state")
    trigger = CameraTrigger.from_config(sim.camera)

    def on_command(_k, msg) -> None:
        st = latest.get()
        if msg.command == "camera_trigger" and st is not None:
            why = camera_trigger_command(trigger, msg.params, ctx.clock.now(),
                                         np.asarray(st.pos)[:2] + offset[:2])
            if why:
                ctx.log.warning("camera_trigger refused: %s", why)

    ctx.bus.subscribe_topic("autopilot/command", on_command, ctx.vehicle)
    while not ctx.stopping.wait(0.01):
        msg = latest.get()
        if msg is None or latest.age_s() * ctx.clock.speed > 1.0:
            continue   # no fresh pose: no frame
        pos = np.asarray(msg.pos) + offset
        if trigger.due(ctx.clock.now(), pos[:2]):
            wc.offer(PoseSnapshot(msg.stamp, pos, np.asarray(msg.q),
                                  np.asarray(msg.omega), np.asarray(msg.vel)), 0)
        ctx.bus.info.update(link="camera_only", camera_trigger=trigger.describe(), **wc.stats())


def run(ctx: ServiceContext) -> None:
    wc = WorldAndCamera(ctx)
    try:
        if ctx.cfg.sim.link == "camera_only":
            _run_camera_only(ctx, wc)
        else:
            _run_physics(ctx, wc)
    except RuntimeError as exc:
        ctx.log.error("%s", exc)
        raise SystemExit(2) from None
    finally:
        wc.close()
