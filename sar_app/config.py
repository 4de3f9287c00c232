"""The project's one typed config: every section composed into SarConfig.

Each section's model lives with its owner (services/<name>/config.py, the planner's in
services/shared/planning/config.py, ground_station/config.py); the bus and run sections and the
loader (TOML file, SAR_* environment, --set) in sar_app/config.py. `sar config show`
prints the effective config as TOML.
"""
from __future__ import annotations

import os

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ground_station.config import GroundStationConfig
from services.common.config import (BusConfig, MavlinkLinkFacts, RunConfig, SharedFacts,
                                    load_model)
from services.controller.config import ControllerConfig
from services.detector.config import DetectorConfig
from services.downlink.config import DownlinkConfig
from services.mavlink_gateway.config import GatewayConfig
from services.shared.planning.config import PlannerConfig
from services.sim.config import SimConfig

__all__ = ["BusConfig", "LauncherConfig", "RunConfig", "SarConfig", "config_to_json",
           "load_config", "shared_facts"]


class LauncherConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    restart_backoff_s: list[float] = Field(default_factory=lambda: [0.5, 1.0, 2.0, 4.0, 8.0])
    restart_reset_after_s: float = 30.0  # a service up this long gets its backoff reset
    stop_timeout_s: float = 5.0  # SIGTERM grace before SIGKILL
    # Your own services, started beside the stack's: "name=python.module" (per vehicle) or
    # "name=python.module:fleet" (one process for the fleet).
    extra_services: list[str] = Field(default_factory=list)


class SarConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    run: RunConfig = Field(default_factory=RunConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    launcher: LauncherConfig = Field(default_factory=LauncherConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    mavlink_gateway: GatewayConfig = Field(default_factory=GatewayConfig)
    downlink: DownlinkConfig = Field(default_factory=DownlinkConfig)
    ground_station: GroundStationConfig = Field(default_factory=GroundStationConfig)

    @model_validator(mode="after")
    def _check(self):
        if self.sim.link == "camera_only" and self.run.clock == "lockstep":
            raise ValueError("sim.link = 'camera_only' flies an external autopilot, which "
                             "cannot be held in lockstep: set run.clock = 'wall'")
        if self.run.clock == "lockstep" and \
                self.detector.queue_len <= self.sim.lockstep.max_frames_in_flight:
            raise ValueError(f"detector.queue_len ({self.detector.queue_len}) must exceed "
                             f"sim.lockstep.max_frames_in_flight "
                             f"({self.sim.lockstep.max_frames_in_flight}): frames in flight "
                             "must fit the detector's queue")
        return self

    @property
    def shared(self) -> SharedFacts:
        """The facts several services need (services.common.config.SharedFacts)."""
        return shared_facts(self)


def shared_facts(cfg: SarConfig) -> SharedFacts:
    """SharedFacts copied from the sections that own them."""
    sim, g = cfg.sim, cfg.mavlink_gateway
    return SharedFacts(
        home_lat=sim.px4.home_lat, home_lon=sim.px4.home_lon, home_alt_m=sim.px4.home_alt_m,
        control_hz=sim.control_hz, detection_latency_s=sim.lockstep.detection_latency_s,
        reference_hz=cfg.planner.service.tick_hz,
        airframe=sim.airframe, thr_min=sim.thr_min, tilt_max_deg=sim.tilt_max_deg,
        mavlink=MavlinkLinkFacts(host=g.host, gateway_port=g.gateway_port,
                                 autopilot_port=g.autopilot_port, gcs_port=g.gcs_port,
                                 gcs_bind_port=g.gcs_bind_port, system_id=g.system_id,
                                 signing_key=g.signing_key, signing_key_file=g.signing_key_file,
                                 rates=g.rates.as_dict()))


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None,
                env: dict[str, str] | None = None) -> SarConfig:
    """Build the effective config. Raises ValueError naming the bad key or value."""
    return load_model(SarConfig, path, overrides, env)


def config_to_json(cfg: SarConfig) -> str:
    return cfg.model_dump_json()
