"""Small JSON state files that survive restarts (a plate's tare, a latched e-stop).

Written atomically (a temporary file in the same directory, fsync, rename, fsync of the
directory), so a crash leaves the old file or the new one, never half of one. Reading checks
the size, the JSON and the file's kind and version; anything else raises StateFileError with
the reason, for the service to report and ignore. No policy here: what a state means is the
caller's business.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

MAX_FILE_BYTES = 64 * 1024


class StateFileError(ValueError):
    """The state file exists but cannot be used; the message says why."""


def default_state_dir(env) -> Path:
    """$XDG_STATE_HOME/clusterbus, or ~/.local/state/clusterbus."""
    base = env.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "clusterbus"


def load_state(path: Path, kind: str, version: int) -> dict | None:
    """The document saved by ``save_state`` (None when there is no file)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise StateFileError(f"{path}: cannot read: {exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise StateFileError(f"{path}: larger than {MAX_FILE_BYTES} bytes")
    try:
        doc = json.loads(raw.decode("utf-8"), parse_constant=_no_constants)
    except (UnicodeDecodeError, ValueError) as exc:
        raise StateFileError(f"{path}: not JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("kind", kind) != kind or doc.get("version") != version:
        raise StateFileError(f"{path}: not a version-{version} {kind} state file")
    return doc


def save_state(path: Path, kind: str, version: int, doc: dict) -> None:
    """Replace the state file atomically. Raises OSError when the disk says no."""
    path.parent.mkdir(parents=True, exist_ok=True)
    body = json.dumps({**doc, "kind": kind, "version": version, "saved_t": time.time()}, indent=1, allow_nan=False)
    write_atomically(path, (body + "\n").encode("utf-8"))


def write_atomically(path: Path, data: bytes, mode: int = 0o600) -> None:
    """Replace ``path`` with ``data``: a temporary file in the same directory, made 0600 at
    creation (``mode`` after, if wider), fsync, rename, fsync of the directory — a crash leaves
    the old file or the new one. Raises OSError when the disk says no."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        if mode != 0o600:
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass  # some filesystems cannot fsync a directory; the file itself is on disk


def _no_constants(name: str) -> float:
    raise ValueError(f"{name} is not a number a state file holds")
