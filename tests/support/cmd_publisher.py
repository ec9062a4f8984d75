"""A stand-in controller for the radio's safety tests: a real service process, on the bus as
`controller` with the controller's identity, that publishes a fixed `VelocityCommand` on
`cmd/<robot>` at a fixed rate, so a test can kill it (-9) and watch what the radio does.
Settings: STANDIN_ROBOT (robot1), STANDIN_V_M_S (0.2), STANDIN_OMEGA_RAD_S (0.0), STANDIN_TTL_S
(0.3), STANDIN_RATE_HZ (10)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from schemas.messages import VelocityCommand
from services.bus import Node, run_service
from services.bus.settings import env_float, env_str


@dataclass(frozen=True)
class StandInConfig:
    robot: str
    v_m_s: float
    omega_rad_s: float
    ttl_s: float
    rate_hz: float

    @classmethod
    def from_env(cls, env) -> "StandInConfig":
        return cls(
            robot=env_str(env, "STANDIN_ROBOT", "robot1"),
            v_m_s=env_float(env, "STANDIN_V_M_S", 0.2),
            omega_rad_s=env_float(env, "STANDIN_OMEGA_RAD_S", 0.0),
            ttl_s=env_float(env, "STANDIN_TTL_S", 0.3, lo=0.001, hi=10.0),
            rate_hz=env_float(env, "STANDIN_RATE_HZ", 10.0, lo=0.1, hi=1000.0),
        )


def serve(node: Node, cfg: StandInConfig) -> None:
    pub = node.publisher(f"cmd/{cfg.robot}", VelocityCommand)

    def tick() -> None:
        pub.put(VelocityCommand(t=time.time(), robot=cfg.robot, v_m_s=cfg.v_m_s, omega_rad_s=cfg.omega_rad_s, ttl_s=cfg.ttl_s))
        node.count("commands")

    node.spin(1.0 / cfg.rate_hz, tick)


if __name__ == "__main__":
    raise SystemExit(run_service("controller", StandInConfig.from_env, serve))
