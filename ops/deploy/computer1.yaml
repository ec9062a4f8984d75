# Lab computer 1: its router and uwb, which reads the Sapphire DART hub over the LAN (TCP).
#
#   docker compose -f ops/deploy/computer1.yaml --env-file ops/deploy/computer1.env up -d
#
# Nothing waits for another container's health: each service waits for its router by itself,
# and a router missing a peer leaves its computer degraded (saying why in `lab status`),
# never half-started.
# Service definitions come from services.yaml (extends); this file adds what differs on the lab
# computers: the router links to the other two computers' routers by host name, and the device
# comes from the env file. A missing value stops `up` with a message naming the variable.
#
# Every service mounts this computer's certificate bundle LAB_CERTS read-only at /certs
# (`lab certs bundle computer1 --host ...`, made on the machine that holds the lab's CA).
x-certs: &certs "${LAB_CERTS:?set LAB_CERTS to this computer's certificates, made by lab certs bundle (docs/deploy.md)}:/certs:ro"

services:
  router:
    extends: {file: services.yaml, service: router}
    volumes: [*certs]
    environment:
      ZENOH_CONNECT: "tcp/${COMPUTER2_HOST:?set COMPUTER2_HOST to computer 2's host name}:7447,tcp/${COMPUTER3_HOST:?set COMPUTER3_HOST to computer 3's host name}:7447"

  uwb:
    extends: {file: services.yaml, service: uwb}
    volumes: [*certs]
    environment:
      UWB_SERIAL_URL: "${UWB_SERIAL_URL:?set UWB_SERIAL_URL to the DART hub, e.g. socket://dart-hub:5117}"
    depends_on:
      router: {condition: service_started}
