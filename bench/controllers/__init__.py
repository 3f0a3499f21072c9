"""Controllers by the lowercase name used in configs, CSV files and plot legends.

Each class carries its parameter dataclass as ``Params`` (as plants do); a plugin's
controller is found by :mod:`bench.registry`, without an entry here.
"""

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

__all__ = ["CONTROLLERS", "Controller", "InputBounds", "LqtFl",
           "LqtFlParams", "MpcFl", "MpcFlParams", "MpcJl", "MpcJlParams", "MpcTsf",
           "MpcTsfParams", "Nmpc", "NmpcParams", "Sdre", "SdreParams", "StepResult", "saturate"]
