"""The controller service as a real process behind a real zenoh router: poses and forces in,
commands out (event-driven on box poses, a 10 Hz floor), the modes, a refused path and refused
gains (old values kept, reason shown), and the stop on stale pose, stale force and e-stop —
zero commands with the reason — with resumption once the cause is cleared."""

from __future__ import annotations

import threading
import time

import pytest

from schemas.messages import ControlParams, ControlStatus, EStop, Force, Path, Pose2D, ServiceStatus, VelocityCommand
from services.bus import QueryError
from services.controller.kinematics import inverse_position
from services.controller.laws import formation_from_box
from services.controller.params import ControllerParams
from tests.support.estop import release_all

BOX = (-5.0, -7.5, 0.0)  # experiment 1: 2.5 m right of the line y = -5
LINE = Path(t=1.0, kind="polyline", points=[[-6.0, -5.0], [6.0, -5.0]])
COV = [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.001]


def pose(body: str, x: float, y: float, theta: float) -> Pose2D:
    return Pose2D(t=time.time(), body=body, x_m=x, y_m=y, theta_rad=theta, vx_m_s=0.0, vy_m_s=0.0,
                  omega_rad_s=0.0, cov=COV, stale=False)


class Feeder:
    """Publishes the box and robots in formation (20 Hz) and both plates (2 Hz) until told to
    pause a stream — the stand-in for the uwb and force services, with their identities."""

    def __init__(self, lab) -> None:
        p = ControllerParams()
        slots = inverse_position(formation_from_box(*BOX, p.formation_r_m, p.formation_d_m))
        self.poses = {"box": BOX, "robot1": (slots.x1, slots.y1, slots.theta1), "robot2": (slots.x2, slots.y2, slots.theta2)}
        uwb, force = lab.client("feeder-uwb", who="uwb"), lab.client("feeder-force", who="force")
        self.pose_pubs = {b: uwb.publisher(f"pose/{b}", Pose2D) for b in self.poses}
        self.force_pubs = {r: force.publisher(f"force/{r}", Force) for r in ("robot1", "robot2")}
        self.send_poses = threading.Event()
        self.send_forces = threading.Event()
        self.send_poses.set()
        self.send_forces.set()
        self.force_n = 27.0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        k = 0
        while not self.stop.wait(0.05):
            if self.send_poses.is_set():
                for body, xyz in self.poses.items():
                    self.pose_pubs[body].put(pose(body, *xyz))
            if self.send_forces.is_set() and k % 10 == 0:
                for robot, pub in self.force_pubs.items():
                    pub.put(Force(t=time.time(), robot=robot, force_n=self.force_n, tare_n=0.0, stale=False))
            k += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)


class Watch:
    """The latest status and the commands seen on the bus."""

    def __init__(self, client) -> None:
        self.lock = threading.Lock()
        self.status: ControlStatus | None = None
        self.cmds: dict[str, list[tuple[float, VelocityCommand]]] = {"robot1": [], "robot2": []}
        client.subscribe("control/status", ControlStatus, self._on_status)
        client.subscribe("cmd/*", VelocityCommand, self._on_cmd)

    def _on_status(self, msg: ControlStatus, _key: str) -> None:
        with self.lock:
            self.status = msg

    def _on_cmd(self, msg: VelocityCommand, key: str) -> None:
        with self.lock:
            self.cmds[key.split("/")[1]].append((time.monotonic(), msg))

    def wait_for(self, test, timeout: float = 5.0, what: str = "") -> ControlStatus:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                s = self.status
            if s is not None and test(s):
                return s
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}; last status: {s}")

    def last_cmd(self, robot: str) -> VelocityCommand:
        with self.lock:
            return self.cmds[robot][-1][1]

    def cmd_rate(self, robot: str, seconds: float) -> float:
        with self.lock:
            n = len(self.cmds[robot])
        time.sleep(seconds)
        with self.lock:
            return (len(self.cmds[robot]) - n) / seconds


@pytest.fixture
def controller(lab):
    lab.start("controller", env={"CONTROL_RATE_HZ": "10", "CONTROL_TTL_S": "0.5"})
    client = lab.client()
    watch = Watch(client)
    time.sleep(0.3)  # let the subscriptions reach the router
    yield client, watch, lambda: Feeder(lab)


def _status(client) -> ServiceStatus:
    return client.get("service/controller/status", ServiceStatus)[0][1]


def test_idle_then_pushing_with_commands_event_driven_and_a_rate_floor(controller, lab):
    client, watch, make_feeder = controller
    s = watch.wait_for(lambda s: s.mode == "idle", what="idle")
    assert s.reason == "no path"
    assert watch.cmd_rate("robot1", 1.0) >= 8.0  # zeros keep flowing at the 10 Hz floor
    assert watch.last_cmd("robot1").v_m_s == 0.0 and watch.last_cmd("robot1").ttl_s == 0.5
    with pytest.raises(QueryError, match="no path"):
        client.get("control/path", Path)

    client.put("control/path", LINE)
    feeder = make_feeder()
    try:
        s = watch.wait_for(lambda s: s.mode == "pushing" and s.command_v_m_s[0] > 0.15, what="pushing")
        assert s.crosstrack_m == pytest.approx(-2.5, abs=1e-6) and s.theta_d_rad > 0.5 and s.torque_nm > 0
        assert s.force_desired_n[0] > s.force_desired_n[1]  # robot 1 pushes harder: turn left, toward the line
        assert s.force_measured_n == [27.0, 27.0]
        assert s.desired.x_m == pytest.approx(-5.0 - ControllerParams().formation_r_m)
        c1, c2 = watch.last_cmd("robot1"), watch.last_cmd("robot2")
        assert c1.v_m_s > c2.v_m_s >= 0 and c1.robot == "robot1" and c2.ttl_s == 0.5
        assert watch.cmd_rate("robot1", 1.0) >= 16.0  # every box pose (20 Hz) steps at once
        got = client.get("control/path", Path)[0][1]
        assert got.points == LINE.points
        assert _status(client).detail["mode"] == "pushing"
    finally:
        feeder.close()
    assert "controller" in lab.logs()


def test_bad_path_and_bad_params_are_refused_with_reasons_old_kept(controller):
    client, watch, _ = controller
    client.put("control/path", LINE)
    watch.wait_for(lambda s: s.mode != "idle", what="a path")
    client.put("control/path", Path(t=2.0, kind="polyline", points=[[0.0, 0.0], [0.0, 0.0]]))
    s = watch.wait_for(lambda s: s.last_rejection is not None, what="a rejection")
    assert "path refused" in s.last_rejection and "zero length" in s.last_rejection
    assert client.get("control/path", Path)[0][1].points == LINE.points  # the old path is kept
    detail = _status(client).detail
    assert "zero length" in detail["path_error"] and detail["last_rejection"] == s.last_rejection

    before = client.get("control/params", ControlParams)[0][1].values
    client.put("control/params", ControlParams(t=3.0, values={"k_h": -5.0, "law": "thesis"}))
    s = watch.wait_for(lambda s: s.last_rejection and "parameters refused" in s.last_rejection, what="params refused")
    assert "k_h" in s.last_rejection
    assert client.get("control/params", ControlParams)[0][1].values == before  # nothing of it applied
    client.put("control/params", ControlParams(t=4.0, values={"k_h": 25.0, "law": "thesis"}))
    deadline = time.monotonic() + 3
    while client.get("control/params", ControlParams)[0][1].values["k_h"] != 25.0:
        assert time.monotonic() < deadline, "the good change never took"
        time.sleep(0.05)
    assert watch.wait_for(lambda s: s.law == "thesis", what="thesis law").law == "thesis"
    counters = _status(client).counters
    assert counters["path_rejected"] == 1 and counters["params_rejected"] == 1 and counters["param_changes"] == 1


def test_stops_on_stale_pose_stale_force_and_estop_and_resumes(controller):
    client, watch, make_feeder = controller
    client.put("control/path", LINE)
    feeder = make_feeder()
    try:
        watch.wait_for(lambda s: s.mode == "pushing", what="pushing")

        feeder.send_poses.clear()  # the uwb service went quiet
        s = watch.wait_for(lambda s: s.mode == "stopped", timeout=3, what="stale pose stop")
        assert "stale pose" in s.reason and s.command_v_m_s == [0.0, 0.0]
        time.sleep(0.3)
        assert watch.last_cmd("robot1").v_m_s == 0.0 and watch.last_cmd("robot2").omega_rad_s == 0.0
        assert watch.cmd_rate("robot2", 0.5) >= 8.0  # the zeros keep coming at the floor rate
        feeder.send_poses.set()
        watch.wait_for(lambda s: s.mode == "pushing", what="resume after poses")

        feeder.send_forces.clear()  # the plates went quiet: stopped within 1.5 s + a tick
        t0 = time.monotonic()
        s = watch.wait_for(lambda s: s.mode == "stopped", timeout=4, what="stale force stop")
        assert "stale force" in s.reason and s.command_v_m_s == [0.0, 0.0]
        assert time.monotonic() - t0 < 2.5
        feeder.send_forces.set()
        watch.wait_for(lambda s: s.mode == "pushing", what="resume after forces")

        client.put("estop", EStop(t=time.time(), engaged=True, reason="hand on the button", source="test"))
        s = watch.wait_for(lambda s: s.mode == "stopped", timeout=2, what="e-stop")
        assert "e-stop engaged" in s.reason and "hand on the button" in s.reason
        time.sleep(0.5)
        assert watch.status.mode == "stopped" and watch.last_cmd("robot1").v_m_s == 0.0  # latched while poses flow
        assert release_all(client)
        watch.wait_for(lambda s: s.mode == "pushing", what="resume after release")

        feeder.force_n = 400.0  # a plate over the limit
        s = watch.wait_for(lambda s: s.mode == "stopped", timeout=3, what="force limit stop")
        assert "force over limit" in s.reason
        feeder.force_n = 27.0
        watch.wait_for(lambda s: s.mode == "pushing", timeout=3, what="resume under the limit")
    finally:
        feeder.close()


def test_the_hybrid_law_chosen_on_the_bus_drives_and_stops_on_the_estop(controller):
    client, watch, make_feeder = controller
    client.put("control/params", ControlParams(t=1.0, values={"law": "hybrid"}))
    client.put("control/path", LINE)
    feeder = make_feeder()
    try:
        s = watch.wait_for(lambda s: s.mode == "pushing" and s.law == "hybrid", what="pushing, hybrid law")
        watch.wait_for(lambda s: s.command_v_m_s[0] > 0.0, what="robot 1 driven")  # robot 2 eases off: 27 N of 5 wanted
        client.put("estop", EStop(t=time.time(), engaged=True, reason="hybrid stop", source="test"))
        s = watch.wait_for(lambda s: s.mode == "stopped", timeout=2, what="e-stop")
        assert "hybrid stop" in s.reason and s.command_v_m_s == [0.0, 0.0]
        time.sleep(0.3)
        assert watch.last_cmd("robot1").v_m_s == 0.0 and watch.last_cmd("robot2").omega_rad_s == 0.0
        assert release_all(client)
    finally:
        feeder.close()


def test_the_geofence_stops_a_cluster_past_the_workspace_edge_until_a_new_path(controller):
    client, watch, make_feeder = controller
    client.put("control/path", LINE)
    feeder = make_feeder()
    inside = dict(feeder.poses)
    try:
        watch.wait_for(lambda s: s.mode == "pushing", what="pushing")
        # the whole cluster 2.5 m to the left: the box at x = -7.5, 1 m past the edge at -6.5
        feeder.poses = {b: (x - 2.5, y, th) for b, (x, y, th) in inside.items()}
        s = watch.wait_for(lambda s: s.mode == "stopped", timeout=2, what="geofence stop")
        assert s.reason.startswith("geofence: box at (-7.50, -7.50) m") and s.command_v_m_s == [0.0, 0.0]
        feeder.poses = inside  # back inside: still held, it would only push on outward
        time.sleep(0.5)
        assert watch.status.mode == "stopped" and "geofence" in watch.status.reason
        assert watch.last_cmd("robot1").v_m_s == 0.0 and watch.last_cmd("robot2").v_m_s == 0.0
        client.put("control/path", LINE)  # a new path releases it
        watch.wait_for(lambda s: s.mode == "pushing", timeout=3, what="pushing after a new path")
    finally:
        feeder.close()


def test_bad_settings_exit_2_naming_the_variable(lab):
    import os
    import subprocess
    import sys
    for env, var in (({"CONTROL_RATE_HZ": "fast"}, "CONTROL_RATE_HZ"),
                     ({"CONTROL_PARAMS": '{"k_h": -1}'}, "k_h"),
                     ({"CONTROL_LAW": "pid"}, "CONTROL_LAW"),
                     ({"CONTROL_PATH": '{"kind": "circle", "center": [0, 0], "radius_m": 2.5}'}, "CONTROL_PATH")):
        out = subprocess.run([sys.executable, "-m", "services.controller"], env={**os.environ, **env, "ZENOH_CONNECT": lab.endpoint},
                             capture_output=True, text=True, timeout=20)
        assert out.returncode == 2 and var in out.stderr, (env, out.stderr)


def test_a_controller_started_after_an_estop_adopts_it_from_the_latch_holders(lab):
    """An e-stop engaged while the controller was down is latched by another holder (here a
    stand-in answering gets on `estop`, as the radio does); the controller adopts it at start,
    commands nothing, and answers gets on `estop` with it; a release moves it on."""
    holder = lab.client("latch-holder", who="radio")
    key = "7720141510261101872/72e46303516b42c812d0d1073f2ed060"
    engaged = EStop(t=time.time(), engaged=True, reason="operator", source="test", holder="radio-standin",
                    active=[{"key": key, "id": None, "reason": "operator", "source": "test", "t": 1.0}])
    holder.queryable("estop", lambda _req: engaged)
    lab.start("controller", env={"CONTROL_RATE_HZ": "10"})
    client = lab.client()
    watch = Watch(client)
    client.put("control/path", LINE)
    feeder = Feeder(lab)
    try:
        s = watch.wait_for(lambda s: s.mode == "stopped" and "e-stop" in s.reason, what="the adopted e-stop")
        assert "operator" in s.reason
        mine = [m for _k, m in client.get("estop", EStop, every_answer=True) if m.holder == "controller"]
        assert mine and mine[0].engaged and mine[0].active[0]["key"] == key
        cmd = watch.last_cmd("robot1")
        assert cmd.v_m_s == 0.0 and cmd.omega_rad_s == 0.0
        client.put("estop", EStop(t=time.time(), engaged=False, reason="on the engage key", source="test", clears=key))
        client.put("estop/release", EStop(t=time.time(), engaged=False, reason="names nothing", source="test"))
        client.put("estop/release", EStop(t=time.time(), engaged=False, reason="names another", source="test", clears="k"))
        time.sleep(1.5)  # and a re-sync with the stand-in, which still holds the engage
        assert watch.wait_for(lambda s: True).mode == "stopped"
        client.put("estop/release", EStop(t=time.time(), engaged=False, reason="clear", source="test", clears=key))
        watch.wait_for(lambda s: s.mode != "stopped", what="resumption after the release")
    finally:
        feeder.close()


def test_a_path_or_params_older_than_the_ones_in_force_are_refused(controller):
    client, watch, _ = controller
    client.put("control/path", Path(t=100.0, kind="polyline", points=[[-6.0, -5.0], [6.0, -5.0]]))
    watch.wait_for(lambda s: s.mode != "idle", what="a path")
    # a late or replayed put of an older path: refused, the newer one stays in force
    client.put("control/path", Path(t=50.0, kind="polyline", points=[[-6.0, 3.0], [6.0, 3.0]]))
    s = watch.wait_for(lambda s: s.last_rejection is not None, what="the old path refused")
    assert "older than the path in force" in s.last_rejection
    assert client.get("control/path", Path)[0][1].points == [[-6.0, -5.0], [6.0, -5.0]]
    client.put("control/params", ControlParams(t=100.0, values={"k_h": 25.0}))
    deadline = time.monotonic() + 3
    while client.get("control/params", ControlParams)[0][1].values["k_h"] != 25.0:
        assert time.monotonic() < deadline, "the change never took"
        time.sleep(0.05)
    client.put("control/params", ControlParams(t=99.0, values={"k_h": 5.0}))
    watch.wait_for(lambda s: s.last_rejection and "parameters refused" in s.last_rejection, what="old params refused")
    assert client.get("control/params", ControlParams)[0][1].values["k_h"] == 25.0
    client.put("control/path", Path(t=101.0, kind="polyline", points=[[-6.0, 3.0], [6.0, 3.0]]))  # newer: taken
    deadline = time.monotonic() + 3
    while client.get("control/path", Path)[0][1].points != [[-6.0, 3.0], [6.0, 3.0]]:
        assert time.monotonic() < deadline, "the newer path never took"
        time.sleep(0.05)
    counters = _status(client).counters
    assert counters["path_rejected"] == 1 and counters["params_rejected"] == 1 and counters["paths"] == 2


def test_the_task_through_the_service_approach_engage_push_and_a_lost_contact(controller):
    client, watch, make_feeder = controller
    client.put("control/params", ControlParams(t=1.0, values={"contact_grace_s": 1.0}))
    feeder = make_feeder()
    in_slots = dict(feeder.poses)
    feeder.poses = {b: (x - 0.6 if b != "box" else x, y, th) for b, (x, y, th) in in_slots.items()}  # 0.6 m behind
    time.sleep(0.3)  # the poses in formation it published first are gone: the path's first tick sees these
    client.put("control/path", LINE)
    try:
        s = watch.wait_for(lambda s: s.mode == "approaching", what="approaching")
        assert "from its slot" in s.reason
        feeder.poses = in_slots
        s = watch.wait_for(lambda s: s.mode == "engaging", timeout=3, what="engaging")
        assert s.reason.startswith("engaging: plates at")
        watch.wait_for(lambda s: s.mode == "pushing", timeout=3, what="pushing once contact is felt")
        feeder.force_n = 0.5  # both plates off the box
        s = watch.wait_for(lambda s: s.mode == "stopped", timeout=5, what="the lost-contact abort")
        assert s.reason.startswith("contact lost: robot") and s.command_v_m_s == [0.0, 0.0]
        feeder.force_n = 27.0  # latched: only a new path releases it
        time.sleep(0.5)
        assert watch.status.mode == "stopped" and watch.last_cmd("robot1").v_m_s == 0.0
    finally:
        feeder.close()
