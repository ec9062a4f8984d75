# clusterbus in containers: the whole lab in simulation on one machine.
#
#   docker compose up            (or `docker-compose up`: Compose v1 1.29 and the v2 plugin)
#
# router, recorder, sim (the devices: UWB hub, force modem and radio link over TCP), uwb, force,
# radio, controller, foxglove (the live view, wss://127.0.0.1:8765) and console (the lab's web
# page, https://127.0.0.1:8080), each a container of the
# one image (definitions in ops/deploy/services.yaml), started in dependency order as each
# becomes healthy; then `path` puts experiment 1's path and the cluster pushes the box.
# Recordings land in ./recordings (LAB_RECORDINGS). The router is published on 127.0.0.1:7447
# (LAB_ROUTER_BIND, LAB_ROUTER_PORT), so `lab status` and the zenoh CLI on the host see every service.
# `docker compose down` stops the services in reverse order with SIGTERM; the recorder
# finalizes its file. The three lab computers: ops/deploy/computerN.yaml (docs/deploy.md).
#
# Secure by default: first the one-shot `certs` makes the lab's CA and identities in a volume
# (on the first start; kept after) and the services mount their certificates read-only; the
# people's (operator, viewer) land in ./certs (LAB_HOST_CERTS) for the host:
# `LAB_CERTS_DIR=certs lab status`. LAB_TRANSPORT=tcp: plain TCP, for development.
services:
  certs:
    extends: {file: ops/deploy/services.yaml, service: certs}
    volumes:
      - ${LAB_HOST_CERTS:-./certs}:/people

  router:
    extends: {file: ops/deploy/services.yaml, service: router}
    depends_on:   # and so every service, each of which waits for the router
      certs: {condition: service_completed_successfully}

  recordings:
    extends: {file: ops/deploy/services.yaml, service: recordings}
    volumes:
      - ${LAB_RECORDINGS:-./recordings}:/recordings

  recorder:
    extends: {file: ops/deploy/services.yaml, service: recorder}
    volumes:
      - ${LAB_RECORDINGS:-./recordings}:/recordings
    depends_on:
      router: {condition: service_healthy}
      recordings: {condition: service_completed_successfully}

  sim:
    extends: {file: ops/deploy/services.yaml, service: sim}
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}   # record from the first simulated second

  uwb:
    extends: {file: ops/deploy/services.yaml, service: uwb}
    environment:
      UWB_SERIAL_URL: socket://sim:5117
    depends_on:
      sim: {condition: service_healthy}

  force:
    extends: {file: ops/deploy/services.yaml, service: force}
    environment:
      FORCE_SERIAL_URL: socket://sim:5118
    depends_on:
      sim: {condition: service_healthy}

  radio:
    extends: {file: ops/deploy/services.yaml, service: radio}
    environment:
      RADIO_SERIAL_URL: socket://sim:5119
    depends_on:
      sim: {condition: service_healthy}

  controller:
    extends: {file: ops/deploy/services.yaml, service: controller}
    depends_on:
      uwb: {condition: service_healthy}
      force: {condition: service_healthy}
      radio: {condition: service_healthy}

  foxglove:
    extends: {file: ops/deploy/services.yaml, service: foxglove}
    depends_on:
      router: {condition: service_healthy}

  console:
    extends: {file: ops/deploy/services.yaml, service: console}
    volumes:
      - ${LAB_RECORDINGS:-./recordings}:/recordings:ro
    depends_on:
      router: {condition: service_healthy}

  path:
    extends: {file: ops/deploy/services.yaml, service: path}
    depends_on:
      controller: {condition: service_healthy}

volumes:
  certs:
  lab-ca:
  force-state:
  radio-state:
