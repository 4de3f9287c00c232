"""The controller's position laws by name: the paper's SFTHOSMC and the two it is compared
with (PX4's cascaded PID, a sign-function SMC). Their interface: services/shared/position_law.py.
"""
from __future__ import annotations

from services.common.flight import VehicleLimits
from services.shared.position_law import PositionLaw

LAW_NAMES = ("sfthosmc", "pid", "smc")

def make_law(name: str, limits: VehicleLimits, cfg=None) -> PositionLaw:
    """Build a law by name ("sfthosmc" | "pid" | "smc") with gains from ControllerConfig."""
    from services.controller.config import ControllerConfig
    cfg = cfg or ControllerConfig()
    common = dict(xy_margin_frac=cfg.thr_xy_margin, takeoff_alt_m=cfg.takeoff_alt_m,
                  tilt_max_takeoff_deg=cfg.tilt_max_takeoff_deg)
    if name == "sfthosmc":
        from services.controller.sfthosmc import Sfthosmc
        return Sfthosmc(limits, cfg.sfthosmc, **common)
    if name == "pid":
        from services.shared.px4_pid import Px4PositionControl
        return Px4PositionControl(limits, cfg.pid, takeoff_alt_m=cfg.takeoff_alt_m,
                                  tilt_max_takeoff_deg=cfg.tilt_max_takeoff_deg)
    if name == "smc":
        from services.controller.smc import SignSmc
        return SignSmc(limits, cfg.smc, **common)
    raise ValueError(f"unknown law {name!r}; choose one of {', '.join(LAW_NAMES)}")
