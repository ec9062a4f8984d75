"""The headless experiment runner and `lab experiment`: deterministic for a seed, closed loop
through the real parsers, filters, controller and radio core, metrics and figures out, and
clear errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# the runner drives the uwb tracker and the controller object (their issues land them)
pytest.importorskip("services.controller.controller")
pytest.importorskip("services.uwb.tracker")

from sim.experiment import run_experiment, write_figures  # noqa: E402
from sim.scenario import builtin  # noqa: E402

VOLATILE = ("wall_s", "realtime_factor", "realtime_factor_cpu")


def short_line(seed: int = 1, seconds: float = 25.0):
    return builtin("line").with_overrides(seed=seed, duration_s=seconds)


def stable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in VOLATILE}


def test_same_seed_same_run_other_seed_another():
    a, b = run_experiment(short_line(3, 12.0)), run_experiment(short_line(3, 12.0))
    assert stable(a.metrics) == stable(b.metrics)
    assert a.series.box_xy == b.series.box_xy
    c = run_experiment(short_line(4, 12.0))
    assert c.series.box_xy != a.series.box_xy


@pytest.mark.parametrize("radio", ["basicx", "aria"])
def test_the_world_alone_replays_the_run_and_costs_less(radio):
    """The real-time factor's baseline: the run's world given its inputs again ends where the
    run did (`_world_alone_cpu_s` raises otherwise) and, with no services, runs faster."""
    plain = run_experiment(short_line(2, 8.0), radio_protocol=radio)
    timed = dict(run_experiment(short_line(2, 8.0), radio_protocol=radio, world_alone=True).metrics)
    world_alone = timed.pop("world_alone_realtime_factor_cpu")
    assert stable(timed) == stable(plain.metrics)
    assert world_alone > timed["realtime_factor_cpu"]


def test_the_loop_closes_the_box_moves_toward_the_line():
    result = run_experiment(short_line(1, 25.0))
    s = result.series
    assert s.crosstrack_true_m[0] == pytest.approx(-2.5, abs=0.05)  # starts 2.5 m right of y = −5
    assert abs(s.crosstrack_true_m[-1]) < 1.0  # pushed most of the way there in 25 s
    assert s.box_xy[-1][0] > s.box_xy[0][0] + 3.0  # left to right
    assert "pushing" in s.mode
    m = result.metrics
    for key in ("settle_time_s", "rms_crosstrack_m", "rms_crosstrack_settled_m", "rms_crosstrack_measured_m",
                "max_force_n", "completed", "realtime_factor"):
        assert key in m
    assert m["completed"] is False  # 25 s is not enough to reach the end of the path
    assert m["realtime_factor"] > 1.0
    assert m["radio_rejected"] == 0


def test_figures_are_written(tmp_path):
    result = run_experiment(short_line(1, 5.0))
    paths = write_figures(result, tmp_path)
    assert len(paths) == 3
    for p in paths:
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def lab(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ops.cli", *args], capture_output=True, text=True, timeout=300)


def test_lab_experiment_prints_one_json_line(tmp_path):
    proc = lab("experiment", "line", "--duration", "6", "--seed", "5", "--noise", "0.2", "--friction", "0.3",
               "--mass", "15", "--controller", "thesis", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    m = json.loads(lines[0])
    assert m["seed"] == 5 and m["controller"] == "thesis" and m["duration_s"] == pytest.approx(6.0, abs=0.01)
    assert len(m["figures"]) == 3


@pytest.mark.parametrize(
    "args, words",
    [
        (["square"], "neither a built-in"),
        (["line", "--start", "1,2"], "--start"),
        (["line", "--outliers", "2"], "outliers"),
        (["line", "--set", "k_nope=1"], "k_nope"),
        (["line", "--start=-4.65,-12,0"], "box would start at (-4.65, -12.00), outside the 13 × 19 m workspace"),
        (["line", "--start=-4.65,-9.4,0"], "robot1 would start at"),
    ],
)
def test_lab_experiment_bad_input_is_one_line_and_exit_1(args, words):
    proc = lab("experiment", *args, "--duration", "1", "--no-figures")
    assert proc.returncode == 1
    assert words in proc.stderr and "Traceback" not in proc.stderr


def test_a_scenario_file_with_a_wrong_field_names_it(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('base = "circle"\n[uwb]\nsigma = 0.2\n')
    proc = lab("experiment", str(f), "--no-figures")
    assert proc.returncode == 1 and "uwb.'sigma'" in proc.stderr


def test_taking_the_hub_numbers_directly_equals_parsing_the_lines():
    # the headless runner skips the text round trip of each hub line; the numbers must be the
    # ones the Dart parser would have read from it
    direct = run_experiment(short_line(2, 8.0))
    parsed = run_experiment(short_line(2, 8.0), parse_lines=True)
    assert direct.series.box_xy == parsed.series.box_xy
    assert stable(direct.metrics) == stable(parsed.metrics)


def test_the_benchmark_s_noise_free_runs_see_the_truth_and_the_default_ones_do_not():
    """`lab bench experiments --noise-free` tells control apart from sensing: its runs' box
    estimate follows the truth to within the filters' lag, the default sensors' does not."""
    from dataclasses import replace

    import numpy as np

    from ops.bench.experiments import job_scenario

    def estimate_error(noise_free: bool) -> tuple[float, int]:
        scenario = replace(job_scenario("line", "best", 1, {}, noise_free), duration_s=20.0)
        result = run_experiment(scenario)
        measured = np.array(result.series.crosstrack_measured_m)
        true = np.array(result.series.crosstrack_true_m)
        known = np.isfinite(measured)
        assert known.sum() > 150
        return float(np.sqrt(np.mean((measured[known] - true[known]) ** 2))), result.metrics["tracker_gated"]

    exact, exact_gated = estimate_error(True)
    default, default_gated = estimate_error(False)
    assert exact < 0.02 and exact_gated == 0
    assert default > 0.03 and default_gated > 0
    s = job_scenario("circle", "thesis", 2, {"k_h": 50.0}, True)
    assert (s.uwb.sigma_m, s.uwb.outlier_prob, s.uwb.bias_sigma_m, s.uwb.dropout_prob) == (0, 0, 0, 0)
    assert s.uwb.rate_hz == 12.0 and s.uwb.latency_s > 0 and s.controller_params["k_h"] == 50.0
    assert s.seed == 2 and s.controller == "thesis"


def test_formation_breaks_and_reforming_time_are_counted_from_the_modes():
    """On the circle the cluster slides along the turning box and re-forms now and then
    (docs/control.md says why); the runner counts each break and the time spent re-forming."""
    result = run_experiment(builtin("circle").with_overrides(seed=1, duration_s=30.0))
    modes = result.series.mode
    first_push = modes.index("pushing")
    breaks = sum(1 for a, b in zip(modes[first_push:], modes[first_push + 1:]) if (a, b) == ("pushing", "approaching"))
    reforming = 0.1 * sum(1 for m in modes[first_push:] if m == "approaching")
    assert result.metrics["formation_breaks"] == breaks >= 1
    assert result.metrics["reforming_s"] == pytest.approx(reforming, abs=0.05) and reforming > 1.0
    line = run_experiment(short_line(1, 25.0)).metrics
    assert line["formation_breaks"] == 0 and line["reforming_s"] == 0.0


def test_the_geofence_stops_a_cluster_pushed_out_of_the_workspace_and_a_body_just_past_the_edge_ends_no_run():
    import math

    # the box faces away from its path 1 m from the workspace's left edge: no room to turn
    out = run_experiment(builtin("line").with_overrides(seed=1, start=(-5.5, -7.5, math.pi)), keep_series=False).metrics
    assert out["left_workspace"] and not out["completed"]
    assert out["final_mode"] == "stopped" and out["final_reason"].startswith("geofence: ")
    assert out["duration_s"] <= out["geofence_stop_s"] + 3.0  # every body at rest within 3 s of the trip
    assert 0.5 < out["outside_workspace_max_m"] < 1.0  # the fence's 0.5 m, the estimate's lag, the braking
    # 2 m from the edge it turns round a little past it, inside the fence's margin, and pushes on
    back = run_experiment(builtin("line").with_overrides(seed=1, start=(-4.5, -7.5, math.pi)), keep_series=False).metrics
    assert back["left_workspace"] and 0.0 < back["outside_workspace_max_m"] < 0.5
    assert back["geofence_stop_s"] is None and back["completed"] and back["final_mode"] == "done"
