"""shimmy_fmu: the TyreCaster FMU's sources and their builder (this folder, ``fmu_src/``, is the package).

What it holds, installed or in a checkout:

* :mod:`shimmy_fmu.builder`: the FMU builder (``tyre-caster build-fmu --out DIR``, ``python build_fmu.py``);
* ``shimmy_tyrecaster_slave.py``: the pythonfmu wrapper, shipped as a file (it is only ever imported
  inside the FMU, next to the bundled plant);
* ``fmu_shim/``: the C source of the FMI shim (it runs the Python slave through the Python C API), compiled by the builder;
* ``tyre_caster.rig.toml``: the rig file of the tyre FMU (the default of ``cbc-master reproduce``);
* :mod:`shimmy_fmu.examples`: the example plants of ``docs/examples/`` (sources, rig files, prebuilt FMUs).

The plant itself is the separate package ``tyre_caster`` (physics only, no FMI); this package knows
how to wrap it, and nothing here is imported by the plant or by ``cbc_master``.
"""
from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version as _version
from pathlib import Path

try:  # the version has one home: pyproject.toml (installed metadata)
    __version__ = _version("shimmy-cbc")
except PackageNotFoundError:
    __version__ = "unknown"

HERE = Path(__file__).resolve().parent

#: the rig file of the tyre FMU (package data)
RIG_FILE = HERE / "tyre_caster.rig.toml"


def examples_dir() -> Path:
    """The folder of the example plants (``docs/examples/`` in a checkout)."""
    import importlib.util

    spec = importlib.util.find_spec("shimmy_fmu.examples")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("shimmy_fmu.examples is not installed")
    return Path(list(spec.submodule_search_locations)[0])


__all__ = ["RIG_FILE", "examples_dir"]
