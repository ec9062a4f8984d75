"""A slow or stalled consumer hurts only itself: a simulated live experiment (the real router
and services as processes, tests/load/live.py) beside each bad client of tests/load/consumers.py,
held against one quiet run of the same seed. In each the run completes with its metrics within
the live run's own jitter of the quiet run's (10 %, `live.METRIC_JITTER`), the controller never
stops on a stale input, the radio's command age p99 stays within 1.5× of the quiet run's, and
the bad client is the one that loses samples, counted by its sequence gaps.

Measured before the keys had their QoS (BLOCK everywhere), beside the slow client: the run
ended 9.8 s late, command age p99 9.4 s, 285 stale stops."""

from __future__ import annotations

from tests.load.live import check_unharmed, run_live

RCVBUF = 4096  # the bad clients' receive buffer: a narrow pipe, full in a second, not a minute


def test_a_subscriber_taking_200_ms_a_sample_loses_its_own_samples_only(quiet, tmp_path):
    run = run_live(tmp_path, ["slow", "--per-sample", "0.2", "--rcvbuf", str(RCVBUF)])
    check_unharmed(run, quiet)
    assert run.consumer is not None and run.consumer["lost"] > 0, run.consumer
    assert run.recorder_lost == 0, run.recorder_gaps


def test_a_client_that_stops_reading_its_socket_loses_its_own_samples_only(quiet, tmp_path):
    run = run_live(tmp_path, ["stuck", "--rcvbuf", str(RCVBUF)])
    check_unharmed(run, quiet)
    c = run.consumer
    assert c is not None and c["blocked_for_s"] > 5.0, c  # it read nothing for most of the run
    assert c["lost"] > 10 * quiet.metrics["done_at_s"], c  # ~400 samples a second went past it


def test_twenty_clients_connecting_and_leaving_in_a_loop_harm_nobody(quiet, tmp_path):
    run = run_live(tmp_path, ["churn", "--clients", "20", "--hold", "2"])
    check_unharmed(run, quiet)
    assert run.consumer is not None and run.consumer["sessions_opened"] >= 100, run.consumer
