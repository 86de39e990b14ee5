"""Shared fixtures: the tyre FMU is built once per test session from the current sources."""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def tyre_fmu(tmp_path_factory) -> Path:
    sys.path.insert(0, str(ROOT))
    try:
        import build_fmu
    finally:
        sys.path.remove(str(ROOT))
    return build_fmu.build(tmp_path_factory.mktemp("fmu"))


EXAMPLE = ROOT / "docs" / "examples" / "hopf_oscillator"


def build_hopf(out: Path, with_state: bool = True) -> Path:
    sys.path.insert(0, str(EXAMPLE))
    try:
        import build
        return build.build(out, with_state=with_state)
    finally:
        sys.path.remove(str(EXAMPLE))
        sys.modules.pop("build", None)


@pytest.fixture(scope="session")
def hopf_fmu(tmp_path_factory) -> Path:
    """The known-answer example plant (subcritical Hopf + fold of cycles), built once."""
    return build_hopf(tmp_path_factory.mktemp("hopf"))
