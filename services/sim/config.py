"""Tunables of services/sim: one section (`[sim]`) of the project's one config
(services.common.config). Every tunable has a documented default here, none lives in code."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class SimConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
