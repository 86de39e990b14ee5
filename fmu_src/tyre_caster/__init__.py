"""tyre_caster: the towed wheel with the non-smooth, time-delayed stretched-string tyre.

Plain Python (numba-compiled kernel), no FMI: the FMU wrapper in build_fmu.py only delegates here.
"""
from .parameters import DAMPING_OPTIONS, ParameterError, TyreParameters
from .plant import OUTPUT_NAMES, PlantError, PlantState, TyreCasterPlant

__all__ = ["DAMPING_OPTIONS", "ParameterError", "TyreParameters", "OUTPUT_NAMES", "PlantError", "PlantState",
           "TyreCasterPlant"]
__version__ = "0.1.0"
