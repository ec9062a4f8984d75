"""Writes tests/data/recordings/golden.mcap: a 30 s synthetic line experiment recorded by the
recorder core, with answers known in closed form (the tests read it back, the report tests
compute its metrics). Run `python -m tests.recorder.golden` only when the recording format
changes on purpose; the committed file is what older recordings look like.

The box starts 2.5 m right of the path y = -5 (pushed towards +x) and converges as
e(t) = -2.5·exp(-t/6): it enters the 0.3 m band at t = 6·ln(2.5/0.3) = 12.72 s and stays.
Robot 1 pushes 60 N, robot 2 40 N, each measured 5 N low. Force robot2 loses two messages.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from schemas import codec
from schemas.messages import ClusterPose, ControlStatus, Force, Pose2D
from schemas.messages import Path as PathMsg
from services.recorder.core import Recorder, RecorderConfig
from services.recordings import open_recording

OUT = Path(__file__).resolve().parent.parent / "data" / "recordings"
T0 = 1_797_000_000.0
DURATION_S = 30.0
RATE_HZ = 10.0
TAU_S = 6.0
E0_M = -2.5
SETTLE_S = TAU_S * math.log(2.5 / 0.3)
FORCE_DESIRED_N = (60.0, 40.0)
FORCE_BIAS_N = -5.0
LOST_FORCE2 = (11, 12)  # seq numbers of force/robot2 that never arrive


def crosstrack(t: float) -> float:
    return E0_M * math.exp(-t / TAU_S)


def box_xy(t: float) -> tuple[float, float]:
    return -4.0 + 0.2 * t, -5.0 + crosstrack(t)


def _pose(body: str, t_abs: float, x: float, y: float) -> Pose2D:
    return Pose2D(t=t_abs, body=body, x_m=x, y_m=y, theta_rad=0.0, vx_m_s=0.2, vy_m_s=0.0, omega_rad_s=0.0,
                  cov=[0.02, 0, 0, 0, 0.02, 0, 0, 0, 0.001], stale=False)


def write(out_dir: Path = OUT) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in out_dir.glob("golden*.mcap"):
        old.unlink()
    # a relative directory, so the path in the metadata does not name this machine's tree
    rec = Recorder(RecorderConfig(recordings_dir=Path(os.path.relpath(out_dir))), prefix="lab", host="golden-host")
    path = codec.encode(PathMsg(t=T0 - 1, kind="polyline", points=[[-6.0, -5.0], [6.0, -5.0]]))
    rec.on_message("control/path", path, int((T0 - 1) * 1e9))
    rec.start(T0, "golden", {"experiment": "line", "synthetic": True}, source="tests.recorder.golden")
    seq: dict[str, int] = {}

    def put(key: str, msg, t_abs: float) -> None:
        n = seq.get(key, 0)
        seq[key] = n + 1
        if key == "force/robot2" and n in LOST_FORCE2:
            return
        rec.on_message(key, codec.encode(msg, n), int(round((t_abs + 0.002) * 1e9)))

    steps = int(DURATION_S * RATE_HZ)
    for i in range(steps):
        t = i / RATE_HZ
        t_abs = T0 + t
        bx, by = box_xy(t)
        put("sim/truth/box", _pose("box", t_abs, bx, by), t_abs)
        put("pose/box", _pose("box", t_abs, bx + 0.02 * math.sin(3 * t), by + 0.03 * math.cos(5 * t)), t_abs)
        for body, side in (("robot1", -1.0), ("robot2", 1.0)):  # robot 1 on the right of +x: lower y
            put(f"sim/truth/{body}", _pose(body, t_abs, bx - 0.5, by + side * 1.0), t_abs)
        if i % 5 == 0:  # 2 Hz plates
            for k, body in enumerate(("robot1", "robot2")):
                put(f"force/{body}", Force(t=t_abs, robot=body, force_n=FORCE_DESIRED_N[k] + FORCE_BIAS_N,
                                           tare_n=0.0, stale=False), t_abs)
        put("control/status", ControlStatus(
            t=t_abs, mode="pushing", reason="in formation", law="best",
            desired=ClusterPose(x_m=bx - 0.5, y_m=-5.0, theta_rad=0.0, d_m=2.0, phi1_rad=0.0, phi2_rad=0.0),
            measured=None, theta_d_rad=0.0, crosstrack_m=crosstrack(t) + 0.03 * math.cos(5 * t), torque_nm=0.0,
            segment=0, force_desired_n=list(FORCE_DESIRED_N),
            force_measured_n=[f + FORCE_BIAS_N for f in FORCE_DESIRED_N], integrators={}, overruns=0), t_abs)
        rec.tick(t_abs)
    session = rec.stop(T0 + DURATION_S)
    target = session.files[0]
    counts: dict[str, int] = {}
    for m in open_recording(target).messages():
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
    (out_dir / "golden.counts.json").write_text(json.dumps(counts, indent=2, sort_keys=True) + "\n")
    return target


if __name__ == "__main__":
    print(write())
