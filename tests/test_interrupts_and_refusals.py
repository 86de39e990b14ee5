"""Issue 27, round two, loose ends N3-N5: a stop signal (Ctrl-C, SIGTERM) never demotes a finished branch
and is handled the same way whichever it is; refusals name their cause once, under the right heading,
with what to change and the exit code of docs/cli.md.

The runs are the small Hopf rig (a few seconds); signals are sent to a real process where the test is
about their delivery (SIGTERM from `docker stop` or `timeout`), and raised in-process where it is about
what the run does at one point of its sequence (while the plot is drawn).
"""
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from cbc_master import cli as cli_module

from test_cbc_master import branch_numbers, small_rig
from test_diagnoses_and_refusals import _wait_for_evals, cli, fix_line, no_traceback, stray_files

DOCS = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def docs_text() -> str:
    return " ".join(DOCS.read_text().split())


def error_lines(err: str) -> list[str]:
    return [x for x in err.splitlines() if x.startswith("error: ")]


@pytest.fixture(scope="module")
def ref(small_reference_run):
    """A finished run of the small rig."""
    return small_reference_run


# ---- N3: a signal after the branch is written does not demote it -----------------------------------
@pytest.mark.parametrize("how, code, name", [("SIGINT", 130, "Interrupted"), ("SIGTERM", 143, "Terminated")])
def test_a_stop_signal_while_the_plot_is_drawn_keeps_the_finished_branch(ref, tmp_path, monkeypatch, capsys, how,
                                                                        code, name):
    """The signal arrives (delivered to this process, through the handler the command line installs)
    once branch.csv/json are written "ok", while bifurcation.png is drawn: branch.json stays ok, no
    branch.failed.* is written, the error names the signal and the plot that was not made, and a
    --resume makes the plot without recomputing anything (was: exit 130 with branch.failed.* beside an
    ok branch.json and no plot)."""
    import cbc_master.run

    rig, ref_out = ref
    out = tmp_path / "out"

    def signalled(*args, **kw):
        os.kill(os.getpid(), getattr(signal, how))
        for _ in range(10**6):  # the handler raises at the next bytecode
            pass
        raise AssertionError("the signal was not delivered")

    monkeypatch.setattr(cbc_master.run, "bifurcation_plot", signalled)
    rc = cli_module.main(["trace", "--rig", str(rig), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == code, err
    no_traceback(err)
    [line] = error_lines(err)
    assert line.startswith(f"error: {name}") and "bifurcation.png was not made" in line, line
    assert "--resume" in fix_line(err) and "bifurcation.png" in fix_line(err)
    meta = json.loads((out / "branch.json").read_text())["meta"]
    assert meta["status"] == "ok" and meta["error"] is None
    assert branch_numbers(out) == branch_numbers(ref_out)
    assert not list(out.glob("branch.failed.*")) and not (out / "bifurcation.png").exists()
    assert not [p.name for p in out.iterdir() if "bifurcation" in p.name]  # no half-drawn plot either
    journal = (out / "journal.jsonl").read_bytes()
    monkeypatch.undo()
    rc = cli_module.main(["trace", "--rig", str(rig), "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert (out / "bifurcation.png").is_file() and (out / "journal.jsonl").read_bytes() == journal
    assert branch_numbers(out) == branch_numbers(ref_out)
    assert json.loads((out / "branch.json").read_text())["meta"]["status"] == "ok"


def test_a_failure_while_the_plot_is_drawn_keeps_the_finished_branch(ref, tmp_path, monkeypatch, capsys):
    """Not only a signal: a full disk while the plot is written is named (NoSpace, exit 3) and leaves the
    finished branch as it is."""
    import cbc_master.run

    rig, ref_out = ref
    out = tmp_path / "out"

    def full(*args, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(cbc_master.run, "bifurcation_plot", full)
    rc = cli_module.main(["trace", "--rig", str(rig), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 3 and "error: NoSpace" in err, err
    assert json.loads((out / "branch.json").read_text())["meta"]["status"] == "ok"
    assert not list(out.glob("branch.failed.*")) and branch_numbers(out) == branch_numbers(ref_out)


# ---- N4: SIGTERM is handled like Ctrl-C ------------------------------------------------------------
@pytest.mark.parametrize("to", ["process", "group"])
def test_sigterm_is_a_named_error_with_the_failed_branch_and_the_run_resumes(hopf_fmu, tmp_path, to):
    """SIGTERM to the master alone (`docker stop`) or to its process group (`timeout`, a batch scheduler),
    with a pool of two workers: exit 143, `error: Terminated` with what to change, branch.json failed with
    the finished points, the pool shut down (no leaked semaphores), no stray file; --resume finishes
    (was: killed silently, no branch.json, a resource_tracker warning)."""
    rig = small_rig(tmp_path, hopf_fmu)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig), "--out", str(out),
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _wait_for_evals(out / "journal.jsonl", 2, proc)
        if to == "group":
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143, err
    no_traceback(err)
    [line] = error_lines(err)
    assert line.startswith("error: Terminated") and "SIGTERM" in line, err
    assert "--resume" in fix_line(err)
    assert "leaked" not in err and "resource_tracker" not in err and "WorkerDied" not in err, err
    doc = json.loads((out / "branch.json").read_text())
    assert doc["meta"]["status"] == "failed" and doc["meta"]["error"].startswith("Terminated")
    assert stray_files(out) == []
    r = cli("trace", "--rig", rig, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "branch.json").read_text())["meta"]["status"] == "ok"


def test_the_documented_exit_codes_of_the_stop_signals_are_the_commands():
    text = docs_text()
    assert "130 stopped by Ctrl-C (SIGINT, `Interrupted`)" in text
    assert "143 stopped by SIGTERM (`Terminated`" in text
    assert "129 stopped by SIGHUP (`HungUp`" in text
    assert cli_module.STOP_EXIT == {"SIGINT": 130, "SIGTERM": 143, "SIGHUP": 129}


# ---- N5 (a): an --out that cannot be written ---------------------------------------------------------
@pytest.mark.parametrize("cmd", ["reproduce", "noise-study"])
def test_an_out_folder_that_cannot_be_written_is_named_with_what_to_change_and_the_documented_code(
        tmp_path, monkeypatch, capsys, cmd):
    """(Simulated: the tests may run as root, for whom mode bits do not forbid writing.)"""
    def read_only(*args, **kw):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "mkdtemp", read_only)
    out = tmp_path / "results"
    rc = cli_module.main([cmd, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 3, err
    [line] = error_lines(err)
    assert line == f"error: NotWritable: --out {out}: cannot write in {tmp_path} (Read-only file system)"
    assert "writable" in fix_line(err) and "--out" in fix_line(err)
    assert "a file could not be written (`NoSpace`, `NotWritable`; also an `--out` folder that cannot be written " \
           "in, found before any work)" in docs_text()
    assert "3 the run failed" in docs_text()
    assert not out.exists()


# ---- N5 (b): an empty journal is named as one --------------------------------------------------------
@pytest.mark.parametrize("content", [b"", b"\n\n"])
def test_branch_files_beside_an_empty_journal_are_refused_naming_the_empty_journal(ref, tmp_path, content):
    rig, ref_out = ref
    work = tmp_path / "w"
    work.mkdir()
    for name in ("branch.csv", "branch.json"):
        shutil.copy(ref_out / name, work / name)
    (work / "journal.jsonl").write_bytes(content)
    before = {p.name: p.read_bytes() for p in work.iterdir()}
    for resume in (["--resume"], []):
        r = cli("trace", "--rig", rig, "--out", work, *resume)
        assert r.returncode == 4, r.stderr
        assert "but no journal" not in r.stderr, r.stderr
        assert (f"{work} holds the branch files of an earlier run (branch.csv, branch.json) and an empty journal "
                "(journal.jsonl: no meta line, nothing to resume): pass --overwrite to start anew") in r.stderr
        assert {p.name: p.read_bytes() for p in work.iterdir() if p.name != ".lock"} == before


# ---- N5 (c): the cause once, under its name ------------------------------------------------------------
def test_a_failed_trace_prints_its_cause_once(ref, tmp_path, monkeypatch, capsys):
    import cbc_master.run
    from cbc_master.run import TraceFailed

    rig, _ = ref

    def fails(*args, **kw):
        raise TraceFailed("the corrector found a unique-cause-7 (make it stop)")

    monkeypatch.setattr(cbc_master.run, "trace", fails)
    rc = cli_module.main(["trace", "--rig", str(rig), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert err.count("unique-cause-7") == 1, err
    assert error_lines(err)[0].startswith("error: the corrector found a unique-cause-7")


def test_a_dead_worker_pool_is_named_worker_died_once_in_the_message_and_branch_json(ref, tmp_path, monkeypatch,
                                                                                    capsys):
    from concurrent.futures.process import BrokenProcessPool

    import cbc_master.run

    rig, _ = ref

    def died(*args, **kw):
        raise BrokenProcessPool("A process in the process pool was terminated abruptly")

    monkeypatch.setattr(cbc_master.run, "trace", died)
    out = tmp_path / "o"
    rc = cli_module.main(["trace", "--rig", str(rig), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "BrokenProcessPool" not in err and err.count("WorkerDied") == 1, err
    assert error_lines(err)[0].startswith("error: WorkerDied: a worker process ended abruptly")
    meta = json.loads((out / "branch.json").read_text())["meta"]
    assert meta["status"] == "failed" and meta["error"].startswith("WorkerDied: ")


# ---- N5 (d): usage and FMU mistakes under their own heading --------------------------------------------
def test_option_and_fmu_path_mistakes_are_not_called_rig_file_problems(ref, tmp_path, capsys):
    rig, _ = ref
    cases = [(["trace", "--rig", str(rig), "--out", str(tmp_path / "a"), "--resume", "--overwrite"],
              "usage problems:", "--resume and --overwrite exclude each other"),
             (["trace", "--rig", str(rig), "--out", str(tmp_path / "b"), "--fmu", "/nonexistent.fmu"],
              "FMU problems:", "FMU /nonexistent.fmu: not found"),
             (["check", "--rig", str(rig), "--fmu", str(tmp_path)],
              "FMU problems:", "is a folder, expected an .fmu file")]
    for argv, heading, problem in cases:
        rc = cli_module.main(argv)
        err = capsys.readouterr().err
        assert rc == 2, err
        assert "rig file problems" not in err, err
        assert re.search(rf"^error: {re.escape(heading)}\n  - .*{re.escape(problem)}", err, re.M), err
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(rig).read_text().replace("[step]", "[step]\nnonsense_key = 1", 1))
    rc = cli_module.main(["check", "--rig", str(bad)])
    assert rc == 2 and "rig file problems:" in capsys.readouterr().err  # a rig file's own mistake keeps its heading


def test_terminated_is_handled_as_an_interrupt_everywhere_an_interrupt_is():
    from cbc_master.fmu import Terminated

    assert issubclass(Terminated, KeyboardInterrupt)
