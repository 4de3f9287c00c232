"""A small stand-in vehicle and a lockstep loop for exercising the position laws on their own.

`PointMassQuad` is the paper's translational model (eq. 2-5, z up) with a first-order attitude
response (an ideal stand-in for PX4's attitude loop), first-order thrust lag, linear drag
against the air (wind), an additive disturbance force, a mass error and ground contact. It has
the same duck-typed interface as services.sim.quadrotor.Quadrotor (reset, step, truth,
measured, limits, t) so the laws' tests do not depend on the full 6-DOF simulator; the bench
flies the real simulator when it is there.

`fly(vehicle, law, reference, duration_s, control_hz)` is a plain lockstep loop (the law sees
`vehicle.measured()`, metrics use `vehicle.truth`) returning a `FlightLog`-like dict of arrays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.flight import GRAVITY, AttitudeThrust, VehicleLimits, VehicleState
from services.common.frames import euler_to_quat, quat_to_euler, quat_to_rotmat, wrap_pi


@dataclass
class PointMassParams:
    mass_kg: float = 1.5
    thrust_max_n: float = 30.0
    thrust_min_frac: float = 0.12
    tilt_max_deg: float = 45.0
    drag_n_per_mps: tuple[float, float, float] = (0.3, 0.3, 0.4)  # the paper's k_x, k_y, k_z
    attitude_tau_s: float = 0.08
    thrust_tau_s: float = 0.05
    physics_hz: float = 500.0
    mass_factor: float = 1.0                      # true mass / nominal (controllers see nominal)
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)   # constant external force


class PointMassQuad:
    def __init__(self, params: PointMassParams | None = None):
        self.p = params or PointMassParams()
        if self.p.mass_kg <= 0 or self.p.physics_hz <= 0:
            raise ValueError("mass and physics rate must be > 0")
        self.limits = VehicleLimits(mass_kg=self.p.mass_kg, thrust_max_n=self.p.thrust_max_n,
                                    thrust_min_n=self.p.thrust_min_frac * self.p.thrust_max_n,
                                    tilt_max_rad=math.radians(self.p.tilt_max_deg))
        self.reset()

    def reset(self, pos=(0.0, 0.0, 0.0), yaw: float = 0.0) -> None:
        self.t = 0.0
        self.pos = np.array(pos, dtype=float)
        self.vel = np.zeros(3)
        self.euler = np.array([0.0, 0.0, float(yaw)])
        m = self.p.mass_kg * self.p.mass_factor
        # Start in equilibrium: on the ground the thrust is unknown; airborne it hovers.
        self.thrust = m * GRAVITY if self.pos[2] > 0.0 else 0.0

    def step(self, sp: AttitudeThrust, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        n = max(1, int(round(dt * self.p.physics_hz)))
        h = dt / n
        roll_d, pitch_d, yaw_d = quat_to_euler(sp.q_d)
        target = np.array([roll_d, pitch_d, yaw_d])
        thrust_cmd = min(max(sp.thrust_n, 0.0), self.p.thrust_max_n)
        m = self.p.mass_kg * self.p.mass_factor
        kd = np.array(self.p.drag_n_per_mps)
        for _ in range(n):
            err = target - self.euler
            err[2] = wrap_pi(err[2])
            self.euler += err * (h / self.p.attitude_tau_s)
            self.thrust += (thrust_cmd - self.thrust) * (h / self.p.thrust_tau_s)
            b3 = quat_to_rotmat(euler_to_quat(*self.euler))[:, 2]
            force = (b3 * self.thrust - kd * (self.vel - np.array(self.p.wind_mps))
                     + np.array(self.p.force_n))
            acc = force / m - np.array([0.0, 0.0, GRAVITY])
            self.vel += acc * h
            self.pos += self.vel * h
            if self.pos[2] <= 0.0:  # ground contact: no penetration, friction stops sliding
                self.pos[2] = 0.0
                if self.vel[2] < 0.0:
                    self.vel[:] = 0.0
        self.t += dt

    @property
    def truth(self) -> VehicleState:
        return VehicleState(t=self.t, pos=self.pos.copy(), vel=self.vel.copy(),
                            q=euler_to_quat(*self.euler), omega=np.zeros(3))

    def measured(self) -> VehicleState:
        return self.truth


def fly(vehicle, law, reference, duration_s: float, control_hz: float = 100.0,
        start_pos=None) -> dict[str, np.ndarray]:
    """Lockstep closed loop: each control step the law sees the vehicle's measured state and the
    reference at the same sim time; logs truth. Returns arrays t, pos, vel, ref_pos, ref_vel,
    ref_acc, thrust, acc_cmd, saturated."""
    if duration_s <= 0 or control_hz <= 0:
        raise ValueError("duration and control rate must be > 0")
    dt = 1.0 / control_hz
    r0 = reference(0.0)
    vehicle.reset(r0.pos if start_pos is None else start_pos, r0.yaw)
    law.reset()
    n = int(round(duration_s * control_hz))
    log = {k: [] for k in ("t", "pos", "vel", "ref_pos", "ref_vel", "ref_acc", "thrust", "acc_cmd",
                           "saturated")}
    for k in range(n):
        t = k * dt
        ref = reference(t)
        sp = law.update(vehicle.measured(), ref, dt)
        tr = vehicle.truth
        for key, v in (("t", t), ("pos", tr.pos), ("vel", tr.vel), ("ref_pos", ref.pos),
                       ("ref_vel", ref.vel), ("ref_acc", ref.acc), ("thrust", sp.thrust_n),
                       ("acc_cmd", sp.acc_cmd), ("saturated", sp.saturated)):
            log[key].append(v)
        vehicle.step(sp, dt)
    return {k: np.array(v) for k, v in log.items()}
