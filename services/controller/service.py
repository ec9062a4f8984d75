"""The controller service process: poses, forces, the e-stop, the path and the gains in from the
bus; robot commands, the cluster state and the control status out.

Wiring only; the control is `controller.Controller`. Every input is stamped with this process's
monotonic clock when it arrives (staleness is judged on our own clock, never by comparing two
machines' clocks). A new box pose runs a control step at once — a fix reaches the robots without
waiting for a timer — and a fixed-rate tick (`CONTROL_RATE_HZ`, default 10 Hz) runs one whenever
no step ran for a period, so commands keep flowing (zeros when stopped) while poses are slow or
gone. An e-stop, a path or a parameter change also steps at once. Puts on `control/path` and
`control/params` are validated by the controller: a refused one is counted, its reason shown in
the status (`last_rejection`, `path_error`/`params_error`) and the old value kept; gets return
the current value. On SIGTERM both robots are sent a zero command before the process leaves.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

from schemas import codec
from schemas.messages import ClusterPose, ClusterState, ControlParams, ControlStatus, Force, Path, Pose2D, VelocityCommand
from services.bus import Node, QueryError, Request, run_service
from services.bus.settings import SettingsError, env_choice, env_float, env_str
from services.controller.controller import Controller, ControllerInputs, ControllerOutputs, ForceInput, PoseInput, position_cov
from services.controller.kinematics import ClusterVars
from services.controller.params import LAWS, ControllerParams, ParamError
from services.controller.paths import PathError, path_from_message, path_to_message
from services.estop import EStopHolder

ROBOTS = ("robot1", "robot2")
BODIES = ("box", *ROBOTS)
COMMAND_TTL_S = 0.5  # CONTROL_TTL_S's default: what the controller stamps on lab/cmd/<robot>


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float  # fixed-rate floor of the command stream
    ttl_s: float  # how long the radio may act on one command
    params: ControllerParams
    path: Path | None  # followed from the start, if given

    @classmethod
    def from_env(cls, env) -> "ControllerConfig":
        overrides: dict = {}
        raw = env_str(env, "CONTROL_PARAMS",
            doc="JSON object of any other parameters (`lab params` lists them); the variables above win over it")
        if raw is not None:
            try:
                overrides = json.loads(raw)
            except ValueError as exc:
                raise SettingsError(f"CONTROL_PARAMS: not JSON: {exc}") from None
            if not isinstance(overrides, dict):
                raise SettingsError("CONTROL_PARAMS: expected a JSON object of parameter name -> value")
        # the common ones have their own variables (they win over CONTROL_PARAMS)
        if env_str(env, "CONTROL_LAW", doc="the control law, `thesis` or `best` (unset: the `lab params` default)") is not None:
            overrides["law"] = env_choice(env, "CONTROL_LAW", LAWS, "best", doc="the control law (unset: `best`)")
        for var, name, doc in (
            ("CONTROL_FORMATION_R_M", "formation_r_m", "box centre → cluster centre, behind the box, m"),
            ("CONTROL_FORMATION_D_M", "formation_d_m", "half the robots' separation, m"),
            ("CONTROL_FORCE_LIMIT_N", "force_limit_n", "a plate above this stops the controller, N"),
            ("CONTROL_V_FWD_M_S", "v_fwd_m_s", "V_fwd,cmd, the pushing speed, m/s"),
        ):
            value = env_float(env, var, None, doc=f"{doc} (unset: the `lab params` default)")  # type: ignore[arg-type]
            if value is not None:
                overrides[name] = value
        try:
            params = ControllerParams().replace(overrides)
        except ParamError as exc:
            raise SettingsError(f"CONTROL_PARAMS / CONTROL_*: {exc}") from None
        path = None
        raw_path = env_str(env, "CONTROL_PATH",
            doc="a path to follow from the start, JSON like a `Path` message without `t`, so a restarted controller resumes by itself")
        if raw_path is not None:
            try:
                path = codec.decode(Path, json.dumps({"t": 0.0, **json.loads(raw_path)}))
                path_from_message(path)
            except (ValueError, TypeError) as exc:  # MessageError and PathError are ValueErrors
                raise SettingsError(f"CONTROL_PATH: {exc}") from None
        return cls(
            rate_hz=env_float(env, "CONTROL_RATE_HZ", 10.0, lo=1.0, hi=200.0, doc="floor of the command rate; box poses also step at once"),
            ttl_s=env_float(env, "CONTROL_TTL_S", COMMAND_TTL_S, lo=0.05, hi=10.0, doc="`ttl_s` on each command"),
            params=params,
            path=path,
        )


def _cluster_pose(c: ClusterVars | None) -> ClusterPose | None:
    if c is None:
        return None
    return ClusterPose(x_m=c.x, y_m=c.y, theta_rad=c.theta, d_m=c.d, phi1_rad=c.phi1, phi2_rad=c.phi2)


def _pair(p: tuple[float, float] | None) -> list[float] | None:
    return None if p is None else [float(p[0]), float(p[1])]


class ControllerService:
    """Bus state around one `Controller`. Every method runs under the node lock."""

    def __init__(self, node: Node, cfg: ControllerConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.period_s = 1.0 / cfg.rate_hz
        self.ctl = Controller(cfg.params)
        self.path_msg: Path | None = None
        # The `t` of the path and the parameters put last: one older than these is not applied
        # (a late or replayed put must not undo a newer one). A CONTROL_PATH has no `t`.
        self.path_t = -math.inf
        self.params_t = -math.inf
        if cfg.path is not None:
            self.ctl.set_path(cfg.path)
            self.path_msg = path_to_message(self.ctl.path, time.time())
        self.inputs = ControllerInputs()
        self.estop = EStopHolder(node, self.on_estop_change)
        self.last_step_s = -math.inf
        self.last_rejection: str | None = None
        self.tick_us: list[float] = []
        self.cmd_pubs = {r: node.publisher(f"cmd/{r}", VelocityCommand, express=True) for r in ROBOTS}
        self.status_pub = node.publisher("control/status", ControlStatus)
        self.cluster_pub = node.publisher("cluster/state", ClusterState)
        self.last_out: ControllerOutputs | None = None

    # --- inputs ---------------------------------------------------------------------------------

    def on_pose(self, msg: Pose2D, key: str) -> None:
        body = key.rsplit("/", 1)[-1]
        if body not in BODIES:
            return  # another body's pose (a tag layout with more bodies): not ours
        if msg.body != body:
            self.node.count("rejected")
            self.node.throttled.warning(f"pose-body:{body}", f"pose on {key} names body {msg.body!r}; ignored")
            return
        pose = PoseInput(msg.x_m, msg.y_m, msg.theta_rad, time.monotonic(), msg.vx_m_s, msg.vy_m_s, msg.omega_rad_s, msg.stale,
                         position_cov(msg.cov))
        setattr(self.inputs, body, pose)
        if body == "box":
            self.step()  # event-driven: a box fix goes out to the robots at once

    def on_force(self, msg: Force, key: str) -> None:
        robot = key.rsplit("/", 1)[-1]
        if msg.robot != robot:
            self.node.count("rejected")
            self.node.throttled.warning(f"force-robot:{robot}", f"force on {key} names robot {msg.robot!r}; ignored")
            return
        force = ForceInput(msg.force_n, time.monotonic(), msg.stale)
        if robot == "robot1":
            self.inputs.force1 = force
        else:
            self.inputs.force2 = force

    def on_estop_change(self) -> None:
        self.inputs.estop_engaged, self.inputs.estop_reason = self.estop.engaged, self.estop.latch.reason
        self.node.detail["estop"] = self.estop.detail()
        self.step()

    def on_path(self, msg: Path, _key: str) -> None:
        if msg.t < self.path_t:
            self._reject("path", f"path refused: its t {msg.t:.3f} is older than the path in force ({self.path_t:.3f})")
            return
        try:
            self.ctl.set_path(msg)
        except PathError as exc:
            self._reject("path", f"path refused: {exc}")
        else:
            self.path_msg = path_to_message(self.ctl.path, msg.t)
            self.path_t = msg.t
            self.node.detail.pop("path_error", None)
            self.node.count("paths")
            self.node.log.info("new path: %s", _describe_path(self.path_msg))
        self._show_config()
        self.step()

    def on_params(self, msg: ControlParams, _key: str) -> None:
        if msg.t < self.params_t:
            self._reject("params", f"parameters refused: their t {msg.t:.3f} is older than the change in force "
                                   f"({self.params_t:.3f})")
            return
        try:
            self.ctl.set_params(msg.values)
        except ParamError as exc:
            self._reject("params", f"parameters refused: {exc}")
        else:
            self.params_t = msg.t
            self.node.detail.pop("params_error", None)
            self.node.count("param_changes")
            self.node.log.info("parameters changed: %s", json.dumps(msg.values, sort_keys=True))
        self._show_config()
        self.step()

    def _reject(self, what: str, reason: str) -> None:
        self.node.count(f"{what}_rejected")
        self.last_rejection = reason[:512]
        self.node.detail[f"{what}_error"] = self.last_rejection
        self.node.detail["last_rejection"] = self.last_rejection
        self.node.log.warning("%s", reason)

    # --- queries --------------------------------------------------------------------------------

    def get_path(self, _req: Request) -> Path:
        if self.path_msg is None:
            raise QueryError("no path set (put one on control/path)")
        return self.path_msg

    def get_params(self, _req: Request) -> ControlParams:
        return ControlParams(t=time.time(), values=self.ctl.params.to_values())

    # --- the control step -----------------------------------------------------------------------

    def on_tick(self) -> None:
        if time.monotonic() - self.last_step_s >= 0.9 * self.period_s:
            self.step()

    def step(self) -> None:
        started = time.perf_counter()
        now = time.monotonic()
        out = self.ctl.step(now, self.inputs)
        self.last_step_s = now
        tick_us = (time.perf_counter() - started) * 1e6
        t = time.time()
        for robot, cmd in zip(ROBOTS, (out.robot1, out.robot2)):
            self.cmd_pubs[robot].put(VelocityCommand(t=t, robot=robot, v_m_s=cmd.v_m_s, omega_rad_s=cmd.omega_rad_s, ttl_s=self.cfg.ttl_s))
        self.node.defer(lambda: self.publish_state(out, t))  # once the commands are on their way
        self.node.count("steps")
        if self.last_out is None or out.mode != self.last_out.mode:
            self.node.log.info("mode %s: %s", out.mode, out.reason)
        self.last_out = out
        self.tick_us.append(tick_us)
        if len(self.tick_us) >= 200:
            self.tick_us.sort()
            self.node.detail["step_us"] = {"p50": round(self.tick_us[100], 1), "max": round(self.tick_us[-1], 1)}
            self.tick_us.clear()
        self.node.detail.update(mode=out.mode, reason=out.reason, law=out.law, segment=out.segment)
        self.node.health = "ok" if out.mode != "stopped" or out.reason.startswith("e-stop") else "degraded"

    def publish_state(self, out: ControllerOutputs, t: float) -> None:
        self.status_pub.put(self.status(out, t))
        if out.measured is not None and out.measured_rates is not None:
            m, r = out.measured, out.measured_rates
            self.cluster_pub.put(ClusterState(
                t=t, x_m=m.x, y_m=m.y, theta_rad=m.theta, d_m=m.d, phi1_rad=m.phi1, phi2_rad=m.phi2,
                vx_m_s=r.x, vy_m_s=r.y, omega_rad_s=r.theta, d_dot_m_s=r.d, phi1_dot_rad_s=r.phi1, phi2_dot_rad_s=r.phi2,
            ))

    def status(self, out: ControllerOutputs, t: float) -> ControlStatus:
        return ControlStatus(
            t=t, mode=out.mode, reason=out.reason[:256], law=out.law,
            desired=_cluster_pose(out.desired), measured=_cluster_pose(out.measured),
            theta_d_rad=out.theta_d_rad, crosstrack_m=out.crosstrack_m, torque_nm=out.torque_nm, segment=out.segment,
            force_desired_n=list(out.force_desired_n), force_measured_n=list(out.force_measured_n),
            integrators=dict(out.integrators), overruns=self.node.counters().get("overruns", 0),
            psi_rad=out.psi_rad, bearing_rad=out.bearing_rad, curvature_1_m=out.curvature_1_m,
            lookahead_xy_m=_pair(out.lookahead_xy), lever_m=_pair(out.lever_m),
            command_v_m_s=[out.robot1.v_m_s, out.robot2.v_m_s], command_omega_rad_s=[out.robot1.omega_rad_s, out.robot2.omega_rad_s],
            last_rejection=self.last_rejection,
        )

    def _show_config(self) -> None:
        self.node.detail["path"] = _describe_path(self.path_msg) if self.path_msg is not None else None
        self.node.detail["params"] = self.ctl.params.to_values()

    def stop_robots(self) -> None:
        t = time.time()
        for robot in ROBOTS:
            self.cmd_pubs[robot].put(VelocityCommand(t=t, robot=robot, v_m_s=0.0, omega_rad_s=0.0, ttl_s=self.cfg.ttl_s))


def _describe_path(p: Path) -> str:
    if p.kind == "circle":
        turn = "clockwise" if p.clockwise else "counter-clockwise"
        return f"circle centre ({p.center[0]:g}, {p.center[1]:g}) radius {p.radius_m:g} m {turn}"
    return "polyline " + " → ".join(f"({x:g}, {y:g})" for x, y in p.points)


def serve(node: Node, cfg: ControllerConfig) -> None:
    svc = ControllerService(node, cfg)
    svc._show_config()
    svc.estop.start()  # an e-stop engaged before we started holds before any pose moves us
    node.subscribe("pose/*", Pose2D, svc.on_pose)
    for robot in ROBOTS:
        node.subscribe(f"force/{robot}", Force, svc.on_force)
    node.subscribe("control/path", Path, svc.on_path)
    node.subscribe("control/params", ControlParams, svc.on_params)
    node.queryable("control/path", svc.get_path)
    node.queryable("control/params", svc.get_params)
    try:
        node.spin(svc.period_s, svc.on_tick)
    finally:
        with node.lock:
            svc.stop_robots()


def main(env=None) -> int:
    return run_service("controller", ControllerConfig.from_env, serve, env)
