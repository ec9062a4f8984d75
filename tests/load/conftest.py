"""One quiet live run shared by every test of this directory: the baseline each bad client's
run is held against (same seed, same start)."""

from __future__ import annotations

import pytest

from tests.load.live import LiveRun, run_live


@pytest.fixture(scope="package")
def quiet(tmp_path_factory) -> LiveRun:
    run = run_live(tmp_path_factory.mktemp("quiet"))
    assert run.metrics.get("completed"), run.log[-3000:]
    assert not run.stale_stops, run.stale_stops
    assert run.recorder_lost == 0, run.recorder_gaps
    return run
