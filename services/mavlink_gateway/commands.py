"""Autopilot commands, pure of sockets: what COMMAND_LONG each of the project's commands is, the
retry policy that waits for its COMMAND_ACK, and what the acknowledgement means.

The retry policy is MAVLink's command protocol: send, wait command_timeout_s (wall) for the
COMMAND_ACK of that command, re-send (the confirmation field counting the tries) up to
command_retries times; MAV_RESULT_IN_PROGRESS restarts the wait; any other result ends it.
"""
from __future__ import annotations

import math

from services.shared.mavlink import px4
from services.shared.mavlink.link import mavlink

COMMANDS = ("arm", "disarm", "offboard", "takeoff", "land", "rtl", "hold", "camera_trigger")
# accepted, these leave the controller's setpoints unused: a stream stopping after them is intended
HANDOVER_COMMANDS = ("land", "rtl", "hold")
RESULT_NAME = {k: v.name.replace("MAV_RESULT_", "") for k, v in mavlink.enums["MAV_RESULT"].items()}
FORCE_DISARM = 21196   # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in flight


class CommandRefused(ValueError):
    """The command is not sent: the text says why (it becomes the ack's result)."""


def command_long(name: str, params: list[float], *, takeoff_alt_m: float,
                 home_alt_m: float) -> tuple[int, list[float]]:
    """(MAV_CMD, params) for one of COMMANDS. home_alt_m: the home's altitude (AMSL, NaN when
    not known), for a take-off to takeoff_alt_m (or params[0]) above it."""
    if name not in COMMANDS:
        raise CommandRefused(f"unknown command {name!r}; known: {', '.join(COMMANDS)}")
    if name == "arm":
        return mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1]
    if name == "disarm":
        force = bool(params and params[0] == FORCE_DISARM)
        return mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, FORCE_DISARM if force else 0]
    if name == "offboard":
        return mavlink.MAV_CMD_DO_SET_MODE, [px4.BASE_CUSTOM, px4.MAIN_OFFBOARD, 0]
    if name == "hold":
        return mavlink.MAV_CMD_DO_SET_MODE, [px4.BASE_CUSTOM, px4.MAIN_AUTO, px4.SUB_AUTO_LOITER]
    if name == "takeoff":
        rel = params[0] if params else takeoff_alt_m
        alt = home_alt_m + rel if math.isfinite(home_alt_m) else math.nan
        return mavlink.MAV_CMD_NAV_TAKEOFF, [-1, 0, 0, math.nan, math.nan, math.nan, alt]
    if name == "land":
        return mavlink.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan]
    if name == "camera_trigger":
        # params [distance_m, interval_s]: distance > 0 -> PX4's distance mode (shoot once at
        # once), else interval > 0 -> time mode, else off (distance 0)
        dist = float(params[0]) if params else 0.0
        interval = float(params[1]) if len(params) > 1 else 0.0
        if not (math.isfinite(dist) and math.isfinite(interval)) or dist < 0 or interval < 0:
            raise CommandRefused("refused: camera_trigger needs [distance_m >= 0, interval_s >= 0]")
        if dist > 0 or interval <= 0:
            return mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST, [dist, 0, 1 if dist > 0 else 0]
        return mavlink.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, [interval * 1e3, -1]
    return mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, []   # rtl


class CommandRetry:
    """One command's tries. Drive it:

        retry = CommandRetry(retries, timeout_s)
        while (attempt := retry.next_attempt(now)) is not None:
            send COMMAND_LONG with confirmation = attempt
            until retry.left_s(now) <= 0: on each COMMAND_ACK for it, retry.on_ack(...);
                                           stop when retry.done
        retry.result (None: no ack after retry.tries tries)
    """

    def __init__(self, retries: int, timeout_s: float):
        self.retries, self.timeout_s = retries, timeout_s
        self.attempt = -1
        self.sent_at = -math.inf
        self.deadline = -math.inf
        self.result: int | None = None
        self.done = False

    @property
    def tries(self) -> int:
        return self.attempt + 1

    def next_attempt(self, now: float) -> int | None:
        """The next try's number (its confirmation field), or None: done or out of tries."""
        if self.done or self.attempt >= self.retries:
            return None
        self.attempt += 1
        self.sent_at, self.deadline = now, now + self.timeout_s
        return self.attempt

    def on_ack(self, result: int, received_at: float, now: float) -> bool:
        """A COMMAND_ACK for this command, received at received_at: False if it answers an
        earlier command (received before this try went out), else True (consumed)."""
        if received_at < self.sent_at:
            return False
        if result == mavlink.MAV_RESULT_IN_PROGRESS:
            self.deadline = now + self.timeout_s
        else:
            self.result, self.done = result, True
        return True

    def left_s(self, now: float) -> float:
        """Seconds this try still waits for its ack."""
        return self.deadline - now


def ack_result(name: str, result: int | None, tries: int, refusal_text: str = "") -> tuple[bool, str]:
    """(accepted, result text) of a command's acknowledgement: TIMEOUT, ACCEPTED, or the
    MAV_RESULT's name with the autopilot's STATUSTEXT that explains it."""
    if result is None:
        return False, f"TIMEOUT: no COMMAND_ACK after {tries} tries"
    if result == mavlink.MAV_RESULT_ACCEPTED:
        return True, "ACCEPTED"
    return False, RESULT_NAME.get(result, str(result)) + (f": {refusal_text}" if refusal_text else "")
