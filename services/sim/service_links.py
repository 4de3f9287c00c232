"""Where the sim's setpoints come from (sim.link), one class each, with the same interface for
the loops (decide, pump, keepalive, resend_state, lockstep_marks, setpoints_wanted,
publish_state / publish_status, info, close):
- ZenohLink ("zenoh"): setpoints straight from the bus (validated; a bad one dropped and
  counted); the sim publishes `state` and `autopilot/status` and flies PX4's setpoint-loss
  failsafe itself;
- MavlinkLink ("mavlink"): the PX4-like MAVLink endpoint (services.sim.mavlink_endpoint)
  decides each tick's setpoint; the gateway publishes `state` from its telemetry.
"""
from __future__ import annotations

import math
import threading
import time

from services.common.messages import (AttitudeSetpointMsg, AutopilotStatusMsg, CommandAckMsg,
                                      VehicleStateMsg)
from services.common.service import ServiceContext
from services.sim.bus_messages import camera_trigger_command, state_msg
from services.sim.sim_runtime import (ZenohLinkAutopilot, idle_setpoint, setpoint_from_msg,
                                      vehicle_index)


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
        msg = state_msg(quad.measured(), stamp, self.autopilot.armed, quad.on_ground)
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
