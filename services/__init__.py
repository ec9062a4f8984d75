"""clusterbus services: one package per service, each a thin bus loop around pure logic."""

import os
from importlib import metadata
from pathlib import Path

# Before numpy loads (every entry point imports this package first): the filters and control
# laws multiply 2×2 to 6×6 matrices, where OpenBLAS's worker threads only spin, and a lab is
# seven processes on a few cores. One thread each made the headless runner ~10 % faster.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def source_revision(root: Path) -> str | None:
    """The commit a checkout at ``root`` has out (12 hex digits), read from .git without
    running git; None outside a checkout."""
    git = root / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head[:12]
        ref = head[5:]
        if (git / ref).is_file():
            return (git / ref).read_text().strip()[:12]
        for line in (git / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line[:12]
    except OSError:
        return None
    return None


def _version() -> str:
    """The release and the build's revision, PEP 440 style: `0.1.0+g1a2b3c4d5e6f`. The image's
    install writes the revision into the version (ops/docker/install_app.py); a checkout adds
    its own commit here, so every status says what code is running."""
    try:
        version = metadata.version("clusterbus")
    except metadata.PackageNotFoundError:  # running from a source tree that was never installed
        version = "0"
    if "+" not in version:
        revision = source_revision(Path(__file__).resolve().parent.parent)
        version += f"+g{revision}" if revision else "+unknown"
    return version


__version__ = _version()
