"""Runs that never lie and never lose work: named failures, a journal that is never destroyed
implicitly, one run per folder, resume that checks what it resumes, costs that survive a resume,
workers that die with their parent, and kill -9 at random moments."""
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from cbc_master.journal import Journal, JournalError
from cbc_master.rig import RigConfig, RigError
from cbc_master.run import TraceFailed, run_trace

from conftest import build_hopf
from test_cbc_master import branch_numbers, small_rig


def cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cbc_master.cli", *map(str, args)], capture_output=True,
                          text=True, **kw)


def totals(out: Path) -> tuple:
    m = json.loads((out / "branch.json").read_text())["meta"]
    return m["status"], m["evaluations"], round(m["sim_time"], 6), m["restarts"]


@pytest.fixture(scope="module")
def ref(hopf_fmu, tmp_path_factory):
    """An uninterrupted run of the small rig (the reference every other run must equal)."""
    tmp = tmp_path_factory.mktemp("ref")
    rig = small_rig(tmp, hopf_fmu)
    t0 = time.perf_counter()
    REF_PROGRESS.clear()  # this run's lines only, also when the fixture is made again (tests run out of order)
    run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp / "ref", progress=REF_PROGRESS.append)
    return rig, tmp / "ref", time.perf_counter() - t0


REF_PROGRESS: list[str] = []  # the reference run's progress lines


def test_a_new_run_refuses_a_folder_with_a_journal_and_keeps_it(ref):
    rig, out, _ = ref
    before = (out / "journal.jsonl").read_bytes()
    r = cli("trace", "--rig", rig, "--out", out)
    assert r.returncode == 4 and "--resume" in r.stderr and "--overwrite" in r.stderr
    assert (out / "journal.jsonl").read_bytes() == before


def test_overwrite_discards_the_journal_and_the_old_branch_files(ref, tmp_path):
    rig, out, _ = ref
    work = tmp_path / "w"
    shutil.copytree(out, work)
    (work / "branch.csv").write_text("stale")
    run_trace(RigConfig.from_toml(rig), RigConfig.from_toml(rig).fmu, work, overwrite=True, progress=lambda m: None)
    assert branch_numbers(work) == branch_numbers(out)
    assert (work / "branch.csv").read_text() != "stale"


def test_two_runs_into_one_folder_the_second_refuses_at_once(ref, tmp_path):
    rig, out, _ = ref
    work = tmp_path / "busy"
    first = subprocess.Popen([sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig), "--out", str(work)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (work / "journal.jsonl").exists() and time.time() < deadline:
        time.sleep(0.05)
    t0 = time.perf_counter()
    second = cli("trace", "--rig", rig, "--out", work, "--resume")
    assert second.returncode == 4 and "in use by another run" in second.stderr
    assert time.perf_counter() - t0 < 15  # refused before any work
    assert first.wait(timeout=300) == 0
    assert branch_numbers(work) == branch_numbers(out) and totals(work) == totals(out)


def test_corrupt_lines_cost_only_themselves(ref, tmp_path):
    rig, out, _ = ref
    work = tmp_path / "corrupt"
    shutil.copytree(out, work)
    path = work / "journal.jsonl"
    lines = path.read_text().splitlines()
    evals = [i for i, x in enumerate(lines) if '"kind": "eval"' in x]
    k = evals[len(evals) // 2]
    lines[k] = lines[k][: len(lines[k]) // 2]                       # cut in the middle of the file
    lines[evals[1]] = json.dumps({"kind": "eval", "key": 3})        # valid JSON of the wrong shape
    path.write_text("\n" + "\n".join(lines) + "\n")                 # and a blank first line
    n0 = sum('"kind": "eval"' in x for x in path.read_text().splitlines())
    msgs = []
    run_trace(RigConfig.from_toml(rig), RigConfig.from_toml(rig).fmu, work, resume=True, progress=msgs.append)
    assert any(f"line {k + 2}: not JSON" in m for m in msgs), msgs
    assert any(f"line {evals[1] + 2}: an 'eval' entry" in m for m in msgs), msgs
    n1 = sum('"kind": "eval"' in x for x in path.read_text().splitlines())
    assert n1 - n0 == 2                                             # exactly the two damaged ones recomputed
    assert branch_numbers(work) == branch_numbers(out) and totals(work) == totals(out)
    problems = json.loads((work / "branch.json").read_text())["meta"]["journal_problems"]
    assert len(problems) == 2 and any(f"line {k + 2}: not JSON" in m for m in problems), problems  # blank: no problem


def test_resume_checks_the_fmu_and_the_rig_by_content(ref, tmp_path):
    rig, out, _ = ref
    other = build_hopf(tmp_path / "other", with_state=False)       # another build: another file
    r = cli("trace", "--rig", rig, "--out", out, "--resume", "--fmu", other)
    assert r.returncode == 2 and "plant FMU (GUID and file hash)" in r.stderr
    changed = tmp_path / "changed.toml"
    changed.write_text(Path(rig).read_text().replace("A1_step = 0.08", "A1_step = 0.07"))
    r = cli("trace", "--rig", changed, "--out", out, "--resume")
    assert r.returncode == 2 and "rig setting continuation.A1_step: journal 0.08, now 0.07" in r.stderr
    # the same settings by another path spelling, or an identical copy, resume (nothing to do)
    same = tmp_path / "copy.toml"
    same.write_text(Path(rig).read_text())
    work = tmp_path / "again"
    shutil.copytree(out, work)
    for spelling in (same, Path(os.path.relpath(rig, tmp_path))):
        r = cli("trace", "--rig", spelling, "--out", work, "--resume", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    assert branch_numbers(work) == branch_numbers(out) and totals(work) == totals(out)


def test_a_run_with_nothing_to_report_fails_with_the_reason(hopf_fmu, tmp_path):
    text = small_rig(tmp_path, hopf_fmu).read_text().replace("start = { x = 2.0 }", "start = { x = 0.01 }")
    rig = tmp_path / "weak.toml"
    rig.write_text(text)
    r = cli("trace", "--rig", rig, "--out", tmp_path / "o")
    assert r.returncode == 3 and "no stable cycle" in r.stderr and "kick" in r.stderr
    meta = json.loads((tmp_path / "o" / "branch.json").read_text())["meta"]
    assert meta["status"] == "failed" and meta["error"].startswith("TraceFailed: ") and "no stable cycle" in meta["error"]
    with pytest.raises(TraceFailed, match=r"^no stable cycle at mu=-0\.5 from the kick: .*: nothing to continue from "
                                          r"\(make the \[kick\] larger, or move \[openloop\] start\)$"):
        run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp_path / "o2", progress=lambda m: None)
    # the same reason when the sweep runs beside the trace (a pool; known only after the trace's own start)
    with pytest.raises(TraceFailed, match=r"^no stable cycle at mu=-0\.5 from the kick: .*: nothing to continue from "):
        run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp_path / "o3", workers=2, progress=lambda m: None)


def test_bad_paths_are_named_errors(ref, tmp_path):
    rig, _, _ = ref
    (tmp_path / "file").write_text("x")
    (tmp_path / "bad.toml").write_text("[signals\n")
    (tmp_path / "notzip.fmu").write_text("x")
    cases = [(["check", "--rig", tmp_path / "missing.toml"], "not found"),
             (["check", "--rig", tmp_path / "bad.toml"], "not valid TOML"),
             (["check", "--rig", rig, "--fmu", tmp_path / "missing.fmu"], "not found"),
             (["check", "--rig", rig, "--fmu", tmp_path], "is a folder"),
             (["check", "--rig", rig, "--fmu", tmp_path / "notzip.fmu"], "not a zip"),
             (["trace", "--rig", rig, "--out", tmp_path / "file"], "is a file")]
    for args, words in cases:
        r = cli(*args)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)


ME_ONLY = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="m" guid="{8c4e810f-3df3-4a00-8276-176fa3c9f000}">
  <ModelExchange modelIdentifier="m"/>
  <ModelVariables>
    <ScalarVariable name="x" valueReference="0" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure><Outputs><Unknown index="1"/></Outputs></ModelStructure>
</fmiModelDescription>"""
CO_SIMULATION = ME_ONLY.replace("<ModelExchange", "<CoSimulation")
FMI3 = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="m" instantiationToken="{8c4e810f-3df3-4a00-8276-176fa3c9f000}">
  <CoSimulation modelIdentifier="m"/>
  <ModelVariables>
    <Float64 name="time" valueReference="1" causality="independent" variability="continuous"/>
    <Float64 name="x" valueReference="0" causality="output" variability="continuous" initial="exact" start="0"/>
  </ModelVariables>
  <ModelStructure><Output valueReference="0"/></ModelStructure>
</fmiModelDescription>"""


def foreign_fmu(path: Path, description: str, *entries: str) -> Path:
    """An FMU-shaped zip: a model description and empty files at `entries`."""
    import zipfile

    with zipfile.ZipFile(path, "w") as z:
        z.writestr("modelDescription.xml", description)
        for name in entries:
            z.writestr(name, b"")
    return path


def test_fmus_this_master_cannot_drive_are_refused_by_name_before_any_work(ref, tmp_path, capsys):
    """FMUs from elsewhere: model exchange only, FMI 3.0 without an FMI 3.0 binary, a malformed description, binaries for other
    platforms only, sources only. `check` and `trace` say what is wrong (exit 2, no traceback) and
    `trace` makes no output folder."""
    from cbc_master import cli as cli_module
    from cbc_master.fmu import PlantFMU, UnusableFMUError

    rig, _, _ = ref
    cases = [(foreign_fmu(tmp_path / "me.fmu", ME_ONLY), "model exchange only (no <CoSimulation>); "
              "this master drives FMI 2.0 and 3.0 co-simulation FMUs"),
             # (FMI 3.0 names platforms by tuple: an FMI 3.0 binary under FMI 2.0's folder name is no binary)
             (foreign_fmu(tmp_path / "v3.fmu", FMI3, "binaries/linux64/m.so"),
              "no binary for x86_64-linux (binaries/x86_64-linux/m.so); it has linux64"),
             (foreign_fmu(tmp_path / "bad.fmu", CO_SIMULATION[:180]),
              "modelDescription.xml is not a valid FMI model description: "),
             (foreign_fmu(tmp_path / "win.fmu", CO_SIMULATION, "binaries/win64/m.dll", "binaries/darwin64/m.dylib"),
              "no binary for linux64 (binaries/linux64/m.so); it has darwin64, win64"),
             (foreign_fmu(tmp_path / "src.fmu", CO_SIMULATION, "sources/m.c"),
              "it has no binaries (only sources/: build its binary for this platform first)")]
    for fmu, words in cases:
        for args in (["check", "--rig", str(rig), "--fmu", str(fmu)],
                     ["trace", "--rig", str(rig), "--fmu", str(fmu), "--out", str(tmp_path / "o")]):
            assert cli_module.main(args) == 2, args
            err = capsys.readouterr().err
            assert err.startswith(f"error: FMU {fmu}: ") and words in err, err
        assert not (tmp_path / "o").exists()
        with pytest.raises(UnusableFMUError, match=words.replace("(", r"\(").replace(")", r"\)")):
            PlantFMU(fmu)
    r = cli("check", "--rig", rig, "--fmu", tmp_path / "me.fmu")  # the same from the command line
    assert r.returncode == 2 and "model exchange only" in r.stderr and "Traceback" not in r.stderr


def test_options_a_run_cannot_work_with_are_refused_before_any_work(ref, tmp_path, capsys):
    """--workers below 1 or not an integer (were: run serially without a word), an --out that cannot be
    made or written (was: a traceback from mkdir): exit 2 naming the option, nothing made."""
    from cbc_master import cli as cli_module

    rig, _, _ = ref
    for bad in ("0", "-3", "1.5", "two"):
        for cmd in (["trace", "--rig", str(rig), "--out", str(tmp_path / "o")], ["reproduce"], ["noise-study"]):
            with pytest.raises(SystemExit) as e:
                cli_module.main([*cmd, "--workers", bad])
            assert e.value.code == 2
            assert f"argument --workers: must be an integer >= 1 (1: serial), got '{bad}'" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    # (an --out that cannot be written in is NotWritable, exit 3, as docs/cli.md says of unwritable files)
    cases = [(tmp_path / "file" / "sub", f"cannot be made, {tmp_path / 'file'} is not a folder", 2, ""),
             (Path("/proc/no-such-folder/o"), "cannot write in /proc (", 3, "NotWritable: "),  # (even as root)
             (tmp_path / "file", "is a file, expected a folder", 2, "")]
    for cmd in (["trace", "--rig", str(rig)], ["reproduce", "--rig", str(rig)], ["noise-study", "--rig", str(rig)]):
        for out, words, code, name in cases:
            assert cli_module.main([*cmd, "--out", str(out)]) == code
            err = capsys.readouterr().err
            assert err.startswith(f"error: {name}--out {out}: {words}"), (cmd, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # no output folder, no probe left


def test_workers_die_with_their_parent(ref, tmp_path):
    rig, _, _ = ref
    p = subprocess.Popen([sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig), "--out",
                          str(tmp_path / "w"), "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children() -> list[int]:
        out = []
        for d in Path("/proc").iterdir():
            try:
                if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == p.pid:
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
        return out

    deadline = time.time() + 60
    while len(children()) < 2 and time.time() < deadline:
        time.sleep(0.1)
    kids = children()
    assert len(kids) >= 2
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    deadline = time.time() + 10
    while any(Path(f"/proc/{k}").exists() and "Z" not in Path(f"/proc/{k}/stat").read_text().split()[2]
              for k in kids) and time.time() < deadline:
        time.sleep(0.2)
    alive = [k for k in kids if Path(f"/proc/{k}").exists()
             and Path(f"/proc/{k}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    assert alive == []


def test_kill_at_random_moments_then_resume_equals_the_uninterrupted_run(ref, tmp_path):
    """Fault injection: kill -9 at 10 seeded random moments; every resume ends on the reference branch,
    costs included, and no finished journal line is lost."""
    rig, out, t_ref = ref
    rng = random.Random(20261215)
    cmd = [sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig)]
    for i in range(10):
        work = tmp_path / f"k{i}"
        proc = subprocess.Popen(cmd + ["--out", str(work)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(1.0, 1.0 + t_ref))  # imports take about a second
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        journal = work / "journal.jsonl"
        kept = [x for x in journal.read_text().splitlines(keepends=True) if x.endswith("\n")] \
            if journal.exists() else []
        r = subprocess.run(cmd + ["--out", str(work), "--resume"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        after = journal.read_text().splitlines(keepends=True)
        assert after[: len(kept)] == kept  # every complete line survived
        assert branch_numbers(work) == branch_numbers(out) and totals(work) == totals(out)


def test_journal_lock_is_released_on_close(tmp_path):
    j = Journal(tmp_path / "j.jsonl")
    with pytest.raises(JournalError, match="in use"):
        Journal(tmp_path / "j.jsonl", "resume")
    j.close()
    Journal(tmp_path / "j.jsonl", "resume").close()


def test_a_finished_run_says_how_the_parameter_moved_and_why_each_trace_stopped(ref):
    _, out, _ = ref
    meta = json.loads((out / "branch.json").read_text())["meta"]
    assert meta["status"] == "ok" and meta["error"] is None and meta["journal_problems"] == []
    assert (out / "bifurcation.png").stat().st_size > 10_000  # the branch's figure beside its files
    assert meta["parameter_path"] == "tunable: set between steps of one instance"
    # the small rig's sweep window is [-0.6, -0.45]: both traces stop when they leave it, and say so
    assert set(meta["stop_reasons"]) == {"down", "up"}
    assert all(why.startswith("mu left [-0.6, -0.45]") for why in meta["stop_reasons"].values())
    # the progress said the same, once per direction
    assert [m for m in REF_PROGRESS if m.startswith(("trace down: ", "trace up: "))] == [
        f"trace {d}: {meta['stop_reasons'][d]}" for d in ("down", "up")]


def test_a_finished_runs_files_name_its_parameter_rig_and_plant(ref, hopf_fmu):
    """branch.json's meta and the journal's meta line say which parameter, rig file and FMU made them
    (the journal's FMU path is the one given, beside its GUID and hash)."""
    rig, out, _ = ref
    cfg = RigConfig.from_toml(rig)
    meta = json.loads((out / "branch.json").read_text())["meta"]
    assert meta["status"] == "ok" and meta["parameter"] == cfg.parameter == "mu"
    assert meta["rig"] == cfg.source and meta["fmu"] == str(hopf_fmu)
    first = json.loads((out / "journal.jsonl").read_text().splitlines()[0])
    assert first["kind"] == "meta" and first["fmu_path"] == str(hopf_fmu)


def test_the_progress_names_the_branch_start_with_its_orbit_and_label(ref):
    rig, out, _ = ref
    p0 = next(p for p in json.loads((out / "branch.json").read_text())["points"] if p["note"].startswith("branch start"))
    assert f"branch start: mu={p0['parameter']:.5g} A1={p0['A1']:.5g} ({p0['stability']})" in REF_PROGRESS
    assert not any(m.startswith("fixed parameter") for m in REF_PROGRESS)  # tunable: no new instances


def test_the_cbc_points_are_numbered_along_the_branch_from_its_start(ref):
    """seq: 0 at the branch start, -1, -2, ... down towards the Hopf point, 1, 2, ... up, in the order
    each trace found them (what the plots and the noise study sort the branch by)."""
    _, out, _ = ref
    doc = json.loads((out / "branch.json").read_text())
    cbc = [p for p in doc["points"] if p["branch"] == "cbc"]
    starts = [p for p in cbc if p["note"].startswith("branch start")]
    assert [p["seq"] for p in starts] == [0]
    down = [p["seq"] for p in cbc if p["seq"] < 0]
    up = [p["seq"] for p in cbc if p["seq"] > 0]
    assert down == list(range(-1, -len(down) - 1, -1)) and up == list(range(1, len(up) + 1))
    assert len(down) >= 1 and len(up) >= 1 and len(down) + len(up) + 1 == len(cbc)


def test_the_rig_files_continuation_settings_reach_both_traces(hopf_fmu, tmp_path, monkeypatch):
    """[continuation] arclength = false (the seed's fixed-amplitude steps) and the sweep's window reach
    the trace of each direction (the trace itself stubbed: what it is asked is the point here)."""
    import cbc_master.run

    rig = small_rig(tmp_path, hopf_fmu)
    rig.write_text(rig.read_text().replace("[continuation]", "[continuation]\narclength = false"))
    asked = []

    def fake_trace(service, start, direction, *args, **kw):
        asked.append((direction, kw))
        return [], "stub"

    monkeypatch.setattr(cbc_master.run, "trace", fake_trace)
    cfg = RigConfig.from_toml(rig)
    assert cfg.continuation.arclength is False
    with pytest.raises(TraceFailed, match="did not continue from its start"):  # the stub traces nothing
        run_trace(cfg, hopf_fmu, tmp_path / "o", progress=lambda m: None)
    assert [d for d, _ in asked] == [-1, +1]
    for _, kw in asked:
        assert kw["arclength"] is False and kw["max_points"] == 2
        assert kw["parameter_window"] == (cfg.openloop.down_to, cfg.openloop.up_to)


def test_a_start_beyond_the_fold_fails_naming_it_and_keeps_the_whole_sweep(hopf_fmu, tmp_path):
    """continuation.start on the sweep's grid but past the fold (the example plant's is at mu = -0.99916 by
    shooting): the sweep finds the stable branch and the fold, the kick at the start dies out, so the
    run fails (exit 3 from the CLI) with the reason, and branch.json keeps every sweep point."""
    import hopf_reference

    text = small_rig(tmp_path, hopf_fmu).read_text().replace("down_to = -0.6", "down_to = -1.2")
    text = text.replace("start = -0.5\nA1_step", "start = -1.2\nA1_step")
    rig = tmp_path / "beyond.toml"
    rig.write_text(text)
    with pytest.raises(TraceFailed) as e:
        run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp_path / "o", progress=lambda m: None)
    assert str(e.value).startswith("the unstable branch could not be entered: no stable orbit at mu=-1.2 to "
                                   "start from: no stable cycle at mu=-1.2 from the kick")
    assert str(e.value).endswith(f"(the stable branch is in {tmp_path / 'o' / 'branch.json'})")
    doc = json.loads((tmp_path / "o" / "branch.json").read_text())
    meta = doc["meta"]
    assert meta["status"] == "failed" and meta["error"] == f"TraceFailed: {e.value}"
    assert meta["stop_reasons"]["start"].startswith("no stable orbit at mu=-1.2")
    (alive, gone), = meta["fold_bracket_open_loop"]
    assert gone < hopf_reference.fold() < alive and alive - gone < 0.01
    pts = doc["points"]
    assert pts and {p["branch"] for p in pts} == {"stable-openloop"}
    assert min(p["parameter"] for p in pts) == alive and max(p["parameter"] for p in pts) == pytest.approx(-0.45)
    from cbc_master import cli as cli_module

    assert cli_module.main(["trace", "--rig", str(rig), "--out", str(tmp_path / "o2")]) == 3


def test_a_trace_that_raises_keeps_the_finished_sweep_in_branch_json(hopf_fmu, tmp_path, monkeypatch):
    """A failure inside the continuation (here: the trace raises) ends the run with status "failed",
    the error by type, and what was finished (the open-loop sweep, the branch start), never an empty branch."""
    import cbc_master.run

    def broken_trace(*args, **kw):
        raise RuntimeError("corrector blew up")

    monkeypatch.setattr(cbc_master.run, "trace", broken_trace)
    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    said = []
    with pytest.raises(RuntimeError, match="corrector blew up"):
        run_trace(cfg, hopf_fmu, tmp_path / "o", progress=said.append)
    assert said[-1] == (f"trace failed; what was finished is in "
                        f"{tmp_path / 'o' / 'branch.json'} and the journal")
    doc = json.loads((tmp_path / "o" / "branch.json").read_text())
    assert doc["meta"]["status"] == "failed" and doc["meta"]["error"] == "RuntimeError: corrector blew up"
    sweep = [p for p in doc["points"] if p["branch"] == "stable-openloop"]
    cbc = [p for p in doc["points"] if p["branch"] == "cbc"]
    assert sweep and len(sweep) + len(cbc) == len(doc["points"])
    assert [p["note"] for p in cbc] == ["branch start from the stable orbit"]  # entered before the trace raised


def test_a_branch_that_never_leaves_its_start_is_a_failure_not_a_success(hopf_fmu, tmp_path, monkeypatch):
    """One CBC point is not a branch: when neither direction continues from the branch start, the run fails
    (exit 3 from the CLI) naming both directions' reasons, and branch.json keeps the sweep and the start."""
    import cbc_master.run
    from cbc_master import cli as cli_module

    reasons = {-1: "no root near mu=-0.5, A1_target=0.4", +1: "mu left [-0.6, -0.45] (-0.68)"}
    monkeypatch.setattr(cbc_master.run, "trace", lambda service, start, direction, *a, **kw: ([], reasons[direction]))
    rig = small_rig(tmp_path, hopf_fmu)
    with pytest.raises(TraceFailed) as e:
        run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp_path / "o", progress=lambda m: None)
    msg = str(e.value)
    assert msg.startswith("the unstable branch did not continue from its start (mu=")
    assert f"down: {reasons[-1]}; up: {reasons[+1]}" in msg
    doc = json.loads((tmp_path / "o" / "branch.json").read_text())
    assert doc["meta"]["status"] == "failed" and doc["meta"]["error"] == f"TraceFailed: {msg}"
    assert [p["note"] for p in doc["points"] if p["branch"] == "cbc"] == ["branch start from the stable orbit"]
    assert any(p["branch"] == "stable-openloop" for p in doc["points"])
    assert cli_module.main(["trace", "--rig", str(rig), "--out", str(tmp_path / "o2")]) == 3
