"""The setpoint stream's policy, pure of sockets and threads: when a setpoint goes out, when the
stream stops, and the figures it reports. The gateway (gateway.py) feeds it the run's sim time
and the wall clock and does the sending.

- A new setpoint from the controller goes out at once, unless that would exceed
  setpoint_max_hz of sim time (then the stream thread sends it when the gap allows); in lockstep
  always at once (the sim waits for exactly that message).
- The newest setpoint is re-sent at least every 1/setpoint_hz wall seconds.
- When the controller's last setpoint is older than controller_timeout_s of sim time the stream
  STOPS, so PX4's own offboard-loss failsafe takes over (a replayed stale command would hide a
  dead controller).
"""
from __future__ import annotations

import collections
import math

import numpy as np

from services.shared.mavlink import convert, px4
from services.shared.mavlink.link import mavlink


def append_windowed(times: collections.deque, now: float, window_s: float) -> None:
    """Append a time stamp and forget those older than the figures' window."""
    times.append(now)
    while times and now - times[0] > window_s:
        times.popleft()


class StreamPolicy:
    """The stream's state: the controller's last setpoint (sim time), the last send (wall and
    sim time), whether the stream runs and since when, and the send times of the window."""

    def __init__(self, setpoint_hz: float, setpoint_max_hz: float, controller_timeout_s: float,
                 window_s: float, lockstep: bool = False):
        self.period = 1.0 / setpoint_hz          # wall seconds between re-sends
        self.min_gap = 1.0 / setpoint_max_hz     # sim seconds between sends
        self.controller_timeout_s = controller_timeout_s
        self.window_s = window_s
        self.lockstep = lockstep
        self.setpoint_sim = -math.inf            # sim time the controller's last setpoint came
        self.last_send_wall = -math.inf
        self.last_send_sim = -math.inf
        self.streaming = False
        self.stream_start = math.nan             # sim time the current stream began
        self.sent = 0
        self.send_times: collections.deque = collections.deque(maxlen=20000)   # wall

    # ---------------------------------------------------------------- the controller's side
    def setpoint_arrived(self, sim_now: float) -> bool:
        """A new setpoint: True to send it at once, False to leave it to the stream thread."""
        self.setpoint_sim = sim_now
        return self.lockstep or sim_now - self.last_send_sim >= self.min_gap

    def controller_alive(self, sim_now: float) -> bool:
        return sim_now - self.setpoint_sim <= self.controller_timeout_s

    def age_s(self, sim_now: float) -> float:
        """Sim seconds the current stream has been running (0 if none)."""
        if not self.streaming or math.isnan(self.stream_start):
            return 0.0
        return sim_now - self.stream_start

    # ---------------------------------------------------------------- sending
    def check(self, sim_now: float) -> tuple[bool, bool]:
        """Before a send: (send, stopped_now). A silent controller stops the stream; stopped_now
        is True only for the send that noticed it (the one that reports the stop)."""
        if self.controller_alive(sim_now):
            return True, False
        stopped_now, self.streaming = self.streaming, False
        return False, stopped_now

    def sent_one(self, wall_now: float, sim_now: float) -> None:
        """A setpoint went out."""
        if not self.streaming:
            self.streaming = True
            self.stream_start = sim_now
        append_windowed(self.send_times, wall_now, self.window_s)
        self.sent += 1
        self.last_send_wall, self.last_send_sim = wall_now, sim_now

    # ---------------------------------------------------------------- the stream thread
    def wait_s(self, wall_now: float) -> float:
        """How long the stream thread may sleep: until the next re-send is due (a full period
        while nothing is being sent)."""
        since = wall_now - self.last_send_wall
        return self.period - since if since < self.period else self.period

    def after_wake(self, woke: bool, wall_now: float, sim_now: float) -> float | None:
        """The stream thread woke (woke: for a deferred setpoint, else on its timer): None when
        nothing is due, else the sim seconds to wait before sending (the setpoint_max_hz gap)."""
        if woke:
            gap = self.min_gap - (sim_now - self.last_send_sim)
            return min(gap, self.min_gap) if gap > 0 else 0.0
        if wall_now - self.last_send_wall < self.period:
            return None
        return 0.0

    # ---------------------------------------------------------------- figures
    def figures(self, wall_now: float, window_s: float | None = None) -> dict:
        """Measured outgoing setpoint rate [Hz] and largest gap [ms] over the window (wall)."""
        window = window_s or self.window_s
        ts = [t for t in list(self.send_times) if wall_now - t <= window]
        if len(ts) < 2:
            gap = (wall_now - ts[-1]) * 1e3 if ts else math.nan
            return {"setpoint_hz": 0.0 if not ts else 1.0 / window, "max_gap_ms": gap}
        gaps = np.diff(ts)
        # A stopped stream (controller silent) is a gap that is still growing, and a rate of 0:
        # the figures must flag it, not replay the window from before it stopped.
        tail = wall_now - ts[-1]
        return {"setpoint_hz": (len(ts) - 1) / (ts[-1] - ts[0]) if self.streaming else 0.0,
                "max_gap_ms": float(max(gaps.max(), tail) * 1e3)}


def stop_event(mode: str, handed_over: bool) -> tuple[str, str]:
    """(level, text) of the event a stopped stream raises: a warning when the vehicle is in
    OFFBOARD on the controller's setpoints, else (a land, RTL or hold the autopilot flies on its
    own) information."""
    if mode == "OFFBOARD" and not handed_over:
        return "warning", ("controller silent: setpoint stream stopped, the autopilot's "
                           "offboard-loss failsafe takes over")
    return "info", ("setpoint stream stopped: the controller is idle while the autopilot flies "
                    f"on its own ({mode if mode != 'OFFBOARD' else 'handed over'})")


def setpoint_message(kind: str, sp, target_system: int, time_boot_ms: int, thrust_model,
                     home_local_ned, home_offset_enu, state_times: dict | None = None):
    """The MAVLink message of a setpoint: SET_ATTITUDE_TARGET for ("attitude",
    AttitudeSetpointMsg), None while thrust_model (MPC_THR_HOVER) is unknown; else
    SET_POSITION_TARGET_LOCAL_NED for ("position", {pos, vel, acc, yaw, yaw_rate}) in ENU from
    the project's origin (home_offset_enu: the autopilot's home from it). state_times: state
    stamp -> its time_boot_ms, so an attitude setpoint carries the time of the state it answers
    (PX4 stamps setpoints on receipt and ignores it; it lets the other end time the loop)."""
    if kind == "attitude":
        if thrust_model is None:
            return None   # sending a guess would be wrong
        q, thr, yaw_rate = convert.attitude_setpoint_to_mavlink(sp.q_d, sp.thrust_n,
                                                               sp.yaw_rate_ff, thrust_model)
        tb = (state_times or {}).get(round(sp.ref_stamp, 6), time_boot_ms)
        mask = px4.ATT_IGNORE_ROLL_RATE | px4.ATT_IGNORE_PITCH_RATE
        return mavlink.MAVLink_set_attitude_target_message(
            tb, target_system, 1, mask, q, 0.0, 0.0, yaw_rate, thr)
    home = home_local_ned if home_local_ned is not None else np.zeros(3)
    pos = None if sp["pos"] is None else np.asarray(sp["pos"], float) - home_offset_enu
    mask, xyz, v, a, yaw, yaw_rate = convert.position_target_to_ned(
        pos, sp["vel"], sp["acc"], sp["yaw"], sp["yaw_rate"])
    xyz = [float(c) for c in np.asarray(xyz) + (home if pos is not None else 0.0)]
    return mavlink.MAVLink_set_position_target_local_ned_message(
        time_boot_ms, target_system, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *xyz, *v, *a, yaw,
        yaw_rate)
