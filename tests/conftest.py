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


def pytest_sessionfinish(session, exitstatus):
    """Close the shared worker pools when the session ends, not only at exit: a process that runs
    pytest in-process and then forks (mutmut, once per mutant) must not fork a live pool."""
    from cbc_master.service import close_pools

    close_pools()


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


@pytest.fixture(scope="session")
def small_reference_run(hopf_fmu, tmp_path_factory) -> tuple[Path, Path]:
    """(rig file, run folder) of one uninterrupted trace of the small rig (test_cbc_master.small_rig) on
    the hopf FMU: what every resumed, repaired or interrupted run must equal. Read it; copy it to change it."""
    from test_cbc_master import small_rig

    from cbc_master.rig import RigConfig
    from cbc_master.run import run_trace

    tmp = tmp_path_factory.mktemp("small_reference")
    rig = small_rig(tmp, hopf_fmu)
    run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp / "ref", progress=lambda m: None)
    return rig, tmp / "ref"


C_EXAMPLE = ROOT / "docs" / "examples" / "c_oscillator"


def _c_example_builder():
    """docs/examples/c_oscillator/build.py as a module (skips the test without a C compiler)."""
    import importlib.util
    import shutil

    if shutil.which("cc") is None:
        pytest.skip("no C compiler (cc) on PATH: the C example FMU (docs/examples/c_oscillator) cannot be built")
    spec = importlib.util.spec_from_file_location("c_oscillator_build", C_EXAMPLE / "build.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (dataclasses look their module up while the file executes)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def c_oscillator_fmus(tmp_path_factory) -> dict[str, Path]:
    """The plain-C example plant, {'tunable': path, 'fixed': path}, compiled once with the system cc."""
    mod = _c_example_builder()
    out = tmp_path_factory.mktemp("c_oscillator")
    return {"tunable": mod.build(out, tunable=True), "fixed": mod.build(out, tunable=False)}


@pytest.fixture(scope="session")
def c_oscillator_fixed_without_snapshots(c_oscillator_fmus, tmp_path_factory) -> Path:
    """The fixed C plant declaring no state snapshots (see :func:`without_snapshots`)."""
    return without_snapshots(c_oscillator_fmus["fixed"], tmp_path_factory.mktemp("cosc_ns") / "COscillatorFixedNS.fmu")


def without_snapshots(fmu: Path, out: Path) -> Path:
    """The FMU with canGetAndSetFMUstate and canSerializeFMUstate declared false (its binary unchanged):
    what many exporting tools give, so the master must run on from each state instead of restoring it."""
    import re
    import zipfile

    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "modelDescription.xml":
                data, n = re.subn(rb'(canGetAndSetFMUstate|canSerializeFMUstate)="true"', rb'\1="false"', data)
                assert n == 2, "both capability flags were expected in the model description"
            dst.writestr(name, data)
    return out


def spread(points: list, k: int) -> list:
    """k points spread evenly along a list, both ends included (a shooting reference costs ~1 s each)."""
    if len(points) <= k:
        return points
    return [points[round(i * (len(points) - 1) / (k - 1))] for i in range(k)]


@pytest.fixture(scope="session")
def c_oscillator_fmi3_fmus(tmp_path_factory) -> dict[str, Path]:
    """The plain-C example plant built as FMI 3.0 co-simulation FMUs from the same model code
    (build.py --fmi3), {'tunable': path, 'fixed': path}, compiled once with the system cc."""
    mod = _c_example_builder()
    out = tmp_path_factory.mktemp("c_oscillator_fmi3")
    return {"tunable": mod.build(out, tunable=True, fmi3=True), "fixed": mod.build(out, tunable=False, fmi3=True)}
