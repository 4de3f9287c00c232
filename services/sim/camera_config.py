"""Camera and world tunables: the `[sim.camera]` and `[sim.world]` tables of the one config."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class CameraConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WorldConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
