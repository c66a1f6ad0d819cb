"""Chance-constrained MPC on the UVAE-SSM: sRBF-MPC, sQ-MPC and Q-MPC (docs/control.md)."""

from models.control.config import CONTROLLER_NAMES, ControllerConfig, ControlResult
from models.control.mpc import MPCController, make_controller
from models.control.network import warm_up

__all__ = [
    "CONTROLLER_NAMES",
    "ControlResult",
    "ControllerConfig",
    "MPCController",
    "make_controller",
    "warm_up",
]
