"""Tunables of services/planner: one section (`[planner]`) of the project's one config
(services.common.config). Every tunable has a documented default here, none lives in code."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class PlannerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
