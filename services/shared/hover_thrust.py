"""PX4's hover-thrust estimator (mc_hover_thrust_estimator, ZeroOrderHoverThrustEkf), written
from its documented algorithm: a one-state Kalman filter on the normalised hover thrust h.

Model (z up): the vertical acceleration a produced by the allocated vertical thrust T is
    a = g T / h - g,                     so  H = da/dh = -g T / h^2.
Per update: the state variance grows by the process noise times dt^2; the innovation
(a_measured - a_predicted) is tested against `gate` sigmas and, if it passes, fused; if it keeps
failing the same way (a low-passed signed test ratio beyond 0.2) the variance is bumped so the
filter can follow a real change (a payload dropped). The measurement noise is learnt online from
the de-biased residual (2 s time constant) and scaled up when the vehicle moves fast vertically
or horizontally (drag and propwash bias the model). The estimate is "valid" once its variance is
below 0.001, with the innovation test passing, for 2 s; PX4's position controller switches to it
only then. Defaults are PX4's (HTE_* parameters, MPC_THR_HOVER as the initial value).
"""
from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field

from services.common.flight import GRAVITY


class HoverThrustParams(BaseModel):
    """HTE_* parameters of PX4 (hover_thrust_estimator_params.c)."""
    model_config = ConfigDict(extra="forbid")
    ht_noise: float = Field(0.0036, gt=0.0, description="HTE_HT_NOISE, process noise (1/s)")
    acc_gate: float = Field(3.0, gt=0.0, description="HTE_ACC_GATE, innovation gate (sigmas)")
    ht_err_init: float = Field(0.1, gt=0.0, description="HTE_HT_ERR_INIT, initial 1-sigma")
    vxy_thr: float = Field(10.0, gt=0.0, description="HTE_VXY_THR, m/s: noise grows beyond")
    vz_thr: float = Field(2.0, gt=0.0, description="HTE_VZ_THR, m/s: noise grows beyond")
    thr_range: float = Field(0.2, gt=0.0, le=1.0, description="HTE_THR_RANGE around the initial")
    valid_after_s: float = Field(2.0, ge=0.0, description="hysteresis before it counts as valid")


class HoverThrustEstimator:
    NOISE_LEARNING_TC_S = 2.0
    LPF_TC_S = 1.0

    def __init__(self, initial_hover_thrust: float, params: HoverThrustParams | None = None):
        if not 0.0 < initial_hover_thrust < 1.0:
            raise ValueError(f"hover thrust must be in (0, 1), got {initial_hover_thrust!r}")
        self.p = params or HoverThrustParams()
        self.initial = float(initial_hover_thrust)
        self.h_min = min(max(self.initial - self.p.thr_range, 0.0), 0.8)
        self.h_max = min(max(self.initial + self.p.thr_range, 0.2), 0.9)
        self.reset()

    def reset(self) -> None:
        self.hover_thrust = self.initial
        self.var = self.p.ht_err_init ** 2
        self.acc_var = 5.0
        self.acc_var_scale = 1.0
        self.residual_lpf = 0.0
        self.signed_ratio_lpf = 0.0
        self.test_ratio = 0.0
        self.valid = False
        self._valid_since: float | None = None

    def update(self, acc_up: float, thrust_up: float, vel, dt: float, t: float) -> bool:
        """One step: measured vertical acceleration [m/s^2, up], the allocated thrust's vertical
        component (normalised, up), the velocity (for the noise scale), dt [s] and time [s].
        Returns `valid`."""
        if not (0.001 < dt < 1.0) or not (math.isfinite(acc_up) and math.isfinite(thrust_up)):
            return self.valid
        self.var += self.p.ht_noise ** 2 * dt * dt
        vxy = math.hypot(float(vel[0]), float(vel[1]))
        scale = max(abs(float(vel[2])) - self.p.vz_thr + 1.0, vxy - self.p.vxy_thr + 1.0, 1.0)
        self.acc_var_scale = scale * scale
        h = self.hover_thrust
        H = -GRAVITY * thrust_up / (h * h)
        R = self.acc_var * self.acc_var_scale
        innov_var = max(H * self.var * H + R, R)
        innov = acc_up - (GRAVITY * thrust_up / h - GRAVITY)
        K = self.var * H / innov_var
        self.test_ratio = innov * innov / (self.p.acc_gate ** 2 * innov_var)
        residual = innov
        if self.test_ratio < 1.0:
            self.hover_thrust = min(max(h + K * innov, self.h_min), self.h_max)
            self.var = min(max((1.0 - K * H) * self.var, 1e-10), 1.0)
            residual = acc_up - (GRAVITY * thrust_up / self.hover_thrust - GRAVITY)
        elif abs(self.signed_ratio_lpf) > 0.2:
            self.var += 1e3 * self.p.ht_noise ** 2 * dt * dt   # a lasting offset: follow it
        a = dt / (self.LPF_TC_S + dt)
        self.residual_lpf = (1.0 - a) * self.residual_lpf + a * residual
        self.signed_ratio_lpf = ((1.0 - a) * self.signed_ratio_lpf
                                 + a * math.copysign(min(self.test_ratio, 1.0), innov))
        a = dt / (self.NOISE_LEARNING_TC_S + dt)
        res = residual - self.residual_lpf
        self.acc_var = min(max((1.0 - a) * self.acc_var + a * (res * res + H * self.var * H), 1.0),
                           400.0)
        ok = self.var < 0.001 and (self.valid or self.test_ratio < 1.0)
        if ok:
            self._valid_since = t if self._valid_since is None else self._valid_since
            self.valid = self.valid or t - self._valid_since >= self.p.valid_after_s
        else:
            self._valid_since, self.valid = None, False
        return self.valid
