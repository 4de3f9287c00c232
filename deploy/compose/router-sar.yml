# The router from the project's own image instead of eclipse/zenoh (no registry needed):
#     docker compose -f docker-compose.yml -f deploy/compose/router-sar.yml up
#     docker compose -f deploy/compose/vehicle.yml -f deploy/compose/router-sar.yml up   # with
#         SAR_IDENTITIES_DIR=../identities (paths are relative to the first file's folder)
# `sar router` (sar_app.router) is zenoh-python in router mode with the access-control rules of
# bus.security.profile, linked to GROUND_ROUTER where the host has one (a vehicle's, retried for
# as long as it runs); its healthcheck opens a client session through it.
services:
  zenoh:
    image: ${SAR_IMAGE:-sar-stack:latest}
    command: ["python", "-m", "sar_app.router", "--listen", "tcp/0.0.0.0:7447",
              "--connect", "${GROUND_ROUTER:-}"]
    environment:
      SAR_BUS__CONNECT: '["tcp/127.0.0.1:7447"]'
      SAR_BUS__SHARED_MEMORY: "false"
      SAR_BUS__SECURITY__PROFILE: ${SAR_SECURITY:-none}
      SAR_RUN__VEHICLES: ${SAR_VEHICLES:-1}
      SAR_LOG_FILE_DIR: /data/logs
    volumes:
      - sar-logs:/data/logs
      - ${SAR_IDENTITIES_DIR:-./deploy/identities}/router:/app/deploy/identities/router:ro
    healthcheck:
      test: ["CMD", "sar", "health-check", "router"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 5s
