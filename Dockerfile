# One image for every clusterbus service. A container runs `lab run $LAB_SERVICE`; its
# healthcheck reads the health file that service keeps (LAB_HEALTH_FILE). compose.yaml sets both.
#
#   docker build -t clusterbus .                       # pull-capable: python:3.11-slim-bookworm + PyPI
#   ops/docker/build.sh                                # offline: local debootstrap base + host wheels
#
# BASE_IMAGE needs python3 (3.11) with the venv module. PIP_OFFLINE=1 installs only from the
# wheels in build/wheels/ (ops/docker/fetch-wheels.sh), so the build needs no network at all.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS deps
ARG PIP_OFFLINE=0
# build/wheel[s]: the wheels when they were fetched, nothing otherwise (a glob may match nothing).
COPY pyproject.toml constraints.txt build/wheel[s] /tmp/deps/
RUN set -eu; cd /tmp/deps; \
    python3 -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))' > runtime.in; \
    if [ "$PIP_OFFLINE" = 1 ]; then from="--no-index --find-links /tmp/deps"; else from=""; fi; \
    python3 -m venv /opt/clusterbus; \
    /opt/clusterbus/bin/pip install --no-cache-dir --disable-pip-version-check --quiet $from \
        -c constraints.txt -r runtime.in; \
    /opt/clusterbus/bin/pip uninstall --quiet --yes pip setuptools; \
    # the libraries' own test suites: ~60 MB nothing imports
    find /opt/clusterbus/lib -type d -name tests -path '*/site-packages/*' -prune -exec rm -rf {} +

FROM ${BASE_IMAGE}
ARG LAB_UID=1000
ARG LAB_GID=1000
# A non-root user; recordings and state go to volumes it owns (compose.yaml). /certs is where
# the lab's certificates are mounted read-only at run time (a volume or a computer's bundle):
# the image holds no key and no certificate.
RUN groupadd --gid "$LAB_GID" lab \
 && useradd --uid "$LAB_UID" --gid "$LAB_GID" --create-home --home-dir /home/lab --shell /bin/sh lab \
 && mkdir -p /recordings /state /certs && chown lab:lab /recordings /state
COPY --from=deps /opt/clusterbus /opt/clusterbus
COPY schemas /app/schemas
COPY services /app/services
COPY sim /app/sim
COPY analysis /app/analysis
COPY ops /app/ops
COPY pyproject.toml /app/
# The git revision built (ops/docker/build.sh passes it): part of the version every status shows.
ARG LAB_REVISION=unknown
# /app runs as the dev checkout does (an editable install, made by install_app.py since the
# image has no build backend): importable, `lab` on PATH, the version known, bytecode compiled.
RUN LAB_REVISION="$LAB_REVISION" /opt/clusterbus/bin/python /app/ops/docker/install_app.py && /opt/clusterbus/bin/lab --help > /dev/null
ENV PATH=/opt/clusterbus/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    RECORDINGS_DIR=/recordings \
    LAB_CERTS_DIR=/certs \
    LAB_HEALTH_FILE=/tmp/clusterbus-health
USER lab
WORKDIR /home/lab
# The meaning of `lab health` ($LAB_SERVICE answers its status queryable through the router with
# health ok) for the price of a `stat`: the service asks itself every 2 s and touches
# LAB_HEALTH_FILE only when its own answer came back ok (services/bus/watchdog.py; the same
# check as ops/deploy/services.yaml). Every 5 s; unhealthy after 60 s + 3 misses.
HEALTHCHECK --interval=5s --timeout=3s --start-period=60s --retries=3 \
    CMD f=${LAB_HEALTH_FILE:-/tmp/clusterbus-health}; read -r l < "$f" && echo "$l" && [ -z "$(find "$f" -mmin +0.1)" ] || { echo 'unhealthy: no ok answer to its own status query through the router for over 6 s'; exit 1; }
STOPSIGNAL SIGTERM
CMD ["sh", "-c", "exec lab run \"${LAB_SERVICE:?set LAB_SERVICE to the service this container runs}\""]
