"""Run once inside the image build (Dockerfile), by the image's venv Python: makes the code in
/app importable and runnable the way the dev checkout's editable install does, with no build
backend in the image. Writes a .pth putting /app on the path, a dist-info carrying the
project's name and version with the build's git revision (LAB_REVISION, from build.sh; every
status reports it), the `lab` command, and compiles
the bytecode (the non-root user cannot write /app later). It must not install or fetch
anything."""

from __future__ import annotations

import compileall
import os
import re
import sys
import sysconfig
import tomllib
from pathlib import Path

APP = Path("/app")


def main() -> int:
    project = tomllib.loads((APP / "pyproject.toml").read_text())["project"]
    site = Path(sysconfig.get_paths()["purelib"])
    (site / "clusterbus.pth").write_text(f"{APP}\n")
    revision = os.environ.get("LAB_REVISION", "")
    local = f"g{revision}" if re.fullmatch(r"[0-9a-f]{7,40}(\.dirty)?", revision) else "unknown"
    version = f"{project['version']}+{local}"
    info = site / f"{project['name']}-{version}.dist-info"
    info.mkdir(exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {version}\n")
    (info / "INSTALLER").write_text("ops/docker/install_app.py\n")
    for name, target in project.get("scripts", {}).items():
        module, func = target.split(":")
        script = Path(sys.prefix, "bin", name)
        script.write_text(f"#!{sys.executable}\nfrom {module} import {func}\nraise SystemExit({func}())\n")
        script.chmod(0o755)
    return 0 if compileall.compile_dir(str(APP), quiet=1) else 1


if __name__ == "__main__":
    raise SystemExit(main())
