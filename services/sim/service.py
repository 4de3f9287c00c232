"""The simulator service: one Quadrotor (services/sim/quadrotor.py) in real time x run.speed.

    python -m services.sim.service --vehicle v0      (the launcher starts it; config in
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
on the bus are in the run's world ENU frame (the frame of services/sim/world.py). Its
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
                                      VehicleStateMsg, WorldTruthMsg)
from services.common.service import ServiceContext, service_main
from services.sim.sim_runtime import (CameraWorker, FrameSlots, PoseSnapshot, RateDivider,
                                      RealTimePacer, ZenohLinkAutopilot, idle_setpoint,
                                      setpoint_from_msg, start_position, state_to_fields,
                                      vehicle_index)


# ------------------------------------------------------------------------------ world, camera

def world_truth_msg(world, stamp: float) -> WorldTruthMsg:
    persons = world.persons
    return WorldTruthMsg(stamp=stamp, world_seed=int(world.cfg.seed),
                         person_ids=[int(p.id) for p in persons],
                         persons=[[float(p.x), float(p.y), 0.0] for p in persons],
                         poses=[str(p.pose) for p in persons])


def camera_frame_msg(frame) -> CameraFrameMsg:
    """services.sim.camera.CapturedFrame -> CameraFrameMsg (stamp = capture sim time)."""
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
        from services.sim.camera import BodyCamera
        from services.sim.world import generate_world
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

    def offer(self, snap: PoseSnapshot, missed: int) -> None:
        if self.worker is not None:
            self.worker.offer(snap, missed)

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


class ZenohLink:
    """sim.link = "zenoh": setpoints from the bus, state out, failsafe in the sim."""

    def __init__(self, ctx: ServiceContext, quad):
        self.ctx = ctx
        self.autopilot = ZenohLinkAutopilot(quad, ctx.cfg.sim.failsafe)
        self.rejected = 0
        self._last_reject_log = 0.0
        self._clock = ctx.clock
        self._arrivals: list[float] = []     # wall receipt times in the last status window
        self._max_gap = 0.0
        self._last_arrival = None
        self._lock = threading.Lock()
        ctx.bus.subscribe_topic("setpoint/attitude", self._on_setpoint, ctx.vehicle)
        self.state_pub = ctx.bus.publisher("state")
        self.status_pub = ctx.bus.publisher("autopilot/status")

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
            self._arrivals.append(now_w)
        self.autopilot.setpoint_arrived(self._clock.now(), sp)

    def decide(self, t: float, dt: float):
        return self.autopilot.decide(t, dt)

    def publish_state(self, quad, stamp: float) -> None:
        self.state_pub.put(_state_msg(quad.measured(), stamp, self.autopilot.armed,
                                      quad.on_ground), stamp=stamp)

    def publish_status(self, quad, stamp: float) -> None:
        with self._lock:
            now_w = time.monotonic()
            self._arrivals = [a for a in self._arrivals if now_w - a <= 1.0]
            hz = len(self._arrivals) / self._clock.speed   # per sim second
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

    def __init__(self, ctx: ServiceContext, quad):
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
        self.quad = quad

    @property
    def armed(self) -> bool:
        """The endpoint's autopilot owns arming (reported on `truth`)."""
        ap = getattr(self.ep, "ap", None)
        return bool(getattr(ap, "armed", True))

    def decide(self, t: float, dt: float):
        sp = self.ep.step(t, dt)
        return sp if sp is not None else idle_setpoint(self.quad.truth.q)

    def publish_state(self, quad, stamp: float) -> None:
        pass   # the gateway publishes state from the endpoint's telemetry

    def publish_status(self, quad, stamp: float) -> None:
        pass   # ... and autopilot/status

    def info(self) -> dict:
        return {}

    def close(self) -> None:
        self.ep.close()


# ------------------------------------------------------------------------------ loops

def _run_physics(ctx: ServiceContext, wc: WorldAndCamera) -> None:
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
    link = ZenohLink(ctx, quad) if sim.link == "zenoh" else MavlinkLink(ctx, quad)
    truth_pub = ctx.bus.publisher("truth")
    dt = 1.0 / sim.control_hz
    steps = dt * quad.physics_hz
    if abs(steps - round(steps)) > 1e-6:
        raise ValueError(f"sim.control_hz {sim.control_hz} must divide sim.physics_hz "
                         f"{quad.physics_hz}")
    clock = ctx.clock
    # Physics starts at run sim time 0 when the run's epoch lies ahead (a bench sets it so:
    # then the physics' own time is the run's sim time), else right away.
    pacer = RealTimePacer(max(0.0, clock.now()), dt, sim.max_lag_s)
    t_base0 = pacer.t_base
    state_div = RateDivider(sim.state_pub_hz, t_base0)
    truth_div = RateDivider(sim.truth_pub_hz, t_base0)
    status_div = RateDivider(sim.status_pub_hz, t_base0)
    slots = FrameSlots(sim.camera.rate_hz, t_base0)
    info_div = RateDivider(1.0 / clock.speed, t_base0)   # every ~1 s wall
    ticks = 0
    busy_wall = 0.0
    w0 = time.monotonic()
    t_win = quad.t
    ctx.log.info("physics up: %s at %s, link %s, %g Hz ticks, speed x%g", sim.airframe,
                 start.tolist(), sim.link, sim.control_hz, clock.speed)
    try:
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
                t = pacer.t_base + quad.t
                if state_div.due(t):
                    link.publish_state(quad, t)
                if truth_div.due(t):
                    truth_pub.put(_state_msg(quad.truth, t, link.armed, quad.on_ground), stamp=t)
                if status_div.due(t):
                    link.publish_status(quad, t)
                missed = slots.check(t)
                if missed is not None:
                    tr = quad.truth
                    wc.offer(PoseSnapshot(t, tr.pos, tr.q, tr.omega, tr.vel), missed)
            busy_wall += time.perf_counter() - tb
            if info_div.due(pacer.t_base + quad.t):
                # figures over the window since the last report
                w_now = time.monotonic()
                wall = max(w_now - w0, 1e-6)
                rtf = (quad.t - t_win) / wall
                ctx.bus.info.update(
                    link=sim.link, sim_t=round(quad.t, 3), t_base=round(pacer.t_base, 4),
                    tick_hz_sim=round(ticks / (wall * clock.speed), 1),
                    rtf=round(rtf, 3), busy_frac=round(busy_wall / wall, 3),
                    lag_ms=round((clock.now() - pacer.t_base - quad.t) * 1e3, 1),
                    max_lag_ms=round(pacer.max_lag_seen_s * 1e3, 1), overruns=pacer.overruns,
                    dropped_s=round(pacer.dropped_s, 3), on_ground=quad.on_ground,
                    **link.info(), **wc.stats())
                pacer.max_lag_seen_s = 0.0
                w0, t_win, ticks, busy_wall = w_now, quad.t, 0, 0.0
    finally:
        link.close()


def _run_camera_only(ctx: ServiceContext, wc: WorldAndCamera) -> None:
    """Render from the state an external autopilot's gateway publishes."""
    sim = ctx.cfg.sim
    offset = start_position(sim, vehicle_index(ctx.vehicle)) if sim.external_state_from_home \
        else np.zeros(3)
    latest = ctx.bus.latest("state")
    slots = FrameSlots(sim.camera.rate_hz, ctx.clock.now())
    period_wall = 1.0 / sim.camera.rate_hz / ctx.clock.speed
    while not ctx.stopping.wait(min(period_wall / 4, 0.05)):
        t = ctx.clock.now()
        missed = slots.check(t)
        if missed is None:
            continue
        msg = latest.get()
        if msg is None or latest.age_s() * ctx.clock.speed > 1.0:
            continue   # no fresh pose: no frame
        wc.offer(PoseSnapshot(msg.stamp, np.asarray(msg.pos) + offset, np.asarray(msg.q),
                              np.asarray(msg.omega), np.asarray(msg.vel)), missed)
        ctx.bus.info.update(link="camera_only", **wc.stats())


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


if __name__ == "__main__":
    raise SystemExit(service_main("sim", run))
