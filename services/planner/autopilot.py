"""Autopilot sequencing for one vehicle, as pure classes driven by explicit inputs (no bus, no
clock), stepped by the mission executor (executor.py).

PX4's offboard entry order: setpoints must already be streaming when OFFBOARD is asked for
(PX4 refuses the mode switch otherwise, and drops out of it if the stream stops), then arm.
`ArmSequence` therefore goes
    wait (autopilot connected, services alive) -> stream (ground reference, offboard_stream_s)
    -> offboard (sent, wait for the ack) -> arm (sent, wait for the ack) -> ready
resending a refused or unanswered command after command_retry_s, up to max_command_attempts,
then `failed` with the reason. `LandSequence` finishes a landing: land (PX4's own touchdown and
auto-disarm), then disarm if the vehicle stays armed past disarm_timeout_s; still armed after
land_timeout_s, or the land command refused to the last attempt, it is `stuck` with the reason
(reported by the executor: a landing that cannot complete is never silent).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

from services.shared.planning.config import PlannerServiceSettings

_ids = itertools.count(1)


def new_command_id(vehicle: str, command: str) -> str:
    return f"executor-{vehicle}-{command}-{next(_ids)}"


@dataclass
class Request:
    """An autopilot command to send now."""
    command: str
    command_id: str
    params: tuple = ()


class _CommandStep:
    """One command sent until accepted: retries on refusal or missing ack."""

    def __init__(self, vehicle: str, command: str, s: PlannerServiceSettings):
        self.vehicle, self.command, self.s = vehicle, command, s
        self.attempts = 0
        self.pending: str | None = None   # command_id awaiting its ack
        self.sent_wall = 0.0
        self.retry_at = -1e18             # sim time of the next try
        self.retry_wall_at = -1e18        # and its wall-time floor (command_retry_min_wall_s)
        self.last_wall = 0.0              # wall time of the last step (acks carry none)
        self.accepted = False
        self.last_refusal = ""

    def step(self, t: float, wall: float) -> Request | None:
        self.last_wall = wall
        if self.accepted:
            return None
        if self.pending is not None:
            if wall - self.sent_wall < self.s.ack_timeout_wall_s:
                return None
            self._refused(t, "no answer", wall)
        if t < self.retry_at or wall < self.retry_wall_at or self.exhausted:
            return None
        self.attempts += 1
        self.pending = new_command_id(self.vehicle, self.command)
        self.sent_wall = wall
        return Request(self.command, self.pending)

    def on_ack(self, command_id: str, accepted: bool, result: str, t: float) -> bool:
        """True when the ack answered this step's pending command."""
        if command_id != self.pending:
            return False
        if accepted:
            self.pending = None
            self.accepted = True
        else:
            self._refused(t, result or "refused")
        return True

    def _refused(self, t: float, why: str, wall: float | None = None) -> None:
        self.pending = None
        self.last_refusal = why
        self.retry_at = t + self.s.command_retry_s
        self.retry_wall_at = (self.last_wall if wall is None else wall) \
            + self.s.command_retry_min_wall_s

    @property
    def exhausted(self) -> bool:
        return not self.accepted and self.pending is None and \
            self.attempts >= self.s.max_command_attempts


class ArmSequence:
    """grid_s > 0 (lockstep): the stream starts at the next multiple of grid_s of sim time
    once the autopilot and services are ready, so the whole flight keeps the same phase
    against the autopilot's periodic messages (HEARTBEAT, ...) whenever the mission was
    started: the same seed then flies the same flight."""

    def __init__(self, vehicle: str, settings: PlannerServiceSettings, grid_s: float = 0.0):
        self.vehicle, self.s = vehicle, settings
        self.grid_s = grid_s
        self.phase = "wait"
        self.stream_t0 = 0.0
        self._t = -math.inf
        self.steps = {c: _CommandStep(vehicle, c, settings) for c in ("offboard", "arm")}
        self.failure = ""
        self.notes: list[str] = []  # what happened, for events (drained by the service)

    @property
    def streaming(self) -> bool:
        """Whether the ground reference must be streamed now."""
        return self.phase in ("stream", "offboard", "arm", "ready") and \
            self._t >= self.stream_t0 - 1e-6

    @property
    def ready(self) -> bool:
        return self.phase == "ready"

    @property
    def failed(self) -> bool:
        return self.phase == "failed"

    def step(self, t: float, wall: float, *, connected: bool, services_ok: bool,
             mode: str = "", armed: bool = False) -> Request | None:
        self._t = t
        if self.phase in ("ready", "failed"):
            return None
        if self.phase == "wait":
            if not (connected and services_ok):
                return None
            t0 = t if self.grid_s <= 0 else math.ceil(t / self.grid_s - 1e-6) * self.grid_s
            self.phase, self.stream_t0 = "stream", t0
            self.notes.append("autopilot connected and services alive: streaming the ground "
                              "reference")
        if not connected:
            return None  # link dropped mid-sequence: wait for it (PREFLIGHT times out)
        if self.phase == "stream":
            if t - self.stream_t0 < self.s.offboard_stream_s - 1e-6:
                return None
            self.phase = "offboard"
        if self.phase == "offboard":
            if "OFFBOARD" in mode.upper() and not self.steps["offboard"].pending:
                self.steps["offboard"].accepted = True
            req = self._run("offboard", t, wall)
            if not self.steps["offboard"].accepted:
                return req
            self.phase = "arm"
        if self.phase == "arm":
            if armed and not self.steps["arm"].pending:
                self.steps["arm"].accepted = True
            req = self._run("arm", t, wall)
            if not self.steps["arm"].accepted:
                return req
            self.phase = "ready"
            self.notes.append("in OFFBOARD and armed")
        return None

    def _run(self, name: str, t: float, wall: float) -> Request | None:
        st = self.steps[name]
        req = st.step(t, wall)
        if st.exhausted:
            self.phase = "failed"
            self.failure = (f"{name} refused {st.attempts} times (last: {st.last_refusal})")
            self.notes.append(self.failure)
        return req

    def on_ack(self, command_id: str, accepted: bool, result: str, t: float) -> None:
        for name, st in self.steps.items():
            if st.on_ack(command_id, accepted, result, t):
                if not accepted:
                    self.notes.append(f"{name} refused ({result or 'no reason'}); retrying")
                return

    def describe(self) -> str:
        if self.phase == "failed":
            return f"preflight failed: {self.failure}"
        tries = {n: s.attempts for n, s in self.steps.items() if s.attempts}
        extra = f" (attempts {tries})" if tries else ""
        return {"wait": "waiting for the autopilot and services", "stream": "streaming setpoints",
                "offboard": "asking for OFFBOARD", "arm": "arming",
                "ready": "armed in OFFBOARD"}[self.phase] + extra


class LandSequence:
    """After the mission's landing: ask the autopilot to land (touchdown, auto-disarm), and
    disarm explicitly if it stays armed."""

    def __init__(self, vehicle: str, settings: PlannerServiceSettings, t: float):
        self.s = settings
        self.t0 = t
        self.land = _CommandStep(vehicle, "land", settings)
        self.disarm = _CommandStep(vehicle, "disarm", settings)
        self.disarmed = False
        self._t = t

    def step(self, t: float, wall: float, *, armed: bool | None) -> Request | None:
        self._t = t
        if self.disarmed:
            return None
        if armed is False:
            self.disarmed = True
            return None
        req = self.land.step(t, wall)
        if req:
            return req
        if t - self.t0 >= self.s.disarm_timeout_s:
            return self.disarm.step(t, wall)
        return None

    def on_ack(self, command_id: str, accepted: bool, result: str, t: float) -> None:
        self.land.on_ack(command_id, accepted, result, t) or \
            self.disarm.on_ack(command_id, accepted, result, t)

    @property
    def failed(self) -> bool:
        return self.disarm.exhausted

    @property
    def stuck(self) -> str:
        """Why the landing cannot complete ("" while it still may)."""
        if self.disarmed:
            return ""
        if self.land.exhausted:
            return f"land refused {self.land.attempts} times (last: {self.land.last_refusal})"
        if self.disarm.exhausted:
            return f"disarm refused {self.disarm.attempts} times (last: {self.disarm.last_refusal})"
        if self._t - self.t0 >= self.s.land_timeout_s:
            return f"still armed {self._t - self.t0:.0f} s after the hand-over"
        return ""
