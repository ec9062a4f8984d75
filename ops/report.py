"""`lab report FILE.mcap [--out DIR] [--json]`: a recorded run as the thesis reports one —
settle time, RMS crosstrack overall and after settling, force tracking error, maximum force,
lost messages — and its figures (overhead paths, crosstrack against time, desired and measured
force per robot) as PNG files plus one self-contained HTML page holding them all.

Crosstrack is computed here from the recorded box pose and the recorded path with the
controller's own path geometry (`services.controller.paths`): the true one from
`lab/sim/truth/box` when the simulator ran, the measured one from `lab/pose/box`. Forces come
from `lab/control/status` (desired and measured per robot, one time base). The metric
definitions and the figures are `analysis.metrics` and `analysis.figures`, shared with the experiment
runner. Times are the recorded log times (the router's timestamps), in seconds from when the
(first) path was set — the start of the run, as the experiment runner counts it. Loss is
counted from the recorded sequence numbers (so a truncated file is judged by what it holds).
Holes are shown: per key every silence longer than three expected periods (`analysis.holes`),
the restarts and duplicates, and a note for each metric computed over a key with a hole or a loss.
This only reads the recording and writes into DIR.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath

import numpy as np

from analysis.holes import holes, incomplete_metrics
from analysis.metrics import SETTLE_BAND_M, run_metrics
from ops import CommandError
from schemas import codec, topic_for_key
from schemas.messages import Path
from services.controller.paths import PathError, distance_to_path, path_from_message
from services.recorder.gaps import SequenceGaps
from services.recordings import Recording, RecordingError, open_recording

BODIES = ("box", "robot1", "robot2")


@dataclass
class Track:
    """A body's positions: receive time (s from the file start) and x, y."""

    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)

    def xy(self) -> np.ndarray:
        return np.column_stack([self.x, self.y]) if self.t else np.zeros((0, 2))


@dataclass
class RunData:
    """What a report needs from a recording, in log-time order."""

    paths: list[tuple[float, Path]] = field(default_factory=list)
    truth: dict[str, Track] = field(default_factory=lambda: {b: Track() for b in BODIES})
    measured: dict[str, Track] = field(default_factory=lambda: {b: Track() for b in BODIES})
    status_t: list[float] = field(default_factory=list)
    force_desired: list[list[float]] = field(default_factory=list)
    force_measured: list[list[float]] = field(default_factory=list)
    plate_max_n: float | None = None
    gaps: SequenceGaps = field(default_factory=SequenceGaps)
    times: dict[str, list[float]] = field(default_factory=dict)  # stream key -> log times (s), for holes
    rates: dict[str, float] = field(default_factory=dict)  # stream key -> its expected rate
    messages: int = 0
    duration_s: float = 0.0


def extract(rec: Recording) -> RunData:
    """One pass over the file, keeping only the numbers a report uses (memory stays small)."""
    prefix = rec.session.get("prefix", "lab") + "/"
    origin_ns = int(float(rec.session.get("started_t", 0)) * 1e9)
    run = RunData()
    stream_channel: dict[int, bool] = {}
    rows: list[tuple[int, int, str, object]] = []  # (log ns, file position, key, the few numbers kept)
    poses = {f"sim/truth/{b}" for b in BODIES} | {f"pose/{b}" for b in BODIES}
    last_ns = origin_ns
    for m in rec.messages(lambda ch: not ch.derived and not ch.replayed):
        run.messages += 1
        topic = m.channel.topic
        if not topic.startswith(prefix):
            continue
        key = topic[len(prefix):]
        cid = m.channel.id
        if cid not in stream_channel:
            t = topic_for_key(key)
            stream_channel[cid] = t is not None and t.kind == "stream"
            if stream_channel[cid] and t.rate_hz > 0:
                run.rates[key] = t.rate_hz
        if stream_channel[cid]:
            run.gaps.observe(key, m.sequence, m.channel.metadata.get("publisher"))
            if key in run.rates:
                run.times.setdefault(key, []).append((m.log_time_ns - origin_ns) / 1e9)
        last_ns = max(last_ns, m.log_time_ns)
        if key not in poses and key not in ("control/path", "control/status", "force/robot1", "force/robot2"):
            continue
        try:
            d = json.loads(m.data)
            if key in poses:
                kept: object = (float(d["x_m"]), float(d["y_m"]))
            elif key == "control/path":
                kept = codec.from_dict(Path, d)
            elif key == "control/status":
                fd, fm = d.get("force_desired_n"), d.get("force_measured_n")
                if not (isinstance(fd, list) and isinstance(fm, list) and len(fd) == 2 and len(fm) == 2):
                    continue
                kept = ([float(v) for v in fd], [float(v) for v in fm])
            else:
                f = d.get("force_n")
                if not (isinstance(f, (int, float)) and math.isfinite(f)):
                    continue
                kept = float(f)
        except (ValueError, KeyError, TypeError, codec.MessageError):
            continue  # the recorder checked every message; a file from elsewhere may not be
        rows.append((m.log_time_ns, m.index, key, kept))
    run.duration_s = (last_ns - origin_ns) / 1e9
    rows.sort(key=lambda r: (r[0], r[1]))  # log-time order, ties in file order
    for log_ns, _i, key, kept in rows:
        t = (log_ns - origin_ns) / 1e9
        if key == "control/path":
            run.paths.append((t, kept))
        elif key == "control/status":
            run.status_t.append(t)
            run.force_desired.append(kept[0])
            run.force_measured.append(kept[1])
        elif key.startswith("force/"):
            run.plate_max_n = kept if run.plate_max_n is None else max(run.plate_max_n, kept)
        else:
            tracks = run.truth if key.startswith("sim/truth/") else run.measured
            track = tracks[key.rsplit("/", 1)[1]]
            track.t.append(t)
            track.x.append(kept[0])
            track.y.append(kept[1])
    return run


def crosstrack(track: Track, paths: list[tuple[float, Path]]) -> tuple[np.ndarray, np.ndarray]:
    """(t, e_CT) of a box track against the path in force at each instant (a path put later
    replaces the earlier one from then on). Samples before the first path are left out."""
    times, errors = [], []
    k, path = -1, None
    for t, x, y in zip(track.t, track.x, track.y):
        while k + 1 < len(paths) and paths[k + 1][0] <= t:
            k += 1
            try:
                path = path_from_message(paths[k][1])
            except PathError:
                path = None
        if path is None:
            continue
        times.append(t)
        errors.append(distance_to_path(path, x, y))
    return np.asarray(times), np.asarray(errors)


def path_xy(msg: Path) -> np.ndarray:
    """The desired path as N×2 points for the overhead figure."""
    if msg.kind == "circle":
        a = np.linspace(0.0, 2 * np.pi, 361)
        return np.column_stack([msg.center[0] + msg.radius_m * np.cos(a), msg.center[1] + msg.radius_m * np.sin(a)])
    return np.asarray(msg.points, dtype=float)


@dataclass
class Report:
    metrics: dict
    notes: list[str]
    series: dict  # what the figures draw


def analyse(run: RunData, band_m: float = SETTLE_BAND_M) -> Report:
    notes: list[str] = []
    if not run.paths:
        raise CommandError("the recording holds no path (lab/control/path): crosstrack needs one "
                           "(record a session that starts after `lab path ...`, or while the controller runs)")
    box_true, box_meas = run.truth["box"], run.measured["box"]
    if not box_true.t and not box_meas.t:
        raise CommandError("the recording holds no box pose (lab/sim/truth/box or lab/pose/box): nothing to report")
    t_true, e_true = crosstrack(box_true, run.paths)
    t_meas, e_meas = crosstrack(box_meas, run.paths)
    if t_true.size:
        t_e, e = t_true, e_true
        source = "truth (lab/sim/truth/box)"
    else:
        t_e, e = t_meas, e_meas
        source = "measured (lab/pose/box)"
        notes.append("no ground truth in the recording: the crosstrack figures use the measured box pose")
    if not t_e.size:
        raise CommandError("no box pose arrived after the path was set: nothing to report")
    # The run starts when its path is set (as the experiment runner counts): settle time and the
    # figures' time axes count from there.
    run0 = run.paths[0][0]
    t_e = t_e - run0
    status_t = np.asarray(run.status_t) - run0
    after = status_t >= 0.0
    fd = np.asarray(run.force_desired)[after] if after.any() else None
    fm = np.asarray(run.force_measured)[after] if after.any() else None
    status_t = status_t[after]
    if fd is None:
        notes.append("no lab/control/status in the recording: no force tracking figures")
    metrics = run_metrics(t_e, e, e_meas if t_true.size and t_meas.size else None, fd, fm, band_m)
    if metrics["max_force_n"] is None and run.plate_max_n is not None:
        metrics["max_force_n"] = round(run.plate_max_n, 4)
    summary = run.gaps.summary()
    found = [h for key in sorted(run.times) for h in holes(key, run.times[key], run.rates[key], run.duration_s)]
    incomplete = incomplete_metrics(found, "sim/truth/box" if t_true.size else "pose/box", run0, summary["gaps"])
    for metric, reasons in incomplete.items():
        if metrics.get(metric) is not None:
            notes.append(f"{metric} is computed over incomplete data: {'; '.join(reasons)}")
    hole_table: dict[str, list[dict]] = {}
    for h in found:
        hole_table.setdefault(h.key, []).append(h.as_dict())
    metrics.update({
        "crosstrack_source": source,
        "lost_messages": summary["lost"],
        "lost_by_key": summary["gaps"],
        "holes": hole_table,  # per key, silences longer than 3 expected periods (s from the file start)
        "restarts": summary["restarts"],
        "duplicates": summary["duplicates"],
        "late": summary["late"],
        "incomplete": {m: r for m, r in incomplete.items() if metrics.get(m) is not None},
        "duration_s": round(run.duration_s, 3),
        "path_set_at_s": round(run0, 3),
        "messages": run.messages,
    })
    robots = {}
    for b in ("robot1", "robot2"):
        robots[b] = run.truth[b] if run.truth[b].t else run.measured[b]
    series = {
        "path_xy": [path_xy(p) for _t, p in run.paths],
        "box_xy": (box_true if box_true.t else box_meas).xy(),
        "robot1_xy": robots["robot1"].xy(),
        "robot2_xy": robots["robot2"].xy(),
        "t_e": t_e, "e": e, "source": source,
        "status_t": status_t, "fd": fd, "fm": fm,
    }
    return Report(metrics, notes, series)


def write_figures(report: Report, out_dir: FilePath, title: str) -> dict[str, FilePath]:
    from analysis import figures  # matplotlib: only when figures are drawn

    s = report.series
    out = {
        "overhead": figures.overhead_figure(s["path_xy"], s["box_xy"], s["robot1_xy"], s["robot2_xy"],
                                            out_dir / "overhead.png", f"{title}: overhead paths"),
        "crosstrack": figures.crosstrack_figure(s["t_e"], s["e"], out_dir / "crosstrack.png",
                                                f"{title}: crosstrack of the box centre, {s['source']}"),
    }
    if s["fd"] is not None:
        out["force"] = figures.force_figure(s["status_t"], s["fd"], s["fm"], out_dir / "force.png",
                                            f"{title}: desired and measured plate force")
    return out


METRIC_LABELS = (
    ("settle_time_s", "settle time (|e| ≤ 0.3 m for good)", "s"),
    ("rms_crosstrack_m", "RMS crosstrack, whole run", "m"),
    ("rms_crosstrack_settled_m", "RMS crosstrack after settling", "m"),
    ("rms_crosstrack_measured_m", "RMS crosstrack, measured pose", "m"),
    ("force_tracking_rms_n", "force tracking error (RMS desired − measured)", "N"),
    ("max_force_n", "maximum force", "N"),
    ("lost_messages", "lost messages (sequence gaps)", ""),
    ("duration_s", "recording length", "s"),
    ("path_set_at_s", "path set at (the run starts)", "s"),
)


def _value(v) -> str:
    if v is None:
        return "—"
    return f"{v:g}" if isinstance(v, (int, float)) else str(v)


def hole_lines(metrics: dict) -> list[tuple[str, str]]:
    """(key, what happened) per key with a hole, a restart or a duplicate."""
    lines = []
    for key, found in metrics["holes"].items():
        spans = ", ".join(f"{h['length_s']:g} s from {h['start_s']:g} s" + (" to the end" if h.get("to_end") else "")
                          for h in found)
        lines.append((key, f"{len(found)} hole{'s' if len(found) > 1 else ''} (no message for longer than "
                           f"3 expected periods): {spans}"))
    lines += [(key, f"{n} restart{'s' if n > 1 else ''} of a publisher") for key, n in metrics["restarts"].items()]
    lines += [(key, f"{n} duplicate{'s' if n > 1 else ''}") for key, n in metrics["duplicates"].items()]
    return lines


def render_html(rec: Recording, report: Report, pngs: dict[str, FilePath]) -> str:
    """One page, no external files: the figures are embedded as data URIs."""
    s = rec.session
    rows = "".join(f"<tr><td>{html.escape(label)}</td><td>{html.escape(_value(report.metrics.get(k)))} {unit}</td></tr>"
                   for k, label, unit in METRIC_LABELS)
    lost = "".join(f"<tr><td><code>{html.escape(k)}</code></td><td>{n}</td></tr>"
                   for k, n in report.metrics["lost_by_key"].items()) or "<tr><td colspan=2>none</td></tr>"
    holes_rows = "".join(f"<tr><td><code>{html.escape(line[0])}</code></td><td>{html.escape(line[1])}</td></tr>"
                         for line in hole_lines(report.metrics)) or "<tr><td colspan=2>none</td></tr>"
    meta = {"session": s.get("name"), "file": str(rec.path), "host": s.get("host"), "clusterbus": s.get("version"),
            "started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(s.get("started_t", 0)))),
            "params": json.dumps(s.get("params", {})), "crosstrack from": report.metrics["crosstrack_source"]}
    meta_rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>" for k, v in meta.items())
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in report.notes)
    images = "".join(
        f'<figure><img alt="{name}" src="data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}">'
        f"<figcaption>{name}</figcaption></figure>" for name, p in pngs.items())
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>clusterbus report: {html.escape(str(s.get('name')))}</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:2em auto;color:#222}}table{{border-collapse:collapse;margin:1em 0}}
td{{border:1px solid #ccc;padding:.3em .7em}}img{{max-width:100%}}figure{{margin:1.5em 0}}code{{font-size:90%}}</style>
</head><body>
<h1>Run report: {html.escape(str(s.get('name')))}</h1>
<table>{meta_rows}</table>
<h2>Metrics</h2><table>{rows}</table>
<h2>Lost messages by key</h2><table>{lost}</table>
<h2>Holes, restarts, duplicates</h2><table>{holes_rows}</table>
{f"<h2>Notes</h2><ul>{notes}</ul>" if notes else ""}
<h2>Figures</h2>{images}
</body></html>
"""


def cmd_report(args: argparse.Namespace) -> int:
    try:
        rec = open_recording(args.file)
    except RecordingError as exc:
        raise CommandError(str(exc)) from None
    run = extract(rec)
    report = analyse(run, args.band)
    if rec.problem:
        report.notes.append(f"{rec.problem}; the report covers what the file holds")
    report.metrics["skipped_messages"] = sum(c.messages for c in rec.skipped)
    report.metrics["skipped_chunks"] = [
        {"start_s": round((c.log_start_ns - rec.origin_ns) / 1e9, 3), "end_s": round((c.log_end_ns - rec.origin_ns) / 1e9, 3),
         "messages": c.messages, "bytes": [c.start_byte, c.end_byte]} for c in rec.skipped]
    if rec.end and rec.end.get("lost") is not None:
        report.metrics["lost_while_recording"] = rec.end.get("lost")
    out_dir = FilePath(args.out) if args.out else FilePath(args.file).with_suffix("").with_name(FilePath(args.file).stem + "-report")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        pngs = write_figures(report, out_dir, str(rec.session.get("name", FilePath(args.file).stem)))
        page = out_dir / "report.html"
        page.write_text(render_html(rec, report, pngs), encoding="utf-8")
        (out_dir / "metrics.json").write_text(json.dumps(report.metrics, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise CommandError(f"cannot write the report to {out_dir}: {exc.strerror or exc}") from None
    report.metrics["report_html"] = str(page)
    report.metrics["figures"] = {k: str(v) for k, v in pngs.items()}
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps(report.metrics))
        return 0
    width = max(len(label) for _k, label, _u in METRIC_LABELS)
    for k, label, unit in METRIC_LABELS:
        print(f"{label:<{width}}  {_value(report.metrics.get(k))} {unit}".rstrip())
    if report.metrics["lost_by_key"]:
        print("lost by key: " + ", ".join(f"{k}={n}" for k, n in report.metrics["lost_by_key"].items()))
    for key, what in hole_lines(report.metrics):
        print(f"{key}: {what}")
    print(f"report: {page}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="metrics and thesis-style figures of a recorded run (PNG + one HTML page)")
    p.add_argument("file", help="a recording, e.g. recordings/run1.mcap")
    p.add_argument("--out", help="directory for the figures and report.html (default: FILE-report/ beside it)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--band", type=float, default=SETTLE_BAND_M, help=f"settle band, metres (default {SETTLE_BAND_M})")
    p.set_defaults(func=cmd_report)
