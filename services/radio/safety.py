"""The radio's safety core: what each robot is told, and when, given the commands, the e-stop
and the clock. Pure (times are passed in, monotonic seconds), so every rule is tested directly.

The rules:
- v and ω are clamped to the configured limits (Pioneer 3-AT: 0.7 m/s, 140°/s), and their
  magnitudes may grow no faster than the acceleration limits; slowing down and stopping are
  never limited.
- A command is acted on for its TTL (capped at ``ttl_max_s``), judged on this receiver's clock
  from the moment it arrived; when it runs out the robot is sent a stop at once ("stale").
- An engaged e-stop sends every robot an e-stop frame at once and holds them stopped; commands
  are ignored until an explicit release, and after the release only a command that arrives
  later moves a robot.
- A new command is sent at once; the latest state is repeated every ``period_s`` as a
  keep-alive (the robot's own watchdog halts it ~2 s after its last frame).
- At shutdown every robot gets a stop.
This module never decides to move a robot without a live command and never raises a limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.scalar import clamp

REASONS = ("command", "keepalive", "stale", "estop", "no_command", "shutdown")


@dataclass(frozen=True)
class Limits:
    v_max_m_s: float = 0.7
    omega_max_rad_s: float = math.radians(140.0)
    accel_max_m_s2: float = 0.5
    alpha_max_rad_s2: float = math.radians(180.0)
    ttl_max_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("v_max_m_s", "omega_max_rad_s", "accel_max_m_s2", "alpha_max_rad_s2", "ttl_max_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, not {value}")


@dataclass(frozen=True, slots=True)
class Decision:
    """One frame to send: ``kind`` drive | stop | estop, ``reason`` one of REASONS."""

    robot: str
    kind: str
    reason: str
    v_m_s: float
    omega_rad_s: float
    cmd_age_s: float | None
    keepalive: bool = False


def slew(prev: float, target: float, rate_max: float, dt_s: float) -> float:
    """Move from ``prev`` toward ``target``: decreasing the magnitude is free (a reversal first
    drops to zero), increasing it is limited to ``rate_max·dt_s``."""
    step = rate_max * max(dt_s, 0.0)
    reversing = target != 0.0 and prev != 0.0 and (prev > 0.0) != (target > 0.0)
    base = 0.0 if reversing else prev
    if abs(target) <= abs(base):
        return target
    return base + math.copysign(min(abs(target - base), step), target)


@dataclass
class _Command:
    v_m_s: float  # after clamping: the target the slew limit moves toward
    omega_rad_s: float
    rx_s: float  # receiver's monotonic clock at receipt
    ttl_s: float  # after capping
    expired: bool = False

    def age(self, now_s: float) -> float:
        return max(0.0, now_s - self.rx_s)


@dataclass
class _Robot:
    cmd: _Command | None = None
    v_m_s: float = 0.0  # last sent
    omega_rad_s: float = 0.0
    last_frame_s: float | None = None


class SafetyCore:
    """Decides every frame for a set of robots. Each call returns the frames to send now; the
    caller sends them and asks `next_deadline()` when to call `due()` again."""

    def __init__(self, robots: tuple[str, ...] | list[str], limits: Limits = Limits(), period_s: float = 0.1) -> None:
        if not robots:
            raise ValueError("no robots")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError("period_s must be positive")
        self.limits = limits
        self.period_s = period_s
        self.robots: dict[str, _Robot] = {r: _Robot() for r in robots}
        self.engaged = False
        self.estop_reason = ""
        self.closed = False
        self.clamped = 0  # commands whose v or ω was over a limit
        self.ignored = 0  # commands that arrived while the e-stop was engaged

    # --- inputs -------------------------------------------------------------------------------

    def command(self, robot: str, v_m_s: float, omega_rad_s: float, ttl_s: float, now_s: float) -> Decision | None:
        """A new command arrived: the frame to send at once, or None while e-stopped/closed.
        Raises KeyError for a robot this core does not drive, ValueError for a non-finite
        value (the bus codec already rejects those)."""
        state = self.robots[robot]
        if not all(math.isfinite(x) for x in (v_m_s, omega_rad_s, ttl_s)) or ttl_s <= 0:
            raise ValueError(f"{robot}: command values must be finite and ttl positive")
        if self.closed:
            return None
        if self.engaged:
            self.ignored += 1
            return None
        lim = self.limits
        v, w = clamp(v_m_s, -lim.v_max_m_s, lim.v_max_m_s), clamp(omega_rad_s, -lim.omega_max_rad_s, lim.omega_max_rad_s)
        if v != v_m_s or w != omega_rad_s:
            self.clamped += 1
        state.cmd = _Command(v, w, now_s, min(ttl_s, lim.ttl_max_s))
        return self._drive(robot, state, now_s, "command")

    def estop(self, engaged: bool, now_s: float, reason: str = "") -> list[Decision]:
        """Engage (every robot gets an e-stop frame now, commands are dropped) or release
        (robots stay stopped until a newer command). Releasing when not engaged does nothing."""
        if self.closed:
            return []
        if engaged:
            self.engaged, self.estop_reason = True, reason
            for state in self.robots.values():
                state.cmd = None
            return [self._stop(r, s, now_s, "estop") for r, s in self.robots.items()]
        if not self.engaged:
            return []
        self.engaged, self.estop_reason = False, ""
        return [self._stop(r, s, now_s, "no_command") for r, s in self.robots.items()]

    def link_restored(self, robot: str, now_s: float) -> None:
        """The robot's link came back: it may have halted meanwhile, so the acceleration limit
        starts from standstill again, and a frame is due now."""
        state = self.robots[robot]
        state.v_m_s = state.omega_rad_s = 0.0
        state.last_frame_s = None

    # --- time ---------------------------------------------------------------------------------

    def due(self, now_s: float) -> list[Decision]:
        """Frames whose time has come: a stop for a command that just ran out, keep-alives."""
        if self.closed:
            return []
        out = []
        for robot, state in self.robots.items():
            cmd = state.cmd
            if cmd is not None and not cmd.expired and now_s >= cmd.rx_s + cmd.ttl_s:
                cmd.expired = True
                out.append(self._stop(robot, state, now_s, "stale"))
            elif state.last_frame_s is None or now_s >= state.last_frame_s + self.period_s:
                out.append(self._keepalive(robot, state, now_s))
        return out

    def next_deadline(self) -> float:
        """Monotonic time of the next frame due (−inf: now; inf: never, after shutdown)."""
        if self.closed:
            return math.inf
        deadline = math.inf
        for state in self.robots.values():
            if state.last_frame_s is None:
                return -math.inf
            deadline = min(deadline, state.last_frame_s + self.period_s)
            if state.cmd is not None and not state.cmd.expired:
                deadline = min(deadline, state.cmd.rx_s + state.cmd.ttl_s)
        return deadline

    def shutdown(self, now_s: float) -> list[Decision]:
        """A stop for every robot; nothing else is decided afterwards."""
        out = [self._stop(r, s, now_s, "shutdown") for r, s in self.robots.items()]
        for state in self.robots.values():
            state.cmd = None
        self.closed = True
        return out

    def state(self, robot: str, now_s: float) -> dict:
        """For the status: what the robot is being told and why."""
        s = self.robots[robot]
        if self.closed:
            mode = "shutdown"
        elif self.engaged:
            mode = "estop"
        elif s.cmd is None:
            mode = "no_command"
        elif s.cmd.expired:
            mode = "stale"
        else:
            mode = "driving"
        return {
            "mode": mode,
            "v_m_s": s.v_m_s,
            "omega_rad_s": s.omega_rad_s,
            "cmd_age_s": None if s.cmd is None else round(s.cmd.age(now_s), 3),
        }

    # --- frames -------------------------------------------------------------------------------

    def _keepalive(self, robot: str, state: _Robot, now_s: float) -> Decision:
        if self.engaged:
            return self._stop(robot, state, now_s, "estop", keepalive=True)
        if state.cmd is None:
            return self._stop(robot, state, now_s, "no_command", keepalive=True)
        if state.cmd.expired:
            return self._stop(robot, state, now_s, "stale", keepalive=True)
        return self._drive(robot, state, now_s, "keepalive")

    def _drive(self, robot: str, state: _Robot, now_s: float, reason: str) -> Decision:
        cmd = state.cmd
        assert cmd is not None
        dt = self.period_s if state.last_frame_s is None else min(now_s - state.last_frame_s, self.period_s)
        state.v_m_s = slew(state.v_m_s, cmd.v_m_s, self.limits.accel_max_m_s2, dt)
        state.omega_rad_s = slew(state.omega_rad_s, cmd.omega_rad_s, self.limits.alpha_max_rad_s2, dt)
        state.last_frame_s = now_s
        return Decision(robot, "drive", reason, state.v_m_s, state.omega_rad_s, cmd.age(now_s), reason == "keepalive")

    def _stop(self, robot: str, state: _Robot, now_s: float, reason: str, *, keepalive: bool = False) -> Decision:
        state.v_m_s = state.omega_rad_s = 0.0
        state.last_frame_s = now_s
        age = None if state.cmd is None else state.cmd.age(now_s)
        kind = "estop" if reason == "estop" else "stop"
        return Decision(robot, kind, reason, 0.0, 0.0, age, keepalive)
