"""The force service process: the base modem's serial link wired to the bus.

A reader thread takes the modem's lines from `SerialLink` (reopened with backoff when the port
vanishes) and hands each, under the node lock, to `Plates`; what comes back is published on
`force/<robot>/raw` and `force/<robot>`. A put on `force/<robot>/tare` sets a tare, which is
saved to the state file at once. A 10 Hz tick reports stale plates; the status (link connected or
not, per-plate values, reject counts) is gathered when asked for. This file holds no parsing or
filtering logic and never lets a bad line or a bad tare request stop the service.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from schemas.messages import Force, ForceReading, ForceTare
from services.bus import Node, run_service
from services.bus.settings import SettingsError, env_choice, env_float, env_int, env_json, env_path, env_str
from services.force import protocol
from services.force.filter import FilterConfig
from services.force.plates import Plates
from services.force.tare_store import StateFileError, load_tares, save_tares
from services.serial_link import Backoff, SerialLink, check_url
from services.state_file import default_state_dir

DEFAULT_SERIAL_URL = "socket://127.0.0.1:5118"  # the simulator's force modem; /dev/ttyUSB1 on the lab PC
TICK_S = 0.1  # the plate tick: stale plates are reported at 10 Hz


def _default_state_file(env) -> Path:
    return default_state_dir(env) / "force-tare.json"


@dataclass(frozen=True)
class ForceConfig:
    serial_url: str
    baudrate: int
    line_format: protocol.LineFormat
    filter: FilterConfig
    state_file: Path
    max_line_bytes: int
    reconnect_max_s: float

    @classmethod
    def from_env(cls, env) -> "ForceConfig":
        url = check_url("FORCE_SERIAL_URL", env_str(env, "FORCE_SERIAL_URL", DEFAULT_SERIAL_URL,
            doc="the base modem: a pyserial URL or device, e.g. `/dev/ttyUSB0` (default: the simulator's, `socket://127.0.0.1:5118`)"))
        tags = env_json(env, "FORCE_TAGS", dict(protocol.DEFAULT_TAGS), _check_tags, doc="tag character → robot")
        decimals_raw = env_str(env, "FORCE_DECIMALS", "2", doc="exact decimals the firmware prints (0–6); `any` to relax")
        if decimals_raw == "any":
            decimals = None
        else:
            decimals = env_int(env, "FORCE_DECIMALS", 2, lo=0, hi=6, doc="exact decimals the firmware prints (0–6); `any` to relax")
        gain = env_float(env, "FORCE_CAL_GAIN", protocol.CAL_GAIN_N_PER_COUNT, lo=1e-6, hi=1e6, doc="counts mode: N per count")
        offset = env_float(env, "FORCE_CAL_OFFSET_N", protocol.CAL_OFFSET_N, lo=-1e6, hi=1e6, doc="counts mode: offset")
        counts_max = env_float(env, "FORCE_COUNTS_MAX", protocol.COUNTS_MAX, lo=1e-6, hi=1e9, doc="counts mode: the largest valid count")
        mode = env_choice(env, "FORCE_MODE", protocol.MODES, "newtons",
            doc="what the plates send: `newtons`, or raw `counts` calibrated here")
        fmt = protocol.LineFormat(tags=tags, mode=mode, decimals=decimals, gain_n_per_count=gain,
                                  offset_n=offset, counts_max=counts_max)
        min_n = env_float(env, "FORCE_MIN_N", -200.0, lo=-1e5, hi=1e5, doc="a reading below this is refused, N (the plate's range)")
        max_n = env_float(env, "FORCE_MAX_N", 850.0, lo=-1e5, hi=1e5, doc="a reading above this is refused, N (the plate's range)")
        if not min_n < max_n:
            raise SettingsError(f"FORCE_MAX_N={max_n}: must be above FORCE_MIN_N={min_n}")
        filt = FilterConfig(
            min_n=min_n,
            max_n=max_n,
            stale_s=env_float(env, "FORCE_STALE_S", 1.5, lo=0.05, hi=60.0, doc="stale after this long without an accepted reading"),
            outlier_sigma=env_float(env, "FORCE_OUTLIER_SIGMA", 3.0, lo=0.5, hi=100.0, doc="outlier bound k·σ̂"),
            outlier_floor_n=env_float(env, "FORCE_OUTLIER_FLOOR_N", 100.0, lo=0.1, hi=1e5, doc="outlier bound's floor"),
            window=env_int(env, "FORCE_OUTLIER_WINDOW", 8, lo=3, hi=100, doc="accepted readings the median is taken over"),
        )
        return cls(
            serial_url=url,
            baudrate=env_int(env, "FORCE_BAUD", protocol.BAUDRATE, lo=300, hi=4_000_000, doc="the base modem's baud rate"),
            line_format=fmt,
            filter=filt,
            state_file=env_path(env, "FORCE_STATE_FILE", _default_state_file(env), doc="the plates' tares, kept across restarts"),
            # the raw line goes into ForceReading.line, which the schema caps at 128 characters
            max_line_bytes=env_int(env, "FORCE_MAX_LINE_BYTES", protocol.MAX_LINE_BYTES, lo=8, hi=128, doc="longer lines are dropped"),
            reconnect_max_s=env_float(env, "FORCE_RECONNECT_MAX_S", 2.0, lo=0.1, hi=60.0, doc="reopen backoff cap, 0.1 s doubling"),
        )


def _check_tags(value: object) -> None:
    if not isinstance(value, dict) or not value:
        raise ValueError('expected a JSON object of tag -> robot, e.g. {"!": "robot1", "_": "robot2"}')
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in value.items()):
        raise ValueError("tags and robot names must be strings")
    protocol.LineFormat(tags=value)  # raises ValueError naming the bad tag


def serve(node: Node, cfg: ForceConfig) -> None:
    try:
        tares = load_tares(cfg.state_file)
        node.detail["state_file"] = {"path": str(cfg.state_file), "loaded": tares}
    except StateFileError as exc:
        tares = {}
        node.count("state_file_corrupt")
        node.log.warning("ignoring the force state file, plates start untared: %s", exc)
        node.detail["state_file"] = {"path": str(cfg.state_file), "error": str(exc)}
    plates = Plates(cfg.line_format, cfg.filter, tares)
    raw_pub = {r: node.publisher(f"force/{r}/raw", ForceReading) for r in plates.robots}
    force_pub = {r: node.publisher(f"force/{r}", Force) for r in plates.robots}
    link = SerialLink(cfg.serial_url, baudrate=cfg.baudrate, max_line_bytes=cfg.max_line_bytes,
                      backoff=Backoff(max_s=cfg.reconnect_max_s), name="force-modem")

    def on_line(line: bytes) -> None:
        with node.lock:
            if node.stopping:
                return
            result = plates.on_line(line, time.monotonic(), time.time())
            if result.reading is not None:
                raw_pub[result.reading.robot].put(result.reading)
            if result.force is not None:
                force_pub[result.force.robot].put(result.force)
            if result.rejected is not None:
                node.count("rejected")
                node.count("lines_rejected")
                node.throttled.warning(f"line:{result.rejected}", f"rejected a modem line ({result.rejected}): {result.text}")

    def on_overlong(n: int) -> None:
        node.count("rejected", n)
        node.count("lines_rejected", n)
        node.count("reject_overlong", n)
        node.throttled.warning("line:overlong", f"dropped {n} modem line(s) longer than {cfg.max_line_bytes} bytes")

    def on_state(connected: bool, text: str) -> None:
        if connected:
            node.log.info("modem link: %s", text)

    def on_tare(msg: ForceTare, key: str) -> None:
        robot = key.split("/")[1]
        if robot not in plates.plates:
            node.count("rejected")
            node.throttled.warning("tare:robot", f"tare for unknown robot {robot!r} ignored")
            return
        try:
            tare_n, force = plates.tare(robot, msg.offset_n, time.monotonic(), time.time())
        except ValueError as exc:
            node.count("tare_failed")
            node.log.warning("tare of %s not applied: %s", robot, exc)
            return
        node.count("tares")
        node.log.info("%s tared at %.2f N", robot, tare_n)
        try:
            save_tares(cfg.state_file, plates.tares())
        except OSError as exc:
            node.count("state_write_errors")
            node.log.error("tare of %s applied but not saved to %s: %s", robot, cfg.state_file, exc)
        if force is not None:
            force_pub[robot].put(force)

    def update_status() -> None:
        now = time.monotonic()
        node.detail["link"] = link.status()
        node.detail["plates"] = plates.detail(now)
        node.detail["lines"] = dict(plates.counts)
        node.health = "ok" if link.connected and not any(p["stale"] for p in node.detail["plates"].values()) else "degraded"

    def tick() -> None:
        for force in plates.on_tick(time.monotonic(), time.time()):
            force_pub[force.robot].put(force)

    node.on_status(update_status)
    node.subscribe("force/*/tare", ForceTare, on_tare)
    with link.reading(on_line, on_state, on_overlong):
        node.spin(TICK_S, tick)


def main(env=None) -> int:
    return run_service("force", ForceConfig.from_env, serve, env)

