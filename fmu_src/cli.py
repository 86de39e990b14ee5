"""Command line of the FMU package: ``build-fmu`` and ``paths``; ``tyre-caster`` adds the plant's commands.

Why a dispatcher: the plant package ``tyre_caster`` is physics only and must not know about FMUs (its
files are bundled into the FMU, so they are part of the FMU's bytes). The ``tyre-caster`` command is
therefore this module's :func:`tyre_caster`: ``build-fmu`` and ``paths`` are handled here, every other
command goes unchanged to ``tyre_caster.cli.main``.
"""
from __future__ import annotations

import argparse
import sys

EXTRA_HELP = """
FMU commands (package shimmy_fmu):
  build-fmu [--out DIR] [--no-shim]   build DIR/TyreCaster.fmu (default DIR: build)
  paths                               print where the packaged rig file, FMU sources and examples are
"""


def _paths(argv: list[str]) -> int:
    from . import HERE, RIG_FILE, examples_dir
    from .builder import PLANT, SHIM, SLAVE

    argparse.ArgumentParser(prog="paths", description="where the packaged files are").parse_args(argv)
    rows = [("rig", RIG_FILE), ("slave", SLAVE), ("shim", SHIM), ("plant", PLANT), ("package", HERE)]
    try:
        rows.append(("examples", examples_dir()))
    except FileNotFoundError:
        pass
    for name, path in rows:
        print(f"{name:9s} {path}")
    return 0


def main(argv: list[str] | None = None, prog: str = "python -m shimmy_fmu") -> int:
    """``build-fmu`` / ``paths``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "build-fmu":
        from .builder import main as build_main

        return build_main(argv[1:], prog=f"{prog} build-fmu")
    if argv and argv[0] == "paths":
        return _paths(argv[1:])
    asked = bool(argv) and argv[0] in ("-h", "--help")
    print(f"usage: {prog} {{build-fmu,paths}} ...\n{EXTRA_HELP}", file=sys.stdout if asked else sys.stderr)
    return 0 if asked else 2


def tyre_caster(argv: list[str] | None = None) -> int:
    """The ``tyre-caster`` command: the plant's CLI plus ``build-fmu`` and ``paths``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("build-fmu", "paths"):
        return main(argv, prog="tyre-caster")
    from tyre_caster.cli import main as plant_main

    try:
        return plant_main(argv)
    except SystemExit as e:
        if argv and argv[0] in ("-h", "--help") or not argv:
            print(EXTRA_HELP, file=sys.stdout if argv else sys.stderr)
        raise e


__all__ = ["main", "tyre_caster"]
