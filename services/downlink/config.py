"""Tunables of services/downlink: one section (`[downlink]`) of the project's one config."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class DownlinkConfig(BaseModel):
    """What a vehicle sends its ground station when the ground link is a radio link
    (run.ground_link = "field"): telemetry thinned, camera frames for the mosaic thinned and
    downscaled. The control path and the durable topics are not touched."""
    model_config = ConfigDict(extra="forbid")
    state_hz: float = Field(5.0, gt=0.0, le=100.0, description="vehicle state to the ground "
                            "[Hz wall] (on board: 100 Hz sim)")
    frame_hz: float = Field(0.5, gt=0.0, le=10.0, description="camera frames to the ground's "
                            "mosaic at most this often [Hz wall]")
    frame_max_px: int = Field(480, ge=64, le=4096, description="longest side of a frame sent "
                              "to the ground [px] (intrinsics scaled with it)")
    frame_jpeg_quality: int = Field(60, ge=10, le=100)
