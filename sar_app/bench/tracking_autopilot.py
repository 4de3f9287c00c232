"""`sar bench tracking --autopilot CONNECTION`: the tracking bench through a real PX4 (SITL or a
vehicle), in one sortie: for each trajectory (services/controller/trajectories.py
autopilot_trajectories: the paper's bench reference, a circle, a figure-8, a lawnmower) and
each controller, the vehicle is brought to the trajectory's first point by PX4's own position
controller, settles, and flies it under

- `sfthosmc`, `pid` (the project's PX4-PID replica), `smc`: the law's attitude + thrust
  setpoints (SET_ATTITUDE_TARGET, the path the controller service takes), on every new state;
- `px4`: PX4's own position controller, fed position + velocity + acceleration setpoints
  (SET_POSITION_TARGET_LOCAL_NED) at the same rate.

Errors are the reference against PX4's estimate (LOCAL_POSITION_NED; on SIH the estimate is not
the truth, and nothing else is available from outside); RMSE per axis and 3D over the
trajectory's constant-speed part. Wall clock, real time: a run takes as long as its flights.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from services.common.flight import Reference
from services.common.messages import AttitudeSetpointMsg, VehicleStateMsg
from services.controller.config import ControllerConfig
from services.controller.laws import make_law
from services.controller.metrics import segment_rmse
from services.controller.core import state_from_msg
from services.controller.trajectories import (SORTIE_CONTROL_HZ, SORTIE_SETTLE_S,
                                              autopilot_trajectories)

CONTROLLERS = ("sfthosmc", "pid", "px4")
ARRIVE_M = 0.5


class _Link:
    """The gateway in this process, and the newest state."""

    def __init__(self, connection: str, mass_kg: float, say):
        from sar_app.config import load_config
        from services.mavlink_gateway.gateway import Gateway
        self.cond = threading.Condition()
        self.state: VehicleStateMsg | None = None
        self.n = 0
        cfg = load_config(env={}, overrides=['run.clock="wall"'])
        self.gw = Gateway(cfg.mavlink_gateway, 0, mass_kg=mass_kg, connection=connection,
                          on_state=self._on_state,
                          on_event=lambda level, text: say(f"  gateway {level}: {text}"))

    def _on_state(self, msg: VehicleStateMsg) -> None:
        with self.cond:
            self.state, self.n = msg, self.n + 1
            self.cond.notify_all()

    def next_state(self, after: int, timeout: float = 1.0) -> tuple[VehicleStateMsg | None, int]:
        with self.cond:
            self.cond.wait_for(lambda: self.n > after, timeout)
            return self.state, self.n


def _goto(link: _Link, target: np.ndarray, timeout_s: float) -> bool:
    """PX4's position controller to `target`, then SORTIE_SETTLE_S there."""
    t0, arrived, n = time.monotonic(), None, 0
    while time.monotonic() - t0 < timeout_s:
        link.gw.set_position_setpoint(pos=target, yaw=0.0)
        st, n = link.next_state(n, 0.1)
        if st is None:
            continue
        near = np.linalg.norm(np.asarray(st.pos) - target) < ARRIVE_M
        arrived = (arrived or time.monotonic()) if near else None
        if arrived is not None and time.monotonic() - arrived >= SORTIE_SETTLE_S:
            return True
        time.sleep(1.0 / SORTIE_CONTROL_HZ)
    return False


def _fly(link: _Link, controller: str, traj, offset: np.ndarray, limits, cfg) -> np.ndarray:
    """One flight of `traj` (shifted by offset) under `controller`; rows of t, ref, estimate."""
    law = None if controller == "px4" else make_law(controller, limits, cfg)
    if law is not None:
        law.reset()
        law.set_integration_enabled(True)
    rows, n = [], 0
    t0 = time.monotonic()
    last = t0
    while True:
        st, n = link.next_state(n, 0.2)
        now = time.monotonic()
        t = now - t0
        if t > traj.duration:
            break
        if st is None or now - last < 0.9 / SORTIE_CONTROL_HZ:
            continue
        dt, last = now - last, now
        r = traj(t)
        ref = Reference(t=t, pos=r.pos + offset, vel=r.vel, acc=r.acc, yaw=r.yaw,
                        yaw_rate=r.yaw_rate)
        if law is None:
            link.gw.set_position_setpoint(pos=ref.pos, vel=ref.vel, acc=ref.acc, yaw=ref.yaw)
        else:
            sp = law.update(state_from_msg(st), ref, min(dt, 2.0 / SORTIE_CONTROL_HZ))
            link.gw.set_attitude_setpoint(AttitudeSetpointMsg(
                thrust_n=float(sp.thrust_n), q_d=[float(x) for x in sp.q_d],
                yaw_rate_ff=float(sp.yaw_rate_ff), acc_cmd=[float(x) for x in sp.acc_cmd],
                law=controller, saturated=bool(sp.saturated), ref_stamp=float(st.stamp)))
        rows.append((t, *ref.pos, *st.pos))
    return np.array(rows)


def _rmse(rows: np.ndarray, traj, names: tuple[str, ...]) -> dict:
    return segment_rmse(rows[:, 0], rows[:, 1:4], rows[:, 4:7], traj, names)


def run(connection: str, controllers=CONTROLLERS, trajectories=None, altitude_m: float = 15.0,
        airframe: str = "px4_sih_quadx", say=print, repeats: int = 1,
        cfg: ControllerConfig | None = None) -> dict:
    """One sortie; with repeats > 1 each flight is flown that many times in a row and the
    figures are the median flight's (by RMSE 3D), with every flight's RMSE 3D in `runs`: PX4
    SITL's estimator makes two flights of the same trajectory differ."""
    if not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    from sar_app.config import load_config
    from services.shared.airframes import get_airframe
    af = get_airframe(airframe)
    sim = load_config(env={}).sim
    limits = af.limits(sim.thr_min, sim.tilt_max_deg)   # the controller service's (nominal)
    cfg = cfg or ControllerConfig()
    trajs = autopilot_trajectories(altitude_m)
    names = list(trajectories or trajs)
    for n in names:
        if n not in trajs:
            raise ValueError(f"unknown trajectory {n!r}; choose from {', '.join(trajs)}")
    for c in controllers:
        if c not in ("sfthosmc", "pid", "smc", "px4"):
            raise ValueError(f"unknown controller {c!r}")
    link = _Link(connection, af.mass_kg, say)
    gw = link.gw.start()
    out: dict = {"connection": connection, "airframe": airframe,
                 "control_hz": SORTIE_CONTROL_HZ,
                 "repeats": repeats, "trajectories": {}}
    try:
        if not gw.wait_connected(60):
            raise RuntimeError(f"no HEARTBEAT on {connection} within 60 s")
        st, _ = link.next_state(0, 30)
        if st is None:
            raise RuntimeError("no state from the autopilot")
        home = np.array(st.pos, float)
        say(f"connected; state at {home.round(2).tolist()}")
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:          # PX4 wants a setpoint stream before OFFBOARD
            gw.set_position_setpoint(pos=home, yaw=0.0)
            time.sleep(0.05)
        for c in ("offboard", "arm"):
            ack = gw.command(c)
            if not ack.accepted:
                raise RuntimeError(f"{c} refused: {ack.result}")
        top = home + np.array([0.0, 0.0, altitude_m])
        if not _goto(link, top, 60):
            raise RuntimeError("take-off did not reach the hover point")
        for name in names:
            traj, scored = trajs[name]
            res = {}
            for c in controllers:
                offset = top - np.array([0.0, 0.0, altitude_m])
                flights = []
                for _ in range(repeats):
                    if not _goto(link, traj(0.0).pos + offset, 90):
                        break
                    flights.append(_rmse(_fly(link, c, traj, offset, limits, cfg), traj, scored))
                    say(f"{name:9s} {c:8s} RMSE 3D {flights[-1]['rmse_3d']:.3f} m, x/y/z "
                        f"{flights[-1]['rmse_xyz']} m ({flights[-1]['rate_hz']} Hz)")
                if not flights:
                    res[c] = {"error": "did not reach the start point"}
                    continue
                flights.sort(key=lambda f: f["rmse_3d"])
                res[c] = dict(flights[(len(flights) - 1) // 2])
                if repeats > 1:
                    res[c]["runs"] = [f["rmse_3d"] for f in flights]
            out["trajectories"][name] = res
        _goto(link, top, 60)
        ack = gw.command("land")
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and gw.status().armed:
            time.sleep(0.5)
        out["landed_disarmed"] = not gw.status().armed
    finally:
        gw.close()
    return out


def format_table(res: dict) -> str:
    ctrls = sorted({c for r in res["trajectories"].values() for c in r})
    lines = ["tracking through " + res["connection"] + " (RMSE 3D over the constant-speed part, m)",
             f"{'trajectory':10s} " + " ".join(f"{c:>9s}" for c in ctrls)]
    for name, r in res["trajectories"].items():
        lines.append(f"{name:10s} " + " ".join(
            f"{r[c]['rmse_3d']:9.3f}" if c in r and "rmse_3d" in r[c] else f"{'-':>9s}"
            for c in ctrls))
    for name, r in res.get("sim", {}).get("trajectories", {}).items():
        lines.append(f"{name + ' sim':14s} " + "  ".join(f"{c} {v['rmse_3d']:.3f}"
                                                      for c, v in r.items()))
    for name, r in res.get("fidelity", {}).items():
        lines.append(f"{name + ' sim/PX4':14s} " + "  ".join(f"{k} {v:.2f}" for k, v in r.items()))
    return "\n".join(lines)

