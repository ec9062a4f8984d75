#!/usr/bin/env bash
# Fetches, on the host, every wheel the image needs (the runtime dependencies in pyproject.toml,
# at the versions pinned in constraints.txt) into build/wheels/, so that the image build installs
# them with `pip install --no-index --find-links` and needs no network inside.
#
#   ops/docker/fetch-wheels.sh [DIR]     default DIR: build/wheels
#
# Wheels are for CPython 3.11 on this host's platform (the image's Python and architecture);
# pip's cache makes a second run fast. Needs a Python 3.8+ with pip (PYTHON, default python3) and PyPI.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
dest="${1:-$root/build/wheels}"
py="${PYTHON:-python3}"
log() { echo "fetch-wheels: $*" >&2; }

mkdir -p "$dest"
reqs="$dest/requirements.txt"
"$py" - "$root/pyproject.toml" >"$reqs" <<'PY'
import re, sys
text = open(sys.argv[1], encoding="utf-8").read()
try:
    import tomllib  # Python 3.11+
    deps = tomllib.loads(text)["project"]["dependencies"]
except ImportError:  # an older host Python (Ubuntu 22.04's 3.10): the list is plain quoted strings
    block = re.search(r"^dependencies = \[(.*?)^\]", text, re.M | re.S).group(1)
    deps = re.findall(r'"([^"]+)"', block)
print("\n".join(deps))
PY
# Binary wheels only, for the image's interpreter whatever the host's Python is.
log "pip download $(paste -sd' ' "$reqs") -c constraints.txt -> $dest"
timeout 900 "$py" -m pip download --quiet --disable-pip-version-check \
    --only-binary=:all: --python-version 3.11 --implementation cp \
    -c "$root/constraints.txt" -r "$reqs" -d "$dest"
# A wheel left over from an older pin would be ignored by pip, but costs build context: drop it.
"$py" - "$dest" "$root/constraints.txt" <<'PY'
import pathlib, re, sys
dest, constraints = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]).read_text()
pins = {re.sub(r"[-_.]+", "_", n).lower(): v for n, v in re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)", constraints, re.M)}
for whl in dest.glob("*.whl"):
    name, version = whl.name.split("-")[:2]
    pin = pins.get(re.sub(r"[-_.]+", "_", name).lower())
    if pin is not None and pin != version:
        whl.unlink()
        print(f"fetch-wheels: removed stale {whl.name}", file=sys.stderr)
PY
log "$(ls "$dest"/*.whl | wc -l) wheels, $(du -sh "$dest" | cut -f1)"
