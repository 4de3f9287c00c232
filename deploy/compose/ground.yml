# The ground host in the field topology (docs/DEPLOYMENT.md "Field topology"): the router the
# vehicles' routers link to, the fleet coordinator and the ground station.
#
#   SAR_VEHICLES=2 docker compose -f deploy/compose/ground.yml up
name: sar-ground

x-env: &env
  SAR_BUS__CONNECT: '["${SAR_BUS_PROTO:-tcp}/zenoh:7447"]'
  SAR_BUS__SHARED_MEMORY: "false"
  SAR_BUS__SECURITY__PROFILE: ${SAR_SECURITY:-none}
  SAR_RUN__VEHICLES: ${SAR_VEHICLES:-1}
  SAR_RUN__CLOCK: wall
  SAR_RUN__GROUND_LINK: field
  SAR_RUN__LOG_DIR: /data/logs
  SAR_LOG_FILE_DIR: /data/logs   # <service>-<vehicle>.log on the logs volume
  SAR_LOG_LEVEL: ${SAR_LOG_LEVEL:-INFO}

x-service: &service
  image: ${SAR_IMAGE:-sar-stack:latest}
  restart: unless-stopped
  stop_grace_period: 10s
  # more of the one config, as in docker-compose.yml (relative to this file's folder)
  env_file:
    - path: ${SAR_ENV_FILE:-services.env}
      required: false
  # the host's processes share one wall-clock epoch (run-epoch, docker/entrypoint.sh)
  depends_on: {zenoh: {condition: service_healthy}, run-epoch: {condition: service_completed_successfully}}
  logging: {driver: json-file, options: {max-size: "20m", max-file: "5"}}

x-hc: &hc {interval: 10s, timeout: 8s, retries: 3, start_period: 30s}

services:
  run-epoch:
    # one shot at every `up`: the host's shared sim-time epoch, which every container's
    # entrypoint exports as SAR_RUN__EPOCH (on the wall clock each process would otherwise
    # count sim time from its own start)
    image: ${SAR_IMAGE:-sar-stack:latest}
    restart: "no"
    command: ["python", "-c", "import time; open('/data/run/epoch', 'w').write(repr(time.time()))"]
    volumes: [sar-run:/data/run]
    labels: {sar.role: init}

  zenoh:
    image: eclipse/zenoh:1.10.1
    command: ["-c", "/etc/zenoh/router-${SAR_SECURITY:-none}.json5"]
    restart: unless-stopped
    # zenoh's link-reading and -writing threads: enough that services waiting on the radio link
    # leave some for the rest (bus.router_rx_threads, router_tx_threads: services/common/config.py)
    environment: {ZENOH_RUNTIME: "${ZENOH_RUNTIME:-(rx: (worker_threads: 16), tx: (worker_threads: 8))}"}
    volumes: [../zenoh:/etc/zenoh:ro, ../identities/router:/certs:ro]
    # where the vehicles' routers reach it over the radio network
    ports: ["${ZENOH_BIND:-0.0.0.0}:${ZENOH_PORT:-7447}:7447/tcp"]
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O - 'http://127.0.0.1:8000/@/*/router' | grep -q zid"]
      interval: 5s
      timeout: 4s
      retries: 5

  coordinator:
    <<: *service
    command: ["python", "-m", "sar_app.service", "services.planner.service_coordinator", "--vehicle", "fleet"]
    environment: *env
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ../identities/coordinator:/app/deploy/identities/coordinator:ro]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "coordinator"]}

  ground-station:
    <<: *service
    command: ["python", "-m", "sar_app.service", "ground_station.service", "--vehicle", "fleet"]
    environment:
      <<: *env
      SAR_GROUND_STATION__HOST: 0.0.0.0
      SAR_GROUND_STATION__PORT: "8000"
      SAR_GROUND_STATION__DB_PATH: /data/gs/ground_station.sqlite3
      SAR_GROUND_STATION__DEV_TOKENS: "false"
      SAR_GROUND_STATION__HTTPS: ${GS_HTTPS:-auto}
      SAR_GROUND_STATION__TOKENS_FILE: /app/deploy/identities/ground_station/tokens.txt
    volumes: [sar-logs:/data/logs, sar-run:/data/run, sar-gs:/data/gs, ../identities/ground_station:/app/deploy/identities/ground_station:ro]
    ports: ["${GS_BIND:-127.0.0.1}:${GS_PORT:-8000}:8000/tcp"]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "ground_station"]}

volumes:
  sar-logs:
  sar-gs:
  sar-run:
