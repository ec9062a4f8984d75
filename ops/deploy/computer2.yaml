# Lab computer 2: its router, force (the XBee base modem on a USB serial port), the controller,
# the recorder (recordings in the checkout's ./recordings unless LAB_RECORDINGS says) and the
# foxglove live view (wss:// on this computer's loopback, port 8765, unless LAB_FOXGLOVE_BIND) and
# the console, the lab's web page (https:// on its loopback, port 8080, unless LAB_CONSOLE_BIND),
# here beside the recordings it lists.
#
#   docker compose -f ops/deploy/computer2.yaml --env-file ops/deploy/computer2.env up -d
#
# Nothing waits for another container's health: each service waits for its router by itself,
# and a router missing a peer leaves its computer degraded (saying why in `lab status`),
# never half-started.
# Service definitions come from services.yaml (extends). The base modem is FORCE_SERIAL_URL, its
# /dev/serial/by-id path under /host/dev, opened as the dialout group (DIALOUT_GID); force waits,
# degraded, until it is plugged in and reopens it after a replug. A missing value stops `up`
# naming the variable.
#
# Every service mounts this computer's certificate bundle LAB_CERTS read-only at /certs
# (`lab certs bundle computer2 --host ...`, made on the machine that holds the lab's CA).
# The host's /dev at /host/dev: a serial adapter plugged in late, or back under another node name,
# appears inside, and its /dev/serial/by-id name (the one to set) stays the same. The cgroup rules
# let the container open USB serial adapters (ttyUSB 188, ttyACM 166) and no other device of the
# host; its terminals and shared memory are hidden behind empty tmpfs.
x-host-dev: &host_dev "/dev:/host/dev:ro"
x-serial-adapters: &serial_adapters ["c 188:* rmw", "c 166:* rmw"]
x-certs: &certs "${LAB_CERTS:?set LAB_CERTS to this computer's certificates, made by lab certs bundle (docs/deploy.md)}:/certs:ro"

services:
  router:
    extends: {file: services.yaml, service: router}
    volumes: [*certs]
    environment:
      ZENOH_CONNECT: "tcp/${COMPUTER1_HOST:?set COMPUTER1_HOST to computer 1's host name}:7447,tcp/${COMPUTER3_HOST:?set COMPUTER3_HOST to computer 3's host name}:7447"

  force:
    extends: {file: services.yaml, service: force}
    volumes: [*certs, *host_dev]
    tmpfs: [/host/dev/pts, /host/dev/shm]
    device_cgroup_rules: *serial_adapters
    group_add: ["${DIALOUT_GID:?set DIALOUT_GID to the host's dialout group id (getent group dialout)}"]
    environment:
      FORCE_SERIAL_URL: "${FORCE_SERIAL_URL:?set FORCE_SERIAL_URL to the base modem, e.g. /host/dev/serial/by-id/usb-FTDI_...-if00-port0}"
    depends_on:
      router: {condition: service_started}

  controller:
    extends: {file: services.yaml, service: controller}
    volumes: [*certs]
    environment:
      # Optional: a path to follow from the start, so a restarted controller resumes by itself,
      # e.g. {"kind": "polyline", "points": [[-6, -5], [6, -5]]}. Unset: put one with `lab path`.
      CONTROL_PATH: "${CONTROL_PATH:-}"
    depends_on:
      router: {condition: service_started}

  recordings:
    extends: {file: services.yaml, service: recordings}
    volumes:
      - ${LAB_RECORDINGS:-../../recordings}:/recordings

  recorder:
    extends: {file: services.yaml, service: recorder}
    volumes:
      - *certs
      - ${LAB_RECORDINGS:-../../recordings}:/recordings
    depends_on:
      router: {condition: service_started}
      recordings: {condition: service_completed_successfully}

  foxglove:
    extends: {file: services.yaml, service: foxglove}
    volumes: [*certs]
    depends_on:
      router: {condition: service_started}

  console:
    extends: {file: services.yaml, service: console}
    volumes:
      - *certs
      - ${LAB_RECORDINGS:-../../recordings}:/recordings:ro
    depends_on:
      router: {condition: service_started}

volumes:
  force-state:
