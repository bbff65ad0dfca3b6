"""Port-Hamiltonian models of the ball and plate (paper Sec. IV-V, Appendices I-II); see docs/MODELS.md."""
from __future__ import annotations

from ballplate_common.models.controllability import (
    RANK_RTOL, RankResult, controllability_report, force_controllability, kalman_matrix, kalman_rank, linearize,
    torque_controllability,
)
from ballplate_common.models.force import ForceModel, quadratic_form_matrix
from ballplate_common.models.reduced import (
    BallOnMovingPlate, BallState, ReducedModel, ball_acceleration_on_tilted_plate,
)
from ballplate_common.models.torque import TorqueModel, YawMode

__all__ = [
    "BallOnMovingPlate", "BallState", "ForceModel", "RANK_RTOL", "RankResult", "ReducedModel", "TorqueModel",
    "YawMode", "ball_acceleration_on_tilted_plate", "controllability_report", "force_controllability",
    "kalman_matrix", "kalman_rank", "linearize", "quadratic_form_matrix", "torque_controllability",
]
