"""Controllers by the lowercase name used in configs, CSV files and plot legends."""

from bench.controllers.base import Controller, InputBounds, StepResult
from bench.controllers.mpc_fl import MpcFl, MpcFlParams

CONTROLLERS: dict[str, type] = {
    "mpc_fl": MpcFl,
}

#: Parameter dataclass of each controller, for config validation.
CONTROLLER_PARAMS: dict[str, type] = {
    "mpc_fl": MpcFlParams,
}

__all__ = ["CONTROLLERS", "CONTROLLER_PARAMS", "Controller", "InputBounds", "MpcFl",
           "MpcFlParams", "StepResult"]
