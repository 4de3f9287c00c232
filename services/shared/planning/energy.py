"""Multirotor energy model (momentum theory with a figure of merit) and the battery budget.

Thrust needed:      F = m (a + g z) + D v_hat,   D = 1/2 rho CdA |v|^2   (body drag)
Hover induced vel.: v_h = sqrt(T / (2 rho A)),   A = total rotor disk area
Forward flight:     v_i^2 = (sqrt(V^4 + 4 v_h^4) - V^2) / 2   (Glauert, V = horizontal speed)
Rotor power:        P_rotor = T (v_i + max(v_z, 0)) / FM        (climb adds T v_z)
Electrical power:   P = (P_rotor + D |v|) / eta + P_avionics
At hover this is the classic P = T^1.5 / sqrt(2 rho A) / FM / eta + P_avionics. Profile power is
folded into the figure of merit; forward flight therefore costs a little less than hover until
parasite drag takes over, as measured on small quadrotors.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.flight import GRAVITY
from services.shared.planning.config import AirframeSettings


class EnergyBudgetError(ValueError):
    """A plan's energy estimate exceeds the usable battery minus the reserve."""


class EnergyModel:
    def __init__(self, airframe: AirframeSettings | None = None):
        self.a = airframe or AirframeSettings()
        self.disk_area_m2 = self.a.rotor_count * math.pi * (self.a.rotor_diameter_m / 2) ** 2

    # --- battery ------------------------------------------------------------------------------
    @property
    def battery_wh(self) -> float:
        return self.a.battery_voltage_v * self.a.battery_capacity_mah / 1000.0

    @property
    def usable_wh(self) -> float:
        return self.battery_wh * self.a.usable_fraction

    @property
    def reserve_wh(self) -> float:
        return self.usable_wh * self.a.reserve_fraction

    @property
    def budget_wh(self) -> float:
        """What a plan may spend: usable energy minus the reserve."""
        return self.usable_wh - self.reserve_wh

    # --- power ---------------------------------------------------------------------------------
    def power_w(self, vel, acc=None) -> np.ndarray:
        """Electrical power [W] at velocities (N, 3) [m/s] and accelerations (N, 3) [m/s^2]."""
        vel = np.atleast_2d(np.asarray(vel, float))
        acc = np.zeros_like(vel) if acc is None else np.atleast_2d(np.asarray(acc, float))
        a = self.a
        speed = np.linalg.norm(vel, axis=1)
        drag = 0.5 * a.air_density * a.drag_area_m2 * speed ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            vhat = np.where(speed[:, None] > 1e-9, vel / speed[:, None], 0.0)
        force = a.mass_kg * (acc + np.array([0.0, 0.0, GRAVITY])) + drag[:, None] * vhat
        thrust = np.linalg.norm(force, axis=1)
        vh = np.sqrt(thrust / (2 * a.air_density * self.disk_area_m2))
        vxy = np.hypot(vel[:, 0], vel[:, 1])
        vi = np.sqrt((np.sqrt(vxy ** 4 + 4 * vh ** 4) - vxy ** 2) / 2)
        p_rotor = thrust * (vi + np.maximum(vel[:, 2], 0.0)) / a.figure_of_merit
        return (p_rotor + drag * speed) / a.drive_efficiency + a.avionics_power_w

    @property
    def hover_power_w(self) -> float:
        return float(self.power_w(np.zeros((1, 3)))[0])

    def cruise_power_w(self, speed_mps: float) -> float:
        return float(self.power_w(np.array([[speed_mps, 0.0, 0.0]]))[0])

    def trajectory_energy_wh(self, traj, dt: float = 0.2, t_from=None, t_to=None) -> float:
        a = traj.t_start if t_from is None else t_from
        b = traj.duration if t_to is None else t_to
        if b <= a:
            return 0.0
        ts = np.arange(a, b, dt)
        s = traj.sample_many(ts)
        p = self.power_w(s["vel"], s["acc"])
        return float(np.sum(p) * dt / 3600.0)

    def leg_energy_wh(self, horizontal_m: float, climb_m: float, speed_mps: float,
                      vspeed_mps: float) -> float:
        """Quick estimate for a straight leg at constant speeds (no ramps)."""
        e = 0.0
        if horizontal_m > 0:
            e += self.cruise_power_w(speed_mps) * horizontal_m / speed_mps
        if climb_m != 0:
            v = np.array([[0.0, 0.0, math.copysign(vspeed_mps, climb_m)]])
            e += float(self.power_w(v)[0]) * abs(climb_m) / vspeed_mps
        return e / 3600.0

    def check_budget(self, energy_wh: float, what: str = "plan") -> None:
        if not math.isfinite(energy_wh) or energy_wh > self.budget_wh:
            raise EnergyBudgetError(
                f"{what} needs {energy_wh:.1f} Wh but the battery allows {self.budget_wh:.1f} Wh "
                f"({self.usable_wh:.1f} Wh usable minus {self.reserve_wh:.1f} Wh reserve); "
                "split it into sorties or use more vehicles")


class BudgetMonitor:
    """Tracks energy used from explicit samples (no clock of its own) and says when to RTL:
    when what is left, minus what the way home costs, reaches the reserve."""

    def __init__(self, model: EnergyModel, return_speed_mps: float, descent_speed_mps: float):
        self.model = model
        self.return_speed = return_speed_mps
        self.descent_speed = descent_speed_mps
        self.used_wh = 0.0
        self._last_t: float | None = None
        self.measured_remaining_wh: float | None = None

    def update(self, t: float, vel, acc=None, battery_remaining_wh: float | None = None) -> None:
        if self._last_t is not None and t > self._last_t:
            dt = t - self._last_t
            self.used_wh += float(self.model.power_w(vel, acc)[0]) * dt / 3600.0
        self._last_t = t
        if battery_remaining_wh is not None:
            self.measured_remaining_wh = float(battery_remaining_wh)

    @property
    def remaining_wh(self) -> float:
        """Usable energy left (a battery measurement, when given, overrides the estimate)."""
        if self.measured_remaining_wh is not None:
            return self.measured_remaining_wh
        return self.model.usable_wh - self.used_wh

    def return_cost_wh(self, pos, home_xy) -> float:
        pos = np.asarray(pos, float)
        dist = float(np.hypot(pos[0] - home_xy[0], pos[1] - home_xy[1]))
        return self.model.leg_energy_wh(dist, 0.0, self.return_speed, 1.0) + \
            self.model.leg_energy_wh(0.0, -max(pos[2], 0.0), 1.0, self.descent_speed)

    def must_return(self, pos, home_xy) -> bool:
        return self.remaining_wh - self.return_cost_wh(pos, home_xy) <= self.model.reserve_wh
