#!/usr/bin/env python
"""Build the towed-wheel plant's FMU from this checkout: a thin entry to the packaged builder.

    python build_fmu.py [--out DIR] [--no-shim]   ->  DIR/TyreCaster.fmu (default DIR = build/)

The builder is ``fmu_src/builder.py`` (the module ``shimmy_fmu.builder``; installed, the same command is
``tyre-caster build-fmu --out DIR``). It is loaded here by file path, so this script always builds this
checkout's sources, whatever is installed; both give byte-identical FMUs from the same sources.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
_NAME = "shimmy_fmu_checkout_builder"


def _load():
    if _NAME in sys.modules:
        return sys.modules[_NAME]
    spec = importlib.util.spec_from_file_location(_NAME, HERE / "fmu_src" / "builder.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[_NAME] = mod
    spec.loader.exec_module(mod)
    return mod


_builder = _load()
SLAVE, PLANT, SHIM = _builder.SLAVE, _builder.PLANT, _builder.SHIM
BUNDLE_NAME, FMU_NAME, MODEL, ENTRY = _builder.BUNDLE_NAME, _builder.FMU_NAME, _builder.MODEL, _builder.ENTRY
source_digest, compile_shim = _builder.source_digest, _builder.compile_shim


def build(out_dir: str | Path = HERE / "build", shim: bool = True) -> Path:
    """Build the FMU into out_dir (default: build/ of this checkout) and return its path."""
    return _builder.build(out_dir, shim=shim)


def main(argv: list[str] | None = None) -> int:
    return _builder.main(argv, default_out=HERE / "build", prog="build_fmu.py")


if __name__ == "__main__":
    sys.exit(main())
