"""Controllers: chance-constrained MPC on the UVAE-SSM (sRBF-MPC, sQ-MPC, Q-MPC) and PI titration
(docs/control.md)."""

from models.control.config import CONTROLLER_NAMES, ControllerConfig, ControlResult
from models.control.factory import CONTROLLER_KINDS, Controller, make_controller
from models.control.mpc import MPCController
from models.control.network import warm_up
from models.control.pi import PIController, PIGains

__all__ = [
    "CONTROLLER_KINDS",
    "CONTROLLER_NAMES",
    "ControlResult",
    "Controller",
    "ControllerConfig",
    "MPCController",
    "PIController",
    "PIGains",
    "make_controller",
    "warm_up",
]
