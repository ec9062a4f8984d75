"""Polling for tests that wait on a live system (a service's status, a container appearing)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

import pytest

T = TypeVar("T")


def wait_for(probe: Callable[[], T], timeout_s: float = 5.0, what: str = "condition", every_s: float = 0.05) -> T:
    """``probe()``'s first truthy value, asked every ``every_s``; the test fails naming ``what``
    when ``timeout_s`` passes without one."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(every_s)
    pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
