"""The API's routers, one an area (system, vehicles, missions, commands, detections, records,
stream); ground_station/api/app.py includes them under /api/v1."""
