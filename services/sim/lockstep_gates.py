"""Lockstep time, the sim's side (run.clock = "lockstep"; the followers' side is
services.common.clock.LockstepClock).

Each sim process (one per vehicle) holds its vehicle's next control tick back until:
- controller: the newest state it sent has been answered by a setpoint (through the gateway's
  MAVLink path: SET_ATTITUDE_TARGET.time_boot_ms names the state it answers). A controller
  joins the lockstep when a setpoint answers a state at most `controller_join_s` old; until
  then (no reference yet, stream stopped on purpose) the sim does not wait for it;
- camera: every triggered frame has been rendered, and at most `max_frames_in_flight` frames
  are triggered but not yet finished by the vehicle's detector (its LockstepAck frame_id);
- executor: it has ticked for every time it is due at (LockstepAck stamp + period_s).
The clock owner (`owner` vehicle's sim) also waits for every other live sim to have finished the
current tick (their LockstepAck "sim"), then publishes the next time on `clock`.

A member that holds a tick back for longer than its stall time (wall seconds) is reported and
left out until it catches up: a dead controller leaves the autopilot's own failsafe to act, as
on a real vehicle, instead of freezing the run. Membership of bus members comes from their acks
and liveliness tokens (gone = not waited for).

`LockstepGates` is the pure part (no Zenoh, no sockets): fed with events, asked who blocks.
`TickWait` is the stall policy of one tick's wait on them (times given): how long each blocker
held the tick, when one is given up on, when the state is sent again, when the owner repeats the
clock. `CeilingPacer` keeps the run at most `speed` times real time.
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field

EPS = 1e-6


@dataclass
class Member:
    """A bus member that reports progress with LockstepAck."""
    service: str
    period_s: float = 0.0
    t_done: float = -math.inf
    frame_id: int = -1
    frame_base: int = -1        # frames triggered before it joined are not its to finish
    last_ack_wall: float = -math.inf
    alive: bool = True          # its liveliness token (when watched)
    stalled: bool = False
    joined: bool = False
    pending: int = 0            # its commands in flight (time stands until they are answered)
    holding: bool = False       # holds time on purpose (never a stall)


@dataclass
class Stall:
    t: float                    # sim time the tick was held at
    who: str
    waited_s: float             # wall seconds it held the tick
    detail: str = ""


@dataclass
class LockstepGates:
    """What holds one vehicle's (and, for the owner, the fleet's) next tick back."""
    max_frames_in_flight: int = 2
    controller_join_s: float = 0.1
    stall_s: dict = field(default_factory=lambda: {"controller": 10.0, "detector": 30.0,
                                                    "executor": 10.0, "sim": 10.0,
                                                    "camera": 30.0})
    # controller, through the link: sim times of the newest state sent / answered
    state_t: float = -math.inf
    answer_t: float = -math.inf
    controller_in_sync: bool = False
    controller_wanted: bool = True
    # the controller's and the gateway's bus tokens: with either gone no answer can come, so
    # the tick is not held for one (unknown = present: a stand-in may declare none)
    chain_gone: set = field(default_factory=set)
    leaves: list = field(default_factory=list)   # sim times the controller left on purpose
    # camera
    frame_triggered: int = -1
    frame_rendered: int = -1
    detection_latency_s: float = 1.0
    # the control tick: blocker(t) is asked before time moves from t to t + tick_s, and a frame
    # must be done before time *reaches* its capture + detection_latency_s (the planner takes
    # the frame's persons at the tick of that time, and the clock of that tick goes out as
    # soon as time gets there)
    tick_s: float = 0.0
    frame_times: dict = field(default_factory=dict)   # frame number -> capture sim time
    members: dict = field(default_factory=dict)    # name -> Member ("detector", "executor", "sim/v1")
    waited_s: collections.Counter = field(default_factory=collections.Counter)
    stalls: list = field(default_factory=list)
    joins: list = field(default_factory=list)      # (t, who) rejoined after a stall / first time

    @classmethod
    def from_config(cls, lc, tick_s: float = 0.0) -> "LockstepGates":
        return cls(max_frames_in_flight=lc.max_frames_in_flight, tick_s=tick_s,
                   controller_join_s=lc.controller_join_s,
                   detection_latency_s=lc.detection_latency_s,
                   stall_s={"controller": lc.controller_stall_s, "detector": lc.detector_stall_s,
                            "executor": lc.executor_stall_s, "sim": lc.sim_stall_s,
                            "camera": lc.detector_stall_s})

    # -------------------------------------------------------------- events
    def state_sent(self, t: float) -> None:
        self.state_t = max(self.state_t, t)

    def setpoints_wanted(self, wanted: bool) -> None:
        """Whether the autopilot flies the controller's setpoints now. Armed in an AUTO mode
        (AUTO.LAND after the planner's hand-over, RTL, a failsafe's loiter) it does not: the
        controller leaves the lockstep without a stall, and joins again by answering once
        its setpoints count."""
        if not wanted and self.controller_in_sync:
            self.controller_in_sync = False
            self.leaves.append(self.state_t)
        self.controller_wanted = wanted

    def chain_liveliness(self, service: str, alive: bool) -> None:
        """The controller's or the gateway's liveliness token appeared (alive) or went."""
        if alive:
            self.chain_gone.discard(service)
        else:
            self.chain_gone.add(service)

    def answered(self, t: float) -> None:
        """A setpoint answering the state of sim time t arrived."""
        if t > self.answer_t:
            self.answer_t = t
        if self.controller_wanted and not self.controller_in_sync and \
                t >= self.state_t - self.controller_join_s - EPS:
            self.controller_in_sync = True
            self.joins.append((t, "controller"))

    def frame(self, frame_id: int, t: float | None = None) -> None:
        self.frame_triggered = max(self.frame_triggered, frame_id)
        if t is not None:
            self.frame_times[frame_id] = t

    def rendered(self, frame_id: int) -> None:
        self.frame_rendered = max(self.frame_rendered, frame_id)

    def ack(self, name: str, t_done: float, period_s: float = 0.0, frame_id: int = -1,
            wall: float | None = None, t_now: float | None = None, pending: int = 0,
            holding: bool = False) -> None:
        m = self.members.get(name)
        if m is None or not m.alive:
            m = m or Member(name)
            m.alive, m.stalled = True, False
            m.frame_base = self.frame_triggered   # frames before it came are not its own
            m.t_done, m.frame_id = -math.inf, -1
            m.joined = False
            self.members[name] = m
        m.period_s = max(0.0, period_s)
        if t_done >= m.t_done:
            m.pending = max(0, pending)
            m.holding = bool(holding)
        m.t_done = max(m.t_done, t_done)
        m.frame_id = max(m.frame_id, frame_id)
        m.last_ack_wall = time.monotonic() if wall is None else wall
        if m.stalled and t_now is not None and self._caught_up(m, t_now):
            m.stalled = False
            self.joins.append((t_now, name))
        if not m.joined:
            m.joined = True
            if t_now is not None:
                self.joins.append((t_now, name))

    def gone(self, name: str) -> None:
        """Its liveliness token went away: not waited for until it acks again."""
        m = self.members.get(name)
        if m is not None:
            m.alive = False

    # -------------------------------------------------------------- the question
    def _caught_up(self, m: Member, t_now: float) -> bool:
        """A stalled member may join again: it is at the clock (its work due now at most)."""
        if m.service == "detector" or m.service.startswith("sim/"):
            return not self._member_blocks(m, t_now) or \
                (m.service.startswith("sim/") and m.t_done >= t_now - 0.1)
        return m.pending == 0 and not m.holding and m.t_done + m.period_s >= t_now - EPS

    def _member_blocks(self, m: Member, t_now: float) -> bool:
        if m.service == "detector":
            done = max(m.frame_id, m.frame_base)
            for k in [k for k in self.frame_times if k <= done]:
                del self.frame_times[k]
            if self.frame_triggered - done > self.max_frames_in_flight:
                return True
            # the oldest frame not done must be done before time reaches its capture + the latency
            oldest = min(self.frame_times.values(), default=math.inf)
            return t_now + self.tick_s + EPS >= oldest + self.detection_latency_s
        if m.service.startswith("sim/"):
            return m.t_done < t_now - EPS
        # periodic members (the planner): due again at t_done + period; the clock may reach
        # that time but not pass it before the member has done it, nor while a command it
        # sent is unanswered, nor while it holds time on purpose
        return m.pending > 0 or m.holding or \
            (m.period_s > 0 and t_now + EPS >= m.t_done + m.period_s)

    def due_at(self, t: float) -> bool:
        """Someone needs the clock at t: a periodic member's work falls due there, or (owner)
        another vehicle's sim is in the lockstep: it ticks only with the clock, every tick."""
        for m in self.members.values():
            if not m.alive or m.stalled:
                continue
            if m.service.startswith("sim/"):
                return True
            if m.period_s > 0 and abs(m.t_done + m.period_s - t) < EPS * 10:
                return True
        return False

    def blocker(self, t_now: float) -> str | None:
        """Who holds the tick from t_now to the next one back (None: nobody)."""
        if self.controller_in_sync and self.answer_t < self.state_t - EPS:
            return "controller"
        if self.frame_triggered - self.frame_rendered > 0 and \
                self.frame_triggered - self.frame_rendered >= self.max_frames_in_flight:
            return "camera"
        for name, m in self.members.items():
            if m.alive and not m.stalled and self._member_blocks(m, t_now):
                return name
        return None

    def stall(self, who: str, t_now: float, waited_s: float) -> Stall:
        """`who` held the tick for waited_s: leave it out until it catches up."""
        detail = ""
        if who == "controller":
            self.controller_in_sync = False
            detail = (f"no setpoint answering the state of t={self.state_t:.2f} s "
                      f"(newest answer t={self.answer_t:.2f} s)")
            if self.chain_gone:
                detail += f"; {' and '.join(sorted(self.chain_gone))} gone from the bus"
        elif who == "camera":
            detail = f"frame {self.frame_triggered} not rendered"
            self.frame_rendered = self.frame_triggered
        else:
            m = self.members[who]
            m.stalled = True
            if m.service == "detector":
                detail = (f"frame {m.frame_id} done, {self.frame_triggered} triggered")
            else:
                detail = f"done through t={m.t_done:.2f} s"
        s = Stall(t_now, who, waited_s, detail)
        self.stalls.append(s)
        return s

    def stall_limit(self, who: str) -> float:
        """Wall seconds `who` may hold a tick. A live controller that is slow (a loaded
        machine) is waited for; one whose chain left the bus is not waited for at all."""
        if who == "controller" and self.chain_gone:
            return 0.0
        m = self.members.get(who)
        if m is not None and m.holding:
            return math.inf
        return self.stall_s.get(who.split("/", 1)[0], 10.0)

    def info(self) -> dict:
        return {"lockstep_waited_s": {k: round(v, 2) for k, v in self.waited_s.items()},
                "lockstep_stalls": len(self.stalls),
                "controller_in_sync": self.controller_in_sync,
                "frames_triggered": self.frame_triggered + 1,
                "members": sorted(n for n, m in self.members.items()
                                  if m.alive and not m.stalled)}


# A lockstep answer normally comes within a few ms; after this long (wall) the state is sent again
RESEND_STATE_S = 0.05
# While a tick stands the owner repeats the time this often (wall s): a late joiner learns it,
# and a lost clock message is sent again.
CLOCK_REPEAT_S = 0.1


@dataclass
class WaitStep:
    """What the sim does at one step of a tick's wait."""
    stall: Stall | None = None     # the blocker given up on (then the wait goes on at once)
    publish_clock: bool = False
    resend_state: bool = False


class TickWait:
    """The wait of the tick at sim time `t` on `gates`, step by step (wall times given):
    each blocker's wait is added to gates.waited_s; one that held the tick past its
    gates.stall_limit is stalled (left out until it catches up); a controller that has not
    answered for RESEND_STATE_S has the state sent again. Call under the gates' lock."""

    def __init__(self, gates: LockstepGates, t: float, now: float, owner: bool):
        self.gates, self.t, self.owner = gates, t, owner
        self.since: float | None = None
        self.who: str | None = None
        self.last_clock = self.last_resend = now

    def step(self, who: str, now: float) -> WaitStep:
        """`who` blocks the tick at wall time `now`."""
        gates = self.gates
        if who != self.who:
            self._account(now)
            self.since, self.who = now, who
        waited = now - self.since
        if waited > gates.stall_limit(who):
            stall = gates.stall(who, self.t, waited)
            gates.waited_s[who] += waited
            self.since, self.who = None, None
            return WaitStep(stall=stall)
        out = WaitStep()
        if self.owner and now - self.last_clock > CLOCK_REPEAT_S:
            out.publish_clock, self.last_clock = True, now
        if who == "controller" and now - max(self.since, self.last_resend) > RESEND_STATE_S:
            out.resend_state, self.last_resend = True, now
        return out

    def done(self, now: float) -> None:
        """Nobody blocks any more (or the sim stops): the last blocker's wait is counted."""
        self._account(now)
        self.since, self.who = None, None

    def _account(self, now: float) -> None:
        if self.who is not None and self.since is not None:
            self.gates.waited_s[self.who] += now - self.since


class CeilingPacer:
    """At most `speed` sim seconds per wall second (0 = no ceiling). After falling behind by
    more than max_behind_s (a slow machine) the schedule restarts from now: no burst."""

    def __init__(self, speed: float, max_behind_s: float = 0.25, clock=time.monotonic):
        self.speed = float(speed)
        self.max_behind_s = max_behind_s
        self._clock = clock
        self._t0: float | None = None
        self._w0 = 0.0
        self.late_ticks = 0           # ticks that came later than the ceiling's schedule
        self.max_late_s = 0.0

    def wait_s(self, t_next: float) -> float:
        """Wall seconds to wait before publishing t_next (0 when due or late)."""
        if self.speed <= 0:
            return 0.0
        now = self._clock()
        if self._t0 is None:
            self._t0, self._w0 = t_next, now
            return 0.0
        due = self._w0 + (t_next - self._t0) / self.speed
        late = now - due
        if late > 0:
            if late > 1e-3:
                self.late_ticks += 1
                self.max_late_s = max(self.max_late_s, late)
            if late > self.max_behind_s:
                self._t0, self._w0 = t_next, now
            return 0.0
        return -late
