# Lab computer 3: its router and radio, which drives both robots through the Ricochet modem on
# a USB serial port.
#
#   docker compose -f ops/deploy/computer3.yaml --env-file ops/deploy/computer3.env up -d
#
# Nothing waits for another container's health: each service waits for its router by itself,
# and a router missing a peer leaves its computer degraded (saying why in `lab status`),
# never half-started.
# Service definitions come from services.yaml (extends). The modem RADIO_MODEM_DEVICE on the host
# appears as /dev/radio-modem in the radio container, writable by the dialout group
# (DIALOUT_GID, 20 on Debian and Ubuntu). A missing value stops `up` naming the variable.
#
# Every service mounts this computer's certificate bundle LAB_CERTS read-only at /certs
# (`lab certs bundle computer3 --host ...`, made on the machine that holds the lab's CA).
x-certs: &certs "${LAB_CERTS:?set LAB_CERTS to this computer's certificates, made by lab certs bundle (docs/deploy.md)}:/certs:ro"

services:
  router:
    extends: {file: services.yaml, service: router}
    volumes: [*certs]
    environment:
      ZENOH_CONNECT: "tcp/${COMPUTER1_HOST:?set COMPUTER1_HOST to computer 1's host name}:7447,tcp/${COMPUTER2_HOST:?set COMPUTER2_HOST to computer 2's host name}:7447"

  radio:
    extends: {file: services.yaml, service: radio}
    volumes: [*certs]
    environment:
      RADIO_SERIAL_URL: "${RADIO_SERIAL_URL:-/dev/radio-modem}"
      RADIO_PROTOCOL: "${RADIO_PROTOCOL:-basicx}"
    devices:
      - "${RADIO_MODEM_DEVICE:?set RADIO_MODEM_DEVICE to the radio modem's serial port, e.g. /dev/ttyUSB0}:/dev/radio-modem"
    group_add: ["${DIALOUT_GID:-20}"]
    depends_on:
      router: {condition: service_started}

volumes:
  radio-state:
