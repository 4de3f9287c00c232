"""SFTHOSMC: Saturated Finite-Time High-Order Sliding Mode Control (the paper, Section 3), read as
in shared/paper/CONTROL-NOTES.md. Per axis xi in {x, y, z} (ENU, z up):

    e1 = xi - xi_d,  e2 = xi_dot - xi_d_dot                                   (eq. 6, typo fixed)
    s  = e2 + integral( l1 sat_eps1(sig(e1)^a1) + l2 sat_eps1(sig(e2)^a2) ) dt (eq. 8)
         a1 = alpha/(2 - alpha),  a2 = alpha
    u_r = -k1 sat_eps2(sig(s)^(1/2)) + w                                      (eq. 10, stabilising sign)
    w_dot = -k2 sign(s) - k3 w                                                (eq. 11 = eq. 16 fixed)
    F_d = xi_d_ddot - l1 sat_eps1(sig(e1)^a1) - l2 sat_eps1(sig(e2)^a2) + u_r - d_hat (eq. 14-15)

d_hat (`drag_feedforward`, on by default): the nominal airframe's drag (VehicleLimits.drag_lin,
drag_quad, per unit mass) at the reference velocity, a feed-forward of the acceleration the
airframe loses to drag while following the reference in still air. Wind and drag-model errors
are left to the sliding terms. PX4's position controller (and its replica, the PID baseline)
has no drag model.

F_d then goes through the shared limiter and extraction (services.controller.laws).

Discrete implementation: sigma by forward Euler at the control rate; w by the exact solution of
eq. 11 over one step with sign(s) held, so |w| <= k2/k3 at every sample. Anti-windup: sigma and
w are held on the axes the physical limiter cut, on the horizontal axes while taking off, and
everywhere while `set_integration_enabled(False)` (mode changes, landed).

Why `time_scale` (config): with the printed gains (time_scale 1) the loop limit-cycles in hover
on the simulator (f450_jetson behind the PX4-like inner loop), the command swinging into the tilt
limit: the fractional powers give unbounded gain near zero error and PX4's attitude loop
(MC_ROLL_P 6.5) is a lag the law does not model; on a point mass with a short attitude lag the
same gains converge. time_scale slows the whole loop homogeneously, keeping its shape; the
default 2 and how it was chosen are in the README ("what is tuned on what").
"""
from __future__ import annotations

import numpy as np

from services.common.flight import Reference, VehicleLimits, VehicleState
from services.controller.config import SfthosmcGains
from services.shared.position_law import PositionLaw, sat_sig


def effective_gains(g: SfthosmcGains) -> tuple[np.ndarray, ...]:
    """(lambda1, lambda2, k1, k2, k3) after the homogeneous time scaling kappa = g.time_scale:
    if e(t) solves the closed loop with the printed gains, e(t/kappa) solves it with these."""
    kap = g.time_scale
    return (np.array(g.lambda1) / kap**2, np.array(g.lambda2) * kap ** (g.alpha - 2.0),
            np.array(g.k1) * kap**-1.5, np.array(g.k2) / kap**3, np.array(g.k3) / kap)


def eq17_bound(gains: SfthosmcGains, acc_ref_max) -> np.ndarray:
    """Theorem 1 (iii), eq. 17, per axis [x, y, z] in m/s^2:
        |u| <= (lambda1 + lambda2) eps1 + k1 eps2 + k2/k3 + sup|xi_d_ddot|
    (the paper prints k1 eps1; with the saturation of eq. 10 the term is k1 eps2). acc_ref_max is
    sup|xi_d_ddot| per axis (scalar or 3 values)."""
    l1, l2, k1, k2, k3 = effective_gains(gains)
    return (l1 + l2) * gains.eps1 + k1 * gains.eps2 + k2 / k3 + np.broadcast_to(
        np.abs(np.asarray(acc_ref_max, dtype=float)), (3,))


# e1, e2: eq. 8's sat_eps1 terms; s: eq. 10's sat_eps2; limiter: the tilt / thrust limiter
BIND_LEVELS = ("e1", "e2", "s", "limiter")


class Sfthosmc(PositionLaw):
    name = "sfthosmc"

    def __init__(self, limits: VehicleLimits, gains: SfthosmcGains | None = None,
                 **common):
        super().__init__(limits, **common)
        g = gains or SfthosmcGains()
        self.gains = g
        self.alpha1 = g.alpha / (2.0 - g.alpha)  # eq. 8
        self.alpha2 = g.alpha
        self.l1, self.l2, self.k1, self.k2, self.k3 = effective_gains(g)
        self.w_bound = self.k2 / self.k3  # |w| <= k2/k3 (Theorem 1)
        # how often each saturation level binds, per axis: eq. 8's two sat_eps1 terms, eq. 10's
        # sat_eps2, and the physical limiter after eq. 15 (over the law's life, not per reset)
        self.bind_counts = {k: np.zeros(3, int) for k in BIND_LEVELS}
        self.bind_steps = 0
        self.reset()

    def reset(self) -> None:
        # sigma: the integral of eq. 8; w: the super-twisting state of eq. 11, w(0) = 0 satisfies
        # |w(0)| <= k2/k3.
        self.sigma = np.zeros(3)
        self.w = np.zeros(3)
        self.s = np.zeros(3)
        self._sigma_rate = np.zeros(3)

    def desired_acceleration(self, state: VehicleState, ref: Reference, dt: float) -> np.ndarray:
        g = self.gains
        e1 = np.asarray(state.pos, float) - ref.pos                      # eq. 6
        e2 = np.asarray(state.vel, float) - ref.vel
        surf = (self.l1 * sat_sig(e1, self.alpha1, g.eps1)
                + self.l2 * sat_sig(e2, self.alpha2, g.eps1))            # integrand of eq. 8
        self.s = e2 + self.sigma                                         # eq. 8
        u_r = -self.k1 * sat_sig(self.s, 0.5, g.eps2) + self.w           # eq. 10
        self.bind_steps += 1
        self.bind_counts["e1"] += np.abs(e1) ** self.alpha1 >= g.eps1
        self.bind_counts["e2"] += np.abs(e2) ** self.alpha2 >= g.eps1
        self.bind_counts["s"] += np.sqrt(np.abs(self.s)) >= g.eps2
        self._sigma_rate = surf
        d_hat = (self.limits.drag_acceleration(ref.vel) if g.drag_feedforward
                 else np.zeros(3))
        return np.asarray(ref.acc, float) - surf + u_r - d_hat           # eq. 15

    def after_limits(self, sat_axes: np.ndarray, dt: float) -> None:
        self.bind_counts["limiter"] += np.asarray(sat_axes, bool)
        active = np.ones(3, bool) if self.gains.anti_windup == "none" else ~sat_axes
        if not self.integration_enabled:
            active[:] = False
        # eq. 8 integral, forward Euler at the control rate.
        self.sigma = np.where(active, self.sigma + self._sigma_rate * dt, self.sigma)
        # eq. 11 integrated exactly over dt with sign(s) held: w_next is a convex combination of
        # w and -(k2/k3) sign(s), so |w| <= k2/k3 holds at every step, not just in the limit.
        decay = np.exp(-self.k3 * dt)
        w_next = self.w * decay - self.w_bound * np.sign(self.s) * (1.0 - decay)
        self.w = np.where(active, w_next, self.w)

    def bound(self, acc_ref_max) -> np.ndarray:
        return eq17_bound(self.gains, acc_ref_max)

    def binding(self) -> dict[str, list[float]]:
        """Fraction of control steps in which each saturation level bound, per axis [x, y, z]."""
        n = max(self.bind_steps, 1)
        return {k: [round(float(c) / n, 4) for c in v] for k, v in self.bind_counts.items()}
