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


def _child(fmu, env):
    out = subprocess.run([sys.executable, "-c", CHILD, str(fmu)], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_later_process_loads_the_compiled_plant_from_the_stable_folder(tyre_fmu, tmp_path):
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NUMBA_CACHE_DIR")}
    env["SHIMMY_CBC_CACHE"] = str(cache)
    first = _child(tyre_fmu, env)           # compiles (~13 s on the 2-core machines)
    later = _child(tyre_fmu, env)           # another process, another temporary folder
    copies = list((cache / "plant").glob("*/shimmy_tyre_caster_plant"))
    assert len(copies) == 1
    assert list((copies[0] / "__pycache__").glob("kernel.*.nbi")), "numba wrote no cache beside the copy"
    # measured: 0.3 s + 0.5 s later, against 0.3 s + 13 s for the first process
    assert later["instantiate"] + later["init_and_first_step"] < 3.0, later
    assert later["init_and_first_step"] < first["init_and_first_step"] / 3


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
