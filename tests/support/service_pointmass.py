"""A point-mass stand-in for one vehicle's sim + gateway + controller, to exercise the planner
service over the real bus without the flight stack (tests, planner development):

    python -m sar_app.service tests.support.service_pointmass --vehicle v0 [--refuse-arm 1] [--start X,Y]

- follows `reference` kinematically in OFFBOARD (v = v_ref + (p_ref - p) / tau), descends in
  AUTO.LAND / AUTO.RTL, holds otherwise; ground at z = 0;
- publishes `state` every loop (100 Hz sim, capped in wall time) and `autopilot/status` at 2 Hz
  sim (connected, armed, mode, landed, home);
- answers `autopilot/command` with `autopilot/ack` the way PX4 would: OFFBOARD only while
  references stream, arm (the first --refuse-arm tries are refused), disarm only on the
  ground, land, rtl, hold; auto-disarms 1 s after touching down from a flight (PX4
  COM_DISARM_LAND) or 10 s after arming without taking off (COM_DISARM_PRFLT);
- holds liveliness tokens for "mavlink_gateway" and "controller" of its vehicle;
- with --battery-drain, reports a battery fraction that drains while armed.
"""
from __future__ import annotations

import math
import queue
import time

import numpy as np

from services.common import topics as tp
from services.common.messages import (AutopilotStatusMsg, CommandAckMsg, ReferenceMsg,
                                      VehicleStateMsg)
from services.common.service import ServiceContext
from services.shared.planning.trajectory import attitude_from_reference


NAME = "pointmass"

TAU_S = 0.3          # position tracking time constant [s sim]
MAX_SPEED = 15.0     # [m/s]
LAND_SPEED = 1.5     # [m/s] in AUTO.LAND
STREAM_FRESH_S = 1.0  # [wall s] a reference this recent counts as a setpoint stream


def add_args(p) -> None:
    p.add_argument("--refuse-arm", type=int, default=0, help="refuse this many arm requests")
    p.add_argument("--start", default="0,0", help="ground start position x,y [m ENU]")
    p.add_argument("--home", default="", help="geodetic home lat,lon reported in the status")
    p.add_argument("--battery-drain", type=float, default=0.0,
                   help="battery fraction used per sim second while armed (0: no battery "
                        "reading, NaN in the status)")


def run(ctx: ServiceContext) -> None:
    bus, clock, v = ctx.bus, ctx.clock, ctx.vehicle
    args = ctx.args  # type: ignore[attr-defined]
    tokens = [bus.session.liveliness().declare_token(tp.alive_key(v, s))
              for s in ("mavlink_gateway", "controller")]
    ref_holder = bus.latest("reference", v)
    cmds: queue.Queue = queue.Queue()
    bus.subscribe_topic("autopilot/command", lambda k, m: cmds.put(m), vehicle=v)
    home = [float(x) for x in args.home.split(",")] if args.home else [math.nan, math.nan]
    x0, y0 = (float(c) for c in args.start.split(","))
    pos, vel = np.array([x0, y0, 0.0]), np.zeros(3)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    armed, mode, flew = False, "POSCTL", False
    refuse = int(args.refuse_arm)
    armed_at, ground_since = 0.0, None
    battery = 1.0
    speed = clock.speed
    loop_dt = max(1.0 / (100.0 * speed), 1.0 / 200.0)
    status_dt = max(0.5 / speed, 0.1)
    next_status = 0.0
    t_prev = clock.now()
    try:
        while not ctx.stopping.is_set():
            w0 = time.monotonic()
            t = clock.now()
            dt = min(max(t - t_prev, 0.0), 0.5)
            t_prev = t
            ref: ReferenceMsg | None = ref_holder.get()
            streaming = ref is not None and ref_holder.age_s() < STREAM_FRESH_S
            landed = pos[2] <= 0.05
            # commands
            while True:
                try:
                    c = cmds.get_nowait()
                except queue.Empty:
                    break
                ok, why = True, "ACCEPTED"
                if c.command == "offboard":
                    ok = streaming
                    why = "ACCEPTED" if ok else "DENIED: no setpoint stream"
                    if ok:
                        mode = "OFFBOARD"
                elif c.command == "arm":
                    if refuse > 0:
                        refuse -= 1
                        ok, why = False, "TEMPORARILY_REJECTED: arming check (test)"
                    else:
                        armed, armed_at = True, t
                elif c.command == "disarm":
                    ok = landed
                    why = "ACCEPTED" if ok else "DENIED: in the air"
                    if ok:
                        armed = False
                elif c.command in ("land", "rtl", "hold"):
                    mode = {"land": "AUTO.LAND", "rtl": "AUTO.RTL", "hold": "AUTO.LOITER"}[c.command]
                else:
                    ok, why = False, f"UNSUPPORTED: {c.command}"
                bus.publish("autopilot/ack", CommandAckMsg(
                    stamp=t, command_id=c.command_id, command=c.command, accepted=ok, result=why),
                    vehicle=v)
            # dynamics
            if armed and mode == "OFFBOARD" and streaming:
                rp, rv = np.asarray(ref.pos, float), np.asarray(ref.vel, float)
                vel = rv + (rp - pos) / TAU_S
                q = attitude_from_reference(ref.acc, ref.yaw)
            elif armed and mode in ("AUTO.LAND", "AUTO.RTL"):
                vel = np.array([0.0, 0.0, -LAND_SPEED])
            else:
                vel = np.zeros(3)
            n = np.linalg.norm(vel)
            if n > MAX_SPEED:
                vel *= MAX_SPEED / n
            if not armed:
                vel = np.zeros(3)
            pos = pos + vel * dt
            if armed:
                battery = max(0.0, battery - args.battery_drain * dt)
            if pos[2] <= 0.0:
                pos[2] = 0.0
                vel[2] = max(vel[2], 0.0)
            landed = pos[2] <= 0.05
            if pos[2] > 1.0:
                flew = True
            if armed and landed:
                ground_since = t if ground_since is None else ground_since
                if (flew and t - ground_since > 1.0) or (not flew and t - armed_at > 10.0):
                    armed, flew = False, False
                    mode = "POSCTL" if mode != "OFFBOARD" else mode
            else:
                ground_since = None
            bus.publish("state", VehicleStateMsg(stamp=t, pos=pos.tolist(), vel=vel.tolist(),
                                                 q=np.asarray(q, float).tolist(), armed=armed,
                                                 landed=landed, source="sim"), vehicle=v)
            if w0 >= next_status:
                next_status = w0 + status_dt
                bus.publish("autopilot/status", AutopilotStatusMsg(
                    stamp=t, connected=True, armed=armed, mode=mode, landed=landed,
                    home_lat=home[0], home_lon=home[1], home_alt=0.0 if args.home else math.nan,
                    battery_frac=battery if args.battery_drain > 0 else math.nan,
                    setpoint_hz=0.0), vehicle=v)
            ctx.stopping.wait(max(0.0, loop_dt - (time.monotonic() - w0)))
    finally:
        for tok in tokens:
            try:
                tok.undeclare()
            except Exception:
                pass
