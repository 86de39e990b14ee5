"""Compile once per machine (issue 10 c): a later process, unpacking the FMU into a new temporary
folder, loads the plant from the stable cache folder and does not compile it again."""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
try:
    from fmu_startup import CHILD  # the benchmark's child process: extract, instantiate, initialise, step
finally:
    sys.path.remove(str(ROOT / "benchmarks"))


def _child(fmu, env) -> str:
    """Run the benchmark's child process; its stdout (numba's cache log with NUMBA_DEBUG_CACHE=1)."""
    out = subprocess.run([sys.executable, "-c", CHILD, str(fmu)], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    json.loads(out.stdout.strip().splitlines()[-1])  # the child got through its steps
    return out.stdout


def _cache_log(stdout: str, what: str) -> list[str]:
    """The files numba's cache log says it `what` ("loaded", "saved") data from or to."""
    return [line.split(f"data {what} ", 1)[1] for line in stdout.splitlines() if f"[cache] data {what} " in line]


def test_a_later_process_loads_the_compiled_plant_from_the_stable_folder(tyre_fmu, tmp_path):
    """What the cache does, not how long it takes (timings: benchmarks/fmu_startup.py): the first process
    copies the plant once and numba compiles and saves it beside the copy; a later process, unpacking
    the FMU into another temporary folder, reuses that copy and loads every compiled function from it:
    numba saves nothing (nothing compiled), no file of the cache changes, no second copy is made."""
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NUMBA_CACHE_DIR")}
    env["SHIMMY_CBC_CACHE"] = str(cache)
    env["NUMBA_DEBUG_CACHE"] = "1"          # numba logs each cache load and each save (a save follows a compile)
    first = _child(tyre_fmu, env)           # compiles
    copies = list((cache / "plant").glob("*/shimmy_tyre_caster_plant"))
    assert len(copies) == 1
    pycache = copies[0] / "__pycache__"
    assert list(pycache.glob("kernel.*.nbi")), "numba wrote no cache beside the copy"
    saved = _cache_log(first, "saved")
    assert saved and all(str(pycache) in f for f in saved), first[-3000:]
    files = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in pycache.iterdir()}
    later = _child(tyre_fmu, env)           # another process, another temporary folder
    assert _cache_log(later, "saved") == [], later[-3000:]          # nothing compiled
    loaded = _cache_log(later, "loaded")
    assert loaded and all(str(pycache) in f for f in loaded), later[-3000:]
    assert {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in pycache.iterdir()} == files
    assert list((cache / "plant").glob("*/shimmy_tyre_caster_plant")) == copies  # the copy reused


def test_an_unwritable_cache_falls_back_to_the_unpacked_fmu(tyre_fmu, tmp_path):
    if os.geteuid() == 0:
        blocker = tmp_path / "not-a-dir"
        blocker.write_text("")              # root ignores permissions: make the root a file instead
        root = blocker / "cache"
    else:
        root = tmp_path / "ro"
        root.mkdir(mode=0o500)
    code = f"""
import os, sys
os.environ["SHIMMY_CBC_CACHE"] = {str(root)!r}
sys.path.insert(0, {str(ROOT)!r})
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from cbc_master.fmu import _LOGS, _callbacks
md = read_model_description({str(tyre_fmu)!r})
s = FMU2Slave(guid=md.guid, unzipDirectory=extract({str(tyre_fmu)!r}), modelIdentifier="TyreCaster", instanceName="ro")
s.instantiate(callbacks=_callbacks(), loggingOn=True)
s.setupExperiment(startTime=0.0)
print([m for m in _LOGS["ro"] if "plant imported" in m][0])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert out.returncode == 0, out.stderr[-3000:]
    assert "no stable cache folder" in out.stdout and "compiles per process" in out.stdout
