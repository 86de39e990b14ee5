"""The tyre FMU in non-Python hosts (issue 10 d): no LD_PRELOAD/PYTHONHOME/PYTHONPATH, clean exit.

tests/fmu_host.c is a small C importer of our own, compiled here with cc against fmpy's FMI headers
and run in fresh processes with an empty environment. Its outputs must equal fmpy's bit for bit.
"""
import math
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

HERE = Path(__file__).resolve().parent
STEPS = 40
RUNS = 5  # 20 of 20 measured by hand (docs/fmu-hosts.md); 5 keep the suite short


def fmi_headers() -> str:
    import fmpy
    return os.path.join(os.path.dirname(fmpy.__file__), "c-code")


@pytest.fixture(scope="module")
def host(tmp_path_factory, tyre_fmu):
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on PATH: the C host test needs one")
    with zipfile.ZipFile(tyre_fmu) as z:
        if "resources/shimmy_python.txt" not in z.namelist():  # written only with the FMU's own binary
            pytest.skip("FMU built without its C binary (no cc)")
        record = z.read("resources/shimmy_python.txt").decode()
    if "libpython=/" not in record:
        pytest.skip("the building Python has no shared libpython: a C host cannot start it (docs/fmu-hosts.md)")
    out = tmp_path_factory.mktemp("host") / "fmu_host"
    subprocess.run([cc, "-O1", "-Wall", f"-I{fmi_headers()}", "-o", str(out), str(HERE / "fmu_host.c"), "-ldl", "-lm"],
                   check=True, capture_output=True, text=True)
    md = read_model_description(str(tyre_fmu))
    unzip = extract(str(tyre_fmu), str(tmp_path_factory.mktemp("unzipped")))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    args = [str(out), unzip, md.coSimulation.modelIdentifier, md.guid] + [
        str(vr[n]) for n in ("V", "M_ctrl", "Omega0", "psi", "Omega")] + [str(STEPS)]
    return args, md, unzip, vr


def run_host(args, env=None):
    return subprocess.run(args, capture_output=True, text=True, timeout=300, env=env if env is not None else {})


def fmpy_reference(md, unzip, vr):
    s = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="ref")
    s.instantiate()
    s.setReal([vr["Omega0"], vr["V"]], [5.0, 1.6])
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    rows = []
    for i in range(STEPS):
        s.setReal([vr["M_ctrl"]], [0.5 * math.sin(0.1 * i)])
        s.doStep(i * 0.005, 0.005)
        rows.append(tuple(s.getReal([vr["psi"], vr["Omega"]])))
    s.terminate()
    s.fmi2FreeInstance(s.component)
    return rows


def test_c_host_in_a_clean_environment_matches_fmpy_and_exits_0(host):
    args, md, unzip, vr = host
    ref = fmpy_reference(md, unzip, vr)
    for run in range(RUNS):
        out = run_host(args)  # env = {}: no LD_PRELOAD, PYTHONHOME, PYTHONPATH, not even PATH/HOME
        assert out.returncode == 0, f"run {run}: exit {out.returncode}\n{out.stderr[-3000:]}"
        lines = out.stdout.splitlines()
        rows = [tuple(float(x) for x in ln.split()[1:]) for ln in lines[:STEPS]]
        assert rows == ref
        assert "replay ok" in lines
        assert lines[-1].startswith("refused V=-1: status 3, V still 1.6")


def test_missing_python_fails_instantiate_with_a_message_saying_what_to_do(host):
    args = host[0]
    out = run_host(args, {"SHIMMY_CBC_PYTHON": "/nonexistent/bin/python3",
                          "SHIMMY_CBC_LIBPYTHON": "/nonexistent/lib/libpython3.11.so.1.0"})
    assert out.returncode == 3, out.stderr
    assert "no Python found" in out.stderr and "SHIMMY_CBC_PYTHON" in out.stderr


def test_python_override_by_environment_variable(host):
    import sysconfig
    args = host[0]
    lib = Path(sysconfig.get_config_var("LIBDIR") or "") / (sysconfig.get_config_var("INSTSONAME") or "")
    if not lib.is_file():
        pytest.skip("this Python has no shared libpython")
    out = run_host(args, {"SHIMMY_CBC_PYTHON": sys.executable})  # libpython found from the executable's prefix
    assert out.returncode == 0, out.stderr[-3000:]


def test_fmpy_command_line_simulate_exits_0_repeatedly(tyre_fmu, tmp_path):
    csv = tmp_path / "torque.csv"
    csv.write_text('"time","M_ctrl"\n0,0\n0.2,0\n0.2,2\n0.4,2\n0.4,0\n1,0\n')
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONHOME")}
    for run in range(3):
        out = subprocess.run([sys.executable, "-m", "fmpy", "simulate", str(tyre_fmu), "--input-file", str(csv),
                              "--start-values", "V", "1.6", "Omega0", "1.0", "--stop-time", "1",
                              "--output-interval", "0.005", "--output-variables", "psi", "Omega",
                              "--output-file", str(tmp_path / f"out{run}.csv")],
                             capture_output=True, text=True, timeout=300, env=env)
        assert out.returncode == 0, f"run {run}: exit {out.returncode}\n{out.stderr[-3000:]}"
        assert len((tmp_path / f"out{run}.csv").read_text().splitlines()) > 100
