"""Message types in code, one dataclass per schema file, field for field.

Field names carry their units (`force_n`, `ttl_s`, `omega_rad_s`). A field that is optional in
the schema has a default here; `tests/test_schemas.py` checks that the two stay mirrors.
Messages are plain data: no behaviour, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

from schemas.codec import message


@message("clusterbus.TagFix.v1")
@dataclass(slots=True, kw_only=True)
class TagFix:
    t: float
    seq: int = 0  # stamped by the Publisher
    tag: str
    x_m: float
    y_m: float
    z_m: float
    header: str  # "R" (3D) or "T" (2D)
    hub_time_s: float | None = None
    line: str | None = None  # the hub line as received, for replay


@message("clusterbus.TagEstimate.v1")
@dataclass(slots=True, kw_only=True)
class TagEstimate:
    t: float
    seq: int = 0  # stamped by the Publisher
    tag: str
    x_m: float
    y_m: float
    vx_m_s: float
    vy_m_s: float
    cov: list[float]  # 4x4 over (x, y, vx, vy), row-major
    age_s: float
    stale: bool


@message("clusterbus.Pose2D.v1")
@dataclass(slots=True, kw_only=True)
class Pose2D:
    t: float
    seq: int = 0  # stamped by the Publisher
    body: str
    x_m: float
    y_m: float
    theta_rad: float
    vx_m_s: float
    vy_m_s: float
    omega_rad_s: float
    cov: list[float]  # 3x3 over (x, y, theta), row-major
    stale: bool


@message("clusterbus.ForceReading.v1")
@dataclass(slots=True, kw_only=True)
class ForceReading:
    t: float
    seq: int = 0  # stamped by the Publisher
    robot: str
    force_n: float
    counts: float | None = None
    line: str | None = None


@message("clusterbus.Force.v1")
@dataclass(slots=True, kw_only=True)
class Force:
    t: float
    seq: int = 0  # stamped by the Publisher
    robot: str
    force_n: float
    tare_n: float
    stale: bool


@message("clusterbus.ForceTare.v1")
@dataclass(slots=True, kw_only=True)
class ForceTare:
    t: float
    offset_n: float | None = None


@message("clusterbus.ClusterState.v1")
@dataclass(slots=True, kw_only=True)
class ClusterState:
    t: float
    seq: int = 0  # stamped by the Publisher
    x_m: float
    y_m: float
    theta_rad: float
    d_m: float
    phi1_rad: float
    phi2_rad: float
    vx_m_s: float
    vy_m_s: float
    omega_rad_s: float
    d_dot_m_s: float
    phi1_dot_rad_s: float
    phi2_dot_rad_s: float


@dataclass(slots=True, kw_only=True)
class ClusterPose:
    """Cluster-space position variables (thesis Fig. 2.2b), nested in ControlStatus."""

    x_m: float
    y_m: float
    theta_rad: float
    d_m: float
    phi1_rad: float
    phi2_rad: float


@message("clusterbus.ControlStatus.v1")
@dataclass(slots=True, kw_only=True)
class ControlStatus:
    t: float
    seq: int = 0  # stamped by the Publisher
    mode: str  # idle | approaching | engaging | pushing | disengaging | done | stopped
    reason: str
    law: str  # thesis | best
    desired: ClusterPose | None
    measured: ClusterPose | None
    theta_d_rad: float | None
    crosstrack_m: float | None
    torque_nm: float | None
    segment: int
    force_desired_n: list[float]  # [robot1, robot2]
    force_measured_n: list[float]
    integrators: dict[str, float]
    overruns: int
    psi_rad: float | None = None
    bearing_rad: float | None = None
    curvature_1_m: float | None = None
    lookahead_xy_m: list[float] | None = None
    lever_m: list[float] | None = None  # [robot1, robot2], + toward the box's left end
    command_v_m_s: list[float] | None = None  # [robot1, robot2]
    command_omega_rad_s: list[float] | None = None
    last_rejection: str | None = None


@message("clusterbus.Path.v1")
@dataclass(slots=True, kw_only=True)
class Path:
    t: float
    kind: str  # polyline | circle
    points: list[list[float]] | None = None
    center: list[float] | None = None
    radius_m: float | None = None
    clockwise: bool | None = None


@message("clusterbus.ControlParams.v1")
@dataclass(slots=True, kw_only=True)
class ControlParams:
    t: float
    values: dict[str, float | str | bool]


@message("clusterbus.VelocityCommand.v1")
@dataclass(slots=True, kw_only=True)
class VelocityCommand:
    t: float
    seq: int = 0  # stamped by the Publisher
    robot: str
    v_m_s: float
    omega_rad_s: float
    ttl_s: float


@message("clusterbus.RadioFrame.v1")
@dataclass(slots=True, kw_only=True)
class RadioFrame:
    t: float
    seq: int = 0  # stamped by the Publisher
    robot: str
    protocol: str  # aria | basicx
    frame_hex: str
    v_m_s: float
    omega_rad_s: float
    cmd_age_s: float | None
    reason: str  # command | keepalive | stale | estop | no_command | shutdown


@message("clusterbus.EStop.v1")
@dataclass(slots=True, kw_only=True)
class EStop:
    t: float
    engaged: bool
    reason: str
    source: str
    id: str | None = None  # an engage: the sender's name for it
    clears: str | None = None  # a release: the key of the engage it clears
    holder: str | None = None  # the rest only in a latch holder's answer to a get
    active: list[dict] | None = None  # each as $defs/engage: {key, id, reason, source, t}
    cleared: list[str] | None = None


@message("clusterbus.Contact.v1")
@dataclass(slots=True, kw_only=True)
class Contact:
    t: float
    seq: int = 0  # stamped by the Publisher
    robot: str
    in_contact: bool
    force_n: float
    lever_m: float | None


@message("clusterbus.Odometry.v1")
@dataclass(slots=True, kw_only=True)
class Odometry:
    t: float
    seq: int = 0  # stamped by the Publisher
    robot: str
    x_m: float  # the robot's odometry frame
    y_m: float
    theta_rad: float  # continuous within a segment
    v_m_s: float
    left_m_s: float
    right_m_s: float
    segment: int
    jump: str | None  # start | gap | step; None continues the segment
    moving: bool
    stall_left: bool
    stall_right: bool
    bumpers: int
    battery_v: float
    sip_hex: str


@message("clusterbus.ServiceStatus.v1")
@dataclass(slots=True, kw_only=True)
class ServiceStatus:
    t: float
    service: str
    version: str
    health: str  # ok | degraded | starting
    uptime_s: float
    counters: dict[str, int]
    config: dict
    detail: dict


@message("clusterbus.RecorderControl.v1")
@dataclass(slots=True, kw_only=True)
class RecorderControl:
    t: float
    action: str  # start | stop
    name: str | None = None
    params: dict[str, float | str | bool] | None = None
    source: str | None = None


@message("clusterbus.RecorderSessions.v1")
@dataclass(slots=True, kw_only=True)
class RecorderSessions:
    t: float
    recording: bool
    directory: str
    sessions: list[dict]  # each as $defs/session of the schema, newest first
    on_disk: list[dict] | None = None  # {"file", "bytes", "modified_t"}, newest first


@message("clusterbus.History.v1")
@dataclass(slots=True, kw_only=True)
class History:
    t: float
    key: str
    start_t: float
    end_t: float
    samples: list[dict]  # {"received_t": s, "message": {...}}, oldest first
    truncated: bool
    next_start_t: float | None
    buffered_from_t: float | None
