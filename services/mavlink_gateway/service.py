"""The MAVLink gateway service: a thin Zenoh adapter around services.mavlink_gateway.gateway.

In:  sar/<v>/setpoint/attitude (controller) -> SET_ATTITUDE_TARGET stream
     sar/<v>/autopilot/command, and rtl/land/hold from sar/fleet/mission/command -> COMMAND_LONG
Out: sar/<v>/state (VehicleState, source "px4", from LOCAL_POSITION_NED + ATTITUDE_QUATERNION),
     sar/<v>/autopilot/status (2 Hz and on change), sar/<v>/autopilot/ack, sar/fleet/events,
     health info: setpoint rate, largest gap vs COM_OF_LOSS_T, link latency, bad frames.
Vehicle vN talks to the autopilot of index N (ports +N, system id +N).
"""
from __future__ import annotations

import queue
import threading

from services.common.messages import EventMsg
from services.common.service import ServiceContext
from services.mavlink_gateway.gateway import Gateway


NAME = "mavlink_gateway"

_MISSION_TO_AUTOPILOT = {"rtl": "rtl", "land": "land", "hold": "hold"}


def vehicle_index(vehicle: str) -> int:
    if not (vehicle.startswith("v") and vehicle[1:].isdigit()):
        raise ValueError(f"vehicle id {vehicle!r} is not vN: cannot derive its MAVLink ports")
    return int(vehicle[1:])


def run(ctx: ServiceContext) -> None:
    cfg = ctx.cfg
    from services.shared.airframes import get_airframe
    index = vehicle_index(ctx.vehicle)
    facts = cfg.shared
    bus = ctx.bus
    state_pub = bus.publisher("state")
    status_pub = bus.publisher("autopilot/status")
    ack_pub = bus.publisher("autopilot/ack")
    event_pub = bus.publisher("events")

    def on_event(level: str, text: str, command_id: str = "", accepted: bool = True) -> None:
        (ctx.log.warning if level in ("warning", "error") else ctx.log.info)("%s", text)
        event_pub.put(EventMsg(level=level, source=f"mavlink_gateway/{ctx.vehicle}", text=text,
                               command_id=command_id, accepted=accepted), stamp=ctx.clock.now())

    gw = Gateway(cfg.mavlink_gateway, index, clock=ctx.clock,
                 mass_kg=get_airframe(facts.airframe).mass_kg,
                 origin=(facts.home_lat, facts.home_lon, facts.home_alt_m),
                 on_state=lambda m: state_pub.put(m),
                 on_status=lambda m: status_pub.put(m), on_event=on_event)
    gw.start()
    ctx.log.info("MAVLink link %s, autopilot system %d", gw.conn_str, gw.target_system)

    commands: queue.Queue = queue.Queue(maxsize=32)

    def worker() -> None:
        while not ctx.stopping.is_set():
            try:
                name, params, cid, who = commands.get(timeout=0.2)
            except queue.Empty:
                continue
            ack = gw.command(name, params, cid)
            ack_pub.put(ack, stamp=ctx.clock.now())
            # a camera trigger the autopilot cannot take was reported at its first refusal
            quiet = ack.accepted or ack.result.startswith("UNSUPPORTED")
            on_event("info" if quiet else "warning",
                     f"{name} ({who or 'unknown'}): {ack.result}", cid, ack.accepted)

    def enqueue(name: str, params, cid: str, who: str) -> None:
        try:
            commands.put_nowait((name, list(params), cid, who))
        except queue.Full:
            from services.common.messages import CommandAckMsg
            ack_pub.put(CommandAckMsg(command_id=cid, command=name, result="refused: command queue full"),
                        stamp=ctx.clock.now())

    def on_setpoint(_key, msg) -> None:
        try:
            gw.set_attitude_setpoint(msg)
        except ValueError as exc:
            bus.counters.drop(_key, str(exc))

    bus.subscribe_topic("setpoint/attitude", on_setpoint, ctx.vehicle)
    bus.subscribe_topic("autopilot/command",
                        lambda _k, m: enqueue(m.command, m.params, m.command_id, m.issued_by),
                        ctx.vehicle)

    def on_mission(_k, m) -> None:
        if m.command in _MISSION_TO_AUTOPILOT and m.vehicle in ("", ctx.vehicle):
            enqueue(_MISSION_TO_AUTOPILOT[m.command], [], m.command_id, m.issued_by)

    bus.subscribe_topic("mission/command", on_mission)
    th = threading.Thread(target=worker, name="gw-commands", daemon=True)
    th.start()
    try:
        if not gw.wait_connected():
            ctx.log.warning("no autopilot HEARTBEAT on %s after %.0f s; still waiting",
                            gw.conn_str, cfg.mavlink_gateway.connect_timeout_s)
        while not ctx.stopping.wait(1.0):
            bus.info.update(gw.health_info())
    finally:
        gw.close()
        th.join(timeout=2)
