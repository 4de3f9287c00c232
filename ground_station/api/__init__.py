"""The ground station's HTTP API (app.py: create_app; routes/: one router an area)."""
from ground_station.api.app import create_app

__all__ = ["create_app"]
