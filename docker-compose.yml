# sar-stack in containers: one zenohd router and every service of
# sar_app/launcher.py SERVICES in its own container (tests/test_deploy_compose.py keeps
# this file and that list in step, and validates it with the Docker Compose v2 binary).
#
#   docker compose up                       # simulated vehicle v0 (profile "sim", from .env)
#   COMPOSE_PROFILES=px4 SAR_CLOCK=wall docker compose up   # external PX4 over UDP, sim renders
#                                           # the camera only; a real autopilot runs in wall time
#   COMPOSE_PROFILES=sim,fleet SAR_VEHICLES=3 docker compose up   # vehicles v0, v1, v2
#
# Configuration: environment variables SAR_<SECTION>__<FIELD> map onto the one config
# (sar_app/config.py); the ${VAR:-default} knobs below are read from the shell or .env.
# Security: SAR_SECURITY=none|tls|mtls|userpass|acl picks deploy/zenoh/router-<profile>.json5
# for the router and bus.security.profile for every service (TLS profiles also need
# SAR_BUS_PROTO=tls); `sar certs` makes deploy/certs and deploy/secrets. See docs/DEPLOYMENT.md.
name: sar

x-sar-env: &sar-env
  # every service is a zenoh client of the router, by explicit endpoint (no scouting)
  SAR_BUS__CONNECT: '["${SAR_BUS_PROTO:-tcp}/zenoh:7447"]'
  # zenoh shared memory cannot cross container boundaries: off (bus.shared_memory)
  SAR_BUS__SHARED_MEMORY: "false"
  SAR_BUS__SECURITY__PROFILE: ${SAR_SECURITY:-none}
  SAR_RUN__VEHICLES: ${SAR_VEHICLES:-1}
  SAR_RUN__SPEED: ${SAR_SPEED:-1.0}
  # lockstep: the sim owns the clock (sar/fleet/clock); wall: an external autopilot's real time
  SAR_RUN__CLOCK: ${SAR_CLOCK:-lockstep}
  # full: the ground hears every topic at its rate; field: thinned by each vehicle's downlink
  SAR_RUN__GROUND_LINK: ${SAR_GROUND_LINK:-full}
  SAR_RUN__SEED: ${SAR_SEED:-0}
  SAR_RUN__LOG_DIR: /data/logs
  # each service also writes <service>-<vehicle>.log on the logs volume (the engine keeps stderr)
  SAR_LOG_FILE_DIR: /data/logs
  SAR_LOG_LEVEL: ${SAR_LOG_LEVEL:-INFO}

x-sar-service: &sar-service
  image: ${SAR_IMAGE:-sar-stack:latest}
  build:
    context: .
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  stop_grace_period: 10s
  # more of the one config for every service, as SAR_<SECTION>__<FIELD>=value lines (optional;
  # `sar bench compose` writes the world and mission settings of its run there)
  env_file:
    - path: ${SAR_ENV_FILE:-deploy/compose/services.env}
      required: false
  # each service mounts only its own identity bundle from `sar certs` (below, per service):
  # never the CA key, never another service's certificate or password
  volumes: [sar-logs:/data/logs, sar-run:/data/run]
  depends_on: &sar-depends
    zenoh:
      condition: service_healthy
    run-epoch:
      condition: service_completed_successfully
  logging: &sar-logging
    driver: json-file
    options: {max-size: "20m", max-file: "5"}

x-healthcheck-timing: &hc-timing
  interval: 10s
  timeout: 8s
  retries: 3
  start_period: 30s

services:
  # ------------------------------------------------------------------ infrastructure
  zenoh:
    # zenohd, pinned to the 1.10 line that matches the eclipse-zenoh 1.10 Python package; where
    # Docker Hub is out of reach, deploy/compose/router-sar.yml runs the project's own router
    # (`sar router`) from the sar-stack image instead
    image: eclipse/zenoh:1.10.1
    command: ["-c", "/etc/zenoh/router-${SAR_SECURITY:-none}.json5"]
    restart: unless-stopped
    environment:
      RUST_LOG: ${ZENOH_LOG:-info}
      # zenoh's link-reading and -writing threads (bus.router_rx_threads, router_tx_threads)
      ZENOH_RUNTIME: "${ZENOH_RUNTIME:-(rx: (worker_threads: 16), tx: (worker_threads: 8))}"
    volumes:
      - ./deploy/zenoh:/etc/zenoh:ro
      # the router's bundle: its certificate, the CA certificate, the login dictionary
      - ./deploy/identities/router:/certs:ro
    ports:
      # services on other machines (companion computers) connect here
      - "${ZENOH_BIND:-127.0.0.1}:${ZENOH_PORT:-7447}:7447/tcp"
    healthcheck:
      # a real query: the router's admin space, through its REST plugin on the container's
      # loopback only (deploy/zenoh/router-*.json5: plugins.rest.http_port)
      test: ["CMD-SHELL", "wget -q -O - 'http://127.0.0.1:8000/@/*/router' | grep -q zid"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 5s
    logging: *sar-logging

  run-epoch:
    # one shot at every `docker compose up`: the run's shared sim-time epoch (entrypoint.sh)
    <<: *sar-service
    restart: "no"
    depends_on: {}
    command: ["python", "-c", "import time; open('/data/run/epoch', 'w').write(repr(time.time()))"]
    labels: {sar.role: init}

  # ------------------------------------------------------------------ vehicle v0, simulated
  sim:
    <<: *sar-service
    profiles: [sim]
    command: ["python", "-m", "sar_app.service", "services.sim.service", "--vehicle", "v0"]
    environment:
      <<: *sar-env
      SAR_VEHICLE: v0
    labels: {sar.service: sim, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/sim.v0:/app/deploy/identities/sim.v0:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "sim", "--vehicle", "v0"]

  mavlink-gateway:
    <<: *sar-service
    profiles: [sim]
    # the autopilot link is MAVLink over UDP on 127.0.0.1, as between PX4 and its companion
    # computer: the gateway shares the simulated autopilot's network namespace
    network_mode: "service:sim"
    depends_on:
      <<: *sar-depends
      sim:
        condition: service_started
        restart: true
    command: ["python", "-m", "sar_app.service", "services.mavlink_gateway.service", "--vehicle", "v0"]
    environment:
      <<: *sar-env
      SAR_VEHICLE: v0
    labels: {sar.service: mavlink_gateway, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/mavlink_gateway.v0:/app/deploy/identities/mavlink_gateway.v0:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "mavlink_gateway", "--vehicle", "v0"]

  # ------------------------------------------------------------------ vehicle v0, external PX4
  sim-px4:
    # no physics: renders the camera from the state PX4 reports (sim.link = camera_only)
    <<: *sar-service
    profiles: [px4]
    command: ["python", "-m", "sar_app.service", "services.sim.service", "--vehicle", "v0"]
    environment:
      <<: *sar-env
      SAR_VEHICLE: v0
      SAR_SIM__LINK: camera_only
    labels: {sar.service: sim, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/sim.v0:/app/deploy/identities/sim.v0:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "sim", "--vehicle", "v0"]

  mavlink-gateway-px4:
    <<: *sar-service
    profiles: [px4]
    command: ["python", "-m", "sar_app.service", "services.mavlink_gateway.service", "--vehicle", "v0"]
    environment:
      <<: *sar-env
      SAR_VEHICLE: v0
      # PX4's onboard (offboard API) link sends to the companion at UDP 14540: listen there
      SAR_MAVLINK_GATEWAY__CONNECTION: ${PX4_CONNECTION:-udpin:0.0.0.0:14540}
      # MAVLink 2 signing on: the key PX4 was given by `sar mavlink setup-signing --new-key
      # --key-file deploy/identities/mavlink_gateway.v0/mavlink-signing.key` (docs/DEPLOYMENT.md);
      # MAVLINK_SIGNING_KEY_FILE= (empty) turns it off, for a PX4 without signing support
      SAR_MAVLINK_GATEWAY__SIGNING_KEY_FILE: ${MAVLINK_SIGNING_KEY_FILE-deploy/identities/mavlink_gateway.v0/mavlink-signing.key}
    ports:
      - "${PX4_BIND:-0.0.0.0}:${PX4_UDP_PORT:-14540}:14540/udp"
    labels: {sar.service: mavlink_gateway, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/mavlink_gateway.v0:/app/deploy/identities/mavlink_gateway.v0:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "mavlink_gateway", "--vehicle", "v0"]

  # ------------------------------------------------------------------ vehicle v0, either way
  controller:
    <<: *sar-service
    command: ["python", "-m", "sar_app.service", "services.controller.service", "--vehicle", "v0"]
    environment:
      <<: *sar-env
      SAR_VEHICLE: v0
    labels: {sar.service: controller, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/controller.v0:/app/deploy/identities/controller.v0:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "controller", "--vehicle", "v0"]

  detector:
    <<: *sar-service
    command: ["python", "-m", "sar_app.service", "services.detector.service", "--vehicle", "v0"]
    environment:
      <<: *sar-env
      SAR_VEHICLE: v0
      # torch threads: the detector must not starve the control loop's cores
      OMP_NUM_THREADS: ${DETECTOR_THREADS:-2}
    labels: {sar.service: detector, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/detector.v0:/app/deploy/identities/detector.v0:ro]
    healthcheck:
      <<: *hc-timing
      start_period: 60s  # model load
      test: ["CMD", "sar", "health-check", "detector", "--vehicle", "v0"]

  executor:
    # the vehicle's own mission (the search flies on board: a lost ground link changes nothing
    # here); its flight saved on the run volume for a restart in the air
    <<: *sar-service
    command: ["python", "-m", "sar_app.service", "services.planner.service_executor", "--vehicle", "v0"]
    environment:
      <<: *sar-env
      SAR_VEHICLE: v0
      SAR_PLANNER__SERVICE__STATE_DIR: /data/run/executor
    labels: {sar.service: executor, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/executor.v0:/app/deploy/identities/executor.v0:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "executor", "--vehicle", "v0"]

  downlink:
    # what crosses a radio link to the ground, thinned (used with SAR_GROUND_LINK=field)
    <<: *sar-service
    command: ["python", "-m", "sar_app.service", "services.downlink.service", "--vehicle", "v0"]
    environment: {<<: *sar-env, SAR_VEHICLE: v0}
    labels: {sar.service: downlink, sar.vehicle: v0}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/downlink.v0:/app/deploy/identities/downlink.v0:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "downlink", "--vehicle", "v0"]

  # ------------------------------------------------------------------ fleet level
  coordinator:
    <<: *sar-service
    command: ["python", "-m", "sar_app.service", "services.planner.service_coordinator", "--vehicle", "fleet"]
    environment:
      <<: *sar-env
    labels: {sar.service: coordinator, sar.vehicle: fleet}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/coordinator:/app/deploy/identities/coordinator:ro]
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "coordinator"]

  ground-station:
    <<: *sar-service
    command: ["python", "-m", "sar_app.service", "ground_station.service", "--vehicle", "fleet"]
    environment:
      <<: *sar-env
      # Inside the container it listens on all interfaces, so every container on the compose
      # network reaches it: no development tokens (refused off loopback anyway), HTTPS with
      # the certificate of its bundle, tokens from `sar gs token --file
      # deploy/identities/ground_station/tokens.txt` (re-read when it changes).
      SAR_GROUND_STATION__HOST: 0.0.0.0
      SAR_GROUND_STATION__PORT: "8000"
      SAR_GROUND_STATION__DB_PATH: /data/gs/ground_station.sqlite3
      SAR_GROUND_STATION__DEV_TOKENS: "false"
      SAR_GROUND_STATION__HTTPS: ${GS_HTTPS:-auto}
      SAR_GROUND_STATION__TOKENS_FILE: /app/deploy/identities/ground_station/tokens.txt
    volumes:
      - sar-logs:/data/logs
      - sar-run:/data/run
      - sar-gs:/data/gs
      - ./deploy/identities/ground_station:/app/deploy/identities/ground_station:ro
    ports:
      - "${GS_BIND:-127.0.0.1}:${GS_PORT:-8000}:8000/tcp"
    labels: {sar.service: ground_station, sar.vehicle: fleet}
    healthcheck:
      <<: *hc-timing
      test: ["CMD", "sar", "health-check", "ground_station"]

  # ------------------------------------------------------------------ fleet profile: v1, v2
  # (with SAR_VEHICLES=3 so the coordinator partitions the area over v0..v2; each vehicle has
  # its own sim, gateway, controller, detector and executor)
  sim-v1:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.sim.service", "--vehicle", "v1"]
    environment: {<<: *sar-env, SAR_VEHICLE: v1}
    labels: {sar.service: sim, sar.vehicle: v1}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/sim.v1:/app/deploy/identities/sim.v1:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "sim", "--vehicle", "v1"]}

  mavlink-gateway-v1:
    <<: *sar-service
    profiles: [fleet]
    network_mode: "service:sim-v1"
    depends_on: {<<: *sar-depends, sim-v1: {condition: service_started, restart: true}}
    command: ["python", "-m", "sar_app.service", "services.mavlink_gateway.service", "--vehicle", "v1"]
    environment: {<<: *sar-env, SAR_VEHICLE: v1}
    labels: {sar.service: mavlink_gateway, sar.vehicle: v1}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/mavlink_gateway.v1:/app/deploy/identities/mavlink_gateway.v1:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "mavlink_gateway", "--vehicle", "v1"]}

  controller-v1:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.controller.service", "--vehicle", "v1"]
    environment: {<<: *sar-env, SAR_VEHICLE: v1}
    labels: {sar.service: controller, sar.vehicle: v1}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/controller.v1:/app/deploy/identities/controller.v1:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "controller", "--vehicle", "v1"]}

  detector-v1:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.detector.service", "--vehicle", "v1"]
    environment: {<<: *sar-env, SAR_VEHICLE: v1, OMP_NUM_THREADS: "${DETECTOR_THREADS:-2}"}
    labels: {sar.service: detector, sar.vehicle: v1}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/detector.v1:/app/deploy/identities/detector.v1:ro]
    healthcheck: {<<: *hc-timing, start_period: 60s, test: ["CMD", "sar", "health-check", "detector", "--vehicle", "v1"]}

  executor-v1:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.planner.service_executor", "--vehicle", "v1"]
    environment: {<<: *sar-env, SAR_VEHICLE: v1, SAR_PLANNER__SERVICE__STATE_DIR: /data/run/executor}
    labels: {sar.service: executor, sar.vehicle: v1}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/executor.v1:/app/deploy/identities/executor.v1:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "executor", "--vehicle", "v1"]}

  downlink-v1:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.downlink.service", "--vehicle", "v1"]
    environment: {<<: *sar-env, SAR_VEHICLE: v1}
    labels: {sar.service: downlink, sar.vehicle: v1}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/downlink.v1:/app/deploy/identities/downlink.v1:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "downlink", "--vehicle", "v1"]}

  sim-v2:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.sim.service", "--vehicle", "v2"]
    environment: {<<: *sar-env, SAR_VEHICLE: v2}
    labels: {sar.service: sim, sar.vehicle: v2}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/sim.v2:/app/deploy/identities/sim.v2:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "sim", "--vehicle", "v2"]}

  mavlink-gateway-v2:
    <<: *sar-service
    profiles: [fleet]
    network_mode: "service:sim-v2"
    depends_on: {<<: *sar-depends, sim-v2: {condition: service_started, restart: true}}
    command: ["python", "-m", "sar_app.service", "services.mavlink_gateway.service", "--vehicle", "v2"]
    environment: {<<: *sar-env, SAR_VEHICLE: v2}
    labels: {sar.service: mavlink_gateway, sar.vehicle: v2}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/mavlink_gateway.v2:/app/deploy/identities/mavlink_gateway.v2:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "mavlink_gateway", "--vehicle", "v2"]}

  controller-v2:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.controller.service", "--vehicle", "v2"]
    environment: {<<: *sar-env, SAR_VEHICLE: v2}
    labels: {sar.service: controller, sar.vehicle: v2}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/controller.v2:/app/deploy/identities/controller.v2:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "controller", "--vehicle", "v2"]}

  detector-v2:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.detector.service", "--vehicle", "v2"]
    environment: {<<: *sar-env, SAR_VEHICLE: v2, OMP_NUM_THREADS: "${DETECTOR_THREADS:-2}"}
    labels: {sar.service: detector, sar.vehicle: v2}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/detector.v2:/app/deploy/identities/detector.v2:ro]
    healthcheck: {<<: *hc-timing, start_period: 60s, test: ["CMD", "sar", "health-check", "detector", "--vehicle", "v2"]}

  executor-v2:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.planner.service_executor", "--vehicle", "v2"]
    environment: {<<: *sar-env, SAR_VEHICLE: v2, SAR_PLANNER__SERVICE__STATE_DIR: /data/run/executor}
    labels: {sar.service: executor, sar.vehicle: v2}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/executor.v2:/app/deploy/identities/executor.v2:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "executor", "--vehicle", "v2"]}

  downlink-v2:
    <<: *sar-service
    profiles: [fleet]
    command: ["python", "-m", "sar_app.service", "services.downlink.service", "--vehicle", "v2"]
    environment: {<<: *sar-env, SAR_VEHICLE: v2}
    labels: {sar.service: downlink, sar.vehicle: v2}
    volumes: [sar-logs:/data/logs, sar-run:/data/run, ./deploy/identities/downlink.v2:/app/deploy/identities/downlink.v2:ro]
    healthcheck: {<<: *hc-timing, test: ["CMD", "sar", "health-check", "downlink", "--vehicle", "v2"]}

volumes:
  sar-logs:
  sar-run:
  sar-gs:
