"""Issue 27, audit of HEAD: everything that can refuse a run is checked before any file of the earlier
run is discarded; a rig file that is not UTF-8, an empty --out, SIGHUP and a --resume with nothing to
resume are named; an FMU whose Python sources fail to import is not given the GUID advice.

In-process runs of the small Hopf rig (tests/conftest.py fixtures), as tests/test_interrupts_and_refusals.py."""
import os
import shutil
import signal
from pathlib import Path

import pytest

from cbc_master import cli as cli_module

from test_cbc_master import small_rig
from test_diagnoses_and_refusals import C_RIG, cli, fix_line, no_traceback


def error_lines(err: str) -> list[str]:
    return [x for x in err.splitlines() if x.startswith("error: ")]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file() and p.name != ".lock"}


# ---- D1: --overwrite discards nothing when the run is refused ------------------------------------------
def _rig_with_start_parameter(tmp_path: Path, hopf_fmu: Path) -> Path:
    rig = small_rig(tmp_path, hopf_fmu)
    text = rig.read_text()
    rig.write_text(text.replace("[start]", "[start]\nmu = 99", 1))
    return rig


@pytest.mark.parametrize("case", ["signal names the FMU lacks", "the parameter in [start]"])
def test_a_refused_overwrite_keeps_the_finished_run(small_reference_run, hopf_fmu, tmp_path, capsys, case):
    """The rig file does not fit the FMU: exit 2 naming the problem, and the finished run in --out is
    left as it was, byte for byte (was: journal.jsonl and branch.* deleted, a stale plot left)."""
    _, ref_out = small_reference_run
    out = tmp_path / "ow"
    shutil.copytree(ref_out, out)
    before = snapshot(out)
    assert {"journal.jsonl", "branch.csv", "branch.json", "bifurcation.png"} <= set(before)
    rig = C_RIG if case.startswith("signal") else _rig_with_start_parameter(tmp_path, hopf_fmu)
    rc = cli_module.main(["trace", "--rig", str(rig), "--fmu", str(hopf_fmu), "--out", str(out), "--overwrite"])
    err = capsys.readouterr().err
    assert rc == 2, err
    no_traceback(err)
    assert snapshot(out) == before


def test_an_overwrite_that_starts_discards_every_file_of_the_earlier_run(small_reference_run, tmp_path, capsys):
    """A run that really starts replaces the journal and branch files, and drops a failed branch and
    the plot of the earlier run (here: the new run is stopped at its first evaluation, so none of its
    own branch files or plot exist and the old ones must be gone)."""
    import cbc_master.service

    rig, ref_out = small_reference_run
    out = tmp_path / "ow"
    shutil.copytree(ref_out, out)
    (out / "branch.failed.json").write_text("{}")
    old_journal = (out / "journal.jsonl").read_bytes()
    original = cbc_master.service.EvaluationService.evaluate

    def stopped(self, requests):
        raise KeyboardInterrupt

    cbc_master.service.EvaluationService.evaluate = stopped
    try:
        rc = cli_module.main(["trace", "--rig", str(rig), "--out", str(out), "--overwrite"])
    finally:
        cbc_master.service.EvaluationService.evaluate = original
    err = capsys.readouterr().err
    assert rc == 130, err
    assert (out / "journal.jsonl").read_bytes() != old_journal
    assert not (out / "bifurcation.png").exists()
    assert not (out / "branch.failed.json").exists() or (out / "branch.failed.json").read_text() != "{}"


# ---- D4: a rig file that is not UTF-8 --------------------------------------------------------------------
def test_a_rig_file_that_is_not_utf8_is_a_rig_file_problem_naming_the_byte(hopf_fmu, tmp_path, capsys):
    rig = small_rig(tmp_path, hopf_fmu)
    text = rig.read_text()
    rig.write_bytes(("# dt in s, angles in \u00b0\n" + text).encode("latin-1"))
    offset = "# dt in s, angles in ".__len__()
    rc = cli_module.main(["check", "--rig", str(rig)])
    err = capsys.readouterr().err
    assert rc == 2, err
    no_traceback(err)
    assert "rig file problems:" in err and str(rig) in err and f"byte {offset}" in err and "UTF-8" in err, err


# ---- D5: an empty --out --------------------------------------------------------------------------------
def test_an_empty_out_is_a_usage_problem(small_reference_run, tmp_path, capsys, monkeypatch):
    rig, _ = small_reference_run
    monkeypatch.chdir(tmp_path)
    rc = cli_module.main(["trace", "--rig", str(rig), "--out", ""])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "usage problems:" in err and "--out" in err
    assert list(tmp_path.iterdir()) == []


# ---- D6 (a): SIGHUP is a stop signal like SIGTERM --------------------------------------------------------
def test_sighup_stops_the_run_by_name_with_exit_129(small_reference_run, tmp_path, capsys, monkeypatch):
    import cbc_master.service

    rig, _ = small_reference_run
    out = tmp_path / "out"

    def hung_up(self, requests):
        os.kill(os.getpid(), signal.SIGHUP)
        for _ in range(10**6):
            pass
        raise AssertionError("the signal was not delivered")

    monkeypatch.setattr(cbc_master.service.EvaluationService, "evaluate", hung_up)
    rc = cli_module.main(["trace", "--rig", str(rig), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 129, err
    no_traceback(err)
    [line] = error_lines(err)
    assert "SIGHUP" in line and "--resume" in fix_line(err)
    [written] = [p for p in (out / "branch.json", out / "branch.failed.json") if p.exists()]
    assert "SIGHUP" in written.read_text()


# ---- D6 (b): --resume with nothing to resume says so -------------------------------------------------------
def test_a_resume_with_nothing_to_resume_says_it_starts_a_new_run(small_reference_run, tmp_path, capsys,
                                                                   monkeypatch):
    import cbc_master.service

    rig, _ = small_reference_run
    out = tmp_path / "mistyped"
    monkeypatch.setattr(cbc_master.service.EvaluationService, "evaluate",
                        lambda self, requests: (_ for _ in ()).throw(KeyboardInterrupt))
    cli_module.main(["trace", "--rig", str(rig), "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert f"nothing to resume in {out}: starting a new run" in err


# ---- D6 (c): the advice of a refused instance follows the FMU's log ------------------------------------------
def test_a_python_fmu_whose_sources_do_not_import_gets_no_guid_advice(hopf_fmu, tmp_path, capsys):
    from test_diagnoses_and_refusals import rewritten

    fmu = rewritten(hopf_fmu, tmp_path / "Broken.fmu",
                    lambda n, d: d + b"\ndef broken(:\n" if n.startswith("resources/") and n.endswith("example.py")
                    else d)
    # (in a subprocess: a Python FMU whose module fails inside this interpreter can take the process down)
    r = cli("check", "--rig", small_rig(tmp_path, hopf_fmu), "--fmu", fmu)
    err = r.stderr
    assert r.returncode in (2, 3), err
    no_traceback(err)
    assert "SyntaxError" in err
    assert "GUID" not in fix_line(err) and "Python sources" in fix_line(err)


def test_a_flattened_traceback_in_the_log_shows_its_message_and_last_line():
    from cbc_master.fmu import log_summary

    log = ["[4] : importing the slave module 'x' failed: Traceback (most recent call last):\n"
           '  File "/r/x.py", line 3, in <module>\n    import numpyy\nModuleNotFoundError: No module named numpyy']
    [line] = log_summary(log)
    assert "importing the slave module 'x' failed:" in line and "No module named numpyy" in line
    assert 'File "' not in line and "import numpyy" not in line.replace("No module named numpyy", "")
