"""Hostile clients beside a simulated live experiment (the real router and services as
processes, secure as they are by default, tests/load/live.py): a viewer and a stranger holding
a certificate of the lab's CA under a name the access control does not know each put 1,000
motion commands, an e-stop release, a path and gains, ask the recorder to start, and declare a
fake controller status and liveliness token. None of it reaches anyone: no radio frame carries
their speed, path and gains are the quiet run's, the controller alone answers as itself, no
recording starts — and the run's metrics are the quiet run's."""

from __future__ import annotations

import os
from pathlib import Path

from services import identity
from tests.load.consumers import HOSTILE_OMEGA_RAD_S, HOSTILE_V_M_S
from tests.load.live import check_unharmed, run_live

STRANGER = "stranger"  # signed by the lab's CA, in no subject of the router's access control


def test_a_viewer_and_a_stranger_cannot_drive_steer_record_or_impersonate(quiet, tmp_path):
    certs = Path(os.environ["LAB_CERTS_DIR"])
    if not identity.cert_path(certs, STRANGER).exists():
        identity.issue(certs, STRANGER, "service")
    run = run_live(tmp_path, ["hostile", "--who", f"viewer,{STRANGER}", "--commands", "1000"], consumer_after_path=True)
    check_unharmed(run, quiet)
    c = run.consumer
    assert c is not None and c["commands_each"] == 1000, c
    assert c["fake_status_asked"] == {"viewer": 0, STRANGER: 0}, c  # their queryables never got an ask
    hostile = (round(HOSTILE_V_M_S, 3), round(HOSTILE_OMEGA_RAD_S, 3))
    assert run.frame_speeds and hostile not in run.frame_speeds  # not one of 2,000 commands reached a robot
    assert run.state["path"] == quiet.state["path"] and run.state["params"] == quiet.state["params"]
    assert [d.get("impostor") for d in run.state["controllers"]] == [None], run.state["controllers"]
    assert not any(s.startswith("hostile-") for s in run.state["sessions"]), run.state["sessions"]
    assert run.metrics["max_force_n"] > 0
