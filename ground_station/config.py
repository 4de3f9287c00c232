"""Tunables of the ground station: the `[ground_station]` section of the one config."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class GroundStationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    host: str = "127.0.0.1"
    port: int = 8000
