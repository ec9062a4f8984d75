"""`lab bench console` runs end to end briefly (its figures come from the benchmark itself, never
from a timed test): both pages and the bare subscriber got the box's poses at their rate, and
every figure it prints is there with its baseline."""

from __future__ import annotations

import argparse

from ops.bench import console as bench
from schemas import topic_for_key


def test_the_console_benchmark_measures_two_pages_beside_a_bare_subscriber():
    result = bench.run(argparse.Namespace(long=False, seconds=3.0))
    expected = topic_for_key("pose/box").rate_hz * result["seconds"]
    for poses in (result["box_poses_to_page"], result["baseline_box_poses"]):
        assert 0.6 * expected < poses < 1.3 * expected, (poses, expected)
    assert 0 < result["baseline_latency_p99_ms"] and 0 < result["latency_p99_ms"]
    assert 0 < result["page_load_median_s"] <= result["page_load_max_s"]
    assert 0 <= result["console_cpu_percent_of_one_core"] < 100
    assert result["rss_first_mb"] > 10 and result["rss_growth_second_half_percent"] is not None
    assert set(result["targets_met"]) == {"page load <= 1 s", "bus -> page p99 <= 50 ms",
                                          "console CPU <= 5 % of a core, two pages", "memory flat (second half within 5 %)"}


def test_memory_growth_is_the_second_half_against_the_first():
    page = {"p99_ms": 10.0, "p50_ms": 3.0, "messages": 100}
    flat = bench.figures([0.1, 0.2], page, page, 3.0, [60.0, 61.0, 61.0, 61.5], 4.0)
    assert flat["rss_growth_second_half_percent"] == round(100 * 0.5 / 61.0, 2) and all(flat["targets_met"].values())
    leaking = bench.figures([0.1, 1.5], {**page, "p99_ms": 80.0}, page, 7.0, [60.0, 61.0, 70.0, 80.0], 4.0)
    assert not any(leaking["targets_met"].values()), leaking["targets_met"]
