"""A plant FMU written elsewhere may crash its process (a segmentation fault in doStep). With workers it
runs in worker processes: the run then names the crash as the FMU's (the signal its worker died of), says
that a resume meets it again, and keeps what was finished (docs/cli.md, "A plant FMU that crashes")."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_cbc_master import small_rig
from test_diagnoses_and_refusals import fix_line, no_traceback

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "hopf_oscillator"
SCRIPT = "hopf_oscillator_slave_shimmyexample.py"
CRASH_AFTER = 3000  # doStep calls of one process: within its first evaluations, after the FMU's trial


@pytest.fixture(scope="module")
def crashing_fmu(tmp_path_factory) -> Path:
    """The hopf example plant, its doStep made to kill its own process with SIGSEGV after CRASH_AFTER calls."""
    from pythonfmu.builder import FmuBuilder

    tmp = tmp_path_factory.mktemp("crashing")
    text = (EXAMPLE / SCRIPT).read_text()
    old = "    def do_step(self, current_time, step_size):\n"
    assert old in text
    text = text.replace(old, old + (
        "        import os, signal\n"
        "        HopfOscillator._calls = getattr(HopfOscillator, '_calls', 0) + 1\n"
        f"        if HopfOscillator._calls > {CRASH_AFTER}:\n"
        "            os.kill(os.getpid(), signal.SIGSEGV)\n"))
    (tmp / SCRIPT).write_text(text)
    fmu = FmuBuilder.build_FMU(tmp / SCRIPT, dest=tmp / "HopfOscillator.fmu", canGetAndSetFMUstate=True,
                               canSerializeFMUstate=True)
    sys.modules.pop(Path(SCRIPT).stem, None)
    return Path(fmu)


def test_a_plant_fmu_that_crashes_its_worker_is_named_as_the_crash_and_keeps_the_finished_work(crashing_fmu,
                                                                                             tmp_path):
    rig = small_rig(tmp_path, crashing_fmu)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig), "--out", str(out),
                        "--workers", "2"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 3, r.stderr
    [error] = [x for x in r.stderr.splitlines() if x.startswith("error: ")]
    assert error.startswith("error: WorkerDied: a worker process crashed (SIGSEGV)") and "FMU" in error
    assert "same crash" in fix_line(r.stderr) and "cbc-master check" in fix_line(r.stderr)
    no_traceback(r.stderr)
    meta = json.loads((out / "branch.json").read_text())["meta"]
    assert meta["status"] == "failed" and "SIGSEGV" in meta["error"]
    assert (out / "journal.jsonl").read_text().strip()  # the journal is kept for a --resume
