"""Controllers by the lowercase name used in configs, CSV files and plot legends."""

from bench.controllers.base import Controller, InputBounds, StepResult, saturate
from bench.controllers.lqt_fl import LqtFl, LqtFlParams
from bench.controllers.mpc_fl import MpcFl, MpcFlParams
from bench.controllers.mpc_jl import MpcJl, MpcJlParams
from bench.controllers.mpc_tsf import MpcTsf, MpcTsfParams
from bench.controllers.nmpc import Nmpc, NmpcParams
from bench.controllers.sdre import Sdre, SdreParams

CONTROLLERS: dict[str, type] = {
    "mpc_fl": MpcFl,
    "lqt_fl": LqtFl,
    "mpc_tsf": MpcTsf,
    "sdre": Sdre,
    "mpc_jl": MpcJl,  # beyond the paper
    "nmpc": Nmpc,  # beyond the paper; needs the nmpc extra (CasADi)
}

#: Parameter dataclass of each controller, for config validation.
CONTROLLER_PARAMS: dict[str, type] = {
    "mpc_fl": MpcFlParams,
    "lqt_fl": LqtFlParams,
    "mpc_tsf": MpcTsfParams,
    "sdre": SdreParams,
    "mpc_jl": MpcJlParams,
    "nmpc": NmpcParams,
}

__all__ = ["CONTROLLERS", "CONTROLLER_PARAMS", "Controller", "InputBounds", "LqtFl",
           "LqtFlParams", "MpcFl", "MpcFlParams", "MpcJl", "MpcJlParams", "MpcTsf",
           "MpcTsfParams", "Nmpc", "NmpcParams", "Sdre", "SdreParams", "StepResult", "saturate"]
