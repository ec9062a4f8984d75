# The clusterbus services as containers of the one image, without their start order or their
# devices: compose.yaml (the simulated lab on one machine) and computer1/2/3.yaml (the lab
# computers) extend these definitions and add those. Not meant to be run on its own.
#
# Every service: `lab run $LAB_SERVICE` (the image's command), a healthcheck that reads the
# service's health file (below), tini as PID 1
# (init) so SIGTERM reaches the service, a graceful stop (each service exits within 2 s of
# SIGTERM), bounded json logs. The bus is mutual TLS with the lab's certificates, mounted
# read-only at /certs: the volume `certs` that the one-shot `certs` fills (compose.yaml), or a
# lab computer's bundle (computerN.yaml). LAB_TRANSPORT=tcp asks for plain TCP (development
# only: no access control, and every service warns).
# What every service shares (YAML anchors; compose ignores x- keys at the top).
x-build: &build
  context: ../..
  args:
    BASE_IMAGE: ${LAB_BASE_IMAGE:-python:3.11-slim-bookworm}
x-logging: &logging
  driver: json-file
  options: {max-size: 10m, max-file: "3"}
# The meaning of `lab health` ($LAB_SERVICE answers lab/service/$LAB_SERVICE/status through
# its router with health ok) for the price of a `stat`: the service asks its own status
# through the router every 2 s, presenting its own certificate, and touches the health file
# (LAB_HEALTH_FILE, set in the image) only when its own answer came back ok, with its loop
# and node lock not stalled (services/bus/watchdog.py). Its text is the last answer, which
# Docker keeps in `docker inspect`. A python probe here cost 0.3-0.4 s of CPU a check.
x-healthcheck: &healthcheck
  test: ["CMD-SHELL", "f=$${LAB_HEALTH_FILE:-/tmp/clusterbus-health}; read -r l < \"$$f\" && echo \"$$l\" && [ -z \"$$(find \"$$f\" -mmin +0.1)\" ] || { echo 'unhealthy: no ok answer to its own status query through the router for over 6 s'; exit 1; }"]
  interval: 5s
  timeout: 3s
  start_period: 60s
  retries: 3
x-client: &client
  image: ${LAB_IMAGE:-clusterbus:latest}
  build: *build
  init: true
  stop_signal: SIGTERM
  stop_grace_period: 10s
  logging: *logging
  restart: unless-stopped   # a driver comes back after a crash or a stall (its watchdog exits 3); `docker kill`/`stop` stay down
  healthcheck: *healthcheck
  # ARP gives up on a peer container that is gone (its router restarting) after 3 × 200 ms, not
  # 3 × 1 s: a reconnect attempt made meanwhile fails in 0.6 s instead of hanging 3 s, so the
  # service is back within a retry of its router listening again.
  sysctls:
    net.ipv4.neigh.eth0.retrans_time_ms: 200
  volumes:
    - certs:/certs:ro

services:
  router:
    <<: *client
    environment:
      LAB_SERVICE: router
      ZENOH_LISTEN: tcp/0.0.0.0:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
    ports:
      # 127.0.0.1 on a single machine; the lab computers' env files open it to the LAN.
      - "${LAB_ROUTER_BIND:-127.0.0.1}:${LAB_ROUTER_PORT:-7447}:7447"

  # The services are clients of their computer's router (compose's DNS name `router`, which
  # the router's certificate names).
  uwb:
    <<: *client
    environment:
      LAB_SERVICE: uwb
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs

  force:
    <<: *client
    environment:
      LAB_SERVICE: force
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
      FORCE_STATE_FILE: /state/force-tare.json   # the tare survives restarts (named volume)
    volumes:
      - certs:/certs:ro
      - force-state:/state

  radio:
    <<: *client
    environment:
      LAB_SERVICE: radio
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
      RADIO_STATE_FILE: /state/radio-estop.json   # an engaged e-stop survives restarts (named volume)
    volumes:
      - certs:/certs:ro
      - radio-state:/state

  controller:
    <<: *client
    environment:
      LAB_SERVICE: controller
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs

  # The live view (docs/services/foxglove.md): Foxglove's WebSocket protocol on port 8765 of
  # its container, published on the host's loopback unless LAB_FOXGLOVE_BIND opens it wider.
  # Reads the bus, writes nothing on it.
  foxglove:
    <<: *client
    environment:
      LAB_SERVICE: foxglove
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
      FOXGLOVE_HOST: 0.0.0.0   # inside the container: the port mapping below decides who reaches it
    ports:
      - "${LAB_FOXGLOVE_BIND:-127.0.0.1}:${LAB_FOXGLOVE_PORT:-8765}:8765"

  # The lab console (docs/services/console.md): the web page on port 8080 of its container,
  # published on the host's loopback unless LAB_CONSOLE_BIND opens it wider. Log-ins need a
  # password file (CONSOLE_PASSWORDS, a path inside the container; unset: log-ins are off, the
  # e-stop button still works); the recordings are mounted read-only by the file that uses it.
  console:
    <<: *client
    environment:
      LAB_SERVICE: console
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
      CONSOLE_HOST: 0.0.0.0   # inside the container: the port mapping below decides who reaches it
      CONSOLE_PASSWORDS: ${LAB_CONSOLE_PASSWORDS:-}
    ports:
      - "${LAB_CONSOLE_BIND:-127.0.0.1}:${LAB_CONSOLE_PORT:-8080}:8080"

  recorder:
    <<: *client
    # Writes the bind-mounted recordings directory as LAB_UID:LAB_GID (the image's user, 1000,
    # unless set); the `recordings` one-shot hands the directory to that user first, and the
    # `certs` one-shot the recorder's key.
    user: "${LAB_UID:-1000}:${LAB_GID:-1000}"
    stop_grace_period: 20s    # SIGTERM finalizes the MCAP file (summary, index) before exit
    environment:
      LAB_SERVICE: recorder
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
      RECORDINGS_DIR: /recordings
      RECORDER_AUTOSTART: ${LAB_SESSION:-lab}

  recordings:
    <<: *client
    user: "0:0"
    restart: "no"
    command: ["sh", "-c", "chown ${LAB_UID:-1000}:${LAB_GID:-1000} /recordings"]
    healthcheck: {disable: true}
    environment: {}
    volumes: []

  # One-shot (compose.yaml): the lab's certificates, made on the first start and kept after.
  # The CA and every identity live in the volume `lab-ca`, which only this one-shot mounts (the
  # CA's key never leaves it); the services get a bundle without the CA's key in `certs`, owned
  # by the image's user `lab` (the recorder's key by LAB_UID), keys 0600; the people (operator,
  # viewer) a bundle in /people, which compose.yaml binds to the host for the host's `lab`.
  # The router's certificate names `router`, the name the services dial. Never overwrites a CA
  # or an identity; a later run copies the same files again.
  certs:
    <<: *client
    user: "0:0"
    restart: "no"
    healthcheck: {disable: true}
    environment: {LAB_CERTS_DIR: /lab-ca}
    command:
      - sh
      - -ec
      - >-
        lab certs init --host router > /dev/null;
        lab certs bundle all --out /certs > /dev/null;
        lab certs bundle operator viewer --out /people > /dev/null;
        chown -R lab:lab /certs; chmod 0755 /certs;
        chown ${LAB_UID:-1000}:${LAB_GID:-1000} /certs/recorder.key;
        chown -R ${LAB_UID:-1000}:${LAB_GID:-1000} /people;
        lab certs list --dir /certs
    volumes:
      - lab-ca:/lab-ca
      - certs:/certs

  # One-shot: puts the path (LAB_PATH, default experiment 1's line y = -5 pushed left to right,
  # as in `lab path line ...`) once the controller is up, and exits. As the operator.
  path:
    <<: *client
    restart: "no"
    healthcheck: {disable: true}
    command: ["sh", "-c", "exec lab path --timeout 10 $$LAB_PATH"]
    environment:
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
      LAB_PATH: ${LAB_PATH:-line -- -6,-5 6,-5}

  sim:
    <<: *client
    restart: "no"             # a simulation that dies is a result to look at, not to paper over
    environment:
      LAB_SERVICE: sim
      ZENOH_CONNECT: tcp/router:7447
      LAB_PREFIX: ${LAB_PREFIX:-lab}
      LAB_LOG_LEVEL: ${LAB_LOG_LEVEL:-INFO}
      LAB_TRANSPORT: ${LAB_TRANSPORT:-tls}
      LAB_CERTS_DIR: /certs
      SIM_HOST: 0.0.0.0       # the device ports, for uwb, force and radio in their containers
      SIM_SCENARIO: ${SIM_SCENARIO:-line}
      SIM_SEED: ${SIM_SEED:-1}
      SIM_RATE: ${SIM_RATE:-1}

volumes:
  certs:
  lab-ca:
  force-state:
  radio-state:
