# Lab computer 3: its router and radio, which drives both robots through the Ricochet modem on
# a USB serial port.
#
#   docker compose -f ops/deploy/computer3.yaml --env-file ops/deploy/computer3.env up -d
#
# Nothing waits for another container's health: each service waits for its router by itself,
# and a router missing a peer leaves its computer degraded (saying why in `lab status`),
# never half-started.
# Service definitions come from services.yaml (extends). The modem is RADIO_SERIAL_URL, its
# /dev/serial/by-id path under /host/dev, opened as the dialout group (DIALOUT_GID); the radio
# waits, degraded and with the robots stopped, until it is plugged in, and reopens it after a
# replug. A missing value stops `up` naming the variable.
#
# Every service mounts this computer's certificate bundle LAB_CERTS read-only at /certs
# (`lab certs bundle computer3 --host ...`, made on the machine that holds the lab's CA).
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
      ZENOH_CONNECT: "tcp/${COMPUTER1_HOST:?set COMPUTER1_HOST to computer 1's host name}:7447,tcp/${COMPUTER2_HOST:?set COMPUTER2_HOST to computer 2's host name}:7447"

  radio:
    extends: {file: services.yaml, service: radio}
    volumes: [*certs, *host_dev]
    tmpfs: [/host/dev/pts, /host/dev/shm]
    device_cgroup_rules: *serial_adapters
    group_add: ["${DIALOUT_GID:?set DIALOUT_GID to the host's dialout group id (getent group dialout)}"]
    environment:
      RADIO_SERIAL_URL: "${RADIO_SERIAL_URL:?set RADIO_SERIAL_URL to the radio modem, e.g. /host/dev/serial/by-id/usb-FTDI_...-if00-port0}"
      RADIO_PROTOCOL: "${RADIO_PROTOCOL:-basicx}"
    depends_on:
      router: {condition: service_started}

volumes:
  radio-state:
