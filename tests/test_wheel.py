"""The wheel is complete: built with `python -m build`, installed alone into a fresh venv outside the
checkout, it builds and validates the FMU and runs `cbc-master reproduce --quick` from an empty folder.

Dependencies come from PyPI or pip's cache; without a network (or when pip cannot install) the tests
are skipped, naming the reason. Cost: ~5 s build, ~35 s install, ~40 s for the quick study.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tarfile
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]

#: what pip/build print when they cannot reach an index (the only failures that skip instead of fail)
OFFLINE = re.compile(r"Could not find a version that satisfies|No matching distribution found|"
                     r"Failed to establish a new connection|Network is unreachable|Temporary failure in name "
                     r"resolution|ProxyError|Connection refused|Read timed out|ConnectionError|SSLError", re.I)

#: files the wheel must carry besides the packages' modules
WHEEL_DATA = ["shimmy_fmu/builder.py", "shimmy_fmu/cli.py", "shimmy_fmu/shimmy_tyrecaster_slave.py",
              "shimmy_fmu/fmu_shim/shim.c", "shimmy_fmu/tyre_caster.rig.toml",
              "shimmy_fmu/examples/hopf_oscillator/hopf_oscillator_slave_shimmyexample.py",
              "shimmy_fmu/examples/hopf_oscillator/build.py", "shimmy_fmu/examples/hopf_oscillator/hopf_oscillator.rig.toml",
              "shimmy_fmu/examples/c_oscillator/c_oscillator.c", "shimmy_fmu/examples/c_oscillator/build.py",
              "shimmy_fmu/examples/c_oscillator/c_oscillator.rig.toml", "tyre_caster/kernel.py", "cbc_master/study.py"]


def _run(cmd, what: str, timeout: float, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, **kw)
    if r.returncode != 0:
        text = r.stdout + r.stderr
        if OFFLINE.search(text):
            pytest.skip(f"{what}: pip cannot reach a package index (no network?): {OFFLINE.search(text).group(0)}")
        pytest.fail(f"{what} failed ({r.returncode}):\n{text[-4000:]}")
    return r


def _clean_env(venv: Path) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP", "PYTHONUSERBASE")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


@pytest.fixture(scope="module")
def dists(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "build", "--outdir", out, ROOT], "python -m build", 900)
    wheel, = out.glob("shimmy_cbc-*.whl")
    sdist, = out.glob("shimmy_cbc-*.tar.gz")
    return {"wheel": wheel, "sdist": sdist}


@pytest.fixture(scope="module")
def venv(dists, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("wheel_venv")
    assert ROOT not in root.parents, "the venv must live outside the checkout"
    v = root / "venv"
    _run([sys.executable, "-m", "venv", v], "python -m venv", 300)
    _run([v / "bin" / "python", "-m", "pip", "install", "-q", dists["wheel"]], "pip install <wheel>", 1200,
         env=_clean_env(v), cwd=root)
    return v


@pytest.fixture
def empty(tmp_path) -> Path:
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_wheel_and_sdist_carry_everything(dists):
    with zipfile.ZipFile(dists["wheel"]) as z:
        names = set(z.namelist())
    missing = [n for n in WHEEL_DATA if n not in names]
    assert not missing, f"missing from the wheel: {missing}"
    for fmu in ("hopf_oscillator/HopfOscillator.fmu", "c_oscillator/COscillator.fmu",
                "c_oscillator/COscillatorFixed.fmu"):  # the prebuilt example FMUs (their rig files name them)
        assert (ROOT / "docs" / "examples" / fmu).is_file(), f"docs/examples/{fmu} missing: run its build.py"
        assert f"shimmy_fmu/examples/{fmu}" in names
    for header in sorted((ROOT / "fmu_src" / "fmu_shim").glob("*.h")):
        assert f"shimmy_fmu/fmu_shim/{header.name}" in names
    assert not [n for n in names if "__pycache__" in n or n.endswith((".pyc", ".nbi", ".nbc"))]
    with tarfile.open(dists["sdist"]) as t:
        sdist = {n.split("/", 1)[1] for n in t.getnames() if "/" in n}
    for n in ("build_fmu.py", "pyproject.toml", "README.md", "fmu_src/fmu_shim/shim.c", "docs/fmu.md",
              "tests/test_wheel.py", "mkdocs.yml"):
        assert n in sdist, f"missing from the sdist: {n}"


def test_the_installed_package_runs_not_the_checkout(venv, empty):
    code = ("import cbc_master, shimmy_fmu, shimmy_fmu.examples, tyre_caster\n"
            "for m in (cbc_master, shimmy_fmu, shimmy_fmu.examples, tyre_caster): print(m.__file__)\n"
            "print(cbc_master.__version__)")
    r = _run([venv / "bin" / "python", "-c", code], "import in the venv", 120, cwd=empty, env=_clean_env(venv))
    *files, version = r.stdout.split()
    for f in files:
        assert Path(f).is_relative_to(venv) and not Path(f).is_relative_to(ROOT), f
    assert version == VERSION


def test_installed_build_fmu_validates_clean_and_matches_the_checkout(venv, empty):
    env = _clean_env(venv)
    r = _run([venv / "bin" / "tyre-caster", "build-fmu", "--out", "fmu"], "tyre-caster build-fmu", 300, cwd=empty,
             env=env)
    fmu = empty / "fmu" / "TyreCaster.fmu"
    assert r.stdout.strip() == str(fmu) and fmu.is_file()
    v = _run([venv / "bin" / "python", "-m", "fmpy", "validate", fmu], "fmpy validate", 300, cwd=empty, env=env)
    assert "No problems found" in v.stdout, v.stdout + v.stderr
    # same sources, same FMU: only the record of the building Python differs from a checkout build
    sys.path.insert(0, str(ROOT))
    try:
        import build_fmu
    finally:
        sys.path.remove(str(ROOT))
    ref = build_fmu.build(empty / "ref")
    with zipfile.ZipFile(fmu) as a, zipfile.ZipFile(ref) as b:
        assert sorted(a.namelist()) == sorted(b.namelist())
        for name in a.namelist():
            if name.endswith((".py", ".xml")):
                assert a.read(name) == b.read(name), name
        assert str(venv) in a.read("resources/shimmy_python.txt").decode()


def test_installed_reproduce_quick_from_an_empty_folder(venv, empty):
    env = _clean_env(venv)
    py = venv / "bin" / "python"
    where = _run([py, "-c", "import shimmy_fmu; from cbc_master.rig_file import build_folder; "
                            "print(shimmy_fmu.RIG_FILE); print(build_folder(shimmy_fmu.RIG_FILE.parent))"],
                 "the packaged rig file", 120, cwd=empty, env=env).stdout.split()
    rig, build = Path(where[0]), Path(where[1])
    assert rig.is_relative_to(venv) and not build.is_relative_to(venv)  # the FMU is built outside site-packages
    try:
        r = _run([venv / "bin" / "cbc-master", "reproduce", "--quick", "--out", "q"], "cbc-master reproduce --quick",
                 900, cwd=empty, env=env)
        report = (empty / "q" / "report.md").read_text()
        assert f"--rig {rig} --quick" in report
        assert (build / "TyreCaster.fmu").is_file(), r.stderr[-2000:]
        assert not list(rig.parent.glob("*.fmu")), "nothing may be written into site-packages"
        assert sorted(p.name for p in empty.iterdir()) == ["q"]
    finally:
        shutil.rmtree(build, ignore_errors=True)  # the per-user cache folder of this (temporary) installation
        try:
            build.parent.rmdir()  # <cache>/build, if nothing else is in it
        except OSError:
            pass


def test_installed_example_rig_files_fit_their_prebuilt_fmus(venv, empty):
    env = _clean_env(venv)
    paths = _run([venv / "bin" / "tyre-caster", "paths"], "tyre-caster paths", 120, cwd=empty, env=env).stdout
    examples = Path(dict(line.split(None, 1) for line in paths.splitlines())["examples"])
    assert examples.is_relative_to(venv)
    for rig in ("c_oscillator/c_oscillator.rig.toml", "hopf_oscillator/hopf_oscillator.rig.toml"):
        r = _run([venv / "bin" / "cbc-master", "check", "--rig", examples / rig], f"cbc-master check {rig}", 300,
                 cwd=empty, env=env)
        assert "fits" in r.stdout
