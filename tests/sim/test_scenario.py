"""Scenario files: the built-in experiments, TOML overrides, and errors that name the field."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sim.scenario import ScenarioError, builtin, load_scenario, parse_scenario, resolve

SCENARIOS_DIR = Path(__file__).resolve().parents[2] / "sim" / "scenarios"


def test_builtin_experiments_match_the_thesis_setups():
    line = builtin("line")
    assert line.path.kind == "polyline" and all(p[1] == -5.0 for p in line.path.points)
    assert line.path.points[0][0] < line.path.points[-1][0]  # pushed left to right
    assert line.box_start.x_m < 0 and line.box_start.y_m == pytest.approx(-7.5)  # third quadrant
    assert line.box_start.theta_rad == 0.0  # parallel to the path
    circle = builtin("circle")
    assert circle.path.kind == "circle" and circle.path.radius_m == 2.5 and circle.path.clockwise
    assert math.hypot(circle.box_start.x_m, circle.box_start.y_m) == pytest.approx(2.5)


def test_a_file_overrides_only_what_it_names(tmp_path):
    f = tmp_path / "heavy.toml"
    f.write_text(
        'base = "line"\nseed = 9\ncontroller = "thesis"\n[box]\nmass_kg = 20.0\nmu_floor = 0.3\n'
        "[uwb]\nsigma_m = 0.3\n[force]\noffset_n = [5.0, -5.0]\n[controller_params]\nk_ct = 0.4\n"
    )
    s = load_scenario(f)
    assert s.seed == 9 and s.controller == "thesis"
    assert s.physics.box.mass_kg == 20.0 and s.physics.box.mu_floor == 0.3
    assert s.physics.box.length_m == 4.0
    assert s.uwb.sigma_m == 0.3 and s.uwb.outlier_prob == 0.02
    assert s.firmware[0].offset_n == 5.0 and s.firmware[1].offset_n == -5.0
    assert s.controller_params == {"k_ct": 0.4}
    assert s.path == builtin("line").path


def test_a_full_file_without_base(tmp_path):
    f = tmp_path / "zigzag.toml"
    f.write_text('[path]\nkind = "polyline"\npoints = [[-5, 0], [0, 2], [5, 0]]\n[start]\nbox = [-5.0, -1.0, 0.3]\n')
    s = resolve(str(f))
    assert s.name == "zigzag" and s.path.points == [[-5.0, 0.0], [0.0, 2.0], [5.0, 0.0]]
    assert s.box_start.theta_rad == pytest.approx(0.3)


@pytest.mark.parametrize(
    "text, field",
    [
        ('base = "line"\nsede = 3\n', "sede"),
        ('base = "line"\n[box]\nmas_kg = 3\n', "box.'mas_kg'"),
        ('base = "line"\n[box]\nmass_kg = "heavy"\n', "box.mass_kg"),
        ('base = "line"\n[uwb]\nsigma_m = -1\n', "uwb.sigma_m"),
        ('base = "line"\n[uwb]\noutlier_prob = 2.0\n', "outlier_prob"),
        ('base = "line"\nduration_s = 0\n', "duration_s"),
        ('base = "line"\ncontroller = "pid"\n', "controller"),
        ('base = "square"\n', "base"),
        ('[start]\nbox = [0, 0, 0]\n', "'path'"),
        ('[path]\nkind = "circle"\nradius_m = 2\n[start]\nbox = [0, 0, 0]\n', "path.center"),
        ('[path]\nkind = "polyline"\npoints = [[0, 0], [1, 0]]\n', "'start'"),
        ('[path]\nkind = "polyline"\npoints = [[0, 0], [1, 0]]\n[start]\nbox = [0, 0]\n', "start.box"),
        ('[path]\nkind = "spiral"\n[start]\nbox = [0, 0, 0]\n', "path.kind"),
        ('base = "line"\n[force]\noffset_n = [1, 2, 3]\n', "force.offset_n"),
        ('base = "line"\n[force]\ngain = 2\n', "force.'gain'"),
        ('base = "line"\n[start]\nrobots = "scattered"\n', "start.robots"),
        ('base = "line"\n[start]\nrobots = [[0, 0, 0]]\n', "start.robots"),
        ('base = "line"\n[start]\nrobots = [[0, 0, 0], [1, 1]]\n', "start.robots[1]"),
        ('base = "line"\n[start]\nrobots_within_m = 0\n', "start.robots_within_m"),
        ('base = "line"\n[start]\nrobot = "random"\n', "start.'robot'"),
    ],
)
def test_bad_fields_are_named(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(f)
    assert field in str(err.value)
    assert "bad.toml" in str(err.value)


def test_not_toml_and_missing_file_are_clear(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("seed = = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(f)
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ScenarioError, match=r"neither a built-in .* sim/scenarios/ \(dogleg, .*fetch"):
        resolve("square")


def test_a_shipped_scenario_is_found_by_its_name():
    """`lab experiment dogleg`, `lab up --sim --scenario fetch`: a file of sim/scenarios/ by its
    name, the same scenario as by its path; a path-like name is not looked up there."""
    for name in ("dogleg", "scurve", "fetch"):
        assert resolve(name) == resolve(str(SCENARIOS_DIR / f"{name}.toml"))
    with pytest.raises(ScenarioError, match="neither a built-in"):
        resolve("../scenarios/dogleg")


def test_command_line_overrides():
    s = builtin("line").with_overrides(seed=4, noise=0.3, outliers=0.05, mass_kg=20.0, mu_floor=0.2,
                                        start=(-3.0, -8.0, 0.1), controller="thesis", duration_s=60.0)
    assert (s.seed, s.uwb.sigma_m, s.uwb.outlier_prob, s.controller, s.duration_s) == (4, 0.3, 0.05, "thesis", 60.0)
    assert s.physics.box.mass_kg == 20.0 and s.physics.box.mu_floor == 0.2
    assert (s.box_start.x_m, s.box_start.y_m, s.box_start.theta_rad) == (-3.0, -8.0, 0.1)
    with pytest.raises(ScenarioError, match="outliers"):
        builtin("line").with_overrides(outliers=1.5)
    assert parse_scenario({"base": "circle"}).path.kind == "circle"
    # --set merges over the scenario's own controller parameters
    own = parse_scenario({"base": "line", "controller_params": {"k_h": 30.0, "lookahead_m": 0.6}})
    assert own.with_overrides(controller_params={"k_h": 50.0}).controller_params == {"k_h": 50.0, "lookahead_m": 0.6}


def test_the_shipped_scenario_files_load():
    files = sorted(SCENARIOS_DIR.glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        s = load_scenario(f)
        assert s.name == f.stem
    line = load_scenario(files[[f.stem for f in files].index("experiment1")])
    assert line.path == builtin("line").path and line.box_start == builtin("line").box_start


def test_robot_starts_formation_random_or_listed():
    from sim.physics import BodyPose

    assert builtin("line").robots_start == "formation"  # the thesis's runs: square behind the box
    random = parse_scenario({"base": "line", "start": {"robots": "random", "robots_within_m": 4.0}})
    assert random.robots_start == "random" and random.robots_within_m == 4.0
    assert random.box_start == builtin("line").box_start  # the base's box stays
    listed = parse_scenario({"base": "line", "start": {"robots": [[1, 2, 0.5], [3, 4, -0.5]]}})
    assert listed.robots_start == (BodyPose(1.0, 2.0, 0.5), BodyPose(3.0, 4.0, -0.5))
    fetch = resolve(str(SCENARIOS_DIR / "fetch.toml"))
    assert fetch.robots_start == "random" and fetch.controller_params["disengage_m"] > 0
