"""cbc_master: plant-agnostic control-based continuation that drives an FMU like a test rig.

Knows nothing about tyres: every plant detail comes from the FMU's model description and a rig file.
"""
try:  # the version has one home: pyproject.toml (installed metadata)
    from importlib.metadata import PackageNotFoundError, version as _version

    __version__ = _version("shimmy-cbc")
except PackageNotFoundError:  # a copy outside an installation (e.g. bundled in an FMU)
    __version__ = "unknown"
