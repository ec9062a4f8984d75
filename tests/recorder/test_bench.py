"""`lab bench recorder` runs end to end at a low rate (its figures come from the benchmark
itself, never from a timed test): everything sent is read back from the MCAP file, in order."""

from __future__ import annotations

import argparse

from ops.bench import recorder as bench


def test_the_recorder_benchmark_reads_back_what_it_sent():
    result = bench.run(argparse.Namespace(long=False, step=0.5, rates="1000,2000", fsync_s=0.25, history_s=1.0))
    assert [s["rate_hz"] for s in result["steps"]] == [1000, 2000]
    for step in result["steps"]:
        assert step["recorded"] == step["recorder_sent"] == step["rate_hz"] // 2
        assert step["bare_received"] == step["bare_sent"]
    assert result["max_lossless_rate_hz"] == 2000 and result["recorder_lost_by_gaps"] == 0
    assert 10 < result["rss_mb"] < 500 and 190 <= result["payload_bytes"] <= 210
    assert result["fsync"]["count"] >= 4 and result["fsync"]["max_ms"] > 0  # 2 s of steps, one every 0.25 s
    phase = result["history_phase"]
    assert phase["history_gets"] >= 1 and phase["history_samples_answered"] > 0
    assert phase["lag_p99_ms_quiet"] > 0 and phase["lag_p99_ms_queried"] > 0
    assert phase["log_minus_publish_p99_ms_quiet"] is not None
