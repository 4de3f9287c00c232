"""Classic first-order sliding-mode position law with a discontinuous sign() term, per axis:

    s = e2 + c e1,     F_d = xi_d_ddot - c e2 - K sign(s)

On s = 0 the error decays as e1_dot = -c e1 (asymptotic, not finite time); K > |d| keeps the
state on the surface despite the disturbance d. Sampled at the control rate, sign(s) flips K
every few steps around s = 0: the chattering that SFTHOSMC's continuous super-twisting term
(eq. 10-11) avoids. Kept deliberately plain (no boundary layer) to show that effect.
"""
from __future__ import annotations

import numpy as np

from services.common.flight import Reference, VehicleLimits, VehicleState
from services.controller.config import SmcGains
from services.shared.position_law import PositionLaw


class SignSmc(PositionLaw):
    name = "smc"

    def __init__(self, limits: VehicleLimits, gains: SmcGains | None = None,
                 **common):
        super().__init__(limits, **common)
        self.gains = gains or SmcGains()
        self.c = np.array(self.gains.c)
        self.k = np.array(self.gains.k)
        self.s = np.zeros(3)

    def reset(self) -> None:
        self.s = np.zeros(3)  # stateless law: nothing to wind up

    def desired_acceleration(self, state: VehicleState, ref: Reference, dt: float) -> np.ndarray:
        e1 = np.asarray(state.pos, float) - ref.pos
        e2 = np.asarray(state.vel, float) - ref.vel
        self.s = e2 + self.c * e1
        return np.asarray(ref.acc, float) - self.c * e2 - self.k * np.sign(self.s)
