"""Tunables of services/controller: one section (`[controller]`) of the project's one config
(sar_app.config). Every tunable has a documented default here, none lives in code.

Gains are per axis [x, y, z] in the ENU world frame (z up). Laws output a desired acceleration
(m/s^2) that the shared extraction in `services.controller.laws` turns into thrust + attitude.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.shared.px4_pid import PidGains

Vec3 = list[float]


def _positive3(name: str, v: list[float], allow_zero: bool = False) -> list[float]:
    if len(v) != 3:
        raise ValueError(f"{name} needs 3 values [x, y, z], got {len(v)}")
    for x in v:
        if not (x >= 0.0 if allow_zero else x > 0.0):
            raise ValueError(f"{name} values must be {'>= 0' if allow_zero else '> 0'}, got {v}")
    return [float(x) for x in v]


class SfthosmcGains(BaseModel):
    """SFTHOSMC gains: the paper's flight gains (Section 4; CONTROL-NOTES) as printed, applied
    through the homogeneous `time_scale` (default 2: the printed gains slowed twofold to fit
    PX4's attitude loop; 1 = the paper's literal gains)."""
    model_config = ConfigDict(extra="forbid")
    # The one exponent parameter: alpha1 = alpha/(2-alpha) (eq. 8), alpha2 = alpha.
    alpha: float = Field(0.78, gt=0.0, lt=1.0)
    lambda1: Vec3 = Field(default_factory=lambda: [7.5, 7.5, 4.0], description="eq. 8, on e1")
    lambda2: Vec3 = Field(default_factory=lambda: [3.2, 3.2, 1.7], description="eq. 8, on e2")
    k1: Vec3 = Field(default_factory=lambda: [3.65, 3.65, 3.65], description="eq. 10, sat(sig(s)^1/2)")
    k2: Vec3 = Field(default_factory=lambda: [6.4, 6.4, 6.4], description="eq. 11, sign(s) in w_dot")
    k3: Vec3 = Field(default_factory=lambda: [0.7, 0.7, 0.7], description="eq. 11, leakage of w")
    eps1: float = Field(4.0, gt=0.0, description="saturation level of the surface terms (eq. 8)")
    eps2: float = Field(5.8, gt=0.0, description="saturation level of the reaching term (eq. 10)")
    # Homogeneous time scaling kappa. kappa > 1 makes the whole closed loop kappa times slower
    # with the same shape: for e'' = -l1 sig(e)^a1 - l2 sig(e')^a2 and the reaching law,
    # e(t/kappa) solves the loop with l1/kappa^2, l2 kappa^(alpha-2), k1 kappa^-1.5, k2 kappa^-3,
    # k3/kappa. Default 2, not the paper's 1: with the printed gains (time_scale = 1, still
    # selectable: `--set controller.sfthosmc.time_scale=1`) the loop limit-cycles in hover
    # behind PX4's default attitude loop (MC_ROLL_P 6.5, a lag the law does not model).
    # Chosen on the outdoor seeds 100-104, which Table 1 does not report (README, "what is
    # tuned on what"; see services/controller/sfthosmc.py).
    time_scale: float = Field(2.0, gt=0.0, le=10.0)
    # eq. 15's d_hat: the nominal airframe's drag at the reference velocity (sfthosmc.py)
    drag_feedforward: bool = True
    # Anti-windup: "freeze" stops the surface integral and w on the axes whose command the
    # physical limiter cut (and everything on the ground); "none" integrates regardless.
    anti_windup: Literal["freeze", "none"] = "freeze"

    @field_validator("lambda1", "lambda2", "k1", "k2", "k3")
    @classmethod
    def _check3(cls, v, info):
        return _positive3(info.field_name, v)


class SmcGains(BaseModel):
    """Classic first-order sliding mode: s = e2 + c e1, u = acc_d - c e2 - K sign(s).
    K must exceed the lumped disturbance (wind drag, mass error) to keep sliding; sign() then
    switches K at the control rate: the chattering this law exists to show."""
    model_config = ConfigDict(extra="forbid")
    c: Vec3 = Field(default_factory=lambda: [1.5, 1.5, 1.5], description="surface slope [1/s]")
    k: Vec3 = Field(default_factory=lambda: [4.0, 4.0, 4.0], description="switching gain [m/s^2]")

    @field_validator("c", "k")
    @classmethod
    def _check3(cls, v, info):
        return _positive3(info.field_name, v)


class ControllerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    law: Literal["sfthosmc", "pid", "smc"] = Field("sfthosmc", description="position law")
    control_hz: float = Field(100.0, gt=0.0, le=2000.0, description="position-loop rate")
    # Shared physical limiting (all laws): the vertical axis keeps priority but leaves this
    # fraction of max thrust for horizontal control (PX4's MPC_THR_XY_MARG, same meaning).
    thr_xy_margin: float = Field(0.3, ge=0.0, le=1.0)
    # Take-off (all laws, as PX4 does before its land detector reports "in air"): below this
    # measured height the tilt limit is MPC_TILTMAX_LND and the horizontal integrators are held,
    # so GPS noise on the skids cannot tilt the vehicle into the ground or wind them up (the
    # vertical integrators run: they lift an unknown payload).
    takeoff_alt_m: float = Field(0.5, ge=0.0, description="below: on the ground / taking off")
    tilt_max_takeoff_deg: float = Field(12.0, gt=0.0, lt=90.0, description="PX4 MPC_TILTMAX_LND")
    # ---- the service (services/controller/service.py), all in sim seconds ----
    # State older than this: integrators reset, nothing published (the autopilot's own
    # failsafe applies). No reference, or one older than reference_timeout_s: nothing published.
    state_timeout_s: float = Field(0.5, gt=0.0)
    reference_timeout_s: float = Field(1.0, gt=0.0)
    # The 50 Hz reference is extrapolated (pos + vel dt + acc dt^2/2) to the state's stamp,
    # at most this far, so a 100 Hz loop does not fly a staircase.
    reference_extrapolate_max_s: float = Field(0.1, ge=0.0)
    # Run each control tick when a new state arrives (at most control_hz) rather than on a
    # free-running timer: up to one period less latency (the in-process lockstep has none).
    sync_to_state: bool = True
    sfthosmc: SfthosmcGains = Field(default_factory=SfthosmcGains)
    pid: PidGains = Field(default_factory=PidGains)
    smc: SmcGains = Field(default_factory=SmcGains)

    @model_validator(mode="after")
    def _check(self):
        if self.pid.mpc_thr_min >= self.pid.mpc_thr_max:
            raise ValueError("controller.pid.mpc_thr_min must be below mpc_thr_max")
        return self
