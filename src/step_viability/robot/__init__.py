"""The modified RABBIT five-link biped: parameters, equations of motion, impact map."""

from step_viability.robot.impact import ImpactResult, impact_map, relabel
from step_viability.robot.model import (
    ACTUATION_MAP,
    N_Q,
    N_U,
    RobotModel,
    build_model,
    forward_dynamics,
)
from step_viability.robot.parameters import RABBIT, RobotParameters

__all__ = [
    "ACTUATION_MAP",
    "N_Q",
    "N_U",
    "RABBIT",
    "ImpactResult",
    "RobotModel",
    "RobotParameters",
    "build_model",
    "forward_dynamics",
    "impact_map",
    "relabel",
]
