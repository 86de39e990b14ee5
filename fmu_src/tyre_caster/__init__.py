"""tyre_caster: the towed wheel with the non-smooth, time-delayed stretched-string tyre.

Plain Python (numba-compiled kernel), no FMI: the FMU wrapper in build_fmu.py only delegates here.
"""
from .parameters import DAMPING_OPTIONS, ParameterError, TyreParameters
from .plant import OUTPUT_NAMES, PlantError, PlantState, TyreCasterPlant

__all__ = ["DAMPING_OPTIONS", "ParameterError", "TyreParameters", "OUTPUT_NAMES", "PlantError", "PlantState",
           "TyreCasterPlant"]
try:  # the version has one home: pyproject.toml (installed metadata)
    from importlib.metadata import PackageNotFoundError, version as _version

    __version__ = _version("shimmy-cbc")
except PackageNotFoundError:  # a copy outside an installation (e.g. bundled in an FMU)
    __version__ = "unknown"
