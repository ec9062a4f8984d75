"""`lab bench foxglove` runs end to end briefly (its figures come from the benchmark itself,
never from a timed test): both paths received the lab's keys at their rates, and the figures it
prints are there with their baseline."""

from __future__ import annotations

import argparse

from ops.bench import foxglove as bench


def test_the_foxglove_benchmark_measures_the_bridge_beside_a_bare_subscriber():
    result = bench.run(argparse.Namespace(long=False, seconds=3.0))
    expected = result["rate_hz"] * result["seconds"]
    assert result["keys"] == len(bench.schedule()) == 19 and 180 < result["rate_hz"] < 220
    for messages in (result["messages"], result["baseline_messages"]):
        assert 0.5 * expected < messages < 1.2 * expected, (messages, expected)
    assert result["channels_subscribed"] > result["keys"]  # the scene's channels too
    assert 0 < result["baseline_latency_p99_ms"] and 0 < result["latency_p99_ms"]
    assert result["latency_p99_ratio"] == round(result["latency_p99_ms"] / result["baseline_latency_p99_ms"], 2)
    assert 0 <= result["bridge_cpu_percent_of_one_core"] < 100
    assert set(result["targets_met"]) == {"latency_p99_ratio <= 2", "bridge_cpu <= 5 % of a core"}
