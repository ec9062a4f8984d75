"""The headless experiment runner: one closed-loop run of a scenario, faster than real time,
deterministic for a seed, with no bus — but with the same code on every hop that the live lab
runs:

    SimWorld (physics, hub, plate firmware, modem, robot-side radio decoders)
      → Dart lines → services.uwb.dart.DartParser → services.uwb.frames.FrameTransform
      → services.uwb.tracker.Tracker (per-tag Kalman filters, body EKFs fused with commands
        and, on ARIA links, the robots' odometry: SIPs → services.radio.sip.RobotOdometry)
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

`run_experiment` returns an `ExperimentResult` (metrics via `analysis.metrics.run_metrics` and
`transport_metrics` — travel, work on the box, lost contacts —, the collisions while the robots
come to the box, the time series, the real-time factor); with ``pose_errors`` the controller's
tracker is held against the truth (`estimate_*`); with ``compare_trackers`` a second tracker, on UWB and commands
alone, runs beside the controller's (which takes the odometry on ARIA links, and the plates'
contact with ``use_contact``) on the same fixes and commands, and the metrics gain both
trackers' pose errors against the truth and their update costs (`fused_*`, `uwb_alone_*`).
`write_figures` draws the thesis's Figures 4.2–4.7 with `analysis.figures`. Pure apart from reading the wall clock for the real-time factor.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path as FilePath

import numpy as np

from analysis import figures
from analysis.metrics import SETTLE_BAND_M, run_metrics
from services.controller.controller import Controller, ControllerInputs, ControllerOutputs, ForceInput, PoseInput, position_cov
from services.controller.params import ControllerParams
from services.controller.paths import Circle, distance_to_path, path_from_message
from services.controller.service import COMMAND_TTL_S
from services.force.filter import FilterConfig
from services.force.plates import Plates
from services.force.protocol import LineFormat
from services.force.service import TICK_S as PLATE_TICK_S
from services.radio.encoders import make_encoder
from services.radio.pacer import LinkPacer
from services.radio.safety import Limits, SafetyCore
from services.radio.sip import RobotOdometry
from services.uwb.bodies import DEFAULT_BODY_MAP
from services.uwb.dart import DartParser
from services.uwb.frames import FrameTransform
from services.uwb.hub import HubFix
from services.uwb.tracker import Tracker, TrackerConfig
from sim.physics import ROBOTS, BodyPose
from sim.scenario import Scenario
from sim.world import DeviceLine, SimWorld

CONTROL_PERIOD_S = 0.1  # the controller's fixed-rate floor (it also steps on every box pose)
SAMPLE_PERIOD_S = 0.1  # time series for metrics and figures
DONE_TAIL_S = 1.0  # keep running this long after the path is done
# A body past the workspace's edge ends no run: the controller's geofence decides, and once it
# has stopped the cluster and every body is at rest (below this speed) nothing more will happen.
AT_REST_M_S = 0.01
MAX_WARMUP_S = 10.0  # the sensors must be publishing within this
PATH_DELAY_S = 2.0  # the path is given this long after every pose and force first arrived
# A plate's contact counts as lost while transporting when the truth has it off the box at two
# samples in a row (0.1 s apart): a bounce of a step or two is not a lost contact.
CONTACT_LOST_SAMPLES = 2
COMING_MODES = ("approaching", "engaging")  # the robots on their way to the box: collisions counted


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
    plate_power_w: list[float] = field(default_factory=list)  # both plates' work on the box, per second
    chassis_power_w: list[float] = field(default_factory=list)  # both chassis' (a corner on the box)
    mode: list[str] = field(default_factory=list)


@dataclass
class ExperimentResult:
    scenario: Scenario
    metrics: dict
    series: Series
    wall_s: float

    def summary(self) -> dict:
        return dict(self.metrics)


class _TrackerErrors:
    """One tracker's pose errors against the truth at every pose it gave from the path on, and
    the cost of each `on_fix`."""

    def __init__(self) -> None:
        self.pos_m: dict[str, list[float]] = defaultdict(list)  # "robot" / "box"
        self.heading_rad: dict[str, list[float]] = defaultdict(list)
        self.costs_ns: list[int] = []

    def add(self, est, truth: BodyPose) -> None:
        kind = "box" if est.body == "box" else "robot"
        self.pos_m[kind].append(math.hypot(est.x_m - truth.x_m, est.y_m - truth.y_m))
        self.heading_rad[kind].append(math.remainder(est.theta_rad - truth.theta_rad, math.tau))

    def metrics(self, label: str) -> dict:
        out = {}
        for kind in ("robot", "box"):
            out[f"{label}_{kind}_pos_rms_m"] = round(_rms(self.pos_m[kind]), 4)
            out[f"{label}_{kind}_heading_rms_deg"] = round(math.degrees(_rms(self.heading_rad[kind])), 2)
        out[f"{label}_update_p50_us"] = round(float(np.percentile(self.costs_ns, 50)) / 1e3, 2) if self.costs_ns else None
        return out


def _rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if values else math.nan


def path_length_m(xy) -> float:
    """The length of a polyline of (x, y) samples, metres: a body's travel."""
    a = np.asarray(xy, dtype=float).reshape(-1, 2)
    return float(np.sum(np.hypot(*np.diff(a, axis=0).T))) if len(a) > 1 else 0.0


def lost_contacts(in_contact, transporting, min_samples: int = CONTACT_LOST_SAMPLES) -> int:
    """How many times a contact was lost while transporting: runs of at least ``min_samples``
    samples in which ``transporting`` holds and ``in_contact`` does not, once the plate has
    touched in that stretch of transporting (a plate that has not reached the box yet, at the
    start or after a re-forming, has lost nothing)."""
    count, run, held = 0, 0, False
    for touching, moving in zip(in_contact, transporting):
        if not moving or touching:
            run, held = 0, bool(moving)
        elif held:
            run += 1
            count += run == min_samples
    return count


def count_collisions(before: set[tuple[str, str]], touching: set[tuple[str, str]], counts: dict[str, int]
                     ) -> set[tuple[str, str]]:
    """Adds to ``counts`` ("robot_box", "robot_robot") the collisions among ``touching`` (the
    physics' pairs of parts in contact) that were not in ``before``: a chassis on the box, or
    any part of one robot on the other (a plate is meant to touch the box). Returns them, the
    ``before`` of the next call."""
    colliding = {(a, b) for a, b in touching if a != "box" or b.endswith("chassis")}
    for a, _b in colliding - before:
        counts["robot_box" if a == "box" else "robot_robot"] += 1
    return colliding


def transport_metrics(series: Series, band_m: float = SETTLE_BAND_M) -> dict:
    """What a run cost and how well it held on, from its series: each body's travel, the work
    the plates and, where a corner touches it, the chassis did on the box (energy, J: their
    power summed over the samples; with the floor's friction it adds up to μ·m·g times the
    distance each part of the box slid), the worst
    crosstrack once the box had first come within the settle band (the capture), the plate force
    tracking (desired − measured, both plates) while pushing, and the contacts lost while
    pushing (`lost_contacts`, per plate, from the truth)."""
    e = np.abs(np.asarray(series.crosstrack_true_m, dtype=float))
    inside = np.flatnonzero(e <= band_m)
    pushing = np.asarray([m == "pushing" for m in series.mode], dtype=bool)
    error = (np.asarray(series.force_desired_n, dtype=float) - np.asarray(series.force_measured_n, dtype=float)).reshape(-1, 2)
    true_n = np.asarray(series.force_true_n, dtype=float).reshape(-1, 2)
    return {
        "robot1_travel_m": round(path_length_m(series.robot1_xy), 3),
        "robot2_travel_m": round(path_length_m(series.robot2_xy), 3),
        "box_travel_m": round(path_length_m(series.box_xy), 3),
        "plate_work_j": round(float(np.sum(series.plate_power_w)) * SAMPLE_PERIOD_S, 1),
        "chassis_work_j": round(float(np.sum(series.chassis_power_w)) * SAMPLE_PERIOD_S, 1),
        "max_crosstrack_captured_m": round(float(np.nanmax(e[inside[0]:])), 4) if inside.size else None,
        "force_tracking_rms_pushing_n": round(_rms(error[pushing].ravel().tolist()), 3) if pushing.any() else None,
        "contact_lost": sum(lost_contacts(true_n[:, k] > 0.0, pushing) for k in range(2)),
    }


class _Run:
    """One run's world, the services' cores on its path, and what they keep between steps.

    A method per device (`on_uwb_line`, `on_plate_line`), per service timer (`plate_tick`,
    `control_step`, `radio_schedule`, and `send` for the radio's pacing) and per sample
    (`sample`); `run_experiment` calls them in the order the loop meets them. The timers' next
    times (`next_*`, `radio_due_s`) are read by the loop to step the world straight to them.
    """

    def __init__(self, scenario: Scenario, radio_protocol: str, parse_lines: bool, use_odometry: bool = True,
                 compare_trackers: bool = False, use_contact: bool = False, pose_errors: bool = False,
                 log_world: bool = False) -> None:
        self.scenario = scenario
        self.parse_lines = parse_lines
        params = ControllerParams(law=scenario.controller).replace(dict(scenario.controller_params))
        aria = radio_protocol == "aria"
        self.world_args = {"d_m": params.formation_d_m, "radio_protocol": radio_protocol,
                           "odometry": scenario.odometry if aria else None}
        self.world = (_LoggedWorld if log_world else SimWorld)(scenario, **self.world_args)
        self.sip_readers = {r: RobotOdometry() for r in ROBOTS} if aria else {}  # the radio service's
        self.path = path_from_message(scenario.path)
        self.controller = Controller(params)  # the path comes once the controller has every input
        self.parser = DartParser()
        self.frame = FrameTransform()
        self.tracker = Tracker(DEFAULT_BODY_MAP, TrackerConfig())
        self.use_odometry, self.use_contact = use_odometry, use_contact
        # for the comparison: a tracker on UWB and commands alone, fed the same
        self.shadow = Tracker(DEFAULT_BODY_MAP, TrackerConfig()) if compare_trackers else None
        self.errors = {self.tracker: _TrackerErrors()} if compare_trackers or pose_errors else {}
        if self.shadow is not None:
            self.errors[self.shadow] = _TrackerErrors()
        self.plates = Plates(LineFormat(), FilterConfig())
        self.safety = SafetyCore(ROBOTS, Limits(), period_s=0.1)
        addrs = self.world.radio_addrs
        self.encoders = {r: make_encoder(radio_protocol, r, addrs[r]) for r in ROBOTS}
        self.link_of = {r: ("modem" if radio_protocol == "basicx" else r) for r in ROBOTS}
        for r, enc in self.encoders.items():
            hello = enc.hello()
            if hello:
                self.world.receive_radio(self.link_of[r], hello)
        self.pacers = {link: LinkPacer(scenario.radio_baud) for link in dict.fromkeys(self.link_of.values())}

        self.body_tags = {m.tag for b in DEFAULT_BODY_MAP.bodies for m in b.mounts}
        self.poses: dict[str, PoseInput] = {}
        self.forces: dict[str, ForceInput] = {}
        self.inputs = ControllerInputs()
        self.series = Series()
        self.next_control = 0.0
        self.next_plate_tick = 0.0
        self.next_sample = 0.0
        self.radio_due_s = self.safety.next_deadline()  # changes only when the core sends or is commanded
        self.inputs_since: float | None = None  # when every pose and force had first arrived
        self.t_path: float | None = None  # when the path was given: the run's time origin
        self.last_out: ControllerOutputs | None = None
        self.done_at: float | None = None
        self.left_workspace = False
        self.outside_max_m = 0.0  # the farthest a body's centre came past the workspace's edge
        self.geofence_at: float | None = None
        self.at_rest = False
        self.pushing_since: float | None = None
        self.stopped_after_push_s = 0.0
        self.reforming_s = 0.0  # approaching again after the push began: the formation broke
        self.formation_breaks = 0
        self.circle_turned_rad = 0.0  # circle: angle travelled around the centre
        self.circle_last_rad: float | None = None
        self.collisions = {"robot_box": 0, "robot_robot": 0}  # while coming to the box (COMING_MODES)
        self.touching: set[tuple[str, str]] = set()

    # --- the loop's clock ---------------------------------------------------------------------

    def running(self) -> bool:
        """Until the scenario's duration from the path on (the path must come first)."""
        return self.t_path is None or self.world.time_s < self.t_path + self.scenario.duration_s - 1e-9

    def next_due_s(self) -> float:
        """The next time the loop acts on (a control, plate, radio or sample time, the end):
        lines falling due before it stop the world's advance by themselves."""
        due = min(self.next_plate_tick, self.next_control, self.radio_due_s)  # once per step: no list built
        for pacer in self.pacers.values():
            due = min(due, pacer.next_send_s())
        if self.t_path is None:
            return min(due, MAX_WARMUP_S)
        due = min(due, self.next_sample, self.t_path + self.scenario.duration_s)
        return due if self.done_at is None else min(due, self.t_path + self.done_at + DONE_TAIL_S)

    def finished(self, now: float) -> bool:
        """A second after an open path's end, or once the geofence has stopped the cluster and
        nothing moves any more."""
        if self.done_at is not None and now - self.t_path >= self.done_at + DONE_TAIL_S:
            return True
        return self.at_rest

    # --- the devices --------------------------------------------------------------------------

    def on_uwb_line(self, line: DeviceLine, now: float) -> bool:
        """As the uwb service: hub line → fix → global frame → tracker → body pose. True when
        it gave a pose of the box (the controller steps on those)."""
        if self.parse_lines or line.fix is None:
            fix = self.parser.parse(line.data.rstrip(b"\r\n"))
            if not isinstance(fix, HubFix):
                return False
            tag, hx, hy = fix.tag, fix.x, fix.y
        else:  # the same numbers without the text round trip (see DeviceLine)
            tag, hx, hy = line.fix_as_sent()
        if tag not in self.body_tags:
            return False  # the reference tags' tracks feed no pose: nothing downstream needs them
        gx, gy, _gz = self.frame.apply(hx, hy, 0.0)
        if self.errors:
            b = self._measured_fix(tag, gx, gy, now)
        else:
            fix = self.tracker.begin_fix(tag, gx, gy, now)
            fix.update_track()  # the tag's own state (the service's `finish`) feeds nothing here
            b = fix.body
        if b is None:
            return False
        self.poses[b.body] = PoseInput(b.x_m, b.y_m, b.theta_rad, now, b.vx_m_s, b.vy_m_s, b.omega_rad_s, b.stale,
                                       position_cov(b.cov))
        return b.body == "box"

    def _measured_fix(self, tag: str, gx: float, gy: float, now: float):
        """The fix into the trackers (both when comparing, each timed), their poses held against
        the truth from the path on; the controller's tracker's is returned."""
        out = None
        pairs = list(self.errors.items())
        if len(pairs[0][1].costs_ns) % 2:  # each goes first every other fix: the second one finds warm caches
            pairs.reverse()
        for tracker, errors in pairs:
            t0 = time.perf_counter_ns()
            b = tracker.on_fix(tag, gx, gy, now).body
            errors.costs_ns.append(time.perf_counter_ns() - t0)
            if b is not None and self.t_path is not None:
                errors.add(b, self.world.truth(b.body))
            if tracker is self.tracker:
                out = b
        return out

    def on_sips(self, now: float) -> None:
        """As the radio service: the SIPs that reached its end of the links, decoded and
        unwrapped into odometry samples, into the trackers that take them."""
        for robot, data in self.world.take_radio_out():
            for _sip, sample in self.sip_readers[robot].feed(data, now):
                if self.use_odometry:
                    self.tracker.on_odometry(robot, sample.x_m, sample.y_m, sample.theta_rad, sample.segment, now)

    def on_plate_line(self, line: DeviceLine, now: float) -> None:
        """As the force service: a modem line → a plate's filtered force."""
        result = self.plates.on_line(line.data.rstrip(b"\r\n"), now, now)
        if result.force is not None:
            self.forces[result.force.robot] = ForceInput(result.force.force_n, now, result.force.stale)
            if self.use_contact:
                self.tracker.on_force(result.force.robot, result.force.force_n, now, result.force.stale)

    def plate_tick(self, now: float) -> None:
        """The force service's staleness tick."""
        self.next_plate_tick = now + PLATE_TICK_S
        for stale in self.plates.on_tick(now, now):
            self.forces[stale.robot] = ForceInput(stale.force_n, now, True)
            if self.use_contact:
                self.tracker.on_force(stale.robot, stale.force_n, now, stale=True)

    # --- the controller -----------------------------------------------------------------------

    def control_step(self, now: float) -> None:
        """The controller service's step (on every box pose, and every CONTROL_PERIOD_S): the
        latest inputs, the path once they have settled, the commands to the tracker's motion
        model and to the radio's safety core."""
        self.next_control = now + CONTROL_PERIOD_S
        inputs, poses, forces = self.inputs, self.poses, self.forces
        inputs.box, inputs.robot1, inputs.robot2 = poses.get("box"), poses.get("robot1"), poses.get("robot2")
        inputs.force1, inputs.force2 = forces.get("robot1"), forces.get("robot2")
        if self.t_path is None and len(poses) == 3 and len(forces) == 2:
            self._give_path_once_settled(now)
        out = self.controller.step(now, inputs)
        self._note_mode(out, now)
        for robot, cmd in (("robot1", out.robot1), ("robot2", out.robot2)):
            self.tracker.on_command(robot, cmd.v_m_s, cmd.omega_rad_s, COMMAND_TTL_S, now)
            if self.shadow is not None:
                self.shadow.on_command(robot, cmd.v_m_s, cmd.omega_rad_s, COMMAND_TTL_S, now)
            decision = self.safety.command(robot, cmd.v_m_s, cmd.omega_rad_s, COMMAND_TTL_S, now)
            if decision is not None:
                self.send(decision)
        self.radio_due_s = self.safety.next_deadline()

    def _give_path_once_settled(self, now: float) -> None:
        # as `lab up --sim` does: the path is put PATH_DELAY_S after uwb and force started
        # publishing, so the filters have settled on the standing robots
        if self.inputs_since is None:
            self.inputs_since = now
        elif now >= self.inputs_since + PATH_DELAY_S:
            self.controller.set_path(self.path)
            self.t_path = now
            self.next_sample = now

    def _note_mode(self, out: ControllerOutputs, now: float) -> None:
        """Formation breaks (pushing → approaching), when the push began and when the path
        was done, all from the path on."""
        last = self.last_out
        self.last_out = out
        if self.t_path is None:
            return
        if last is not None and last.mode == "pushing" and out.mode == "approaching":
            self.formation_breaks += 1
        if out.mode == "pushing" and self.pushing_since is None:
            self.pushing_since = now - self.t_path
        if out.mode == "done" and self.done_at is None:
            self.done_at = now - self.t_path

    # --- the radio ----------------------------------------------------------------------------

    def radio_schedule(self, now: float) -> None:
        """The radio service's scheduler: keep-alives and TTL stops."""
        for decision in self.safety.due(now):
            self.send(decision)
        self.radio_due_s = self.safety.next_deadline()

    def send(self, decision=None) -> None:
        """As the radio service: offer the decided frame to its link's pacer, write what fits."""
        if decision is not None:
            self.pacers[self.link_of[decision.robot]].offer(decision)
        now = self.world.time_s
        for link, pacer in self.pacers.items():
            d = pacer.take(now)
            if d is not None:
                frame_out = self.encoders[d.robot].encode(d.v_m_s, d.omega_rad_s, d.kind, keepalive=d.keepalive)
                pacer.sent(now, len(frame_out.data))
                self.world.receive_radio(link, frame_out.data)

    # --- the metrics' samples -----------------------------------------------------------------

    def sample(self, now: float) -> None:
        """Every SAMPLE_PERIOD_S from the path on: the truth and what the controller saw."""
        self.next_sample = now + SAMPLE_PERIOD_S
        world = self.world
        box = world.truth("box")
        r1, r2 = world.truth("robot1"), world.truth("robot2")
        self._watch_workspace((box, r1, r2), now)
        last_out = self.last_out
        s = self.series
        s.t.append(now - self.t_path)
        s.crosstrack_true_m.append(distance_to_path(self.path, box.x_m, box.y_m))
        meas = last_out.crosstrack_m if last_out is not None and last_out.crosstrack_m is not None else math.nan
        s.crosstrack_measured_m.append(meas)
        s.box_xy.append((box.x_m, box.y_m))
        s.robot1_xy.append((r1.x_m, r1.y_m))
        s.robot2_xy.append((r2.x_m, r2.y_m))
        fd = last_out.force_desired_n if last_out is not None else (0.0, 0.0)
        fm = last_out.force_measured_n if last_out is not None else (0.0, 0.0)
        s.force_desired_n.append((float(fd[0]), float(fd[1])))
        s.force_measured_n.append((float(fm[0]), float(fm[1])))
        c1, c2 = world.contact("robot1"), world.contact("robot2")
        s.force_true_n.append((c1.force_n, c2.force_n))
        s.plate_power_w.append(c1.power_w + c2.power_w)
        s.chassis_power_w.append(c1.chassis_power_w + c2.chassis_power_w)
        mode = last_out.mode if last_out is not None else "idle"
        s.mode.append(mode)
        if mode in COMING_MODES:
            self._count_collisions()
        elif self.touching:
            self.touching = set()
        if self.pushing_since is not None and mode == "stopped":
            self.stopped_after_push_s += SAMPLE_PERIOD_S
        if self.pushing_since is not None and mode == "approaching":
            self.reforming_s += SAMPLE_PERIOD_S
        if isinstance(self.path, Circle):
            self._unwrap_circle(box)

    def _count_collisions(self) -> None:
        """Collisions begun since the last sample, only while the robots come to the box: the
        look at every contact costs about as much as a physics step."""
        self.touching = count_collisions(self.touching, self.world.touching(), self.collisions)

    def _watch_workspace(self, bodies: tuple[BodyPose, ...], now: float) -> None:
        """How far past the workspace's edge any body came, when the geofence stopped the
        cluster, and whether everything is at rest since."""
        overrun = max(self.scenario.physics.workspace.overrun_m(b.x_m, b.y_m) for b in bodies)
        self.outside_max_m = max(self.outside_max_m, overrun)
        self.left_workspace = self.left_workspace or overrun > 0.0
        if self.geofence_at is None and self.controller.geofence_reason is not None:
            self.geofence_at = now - self.t_path
        self.at_rest = self.geofence_at is not None and all(
            math.hypot(b.vx_m_s, b.vy_m_s) < AT_REST_M_S for b in bodies)

    def _unwrap_circle(self, box: BodyPose) -> None:
        a = math.atan2(box.y_m - self.path.cy, box.x_m - self.path.cx)
        if self.circle_last_rad is not None:
            self.circle_turned_rad += math.remainder(a - self.circle_last_rad, math.tau)
        self.circle_last_rad = a

    # --- the result ---------------------------------------------------------------------------

    def metrics(self, wall: float, cpu: float) -> dict:
        """`analysis.metrics.run_metrics` of the series, and the run's own counts and times."""
        series, world, scenario, last_out = self.series, self.world, self.scenario, self.last_out
        metrics = run_metrics(
            np.asarray(series.t),
            np.asarray(series.crosstrack_true_m),
            crosstrack_measured_m=np.asarray(series.crosstrack_measured_m),
            force_desired_n=np.asarray(series.force_desired_n),
            force_measured_n=np.asarray(series.force_measured_n),
        )
        laps = abs(self.circle_turned_rad) / math.tau if isinstance(self.path, Circle) else None
        # a body briefly past the edge (inside the geofence's margin) spoils no run; the geofence
        # stops it for good, so a tripped run never reaches the end of its path or its lap
        if isinstance(self.path, Circle):
            completed = laps is not None and laps >= 1.0
        else:
            completed = self.done_at is not None
        metrics.update(
            scenario=scenario.name,
            controller=scenario.controller,
            seed=scenario.seed,
            completed=bool(completed),
            duration_s=round(world.time_s - (self.t_path or 0.0), 3),  # from the path on
            done_at_s=None if self.done_at is None else round(self.done_at, 3),
            laps=None if laps is None else round(laps, 3),
            left_workspace=self.left_workspace,
            outside_workspace_max_m=round(self.outside_max_m, 3),
            geofence_stop_s=None if self.geofence_at is None else round(self.geofence_at, 3),
            pushing_from_s=None if self.pushing_since is None else round(self.pushing_since, 3),
            stopped_after_push_s=round(self.stopped_after_push_s, 3),
            formation_breaks=self.formation_breaks,
            reforming_s=round(self.reforming_s, 3),
            max_force_true_n=round(float(np.max(series.force_true_n)), 2) if series.force_true_n else None,
            final_mode=last_out.mode if last_out is not None else None,
            final_reason=last_out.reason if last_out is not None else None,
            wall_s=round(wall, 3),
            realtime_factor=round(world.time_s / wall, 1) if wall > 0 else None,
            # simulated seconds per second of this process's CPU time: one core, whatever else
            # the machine is doing (the wall-clock figure above suffers from a shared machine)
            realtime_factor_cpu=round(world.time_s / cpu, 1) if cpu > 0 else None,
            tracker_gated=int(self.tracker.counts.get("gated", 0)),
            radio_rejected=world.radio_rejected,
            collisions_robot_box=self.collisions["robot_box"],
            collisions_robot_robot=self.collisions["robot_robot"],
        )
        metrics.update(transport_metrics(series))
        if self.shadow is not None:
            metrics.update(self._comparison())
        elif self.errors:
            errors = self.errors[self.tracker].metrics("estimate")
            metrics.update({k: v for k, v in errors.items() if not k.endswith("_us")})
        return metrics

    def _comparison(self) -> dict:
        """Both trackers' pose errors and update costs, and the controller's cost over the other's."""
        fused, alone = self.tracker, self.shadow
        out = {**self.errors[fused].metrics("fused"), **self.errors[alone].metrics("uwb_alone")}
        a, b = out["fused_update_p50_us"], out["uwb_alone_update_p50_us"]
        out["fused_update_ratio"] = round(a / b, 3) if a and b else None
        out["odometry_samples"] = int(fused.counts.get("odometry", 0))
        out["contact_applied"] = int(fused.counts.get("contact_applied", 0))
        return out


class _LoggedWorld(SimWorld):
    """A run's world that keeps every input it is given, in order, for `_world_alone_cpu_s`."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.inputs: list[tuple] = []

    def advance(self, duration_s: float, *, until_due: bool = False) -> list[DeviceLine]:
        self.inputs.append(("advance", duration_s, until_due))
        return super().advance(duration_s, until_due=until_due)

    def receive_radio(self, link: str, data: bytes) -> None:
        self.inputs.append(("receive_radio", link, data))
        super().receive_radio(link, data)

    def take_radio_out(self) -> list[tuple[str, bytes]]:
        self.inputs.append(("take_radio_out",))
        return super().take_radio_out()


def _world_alone_cpu_s(run: _Run) -> float:
    """The CPU seconds of the run's world alone: a fresh world given the run's inputs again, with
    none of the services (it is seeded, so it does the same steps, contacts and radio frames)."""
    assert isinstance(run.world, _LoggedWorld)
    world = SimWorld(run.scenario, **run.world_args)
    cpu0 = time.process_time()
    for name, *args in run.world.inputs:
        if name == "advance":
            world.advance(args[0], until_due=args[1])
        else:
            getattr(world, name)(*args)
    cpu = time.process_time() - cpu0
    if world.truth("box") != run.world.truth("box"):
        raise RuntimeError("the world's replay did not end where its run did")
    return cpu


def run_experiment(scenario: Scenario, *, radio_protocol: str = "basicx", keep_series: bool = True,
                   parse_lines: bool = False, use_odometry: bool = True, use_contact: bool = False,
                   compare_trackers: bool = False, pose_errors: bool = False, world_alone: bool = False) -> ExperimentResult:
    """One closed-loop run; see the module docstring for the chain. ``parse_lines`` sends every
    hub line through its text and the Dart parser (the same numbers arrive either way; the
    test suite checks that). On ARIA links the robots send their odometry back and the
    controller's tracker fuses it unless ``use_odometry`` is False; ``use_contact`` ties the
    box to the robots while both plates feel force (off by default: the recorded BasicX runs
    stay as they were); ``compare_trackers`` runs a UWB-alone tracker beside it (see the
    module docstring); ``pose_errors`` holds the controller's tracker alone against the truth
    (``estimate_*``); ``world_alone`` runs the run's world again by itself after it, and the
    metrics gain its real-time factor (``world_alone_realtime_factor_cpu``): the baseline the
    services' cost shows against."""
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    run = _Run(scenario, radio_protocol, parse_lines, use_odometry, compare_trackers, use_contact, pose_errors,
               log_world=world_alone)
    world = run.world
    dt = scenario.physics.dt_s
    while run.running():
        if run.t_path is None and world.time_s > MAX_WARMUP_S:
            raise RuntimeError(f"no poses and forces after {MAX_WARMUP_S:g} s of simulated time: the sensors are not coming up")
        # Step to the next thing this loop would act on (a line falling due, a control, plate,
        # radio or sample time, the end): the same steps as looking after every one, without
        # the look. The deadlines are those of the checks below.
        lines = world.advance(max(run.next_due_s() - world.time_s, dt), until_due=True)
        now = world.time_s
        if run.sip_readers:
            run.on_sips(now)
        box_updated = False
        for line in lines:
            if line.device == "uwb":
                box_updated = run.on_uwb_line(line, now) or box_updated
            else:
                run.on_plate_line(line, now)
        if now >= run.next_plate_tick - 1e-9:
            run.plate_tick(now)
        if box_updated or now >= run.next_control - 1e-9:
            run.control_step(now)
        if now >= run.radio_due_s:
            run.radio_schedule(now)
        run.send()  # a paced frame whose wire came free
        if run.t_path is not None and now >= run.next_sample - 1e-9:
            run.sample(now)
        if run.finished(now):
            break

    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    metrics = run.metrics(wall, cpu)
    if world_alone:
        metrics["world_alone_realtime_factor_cpu"] = round(world.time_s / _world_alone_cpu_s(run), 1)
    return ExperimentResult(scenario, metrics, run.series if keep_series else Series(), wall)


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
