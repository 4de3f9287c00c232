# One vehicle's companion computer in the field topology (docs/DEPLOYMENT.md "Field topology"):
# its own zenoh router linked to the ground host's, and the vehicle's services on it.
#
#   SAR_VEHICLE_ID=v0 GROUND_ROUTER=tcp/192.168.1.10:7447 \
#     docker compose -f deploy/compose/vehicle.yml up          # simulated vehicle
#   ... COMPOSE_PROFILES=px4 ...                                # a real PX4 over UDP 14540
#
# Hosts run on the wall clock and the ground hears the thinned downlink (run.ground_link).
name: sar-vehicle

x-env: &env
  SAR_BUS__CONNECT: '["${SAR_BUS_PROTO:-tcp}/zenoh:7447"]'
  SAR_BUS__SHARED_MEMORY: "false"
  SAR_BUS__SECURITY__PROFILE: ${SAR_SECURITY:-none}
  SAR_RUN__VEHICLES: ${SAR_VEHICLES:-1}
  SAR_RUN__SPEED: "1.0"
  SAR_RUN__CLOCK: wall
  SAR_RUN__GROUND_LINK: field
  SAR_RUN__SEED: ${SAR_SEED:-0}
  SAR_RUN__LOG_DIR: /data/logs
  SAR_LOG_FILE_DIR: /data/logs   # <service>-<vehicle>.log on the logs volume
  SAR_LOG_LEVEL: ${SAR_LOG_LEVEL:-INFO}
  SAR_VEHICLE: ${SAR_VEHICLE_ID:-v0}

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
    # the link to the ground host's router: retried for as long as it runs
    command: ["-c", "/etc/zenoh/router-${SAR_SECURITY:-none}.json5",
              "-e", "${GROUND_ROUTER:?the ground host's router, e.g. tcp/192.168.1.10:7447}"]
    restart: unless-stopped
    # zenoh's link-reading and -writing threads: enough that services waiting on the radio link
    # leave some for the rest (bus.router_rx_threads, router_tx_threads: services/common/config.py)
    environment: {ZENOH_RUNTIME: "${ZENOH_RUNTIME:-(rx: (worker_threads: 16), tx: (worker_threads: 8))}"}
    volumes: [../zenoh:/etc/zenoh:ro, ../identities/router:/certs:ro]
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O - 'http://127.0.0.1:8000/@/*/router' | grep -q zid"]
      interval: 5s
      timeout: 4s
      retries: 5

  sim:
    <<: *service
    profiles: [sim]
    command: ["python", "-m", "sar_app.service", "services.sim.service", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]
    environment: *env
    volumes: [sar-logs:/data/logs, sar-run:/data/run, "../identities/sim.${SAR_VEHICLE_ID:-v0}:/app/deploy/identities/sim.${SAR_VEHICLE_ID:-v0}:ro"]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "sim", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]}

  mavlink-gateway:
    <<: *service
    profiles: [sim]
    network_mode: "service:sim"
    command: ["python", "-m", "sar_app.service", "services.mavlink_gateway.service", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]
    environment: *env
    volumes: [sar-logs:/data/logs, sar-run:/data/run, "../identities/mavlink_gateway.${SAR_VEHICLE_ID:-v0}:/app/deploy/identities/mavlink_gateway.${SAR_VEHICLE_ID:-v0}:ro"]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "mavlink_gateway", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]}

  mavlink-gateway-px4:
    <<: *service
    profiles: [px4]
    command: ["python", "-m", "sar_app.service", "services.mavlink_gateway.service", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]
    environment: {<<: *env, SAR_MAVLINK_GATEWAY__CONNECTION: "udpin:0.0.0.0:14540"}
    ports: ["14540:14540/udp"]
    volumes: [sar-logs:/data/logs, sar-run:/data/run, "../identities/mavlink_gateway.${SAR_VEHICLE_ID:-v0}:/app/deploy/identities/mavlink_gateway.${SAR_VEHICLE_ID:-v0}:ro"]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "mavlink_gateway", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]}

  controller:
    <<: *service
    command: ["python", "-m", "sar_app.service", "services.controller.service", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]
    environment: *env
    volumes: [sar-logs:/data/logs, sar-run:/data/run, "../identities/controller.${SAR_VEHICLE_ID:-v0}:/app/deploy/identities/controller.${SAR_VEHICLE_ID:-v0}:ro"]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "controller", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]}

  detector:
    <<: *service
    command: ["python", "-m", "sar_app.service", "services.detector.service", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]
    environment: {<<: *env, OMP_NUM_THREADS: "${DETECTOR_THREADS:-2}"}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, "../identities/detector.${SAR_VEHICLE_ID:-v0}:/app/deploy/identities/detector.${SAR_VEHICLE_ID:-v0}:ro"]
    healthcheck: {<<: *hc, start_period: 60s, test: ["CMD", "sar", "health-check", "detector", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]}

  executor:
    <<: *service
    command: ["python", "-m", "sar_app.service", "services.planner.service_executor", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]
    environment: {<<: *env, SAR_PLANNER__SERVICE__STATE_DIR: /data/run/executor}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, "../identities/executor.${SAR_VEHICLE_ID:-v0}:/app/deploy/identities/executor.${SAR_VEHICLE_ID:-v0}:ro"]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "executor", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]}

  downlink:
    <<: *service
    command: ["python", "-m", "sar_app.service", "services.downlink.service", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]
    environment: *env
    volumes: [sar-logs:/data/logs, sar-run:/data/run, "../identities/downlink.${SAR_VEHICLE_ID:-v0}:/app/deploy/identities/downlink.${SAR_VEHICLE_ID:-v0}:ro"]
    healthcheck: {<<: *hc, test: ["CMD", "sar", "health-check", "downlink", "--vehicle", "${SAR_VEHICLE_ID:-v0}"]}

volumes:
  sar-logs:
  sar-run:
