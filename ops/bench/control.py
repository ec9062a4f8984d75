"""Controller benchmark: the cost of one full controller tick, and the closed loop on the
simulator's physics, the thesis law against the best law in the same run.

Tick cost: `Controller.step` (mode machine, staleness checks, kinematics, path tracker, line law,
allocation, force PI, position loop) timed one call at a time on a recorded stream of inputs —
the first closed-loop run's own inputs, so every branch a pushing tick takes is exercised. The
baseline is the same tick's inverse-Jacobian work done the textbook way, building the 6×6
matrices with numpy and inverting J numerically (`np.linalg.inv`), which is what a direct
transcription of Fig. 2.3 would cost.

Closed loop (ideal sensing: truth poses at 12 Hz, plate forces averaged over 500 ms and
delivered every 500 ms as the Arduino does): experiment 1 (line y = −5, box 2.5 m to its right)
and experiment 2 (the 2.5 m circle, clockwise), each for both laws, with `analysis.metrics`. The
experiment runner measures the full system with sensor models; these are the controller's own
figures. Nothing here touches the bus.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from analysis.metrics import run_metrics
from services.controller.controller import Controller, ControllerInputs, ControllerOutputs, ForceInput, PoseInput
from services.controller.kinematics import ClusterVars, RobotPair, forward_jacobian, forward_position, inverse_velocity
from services.controller.params import ControllerParams
from services.controller.paths import Circle, Polyline, circle, distance_to_path, polyline
from sim.physics import BodyPose, LabPhysics, PhysicsParams, formation_poses

CONTROL_HZ = 12.0  # a box pose per UWB cycle
PLATE_PERIOD_S = 0.5  # the force plates' output period
EXPERIMENT_1 = (polyline([[-6.0, -5.0], [6.5, -5.0]]), BodyPose(-5.0, -7.5, 0.0))
EXPERIMENT_2 = (circle([0.0, 0.0], 2.5, True), BodyPose(0.0, 2.5, 0.0))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ticks", type=int, default=None, help="ticks timed per law (default 20000, --long 200000)")
    p.add_argument("--seconds", type=float, default=None, help="simulated seconds per closed-loop run (default 60, --long 200)")


def closed_loop(
    law: str,
    path: Polyline | Circle,
    box: BodyPose,
    seconds: float,
    params: ControllerParams | None = None,
    robots: dict[str, BodyPose] | None = None,
) -> tuple[np.ndarray, np.ndarray, list[ControllerOutputs], list[tuple[float, ControllerInputs]]]:
    """Run the controller on `sim.physics` with ideal sensing (robots square behind the box
    unless ``robots`` places them); returns the times, the true crosstrack, the controller's
    outputs and the (now, inputs) it was given."""
    phys_params = PhysicsParams()
    robots = robots or formation_poses(box, 1.0, phys_params)
    phys = LabPhysics(phys_params, box, robots["robot1"], robots["robot2"])
    ctl = Controller((params or ControllerParams()).replace({"law": law}), path)
    substeps = round(1.0 / CONTROL_HZ / phys_params.dt_s)
    forces = [ForceInput(0.0, 0.0), ForceInput(0.0, 0.0)]
    acc, n, t_plate = [0.0, 0.0], 0, 0.0
    times, crosstrack, outs, fed = [], [], [], []
    for _ in range(int(seconds * CONTROL_HZ)):
        now = phys.time_s
        poses = phys.poses()
        pose = {k: PoseInput(b.x_m, b.y_m, b.theta_rad, now, b.vx_m_s, b.vy_m_s, b.omega_rad_s) for k, b in poses.items()}
        inputs = ControllerInputs(pose["box"], pose["robot1"], pose["robot2"], forces[0], forces[1])
        out = ctl.step(now, inputs)
        fed.append((now, inputs))
        phys.command("robot1", out.robot1.v_m_s, out.robot1.omega_rad_s)
        phys.command("robot2", out.robot2.v_m_s, out.robot2.omega_rad_s)
        for _ in range(substeps):
            phys.step()
            acc = [acc[0] + phys.plate_force_n("robot1"), acc[1] + phys.plate_force_n("robot2")]
            n += 1
            if phys.time_s - t_plate >= PLATE_PERIOD_S:  # one plate line: the mean since the last
                t_plate = phys.time_s
                forces = [ForceInput(acc[i] / n, phys.time_s) for i in (0, 1)]
                acc, n = [0.0, 0.0], 0
        b = poses["box"]
        times.append(now)
        crosstrack.append(distance_to_path(path, b.x_m, b.y_m))
        outs.append(out)
        if out.mode == "done":
            break
    return np.array(times), np.array(crosstrack), outs, fed


def _percentiles_us(samples_ns: list[int]) -> tuple[float, float]:
    a = np.array(samples_ns, dtype=float) / 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def time_ticks(law: str, stream: list[tuple[float, ControllerInputs]], ticks: int, path) -> tuple[list[int], list[int]]:
    """Wall-clock and thread-CPU nanoseconds of each tick (the CPU figure leaves out the time the
    process was not running, which on a loaded 2-core machine dominates the wall-clock p99)."""
    ctl = Controller(ControllerParams(law=law), path)
    wall, cpu = time.perf_counter_ns, time.thread_time_ns
    walls, cpus = [], []
    n = len(stream)
    for k in range(ticks):
        now, inputs = stream[k % n]
        if k and k % n == 0:  # the stream starts over: so does the controller (its clock would go back)
            ctl = Controller(ControllerParams(law=law), path)
        c0, t0 = cpu(), wall()
        ctl.step(now, inputs)
        t1, c1 = wall(), cpu()
        walls.append(t1 - t0)
        cpus.append(c1 - c0)
    return walls, cpus


def time_numpy_jacobian(stream: list[tuple[float, ControllerInputs]], ticks: int) -> list[int]:
    """The baseline: J from the robots (numpy), J⁻¹ by np.linalg.inv, Ṙ = J⁻¹·Ċ."""
    clock = time.perf_counter_ns
    samples = []
    cdot = np.array([0.2, 0.0, 0.05, 0.0, 0.0, 0.0])
    n = len(stream)
    for k in range(ticks):
        _, inputs = stream[k % n]
        r1, r2 = inputs.robot1, inputs.robot2
        t0 = clock()
        robots = RobotPair(r1.x_m, r1.y_m, r1.theta_rad, r2.x_m, r2.y_m, r2.theta_rad)
        forward_position(robots)
        np.linalg.inv(forward_jacobian(robots)) @ cdot
        samples.append(clock() - t0)
    return samples


def time_closed_form_jacobian(stream: list[tuple[float, ControllerInputs]], ticks: int) -> list[int]:
    """The same work as the baseline as the controller does it: closed-form Ṙ = J⁻¹(C)·Ċ on floats."""
    clock = time.perf_counter_ns
    samples = []
    cdot = ClusterVars(0.2, 0.0, 0.05, 0.0, 0.0, 0.0)
    n = len(stream)
    for k in range(ticks):
        _, inputs = stream[k % n]
        r1, r2 = inputs.robot1, inputs.robot2
        t0 = clock()
        cluster = forward_position(RobotPair(r1.x_m, r1.y_m, r1.theta_rad, r2.x_m, r2.y_m, r2.theta_rad))
        inverse_velocity(cluster, cdot)
        samples.append(clock() - t0)
    return samples


def run(args: argparse.Namespace) -> dict:
    ticks = args.ticks or (200_000 if args.long else 20_000)
    seconds = args.seconds or (200.0 if args.long else 60.0)
    started = time.perf_counter()
    result: dict = {}
    streams = {}
    for name, (path, box) in (("line", EXPERIMENT_1), ("circle", EXPERIMENT_2)):
        for law in ("thesis", "best", "hybrid"):
            t, e, outs, fed = closed_loop(law, path, box, seconds)
            m = run_metrics(t, e)
            pushing = sum(o.mode == "pushing" for o in outs) / max(len(outs), 1)
            result[f"{name}_{law}_settle_s"] = m["settle_time_s"]
            result[f"{name}_{law}_rms_m"] = m["rms_crosstrack_m"]
            result[f"{name}_{law}_rms_settled_m"] = m["rms_crosstrack_settled_m"]
            result[f"{name}_{law}_pushing_fraction"] = round(pushing, 3)
            if law == "best":
                streams[name] = (path, [(now, inp) for (now, inp), o in zip(fed, outs) if o.mode == "pushing"])
    path, stream = streams["circle"]
    best, best_cpu = time_ticks("best", stream, ticks, path)
    thesis, thesis_cpu = time_ticks("thesis", stream, ticks, path)
    baseline = time_numpy_jacobian(stream, ticks)
    result["tick_p50_us"], result["tick_p99_us"] = (round(x, 1) for x in _percentiles_us(best))
    result["tick_cpu_p50_us"], result["tick_cpu_p99_us"] = (round(x, 1) for x in _percentiles_us(best_cpu))
    result["thesis_tick_p50_us"], result["thesis_tick_p99_us"] = (round(x, 1) for x in _percentiles_us(thesis))
    result["thesis_tick_cpu_p99_us"] = round(_percentiles_us(thesis_cpu)[1], 1)
    result["numpy_inverse_jacobian_p50_us"], result["numpy_inverse_jacobian_p99_us"] = (
        round(x, 1) for x in _percentiles_us(baseline))
    result["closed_form_inverse_jacobian_p50_us"] = round(_percentiles_us(time_closed_form_jacobian(stream, ticks))[0], 2)
    result["ticks_timed"] = ticks
    result["closed_loop_sim_s"] = seconds
    result["circle_rms_best_over_thesis"] = round(result["circle_best_rms_m"] / result["circle_thesis_rms_m"], 3)
    result["targets_met"] = bool(
        result["tick_p50_us"] <= 200.0
        and result["tick_p99_us"] <= 1000.0
        and result["line_best_settle_s"] is not None and result["line_best_settle_s"] <= 40.0
        and result["circle_best_rms_m"] <= 0.25
    )
    result["load_avg_1m"] = round(os.getloadavg()[0], 2)  # other work on the machine shows in the wall p99
    result["wall_s"] = round(time.perf_counter() - started, 1)
    return result
