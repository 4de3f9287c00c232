"""Closed-loop flight in one process: a position law and the simulator, as fast as the CPU goes
(benches and tests of the control laws; the services' flight is the sim service).

    log = simulate(quad, law, reference, duration_s, control_hz=100)

Each control tick k (t_k = k / control_hz): the law reads `quad.measured()` and `reference(t_k)`,
returns an AttitudeThrust setpoint, the quad integrates one control period holding it. The log
row k holds the TRUE state at t_k (for metrics), the measured position the law saw, the reference
and the law's command. `law` needs `reset()` and `update(state, ref, dt) -> AttitudeThrust`;
`reference` is any callable t -> Reference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.flight import AttitudeThrust, Reference


@dataclass
class FlightLog:
    """Arrays of one flight, one row per control tick (N rows, 3 columns for vectors)."""
    t: np.ndarray
    pos: np.ndarray            # true position
    vel: np.ndarray            # true velocity
    euler: np.ndarray          # true roll, pitch, yaw [rad]
    meas_pos: np.ndarray       # what the law saw
    meas_vel: np.ndarray
    ref_pos: np.ndarray
    ref_vel: np.ndarray
    ref_acc: np.ndarray
    ref_yaw: np.ndarray
    thrust: np.ndarray         # commanded collective thrust [N]
    euler_cmd: np.ndarray      # commanded roll, pitch, yaw [rad]
    acc_cmd: np.ndarray        # the law's desired acceleration (before limits)
    saturated: np.ndarray      # the law's saturation flag (bool)
    mixer_saturated: np.ndarray  # the inner loop's mixer could not allocate (bool)
    wind: np.ndarray           # wind at the vehicle
    on_ground: np.ndarray      # bool
    meta: dict = field(default_factory=dict)

    @property
    def err(self) -> np.ndarray:
        """True position error pos - ref_pos (N, 3)."""
        return self.pos - self.ref_pos

    def rmse(self) -> np.ndarray:
        return np.sqrt(np.mean(self.err ** 2, axis=0))

    def __len__(self) -> int:
        return len(self.t)


def _euler_rows(q: np.ndarray) -> np.ndarray:
    """Vectorised ZYX Euler angles of quaternion rows [w, x, y, z] (same as frames.quat_to_euler)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def _alloc(n: int) -> dict:
    v3 = ("pos", "vel", "euler", "meas_pos", "meas_vel", "ref_pos", "ref_vel", "ref_acc",
          "euler_cmd", "acc_cmd", "wind")
    d = {k: np.zeros((n, 3)) for k in v3}
    d.update(t=np.zeros(n), ref_yaw=np.zeros(n), thrust=np.zeros(n),
             saturated=np.zeros(n, dtype=bool), mixer_saturated=np.zeros(n, dtype=bool),
             on_ground=np.zeros(n, dtype=bool))
    return d


def simulate(quad, law, reference, duration_s: float, control_hz: float = 100.0,
             physics_hz: float | None = None, reset_law: bool = True) -> FlightLog:
    """Fly `law` on `quad` along `reference` for duration_s of sim time. The quad is used as it
    is (call quad.reset(...) before for a fresh flight); the law is reset unless told not to.
    physics_hz, when given, changes the quad's RK4 rate first."""
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be a finite number > 0, got {duration_s!r}")
    if not (isinstance(control_hz, (int, float)) and math.isfinite(control_hz) and control_hz > 0):
        raise ValueError(f"control_hz must be a finite number > 0, got {control_hz!r}")
    if not callable(reference):
        raise ValueError("reference must be a callable t -> Reference")
    for name in ("reset", "update"):
        if not callable(getattr(law, name, None)):
            raise ValueError(f"law must have a {name}() method")
    if physics_hz is not None and physics_hz != quad.physics_hz:
        quad.set_physics_hz(physics_hz)
    dt = 1.0 / control_hz
    ratio = quad.physics_hz * dt
    if abs(ratio - round(ratio)) > 1e-6:
        raise ValueError(f"control_hz {control_hz} must divide physics_hz {quad.physics_hz}")
    n = int(round(duration_s * control_hz))
    if reset_law:
        law.reset()
    L = _alloc(n)
    t_arr, pos, vel, eul = L["t"], L["pos"], L["vel"], L["euler"]
    mpos, mvel = L["meas_pos"], L["meas_vel"]
    rpos, rvel, racc, ryaw = L["ref_pos"], L["ref_vel"], L["ref_acc"], L["ref_yaw"]
    thr, ecmd, acmd, sat = L["thrust"], L["euler_cmd"], L["acc_cmd"], L["saturated"]
    msat, wind, gnd = L["mixer_saturated"], L["wind"], L["on_ground"]
    x = quad._x  # read-only view of the true state, avoids a VehicleState per row
    q_true = np.zeros((n, 4))
    q_cmd = np.zeros((n, 4))
    t0 = quad.t
    for k in range(n):
        t = quad.t
        meas = quad.measured()
        ref = reference(t - t0)
        if not isinstance(ref, Reference):
            raise ValueError(f"reference({t - t0:.3f}) returned {type(ref).__name__}, not Reference")
        sp = law.update(meas, ref, dt)
        if not isinstance(sp, AttitudeThrust):
            raise ValueError(f"law.update returned {type(sp).__name__}, not AttitudeThrust")
        t_arr[k] = t
        pos[k] = x[0:3]
        vel[k] = x[3:6]
        q_true[k] = x[6:10]
        mpos[k] = meas.pos
        mvel[k] = meas.vel
        rpos[k] = ref.pos
        rvel[k] = ref.vel
        racc[k] = ref.acc
        ryaw[k] = ref.yaw
        thr[k] = sp.thrust_n
        q_cmd[k] = sp.q_d
        acmd[k] = sp.acc_cmd
        sat[k] = sp.saturated
        wind[k] = quad._dist.wind
        gnd[k] = quad.on_ground
        quad.step(sp, dt)
        msat[k] = quad.mixer_saturated
    eul[:] = _euler_rows(q_true)
    nq = np.linalg.norm(q_cmd, axis=1, keepdims=True)
    ecmd[:] = _euler_rows(q_cmd / np.where(nq > 0, nq, 1.0))
    return FlightLog(**L, meta=dict(control_hz=control_hz, physics_hz=quad.physics_hz,
                                    seed=quad.seed, profile=quad.profile_name,
                                    airframe=quad.airframe.name, touchdowns=list(quad.touchdowns)))
