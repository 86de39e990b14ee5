"""Issue 27, items 3-5: an FMU's refusal in its own words, diagnoses from the run's evidence, and every
failure class a named error with what to change, the exit code of docs/cli.md, and no stray file.

Each test runs the command line as a user would (a subprocess, or ``main`` in-process where a failure
is simulated) and checks what the user is told: the cause, the setting to change, the exit code.
"""
import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from cbc_master import cli as cli_module
from cbc_master.records import write_atomic

from test_cbc_master import small_rig

C_RIG = Path(__file__).resolve().parents[1] / "docs" / "examples" / "c_oscillator" / "c_oscillator.rig.toml"
TYRE_RIG = Path(__file__).resolve().parents[1] / "fmu_src" / "tyre_caster.rig.toml"


def cli(*args, env=None, **kw) -> subprocess.CompletedProcess:
    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "cbc_master.cli", *map(str, args)], capture_output=True, text=True,
                          env=e, **kw)


def no_traceback(text: str) -> None:
    assert "Traceback" not in text and not re.search(r'^\s*File "', text, re.M), text


def fix_line(text: str) -> str:
    """The 'what to change' line of an error (one line), or ''."""
    m = re.search(r"^  what to change: (.+)$", text, re.M)
    return m.group(1) if m else ""


def rewritten(src: Path, dst: Path, change) -> Path:
    """A copy of an FMU with change(name, data) applied to each member."""
    with zipfile.ZipFile(src) as s, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as d:
        for name in s.namelist():
            d.writestr(name, change(name, s.read(name)))
    return dst


def c_rig(tmp_path: Path, fmu: Path, **replace: str) -> Path:
    text = C_RIG.read_text().replace('path = "COscillator.fmu"', f'path = "{fmu}"')
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    p = tmp_path / "c.rig.toml"
    p.write_text(text)
    return p


def hopf_rig(tmp_path: Path, hopf_fmu: Path, name: str, *edits: tuple[str, str]) -> Path:
    text = small_rig(tmp_path, hopf_fmu).read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    p = tmp_path / name
    p.write_text(text)
    return p


def stray_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*.tmp")) if folder.exists() else []


# ---- item 3: the FMU's own words, check refuses what trace would die on ---------------------------------
def test_a_guid_that_does_not_match_the_binary_is_refused_by_check_and_trace_in_the_fmus_words(c_oscillator_fmus,
                                                                                               tmp_path):
    fmu = rewritten(c_oscillator_fmus["tunable"], tmp_path / "WrongGuid.fmu",
                    lambda n, d: re.sub(rb'guid="[^"]*"', b'guid="{00000000-1111-2222-3333-444444444444}"', d)
                    if n == "modelDescription.xml" else d)
    rig = c_rig(tmp_path, fmu)
    r = cli("check", "--rig", rig)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "fmi2Instantiate" in r.stderr and "00000000-1111-2222-3333-444444444444" in r.stderr  # the FMU's own line
    assert "FMU log:" in r.stderr and "GUID" in fix_line(r.stderr)
    no_traceback(r.stderr)
    out = tmp_path / "out"
    t = cli("trace", "--rig", rig, "--out", out)
    assert t.returncode == 3, t.stderr
    no_traceback(t.stderr)
    log_lines = [x for x in t.stderr.splitlines() if "00000000-1111-2222-3333-444444444444" in x]
    assert len(log_lines) == 1, t.stderr  # printed once, not by every layer the failure passes
    # refused before any work (the trial instance is brought up before the folder is touched, so an
    # --overwrite of a finished run discards nothing): no branch files, no journal to block the rerun
    assert not list(out.glob("branch*")) and not (out / "journal.jsonl").exists()
    assert stray_files(out) == []


@pytest.mark.parametrize("damage", ["garbage", "wrong class"])
def test_a_binary_that_does_not_load_is_named_by_check_and_trace(c_oscillator_fmus, tmp_path, damage):
    def change(name, data):
        if not name.endswith(".so"):
            return data
        return b"not a shared library\n" * 50 if damage == "garbage" else data[:4] + b"\x01" + data[5:]  # ELFCLASS32

    fmu = rewritten(c_oscillator_fmus["tunable"], tmp_path / "Broken.fmu", change)
    rig = c_rig(tmp_path, fmu)
    cwd = os.getcwd()
    r = cli("check", "--rig", rig)
    assert r.returncode == 3 and "does not load" in r.stderr and "binaries/" in r.stderr, r.stderr
    assert ("ELF class" if damage == "wrong class" else "ELF header") in r.stderr
    assert "rebuild" in fix_line(r.stderr)
    no_traceback(r.stderr)
    t = cli("trace", "--rig", rig, "--out", tmp_path / "out")
    assert t.returncode == 3 and "does not load" in t.stderr, t.stderr
    no_traceback(t.stderr)
    assert os.getcwd() == cwd


def test_start_values_the_tyre_refuses_are_named_once_without_its_internal_traceback(tyre_fmu, tmp_path):
    text = TYRE_RIG.read_text().replace('path = "{build}/TyreCaster.fmu"', f'path = "{tyre_fmu}"')
    text = text.replace("psi0 = 0.0\n", "psi0 = 0.0\nmu_0 = 0.5\n", 1)  # valid alone; refused at initialisation
    rig = tmp_path / "tyre.rig.toml"
    rig.write_text(text)
    r = cli("check", "--rig", rig)
    assert r.returncode == 3, r.stdout + r.stderr
    no_traceback(r.stderr)
    assert [x for x in r.stderr.splitlines() if "mu_0=0.5" in x], r.stderr  # the FMU's reason
    assert "[start]" in fix_line(r.stderr)
    t = cli("trace", "--rig", rig, "--out", tmp_path / "out")
    assert t.returncode == 3, t.stderr
    no_traceback(t.stderr)
    assert len([x for x in t.stderr.splitlines() if "mu_0=0.5" in x]) == 1, t.stderr
    assert "make the [kick] larger" not in t.stderr
    assert len(t.stderr.splitlines()) < 12, t.stderr
    assert "fmi2Terminate" not in r.stderr + t.stderr, t.stderr  # closing the refused instance is no error


def test_an_instance_whose_initialisation_was_refused_is_freed_without_terminate(tyre_fmu):
    """FMI 2.0 allows fmi2Terminate only in stepComplete and stepFailed: after a refused
    exitInitializationMode the instance is still in initializationMode, so close() frees it and adds
    nothing to its log (was: fmi2Terminate, which the tyre FMU refuses with an error line). After a
    successful initialisation close() terminates it, then frees it."""
    from cbc_master.fmu import FMURefused, PlantFMU

    def spied(plant: PlantFMU) -> list[str]:
        calls, slave = [], plant._slave
        terminate, free = slave.terminate, slave.fmi2FreeInstance
        slave.terminate = lambda *a: (calls.append("terminate"), terminate(*a))[1]
        slave.fmi2FreeInstance = lambda *a: (calls.append("free"), free(*a))[1]
        return calls

    plant = PlantFMU(tyre_fmu)
    with pytest.raises(FMURefused, match="exitInitializationMode") as e:
        plant.instantiate({"mu_0": 0.5})  # valid alone; refused at initialisation
    assert any("mu_0=0.5" in line for line in e.value.log)
    log, calls = list(plant.log), spied(plant)
    plant.close()
    assert calls == ["free"] and plant.log == log, plant.log[len(log):]
    plant.instantiate()  # the model description's start values: initialised
    calls = spied(plant)
    plant.close()
    assert calls == ["terminate", "free"]
    assert not [line for line in plant.log if line.startswith(("[3]", "[4]"))], plant.log


# ---- item 4: diagnoses from the evidence -----------------------------------------------------------------
@pytest.mark.parametrize("kd, cause", [("0.01", "too weak"), ("-2.0", "wrong sign")])
def test_gains_that_cannot_hold_the_orbit_are_named_not_taken_for_a_missing_branch(hopf_fmu, tmp_path, kd, cause):
    rig = hopf_rig(tmp_path, hopf_fmu, "gains.toml", ("kd = 2.0", f"kd = {kd}"))
    r = cli("trace", "--rig", rig, "--out", tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err = [x for x in r.stderr.splitlines() if x.startswith("error:")][0]
    assert "no unstable orbit" not in err
    assert "did not follow its target" in err and cause in err and f"kd = {float(kd):g}" in err
    held = re.search(r"A1_target=([\d.e+-]+) the held orbit had A1=([\d.e+-]+)", err)
    assert held and float(held.group(2)) > 100 * float(held.group(1))  # the measured numbers are given
    fix = fix_line(r.stderr)
    assert "gains" in fix and fix not in err  # what to change on its own line, once


def test_a_max_time_too_short_to_measure_a_period_is_named_with_the_numbers(hopf_fmu, tmp_path):
    rig = hopf_rig(tmp_path, hopf_fmu, "short.toml", ("max_time = 60.0", "max_time = 1.5"))
    r = cli("trace", "--rig", rig, "--out", tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err = [x for x in r.stderr.splitlines() if x.startswith("error:")][0]
    assert "no unstable orbit" not in err
    assert "[measure] max_time = 1.5 s" in err and "raise [measure] max_time" in fix_line(r.stderr)
    assert re.search(r"the gate needs \d+", err)


def test_an_open_loop_max_time_too_short_is_not_blamed_on_the_kick(hopf_fmu, tmp_path):
    rig = hopf_rig(tmp_path, hopf_fmu, "olshort.toml", ("max_time = 80.0", "max_time = 2.0"))
    assert cli("check", "--rig", rig).returncode == 0  # (a period of 0.85 s is not known before running)
    r = cli("trace", "--rig", rig, "--out", tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err = [x for x in r.stderr.splitlines() if x.startswith("error:")][0]
    assert "make the [kick] larger" not in err
    assert "[openloop] max_time = 2 s" in err and "raise [openloop] max_time" in fix_line(r.stderr)
    m = re.search(r"at least ([\d.]+) s", fix_line(r.stderr))
    assert m and float(m.group(1)) > 2.0


def test_a_step_that_passes_check_but_aliases_the_period_is_named_with_the_numbers(hopf_fmu, tmp_path):
    rig = hopf_rig(tmp_path, hopf_fmu, "coarse.toml", ("dt = 0.01", "dt = 0.2"))
    assert cli("check", "--rig", rig).returncode == 0  # (the plant declares no default step: dt is not refused)
    r = cli("trace", "--rig", rig, "--out", tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err = [x for x in r.stderr.splitlines() if x.startswith("error:")][0]
    assert "make the [kick] larger" not in r.stderr and "not resolved" in err
    m = re.search(r"the measured period, ([\d.]+) s, is only ([\d.]+) communication steps of dt = 0.2 s", err)
    assert m and float(m.group(2)) == pytest.approx(float(m.group(1)) / 0.2, rel=0.01)  # consistent numbers
    smaller = re.search(r"make \[step\] dt smaller \(at most ([\d.]+) s", fix_line(r.stderr))
    assert smaller and float(smaller.group(1)) < 0.2


@pytest.mark.parametrize("edit, named", [(("dt = 0.01", "dt = 0.5"), "[step] dt=0.5"),
                                         (("max_time = 60.0", "max_time = 0.5"), "[measure] max_time=0.5")])
def test_check_refuses_timing_it_can_know_before_running(c_oscillator_fmus, tmp_path, edit, named):
    rig = c_rig(tmp_path, c_oscillator_fmus["tunable"], **{edit[0]: edit[1]})
    r = cli("check", "--rig", rig)
    assert r.returncode == 2 and named in r.stderr, r.stdout + r.stderr
    assert ("default step" if "dt" in named else "gate") in r.stderr
    limit = re.search(r"use (dt <=|max_time >=) ([\d.]+) s", r.stderr)  # the allowed range, named
    assert limit and (float(limit.group(2)) < 0.5 if "dt" in named else float(limit.group(2)) > 0.5)
    t = cli("trace", "--rig", rig, "--out", tmp_path / "out")  # and trace refuses it before any work
    assert t.returncode == 2 and named in t.stderr


def test_check_brings_the_fmu_up_once_and_says_so(c_oscillator_fmus, tmp_path):
    r = cli("check", "--rig", c_rig(tmp_path, c_oscillator_fmus["tunable"]))
    assert r.returncode == 0 and "fits" in r.stdout and "trial instance" in r.stdout, r.stdout + r.stderr


# ---- item 5: every failure class a named error with what to change ----------------------------------------
def test_write_atomic_leaves_no_temporary_file_on_a_full_disk(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError):
        write_atomic(tmp_path / "branch.csv", "x" * 1000)
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_during_a_run_is_a_named_error_with_exit_3_and_no_stray_file(hopf_fmu, tmp_path, monkeypatch,
                                                                                 capsys):
    rig = small_rig(tmp_path, hopf_fmu)
    out = tmp_path / "out"
    real, calls = os.fsync, [0]

    def filling(fd):  # the disk fills after a few journal lines
        calls[0] += 1
        if calls[0] > 6:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", filling)
    code = cli_module.main(["trace", "--rig", str(rig), "--out", str(out)])
    err = capsys.readouterr().err
    monkeypatch.setattr(os, "fsync", real)
    assert code == 3, err
    assert "error: NoSpace" in err and "free space" in fix_line(err) and "--resume" in fix_line(err)
    no_traceback(err)
    assert stray_files(out) == [] and not list(out.glob(".*.tmp"))


def test_an_unwritable_fmu_cache_folder_is_named_before_any_work(hopf_fmu, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    out = tmp_path / "out"
    r = cli("trace", "--rig", small_rig(tmp_path, hopf_fmu), "--out", out,
            env={"SHIMMY_FMU_CACHE": str(blocker / "cache")})
    assert r.returncode == 2, r.stderr
    assert "FMU cache folder" in r.stderr and "SHIMMY_FMU_CACHE" in fix_line(r.stderr)
    no_traceback(r.stderr)
    assert not (out / "journal.jsonl").exists()  # nothing that blocks the corrected rerun


def _files(folder: Path) -> dict[str, tuple]:
    """Every file in a folder (hidden ones too) with its bytes, inode and modification time: what a
    write, a rename or a rewrite with the same bytes would change."""
    return {p.name: (p.read_bytes(), p.stat().st_ino, p.stat().st_mtime_ns) for p in folder.iterdir() if p.is_file()}


def _read_only(monkeypatch, folder: Path, how: str) -> None:
    """Make `folder` read-only as far as this process can tell. (Simulated: the tests may run as root,
    for whom a file's mode bits do not forbid writing.)

    "file": journal.jsonl is a read-only file (opening it to write: EACCES), the rest writable;
    "mount": the folder is on a read-only mount (creating, writing, renaming or removing anything in it:
    EROFS), and its lock file ``.lock`` is not there (a copy of a finished run, hidden files left out)."""
    import builtins
    import io

    if how == "file":
        from cbc_master import journal as journal_module

        real = builtins.open

        def read_only(file, mode="r", *a, **k):
            if Path(str(file)).name == "journal.jsonl" and any(c in mode for c in "aw+x"):
                raise PermissionError(errno.EACCES, "Permission denied", str(file))
            return real(file, mode, *a, **k)

        monkeypatch.setattr(journal_module, "open", read_only, raising=False)
        return
    assert how == "mount"
    (folder / ".lock").unlink()
    top = folder.resolve()

    def inside(path) -> bool:
        if not isinstance(path, (str, bytes, os.PathLike)):
            return False  # a file descriptor
        return Path(os.fsdecode(path)).resolve().is_relative_to(top)

    def refuse(path):
        raise OSError(errno.EROFS, "Read-only file system", os.fsdecode(path))

    real_open = builtins.open

    def ro_open(file, mode="r", *a, **k):
        if any(c in mode for c in "aw+x") and inside(file):
            refuse(file)
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr(builtins, "open", ro_open)
    monkeypatch.setattr(io, "open", ro_open)  # (pathlib's)
    real_os_open = os.open
    writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC

    def ro_os_open(path, flags, *a, **k):
        if flags & writing and inside(path):
            refuse(path)
        return real_os_open(path, flags, *a, **k)

    monkeypatch.setattr(os, "open", ro_os_open)
    for name in ("mkdir", "rmdir", "unlink", "remove"):
        def guarded(path, *a, _real=getattr(os, name), **k):
            if inside(path):
                refuse(path)
            return _real(path, *a, **k)

        monkeypatch.setattr(os, name, guarded)
    for name in ("replace", "rename"):
        def moved(src, dst, *a, _real=getattr(os, name), **k):
            if inside(src) or inside(dst):
                refuse(dst)
            return _real(src, dst, *a, **k)

        monkeypatch.setattr(os, name, moved)


@pytest.mark.parametrize("how", ["file", "mount"])
def test_a_resume_with_nothing_to_append_succeeds_on_a_read_only_journal_and_changes_nothing(hopf_fmu, tmp_path,
                                                                                            monkeypatch, capsys, how):
    """A finished run resumed where its journal cannot be written (a read-only file, or the whole folder
    on a read-only mount without its lock file): nothing needs appending, so the run reads the journal,
    reports the branch and changes no file (was: NotWritable, exit 3, or exit 2 for the folder)."""
    rig = small_rig(tmp_path, hopf_fmu)
    out = tmp_path / "out"
    assert cli("trace", "--rig", rig, "--out", out).returncode == 0
    branch = json.loads((out / "branch.json").read_text())
    _read_only(monkeypatch, out, how)
    before = _files(out)
    capsys.readouterr()
    code = cli_module.main(["trace", "--rig", str(rig), "--out", str(out), "--resume"])
    captured = capsys.readouterr()
    monkeypatch.undo()
    assert code == 0, captured.err
    assert "error" not in captured.err and f"results in {out}" in captured.out
    assert _files(out) == before  # not a byte, not a rename, not a new file (no lock file made either)
    assert json.loads((out / "branch.json").read_text()) == branch


@pytest.mark.parametrize("how", ["file", "mount"])
def test_a_read_only_journal_that_must_be_appended_to_is_a_named_error_and_changes_nothing(hopf_fmu, tmp_path,
                                                                                           monkeypatch, capsys, how):
    """A run resumed after a kill (its last evaluations not in the journal) where the journal cannot be
    written: stopped at the first append with NotWritable naming the journal (or the lock it cannot
    take), what to change, exit 3, and the journal and branch files as they were (no failed branch
    written beside them)."""
    rig = small_rig(tmp_path, hopf_fmu)
    out = tmp_path / "out"
    assert cli("trace", "--rig", rig, "--out", out).returncode == 0
    journal = out / "journal.jsonl"
    lines = journal.read_text().splitlines(keepends=True)
    assert json.loads(lines[-1])["kind"] == "eval"
    journal.write_text("".join(lines[:-3]))  # as a kill leaves it: the last evaluations are computed again
    _read_only(monkeypatch, out, how)
    before = _files(out)
    capsys.readouterr()
    code = cli_module.main(["trace", "--rig", str(rig), "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    monkeypatch.undo()
    assert code == 3, err
    first = next(line for line in err.splitlines() if line.startswith("error: "))
    assert first.startswith("error: NotWritable: cannot write ") and "journal.jsonl" in first, err
    if how == "mount":
        assert "Read-only file system" in first and "lock" in first
    assert "writable" in fix_line(err)
    no_traceback(err)
    assert _files(out) == before
    assert stray_files(out) == [] and not list(out.glob("branch.failed.*"))


def _children(pid: int) -> list[tuple[int, str]]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                ppid = int(stat.rsplit(")", 1)[1].split()[1])
                if ppid == pid:
                    out.append((int(d.name), (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()))
            except (OSError, ValueError, IndexError):
                continue
    return out


def _wait_for_evals(journal: Path, n: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout and proc.poll() is None:
        if journal.exists() and journal.read_text(errors="replace").count('"kind": "eval"') >= n:
            return
        time.sleep(0.05)
    raise AssertionError("the run ended (or hung) before it had journaled evaluations")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the worker processes in /proc")
def test_a_killed_worker_is_a_named_error_and_the_run_resumes(hopf_fmu, tmp_path):
    rig = small_rig(tmp_path, hopf_fmu)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig), "--out", str(out),
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_evals(out / "journal.jsonl", 1, proc)
        workers = [p for p, cmd in _children(proc.pid) if "spawn_main" in cmd]
        assert workers
        os.kill(workers[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, err
    assert "WorkerDied" in err and "--resume" in fix_line(err)
    no_traceback(err)
    assert json.loads((out / "branch.json").read_text())["meta"]["status"] == "failed"
    assert stray_files(out) == []
    r = cli("trace", "--rig", rig, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr


def test_ctrl_c_writes_the_failed_branch_exits_130_and_the_run_resumes(hopf_fmu, tmp_path):
    rig = small_rig(tmp_path, hopf_fmu)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _wait_for_evals(out / "journal.jsonl", 2, proc)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole process group
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Interrupted" in err and "--resume" in fix_line(err)
    no_traceback(err)
    meta = json.loads((out / "branch.json").read_text())["meta"]
    assert meta["status"] == "failed" and "interrupted" in meta["error"].lower()
    entries = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines() if '"kind": "eval"' in x]
    assert not any("KeyboardInterrupt" in str(e.get("result", {}).get("error")) for e in entries)  # none journaled
    assert stray_files(out) == []
    r = cli("trace", "--rig", rig, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr
