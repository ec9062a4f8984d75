"""`lab up --sim`: a live experiment. The whole lab on this machine against the simulator, end to
end through the bus — router, sim, uwb, force, controller, radio, recorder as separate
processes, the devices on loopback TCP — then the experiment: the controller is given
the scenario's law and parameters at start, the path is put on `lab/control/path`, and the run
is watched from ground truth (`lab/sim/truth/*`) and the controller's status until the path is
done, the duration is up, or Ctrl-C. It prints progress once a second, then one JSON line of
metrics (the same `analysis.metrics.run_metrics` as `lab experiment`, computed from the truth on the
bus), writes the thesis figures, and stops everything. `--forever` keeps the lab running after
the run until Ctrl-C.

Nothing here touches a device or the physics: it only starts processes, puts two messages and
listens, so what it measures is what the services did.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from ops import CommandError
from ops.launcher import Stack, _stop_on_signals, free_port, wait_for_port
from ops.registry import LAB_UP
from ops.scenario_flags import build_scenario, check_scenario
from schemas.messages import ControlStatus, Force, Pose2D
from schemas.messages import Path as PathMessage
from services.bus import Node
from services.bus.settings import env_path
from services.controller.paths import distance_to_path

DEVICES = ("uwb", "force", "radio")
LIVE_ORDER = ("sim", *LAB_UP)  # the simulated devices first, then the lab as `lab up` starts it
SAMPLE_PERIOD_S = 0.1
DONE_TAIL_S = 1.0
STARTUP_S = 40.0  # every service alive within this
NEEDED = ("sim", "uwb", "force", "controller", "radio")  # what pushes the box: --only cannot leave them out


def live_services(args: argparse.Namespace) -> list[str]:
    """The services a simulated lab starts, in LIVE_ORDER: all, or ``--only``'s with what the run
    cannot go without."""
    if not getattr(args, "only", None):
        return list(LIVE_ORDER)
    wanted = {n.strip() for n in args.only.split(",") if n.strip()}
    unknown = sorted(wanted - set(LIVE_ORDER))
    if unknown:
        raise CommandError(f"--only: no service {', '.join(unknown)}; known: {', '.join(LIVE_ORDER)}")
    return [n for n in LIVE_ORDER if n in wanted or n in NEEDED]


def service_envs(scenario, args: argparse.Namespace, ports: dict[str, int], state_dir: str) -> dict[str, dict[str, str]]:
    """Each service's variables for a simulated lab (devices as socket:// URLs)."""
    from services.controller.params import ControllerParams

    params = ControllerParams(law=scenario.controller).replace(dict(scenario.controller_params))
    protocol = radio_protocol(args)
    sim_env = {
        "SIM_SCENARIO": args.scenario,
        "SIM_SEED": str(scenario.seed),
        "SIM_UWB_PORT": str(ports["uwb"]),
        "SIM_FORCE_PORT": str(ports["force"]),
        "SIM_RADIO_PORT": str(ports["radio"]),
        **({"SIM_RADIO2_PORT": str(ports["radio2"])} if "radio2" in ports else {}),
        "SIM_D_M": str(params.formation_d_m),
        "SIM_RADIO_PROTOCOL": protocol,
    }
    for flag, var in (("noise", "SIM_NOISE"), ("outliers", "SIM_OUTLIERS"), ("mass", "SIM_MASS"), ("friction", "SIM_FRICTION"),
                      ("start", "SIM_START")):
        value = getattr(args, flag, None)
        if value is not None:
            sim_env[var] = str(value)
    return {
        "sim": sim_env,
        "uwb": {"UWB_SERIAL_URL": f"socket://127.0.0.1:{ports['uwb']}",
                **({"UWB_CONTACT": "on"} if getattr(args, "contact", False) else {})},
        "force": {"FORCE_SERIAL_URL": f"socket://127.0.0.1:{ports['force']}",
                  "FORCE_STATE_FILE": os.path.join(state_dir, "force-tare.json")},
        "controller": {"CONTROL_PARAMS": json.dumps({"law": scenario.controller, **scenario.controller_params})},
        # a simulated run starts from clean state: no tare, no e-stop latched by an earlier run
        "radio": {**radio_links(protocol, ports), "RADIO_PROTOCOL": protocol,
                  "RADIO_STATE_FILE": os.path.join(state_dir, "radio-estop.json")},
        "recorder": {"RECORDER_AUTOSTART": recording_name(scenario)},
    }


def radio_protocol(args: argparse.Namespace) -> str:
    return getattr(args, "radio_protocol", None) or "basicx"


def device_ports(protocol: str) -> dict[str, int]:
    """A free port per simulated device; on ARIA links robot 2 has a radio port of its own."""
    return {k: free_port() for k in (*DEVICES, *(("radio2",) if protocol == "aria" else ()))}


def radio_links(protocol: str, ports: dict[str, int]) -> dict[str, str]:
    """The radio's link variables: the shared modem (basicx) or one link per Pioneer (aria)."""
    from services.radio.service import url_variable

    if protocol == "basicx":
        return {"RADIO_SERIAL_URL": f"socket://127.0.0.1:{ports['radio']}"}
    return {url_variable("robot1"): f"socket://127.0.0.1:{ports['radio']}",
            url_variable("robot2"): f"socket://127.0.0.1:{ports['radio2']}"}


def recordings_dir(env: Mapping[str, str]) -> Path:
    """Where the recorder child writes: it inherits this environment and reads the variable
    with the same reader and default."""
    return env_path(env, "RECORDINGS_DIR", Path("recordings"))


def recording_name(scenario) -> str:
    """The recorder session of a live run: sim-NAME-LAW-seedN-YYYYmmdd-HHMMSS."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", scenario.name)[:24]
    return f"sim-{name}-{scenario.controller}-seed{scenario.seed}-{time.strftime('%Y%m%d-%H%M%S')}"


class LiveWatch:
    """What the run looks like from the bus: the latest truth and controller status, sampled."""

    def __init__(self, path) -> None:
        self.path = path
        self.truth: dict[str, Pose2D] = {}
        self.status: ControlStatus | None = None
        self.lock = threading.Lock()
        self.t: list[float] = []
        self.e_true: list[float] = []
        self.e_meas: list[float] = []
        self.tracks: dict[str, list[tuple[float, float]]] = {b: [] for b in ("box", "robot1", "robot2")}
        self.f_des: list[tuple[float, float]] = []
        self.f_meas: list[tuple[float, float]] = []
        self.modes: list[str] = []
        self.done_at: float | None = None

    def on_truth(self, msg: Pose2D, _key: str) -> None:
        with self.lock:
            self.truth[msg.body] = msg

    def on_status(self, msg: ControlStatus, _key: str) -> None:
        with self.lock:
            self.status = msg

    def ready(self) -> bool:
        with self.lock:
            return all(b in self.truth for b in ("box", "robot1", "robot2"))

    def sample(self, t: float) -> dict | None:
        with self.lock:
            truth, status = dict(self.truth), self.status
        if not all(b in truth for b in ("box", "robot1", "robot2")):
            return None
        box = truth["box"]
        e = distance_to_path(self.path, box.x_m, box.y_m)
        self.t.append(t)
        self.e_true.append(e)
        self.e_meas.append(status.crosstrack_m if status is not None and status.crosstrack_m is not None else math.nan)
        for b in self.tracks:
            self.tracks[b].append((truth[b].x_m, truth[b].y_m))
        fd = status.force_desired_n if status is not None else [0.0, 0.0]
        fm = status.force_measured_n if status is not None else [0.0, 0.0]
        self.f_des.append((float(fd[0]), float(fd[1])))
        self.f_meas.append((float(fm[0]), float(fm[1])))
        mode = status.mode if status is not None else "idle"
        self.modes.append(mode)
        if mode == "done" and self.done_at is None:
            self.done_at = t
        return {"t": t, "mode": mode, "crosstrack_m": e, "box": box,
                "reason": status.reason if status is not None else ""}


def run_live(args: argparse.Namespace) -> int:
    """The body of `lab up --sim`: exit 0 when the run completed, 3 when it did not (the box
    never reached the end of the path / a lap), 1 when the lab failed."""
    metrics, status = live_metrics(args)
    if metrics is not None:
        print(json.dumps(metrics), flush=True)
    return status


def live_metrics(args: argparse.Namespace, out=None) -> tuple[dict | None, int]:
    """Start the simulated lab, run the scenario through the bus, stop; (metrics, status).
    ``out`` receives the children's log lines (default stdout)."""
    from analysis import figures
    from sim.experiment import path_samples

    scenario = build_scenario(args)
    check_scenario(scenario)
    # not the devices' usual 5117-5119: anything else on this machine that dials those (another
    # lab, a test) would join our simulated modems, and a second radio's stop frames would halt
    # our robots. The ports are printed.
    ports = device_ports(radio_protocol(args))
    names = live_services(args)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        _stop_on_signals(stop)
    stack = Stack(port=args.port, prefix=args.prefix, **({"out": out} if out is not None else {}))
    status = 0
    metrics: dict | None = None
    with tempfile.TemporaryDirectory(prefix="clusterbus-sim-") as state_dir:
        envs = service_envs(scenario, args, ports, state_dir)
        try:
            stack.start_router()
            for name in names:
                child = stack.start(name, env=envs.get(name, {}))
                if name == "sim":  # the devices listen before the services dial them: no refusals logged
                    for port in ports.values():
                        wait_for_port(port, STARTUP_S, child.proc, what="the simulator")
            stack.wait_alive(["router", *names], timeout_s=STARTUP_S)
            stack.say("lab", f"up: router on {stack.bus_endpoint()} + {', '.join(names)}; simulated devices on "
                             f"uwb :{ports['uwb']}, force :{ports['force']}, radio :{ports['radio']}"
                             + (f" and :{ports['radio2']} (aria)" if "radio2" in ports else ""))
            stack.say_where_served(names)  # where to watch the run live
            metrics = _experiment(stack, scenario, args, stop)
            if metrics is None:
                status = 1
            else:
                watch = metrics.pop("_watch")
                if not getattr(args, "no_figures", False):
                    metrics["figures"] = _figures(watch, scenario, args, figures, path_samples)
                if "recorder" in names:
                    metrics["recording"] = str(recordings_dir(os.environ) / (envs["recorder"]["RECORDER_AUTOSTART"] + ".mcap"))
                if not metrics["completed"]:
                    status = 3
            if getattr(args, "forever", False) and not stop.is_set():
                stack.say("lab", "the run is over; the lab stays up until Ctrl-C")
                status = stack.watch(stop) or status
        except CommandError as exc:
            stack.say("lab", f"failed: {exc}")
            status = 1
        finally:
            clean = stack.stop_and_report()
    status = status or (0 if clean else 1)
    return metrics, status


def _experiment(stack: Stack, scenario, args: argparse.Namespace, stop: threading.Event) -> dict | None:
    from analysis.metrics import run_metrics
    from services.controller.paths import path_from_message

    path = path_from_message(scenario.path)
    watch = LiveWatch(path)
    bus = stack.client_settings()
    with Node("lab-sim-run", bus, announce=False, handle_signals=False, connect_timeout_s=5) as node:
        for body in ("box", "robot1", "robot2"):
            node.subscribe(f"sim/truth/{body}", Pose2D, watch.on_truth)
        node.subscribe("control/status", ControlStatus, watch.on_status)
        # the tracker needs a moment of fixes before poses exist; the run starts with the path
        # the path goes out once uwb and force are publishing (the headless runner does the same)
        seen: set[str] = set()
        node.subscribe("pose/*", Pose2D, lambda m, k: seen.add(k))
        node.subscribe("force/*", Force, lambda m, k: seen.add(k))
        needed = {"pose/box", "pose/robot1", "pose/robot2", "force/robot1", "force/robot2"}
        deadline = time.monotonic() + 20.0
        while not (watch.ready() and needed <= seen):
            if time.monotonic() > deadline or stop.is_set():
                missing = sorted(needed - seen) or ["ground truth"]
                raise CommandError(f"nothing on {', '.join(missing)} within 20 s")
            time.sleep(0.05)
        from sim.experiment import PATH_DELAY_S

        time.sleep(PATH_DELAY_S)  # the filters settle on the standing robots first
        msg = replace(scenario.path, t=time.time())
        node.put("control/path", PathMessage(**{k: getattr(msg, k) for k in ("t", "kind", "points", "center", "radius_m", "clockwise")}))
        stack.say("lab", f"path put: {scenario.name} ({scenario.path.kind}), {scenario.controller} controller, "
                         f"seed {scenario.seed}; running up to {scenario.duration_s:.0f} s (Ctrl-C stops)")
        t0 = time.monotonic()
        next_sample = 0.0
        next_print = 0.0
        while not stop.is_set():
            t = time.monotonic() - t0
            if t >= scenario.duration_s:
                break
            dead = stack.dead_child()
            if dead is not None:
                stack.say("lab", f"{dead.name} DIED with exit status {dead.proc.returncode}; stopping the run")
                return None
            if t >= next_sample:
                next_sample += SAMPLE_PERIOD_S
                s = watch.sample(t)
                if s is not None and t >= next_print:
                    next_print += 10.0 if getattr(args, "quiet", False) else 1.0
                    b = s["box"]
                    stack.say("run", f"t={t:6.1f} s  {s['mode']:<11} crosstrack {s['crosstrack_m']:+6.2f} m  "
                                     f"box ({b.x_m:+6.2f}, {b.y_m:+6.2f}, {math.degrees(b.theta_rad):+6.1f}°)")
            if watch.done_at is not None and t >= watch.done_at + DONE_TAIL_S:
                break
            time.sleep(0.01)
        interrupted = stop.is_set()
        t_end = time.monotonic() - t0
    if len(watch.t) < 2:
        return None
    m = run_metrics(np.asarray(watch.t), np.asarray(watch.e_true), crosstrack_measured_m=np.asarray(watch.e_meas),
                    force_desired_n=np.asarray(watch.f_des), force_measured_n=np.asarray(watch.f_meas))
    if path.kind == "circle":
        xy = np.asarray(watch.tracks["box"])
        a = np.unwrap(np.arctan2(xy[:, 1] - path.cy, xy[:, 0] - path.cx))
        laps = float(abs(a[-1] - a[0]) / (2 * math.pi))
        completed = laps >= 1.0
    else:
        laps = None
        completed = watch.done_at is not None
    m.update(scenario=scenario.name, controller=scenario.controller, seed=scenario.seed, live=True,
             completed=bool(completed), interrupted=interrupted, duration_s=round(t_end, 3),
             done_at_s=None if watch.done_at is None else round(watch.done_at, 3),
             laps=None if laps is None else round(laps, 3), final_mode=watch.modes[-1] if watch.modes else None,
             pushing_from_s=next((round(t, 3) for t, mode in zip(watch.t, watch.modes) if mode == "pushing"), None),
             realtime_factor=1.0, _watch=watch)
    return m


def _figures(watch: LiveWatch, scenario, args, figures, path_samples) -> list[str]:
    out = Path(args.out or f"out/live/{scenario.name}-{scenario.controller}-seed{scenario.seed}")
    t = np.asarray(watch.t)
    return [str(p) for p in (
        figures.overhead_figure(path_samples(scenario), np.asarray(watch.tracks["box"]), np.asarray(watch.tracks["robot1"]),
                                np.asarray(watch.tracks["robot2"]), out / f"{scenario.name}-overhead.png",
                                f"{scenario.name} (live, through the bus): overhead view"),
        figures.crosstrack_figure(t, np.asarray(watch.e_true), out / f"{scenario.name}-crosstrack.png",
                                  f"{scenario.name} (live): crosstrack error of the box centre (truth)"),
        figures.force_figure(t, np.asarray(watch.f_des), np.asarray(watch.f_meas), out / f"{scenario.name}-force.png",
                             f"{scenario.name} (live): desired and measured plate force"),
    )]


def add_sim_flags(up: argparse.ArgumentParser) -> None:
    """The `lab up --sim` options (added to `lab up`'s parser by ops.launcher)."""
    from ops.scenario_flags import add_scenario_flags

    up.add_argument("--sim", action="store_true",
                    help="run the lab against the simulator and push the scenario end to end, then print its metrics")
    up.add_argument("--scenario", default="line", help="with --sim: line (default), circle, a sim/scenarios/ name or a FILE.toml")
    add_scenario_flags(up)
    up.add_argument("--out", help="with --sim: directory for the figures (default out/live/NAME-CONTROLLER-seedN)")
    up.add_argument("--no-figures", action="store_true", help="with --sim: print the metrics only")
    up.add_argument("--forever", action="store_true", help="with --sim: keep the lab up after the run until Ctrl-C")
    up.add_argument("--quiet", action="store_true", help="with --sim: progress every 10 s instead of every second")
