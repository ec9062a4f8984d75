"""The settings reference: `lab config` reads every service's settings from its config class
(a recording environment, no process), docs/settings.md is exactly what it generates, every
setting says what it means, and settings read outside the typed helpers are gone (a bad
LAB_LOG_LEVEL stops a service at start like any other bad value)."""

from __future__ import annotations

import os
import subprocess
import sys

from ops.config import DOCS_PAGE, EVERY_SERVICE, all_settings, render_markdown
from ops.registry import SERVICES
from services.bus.settings import SettingsRecorder, env_float, env_int
from services.radio.service import RadioConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_recorder_notes_what_a_config_reads_with_its_bounds():
    env = SettingsRecorder()
    assert env_float(env, "A_S", 0.5, lo=0.1, hi=10.0, doc="how long") == 0.5
    assert env_int(env, "B", 9600, lo=300, hi=4_000_000) == 9600
    assert env.seen["A_S"].allowed == "0.1–10" and env.seen["A_S"].doc == "how long"
    assert env.seen["B"].allowed == "300–4,000,000" and env.seen["B"].kind == "integer"
    RadioConfig.from_env(env)
    assert env.seen["RADIO_BAUD"].default == 9600 and env.seen["RADIO_PROTOCOL"].allowed == "basicx, aria"


def test_every_service_with_settings_is_listed_and_every_setting_means_something():
    table = all_settings()
    assert set(table) == {EVERY_SERVICE, *SERVICES} - {"router"}  # the router has only the bus's
    assert "LAB_LOG_LEVEL" in {s.name for s in table[EVERY_SERVICE]}
    undocumented = [f"{service}: {s.name}" for service, settings in table.items() for s in settings if not s.doc]
    assert not undocumented, undocumented


def test_the_docs_page_is_what_the_code_generates():
    assert DOCS_PAGE.read_text() == render_markdown(all_settings()), "run `lab config --write-docs`"


def test_a_bad_log_level_stops_a_service_at_start():
    env = {**os.environ, "PYTHONPATH": ROOT, "LAB_LOG_LEVEL": "LOUD"}
    proc = subprocess.run([sys.executable, "-m", "services.radio"], env=env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "LAB_LOG_LEVEL='LOUD'" in proc.stderr
