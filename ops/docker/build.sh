#!/usr/bin/env bash
# Builds the clusterbus image with no registry and no network inside the build:
#   1. ops/docker/build-base.sh    Debian bookworm + python3 + venv by debootstrap, `docker import`ed
#   2. ops/docker/fetch-wheels.sh  the pinned wheels, downloaded on the host into build/wheels/
#   3. docker build --network none --build-arg BASE_IMAGE=<that base> --build-arg PIP_OFFLINE=1
#
#   ops/docker/build.sh [--tag clusterbus:latest] [--keep 5]
#
# The image is tagged twice: --tag, and the same name with the git revision as its tag
# (clusterbus:1a2b3c4d5e6f, ".dirty" when the checkout has uncommitted changes). The newest
# --keep revision tags of that name are kept, so going back is
# `LAB_IMAGE=clusterbus:<revision> docker compose ... up -d` (docs/deploy.md).
#
# Pull-capable machines can skip all this: `docker build -t clusterbus:latest .` (base
# python:3.11-slim-bookworm, wheels from PyPI inside the build). Steps 1 and 2 reuse what they
# made before; docker's layer cache makes an unchanged rebuild take seconds.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
tag=clusterbus:latest
keep=5
while [ $# -gt 0 ]; do
    case "$1" in
        --tag) tag="$2"; shift 2 ;;
        --keep) keep="$2"; shift 2 ;;
        *) echo "usage: ops/docker/build.sh [--tag NAME:TAG] [--keep N]" >&2; exit 2 ;;
    esac
done
case "$keep" in ''|*[!0-9]*) echo "build: --keep wants a whole number, not '$keep'" >&2; exit 2 ;; esac
revision=$(git -C "$root" rev-parse --short=12 HEAD 2>/dev/null || echo unknown)
if [ "$revision" != unknown ] && [ -n "$(git -C "$root" status --porcelain --untracked-files=no 2>/dev/null)" ]; then
    revision="$revision.dirty"
fi
name="${tag%:*}"
base=$("$root/ops/docker/build-base.sh")
"$root/ops/docker/fetch-wheels.sh" "$root/build/wheels"
echo "build: docker build --network none (base $base) -> $tag" >&2
# The classic builder (BuildKit needs the buildx plugin, which Debian's docker.io lacks) is
# enough: the Dockerfile uses no BuildKit-only syntax.
timeout 1800 docker build --network none --quiet \
    --build-arg BASE_IMAGE="$base" --build-arg PIP_OFFLINE=1 \
    --label org.opencontainers.image.source=clusterbus \
    --label clusterbus.revision="$revision" --build-arg LAB_REVISION="$revision" \
    -t "$tag" -t "$name:$revision" "$root" >/dev/null
# Revision tags beyond the newest $keep go, then the builds no tag names any more; the
# dependency stage's cache (unlabelled) stays.
docker image ls "$name" --format '{{.CreatedAt}}\t{{.Tag}}' | sort -r | cut -f2 \
    | { grep -E '^[0-9a-f]{12}(\.dirty)?$' || true; } | tail -n +"$((keep + 1))" \
    | while read -r old; do docker image rm "$name:$old" >/dev/null; done
docker image prune --force --filter label=clusterbus.revision >/dev/null
echo "build: $tag = $name:$revision $(docker image inspect --format '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}')" >&2
