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

Modules: service_world.py (world and camera), service_links.py (the two links),
service_loops.py (the wall loop, what a tick publishes), service_lockstep.py (the lockstep loop
and its bus wiring; the gates and their stall policy are pure, in lockstep_gates.py),
bus_messages.py (the messages, pure); this module picks the mode and starts the physics.
"""
from __future__ import annotations

import numpy as np

from services.common.camera_trigger import CameraTrigger
from services.common.service import ServiceContext
from services.sim.bus_messages import camera_trigger_command
from services.sim.service_links import MavlinkLink, ZenohLink
from services.sim.service_lockstep import loop_lockstep
from services.sim.service_loops import loop_wall
from services.sim.service_world import WorldAndCamera
from services.sim.sim_runtime import PoseSnapshot, idle_setpoint, start_position, vehicle_index

NAME = "sim"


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
            loop_lockstep(ctx, wc, quad, link, trigger, dt)
        else:
            loop_wall(ctx, wc, quad, link, trigger, dt)
    finally:
        link.close()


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
