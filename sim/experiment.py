"""The headless experiment runner: one closed-loop run of a scenario, faster than real time,
deterministic for a seed, with no bus — but with the same code on every hop that the live lab
runs:

    SimWorld (physics, hub, plate firmware, modem, robot-side radio decoders)
      → Dart lines → services.uwb.dart.DartParser → services.uwb.frames.FrameTransform
      → services.uwb.tracker.Tracker (per-tag Kalman filters, body EKFs fused with commands)
      → modem lines → services.force.plates.Plates (parser, range/outlier filter, staleness)
      → services.controller.controller.Controller.step (event-driven on box poses, ≥ 10 Hz)
      → services.radio.safety.SafetyCore (clamps, TTL, keep-alives) → services.radio encoders
      → services.radio.pacer.LinkPacer (one frame at a time, at the link's baud rate)
      → bytes on the simulated radio link, through its wire and after its latency.

Nothing on that path knows it is simulated; only the metrics read the truth. As in `lab up
--sim`, the path is given PATH_DELAY_S (2 s) after the controller first has poses of all three
bodies and both plate forces, and the run's clock starts then; it ends at the
scenario's duration, a second after the controller reports the end of an open path, or once
the controller's geofence has stopped the cluster and every body is at rest (a body past the
workspace's edge is reported, `left_workspace` and how far, and the geofence decides).

`run_experiment` returns an `ExperimentResult` (metrics via `analysis.metrics.run_metrics`, the time
series, the real-time factor); `write_figures` draws the thesis's Figures 4.2–4.7 with
`analysis.figures`. Pure apart from reading the wall clock for the real-time factor.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath

import numpy as np

from services.controller.controller import Controller, ControllerInputs, ForceInput, PoseInput
from services.controller.params import ControllerParams
from services.controller.paths import Circle, PathTracker, path_from_message
from services.force.filter import FilterConfig
from services.force.plates import Plates
from services.force.protocol import LineFormat
from services.radio.encoders import make_encoder
from services.radio.pacer import LinkPacer
from services.radio.safety import Limits, SafetyCore
from services.uwb.bodies import DEFAULT_BODY_MAP
from services.uwb.dart import DartParser
from services.uwb.frames import FrameTransform
from services.uwb.hub import HubFix
from services.uwb.tracker import Tracker, TrackerConfig
from analysis import figures
from analysis.metrics import run_metrics
from sim.physics import ROBOTS
from sim.scenario import Scenario
from sim.world import SimWorld

CONTROL_PERIOD_S = 0.1  # the controller's fixed-rate floor (it also steps on every box pose)
COMMAND_TTL_S = 0.5  # what the controller service stamps on lab/cmd/<robot>
SAMPLE_PERIOD_S = 0.1
PLATE_TICK_S = 0.1  # how often the force service checks its plates for staleness  # time series for metrics and figures
DONE_TAIL_S = 1.0  # keep running this long after the path is done
# A body past the workspace's edge ends no run: the controller's geofence decides, and once it
# has stopped the cluster and every body is at rest (below this speed) nothing more will happen.
AT_REST_M_S = 0.01
MAX_WARMUP_S = 10.0  # the sensors must be publishing within this
PATH_DELAY_S = 2.0  # the path is given this long after every pose and force first arrived


@dataclass
class Series:
    """Time series sampled every SAMPLE_PERIOD_S (truth and what the controller saw)."""

    t: list[float] = field(default_factory=list)
    crosstrack_true_m: list[float] = field(default_factory=list)
    crosstrack_measured_m: list[float] = field(default_factory=list)
    box_xy: list[tuple[float, float]] = field(default_factory=list)
    robot1_xy: list[tuple[float, float]] = field(default_factory=list)
    robot2_xy: list[tuple[float, float]] = field(default_factory=list)
    force_desired_n: list[tuple[float, float]] = field(default_factory=list)
    force_measured_n: list[tuple[float, float]] = field(default_factory=list)
    force_true_n: list[tuple[float, float]] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)


@dataclass
class ExperimentResult:
    scenario: Scenario
    metrics: dict
    series: Series
    wall_s: float

    def summary(self) -> dict:
        return dict(self.metrics)


def _true_crosstrack(tracker: PathTracker, x: float, y: float) -> float:
    return tracker.update(x, y, 0.0).crosstrack_m


def run_experiment(scenario: Scenario, *, radio_protocol: str = "basicx", keep_series: bool = True,
                   parse_lines: bool = False) -> ExperimentResult:
    """One closed-loop run; see the module docstring for the chain. ``parse_lines`` sends every
    hub line through its text and the Dart parser (the same numbers arrive either way; the
    test suite checks that)."""
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    params = ControllerParams(law=scenario.controller).replace(dict(scenario.controller_params))
    world = SimWorld(scenario, d_m=params.formation_d_m, radio_protocol=radio_protocol)
    path = path_from_message(scenario.path)
    controller = Controller(params)  # the path comes once the controller has every input (below)
    truth_path = PathTracker(path)
    parser = DartParser()
    frame = FrameTransform()
    tracker = Tracker(DEFAULT_BODY_MAP, TrackerConfig())
    plates = Plates(LineFormat(), FilterConfig())
    safety = SafetyCore(ROBOTS, Limits(), period_s=0.1)
    addrs = world.radio_addrs
    encoders = {r: make_encoder(radio_protocol, r, addrs[r]) for r in ROBOTS}
    link_of = {r: ("modem" if radio_protocol == "basicx" else r) for r in ROBOTS}
    for r, enc in encoders.items():
        hello = enc.hello()
        if hello:
            world.receive_radio(link_of[r], hello)

    body_tags = {m.tag for b in DEFAULT_BODY_MAP.bodies for m in b.mounts}
    poses: dict[str, PoseInput] = {}
    forces: dict[str, ForceInput] = {}
    inputs = ControllerInputs()
    series = Series()
    dt = scenario.physics.dt_s
    next_control = 0.0
    next_plate_tick = 0.0
    next_sample = 0.0
    done_at: float | None = None
    last_out = None
    left_workspace = False
    outside_max_m = 0.0  # the farthest a body's centre came past the workspace's edge
    geofence_at: float | None = None
    at_rest = False
    t_path: float | None = None  # when the path was given: the run's time origin
    inputs_since: float | None = None
    pushing_since: float | None = None
    stopped_after_push_s = 0.0
    reforming_s = 0.0  # approaching again after the push began: the formation broke
    formation_breaks = 0
    unwrapped = [0.0, None]  # circle: angle travelled around the centre, last angle

    pacers = {link: LinkPacer(scenario.radio_baud) for link in dict.fromkeys(link_of.values())}

    def send(decision=None) -> None:
        """As the radio service: offer the decided frame to its link's pacer, write what fits."""
        if decision is not None:
            pacers[link_of[decision.robot]].offer(decision)
        now = world.time_s
        for link, pacer in pacers.items():
            d = pacer.take(now)
            if d is not None:
                frame_out = encoders[d.robot].encode(d.v_m_s, d.omega_rad_s, d.kind, keepalive=d.keepalive)
                pacer.sent(now, len(frame_out.data))
                world.receive_radio(link, frame_out.data)

    warmup_end = MAX_WARMUP_S
    radio_due_s = safety.next_deadline()  # changes only when the core sends or is commanded
    while t_path is None or world.time_s < t_path + scenario.duration_s - 1e-9:
        if t_path is None and world.time_s > warmup_end:
            raise RuntimeError(f"no poses and forces after {MAX_WARMUP_S:g} s of simulated time: the sensors are not coming up")
        # Step to the next thing this loop would act on (a line falling due, a control, plate,
        # radio or sample time, the end): the same steps as looking after every one, without
        # the look. The deadlines are those of the checks below.
        deadlines = [next_plate_tick, next_control, radio_due_s, *(p.next_send_s() for p in pacers.values())]
        if t_path is None:
            deadlines.append(warmup_end)
        else:
            deadlines += [next_sample, t_path + scenario.duration_s]
            if done_at is not None:
                deadlines.append(t_path + done_at + DONE_TAIL_S)
        lines = world.advance(max(min(deadlines) - world.time_s, dt), until_due=True)
        now = world.time_s
        box_updated = False
        for line in lines:
            if line.device == "uwb":
                if parse_lines or line.fix is None:
                    fix = parser.parse(line.data.rstrip(b"\r\n"))
                    if not isinstance(fix, HubFix):
                        continue
                    tag, hx, hy = fix.tag, fix.x, fix.y
                else:  # the same numbers without the text round trip (see DeviceLine)
                    tag, hx, hy = line.fix_as_sent()
                if tag not in body_tags:
                    continue  # the reference tags' tracks feed no pose: nothing downstream needs them
                gx, gy, _gz = frame.apply(hx, hy, 0.0)
                outcome = tracker.on_fix(tag, gx, gy, now)
                b = outcome.body
                if b is not None:
                    poses[b.body] = PoseInput(b.x_m, b.y_m, b.theta_rad, now, b.vx_m_s, b.vy_m_s, b.omega_rad_s, b.stale)
                    box_updated = box_updated or b.body == "box"
            else:
                result = plates.on_line(line.data.rstrip(b"\r\n"), now, now)
                if result.force is not None:
                    forces[result.force.robot] = ForceInput(result.force.force_n, now, result.force.stale)
        if now >= next_plate_tick - 1e-9:  # the force service's staleness tick
            next_plate_tick = now + PLATE_TICK_S
            for stale in plates.on_tick(now, now):
                forces[stale.robot] = ForceInput(stale.force_n, now, True)

        if box_updated or now >= next_control - 1e-9:
            next_control = now + CONTROL_PERIOD_S
            inputs.box, inputs.robot1, inputs.robot2 = poses.get("box"), poses.get("robot1"), poses.get("robot2")
            inputs.force1, inputs.force2 = forces.get("robot1"), forces.get("robot2")
            if t_path is None and len(poses) == 3 and len(forces) == 2:
                # as `lab up --sim` does: the path is put PATH_DELAY_S after uwb and force
                # started publishing, so the filters have settled on the standing robots
                if inputs_since is None:
                    inputs_since = now
                elif now >= inputs_since + PATH_DELAY_S:
                    controller.set_path(path)
                    t_path = now
                    next_sample = now
            out = controller.step(now, inputs)
            if t_path is not None and last_out is not None and last_out.mode == "pushing" and out.mode == "approaching":
                formation_breaks += 1
            last_out = out
            for robot, cmd in (("robot1", out.robot1), ("robot2", out.robot2)):
                tracker.on_command(robot, cmd.v_m_s, cmd.omega_rad_s, COMMAND_TTL_S, now)
                decision = safety.command(robot, cmd.v_m_s, cmd.omega_rad_s, COMMAND_TTL_S, now)
                if decision is not None:
                    send(decision)
            radio_due_s = safety.next_deadline()
            if t_path is not None and out.mode == "pushing" and pushing_since is None:
                pushing_since = now - t_path
            if t_path is not None and out.mode == "done" and done_at is None:
                done_at = now - t_path
        if now >= radio_due_s:  # the radio service's scheduler: keep-alives and TTL stops
            for decision in safety.due(now):
                send(decision)
            radio_due_s = safety.next_deadline()
        send()  # a paced frame whose wire came free

        if t_path is not None and now >= next_sample - 1e-9:
            next_sample = now + SAMPLE_PERIOD_S
            box = world.truth("box")
            r1, r2 = world.truth("robot1"), world.truth("robot2")
            bodies = (box, r1, r2)
            ws = scenario.physics.workspace
            overrun = max(ws.overrun_m(b.x_m, b.y_m) for b in bodies)
            outside_max_m = max(outside_max_m, overrun)
            left_workspace = left_workspace or overrun > 0.0
            if geofence_at is None and controller.geofence_reason is not None:
                geofence_at = now - t_path
            at_rest = geofence_at is not None and all(math.hypot(b.vx_m_s, b.vy_m_s) < AT_REST_M_S for b in bodies)
            series.t.append(now - t_path)
            series.crosstrack_true_m.append(_true_crosstrack(truth_path, box.x_m, box.y_m))
            meas = last_out.crosstrack_m if last_out is not None and last_out.crosstrack_m is not None else math.nan
            series.crosstrack_measured_m.append(meas)
            series.box_xy.append((box.x_m, box.y_m))
            series.robot1_xy.append((r1.x_m, r1.y_m))
            series.robot2_xy.append((r2.x_m, r2.y_m))
            fd = last_out.force_desired_n if last_out is not None else (0.0, 0.0)
            fm = last_out.force_measured_n if last_out is not None else (0.0, 0.0)
            series.force_desired_n.append((float(fd[0]), float(fd[1])))
            series.force_measured_n.append((float(fm[0]), float(fm[1])))
            series.force_true_n.append((world.contact("robot1").force_n, world.contact("robot2").force_n))
            mode = last_out.mode if last_out is not None else "idle"
            series.mode.append(mode)
            if pushing_since is not None and mode == "stopped":
                stopped_after_push_s += SAMPLE_PERIOD_S
            if pushing_since is not None and mode == "approaching":
                reforming_s += SAMPLE_PERIOD_S
            if isinstance(path, Circle):
                a = math.atan2(box.y_m - path.cy, box.x_m - path.cx)
                if unwrapped[1] is not None:
                    unwrapped[0] += math.remainder(a - unwrapped[1], math.tau)
                unwrapped[1] = a
        if done_at is not None and now - t_path >= done_at + DONE_TAIL_S:
            break
        if at_rest:  # the geofence stopped the cluster and nothing moves any more
            break

    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    t = np.asarray(series.t)
    metrics = run_metrics(
        t,
        np.asarray(series.crosstrack_true_m),
        crosstrack_measured_m=np.asarray(series.crosstrack_measured_m),
        force_desired_n=np.asarray(series.force_desired_n),
        force_measured_n=np.asarray(series.force_measured_n),
    )
    laps = abs(unwrapped[0]) / math.tau if isinstance(path, Circle) else None
    # a body briefly past the edge (inside the geofence's margin) spoils no run; the geofence
    # stops it for good, so a tripped run never reaches the end of its path or its lap
    if isinstance(path, Circle):
        completed = laps is not None and laps >= 1.0
    else:
        completed = done_at is not None
    metrics.update(
        scenario=scenario.name,
        controller=scenario.controller,
        seed=scenario.seed,
        completed=bool(completed),
        duration_s=round(world.time_s - (t_path or 0.0), 3),  # from the path on
        done_at_s=None if done_at is None else round(done_at, 3),
        laps=None if laps is None else round(laps, 3),
        left_workspace=left_workspace,
        outside_workspace_max_m=round(outside_max_m, 3),
        geofence_stop_s=None if geofence_at is None else round(geofence_at, 3),
        pushing_from_s=None if pushing_since is None else round(pushing_since, 3),
        stopped_after_push_s=round(stopped_after_push_s, 3),
        formation_breaks=formation_breaks,
        reforming_s=round(reforming_s, 3),
        max_force_true_n=round(float(np.max(series.force_true_n)), 2) if series.force_true_n else None,
        final_mode=last_out.mode if last_out is not None else None,
        final_reason=last_out.reason if last_out is not None else None,
        wall_s=round(wall, 3),
        realtime_factor=round(world.time_s / wall, 1) if wall > 0 else None,
        # simulated seconds per second of this process's CPU time: one core, whatever else
        # the machine is doing (the wall-clock figure above suffers from a shared machine)
        realtime_factor_cpu=round(world.time_s / cpu, 1) if cpu > 0 else None,
        tracker_gated=int(tracker.counts.get("gated", 0)),
        radio_rejected=world.radio_rejected,
    )
    return ExperimentResult(scenario, metrics, series if keep_series else Series(), wall)


def path_samples(scenario: Scenario) -> np.ndarray:
    """The desired path as an N×2 array for the overhead figure."""
    p = scenario.path
    if p.kind == "circle":
        a = np.linspace(0, 2 * np.pi, 361)
        return np.column_stack([p.center[0] + p.radius_m * np.cos(a), p.center[1] + p.radius_m * np.sin(a)])
    return np.asarray(p.points, dtype=float)


def write_figures(result: ExperimentResult, out_dir: str | FilePath) -> list[str]:
    """The thesis's figures for this run: overhead paths (4.2/4.5), crosstrack (4.3/4.6),
    desired vs measured plate force (4.4/4.7). Returns the PNG paths."""
    out = FilePath(out_dir)
    s = result.series
    name = result.scenario.name
    law = result.scenario.controller
    t = np.asarray(s.t)
    written = [
        figures.overhead_figure(path_samples(result.scenario), np.asarray(s.box_xy), np.asarray(s.robot1_xy),
                                np.asarray(s.robot2_xy), out / f"{name}-overhead.png",
                                f"{name}: overhead view ({law} controller, seed {result.scenario.seed})"),
        figures.crosstrack_figure(t, np.asarray(s.crosstrack_true_m), out / f"{name}-crosstrack.png",
                                  f"{name}: crosstrack error of the box centre (truth)"),
        figures.force_figure(t, np.asarray(s.force_desired_n), np.asarray(s.force_measured_n), out / f"{name}-force.png",
                             f"{name}: desired and measured plate force"),
    ]
    return [str(p) for p in written]
