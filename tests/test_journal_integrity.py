"""A journal with integrity (issue 27, items 1, 2, 6, 8): every line carries its format version, the
fingerprint of the run that wrote it and a checksum; a damaged line, valid JSON or not, costs only
itself (reported by number, recomputed), a damaged meta line is rebuilt from the rig file and FMU
when the intact entries' fingerprints match, a refused run leaves nothing that blocks its corrected
rerun, branch files are never overwritten silently nor shrunk by a failed run, and costs are summed
in an order-independent way (serial = pool to the bit)."""
import builtins
import errno
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbc_master import journal as journal_module
from cbc_master.journal import FORMAT, Journal, JournalError, JournalNotWritable, checksum
from cbc_master.rig import RigConfig, RigError
from cbc_master.run import run_trace

from test_cbc_master import branch_numbers, small_rig


def cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cbc_master.cli", *map(str, args)], capture_output=True,
                          text=True, **kw)


def totals(out: Path) -> tuple:
    m = json.loads((out / "branch.json").read_text())["meta"]
    return m["status"], m["evaluations"], m["sim_time"], m["restarts"]


@pytest.fixture(scope="module")
def ref(small_reference_run):
    """An uninterrupted run of the small rig: what every repaired resume must equal."""
    return small_reference_run


def copy_of(ref_out: Path, to: Path) -> tuple[Path, list[str]]:
    shutil.copytree(ref_out, to)
    return to / "journal.jsonl", (to / "journal.jsonl").read_text().splitlines()


def flip_in_key(line: str, key: str) -> str:
    """The line with one letter of a key's name changed (still valid JSON)."""
    at = line.index(f'"{key}"') + 1
    return line[:at] + chr(ord(line[at]) ^ 0x20) + line[at + 1:]


def pt(parameter: float, A1: float):
    """A whole branch point (every field), as a sweep writes it."""
    import math

    from cbc_master.records import PointRecord

    nan = math.nan
    return PointRecord("cbc", "bracket", parameter, A1, A1, 0.0, 2.0, A1, "unstable", "test", nan, nan, nan, nan,
                       0.0, 0.1, 0.2, 1.0, 0.1, 0.2, 0.05, 0.05, True, 2, 10.0, 0.5)


def evals_in(path: Path) -> int:
    return sum('"kind": "eval"' in x for x in path.read_text().splitlines())


# ---- the line format ------------------------------------------------------------------------------
def test_every_line_carries_its_format_version_run_fingerprint_and_checksum(tmp_path):
    path = tmp_path / "j.jsonl"
    j = Journal(path, stamp={"rig": "r1", "fmu": "f1", "corrector": "bracket"})
    entry = {"kind": "eval", "key": "a", "result": {"A1": 0.25, "records": {"x": float("nan")}}}
    j.append(entry)
    j.close()
    line = json.loads(path.read_text())
    assert line["v"] == FORMAT == 2 and line["run"] == {"rig": "r1", "fmu": "f1", "corrector": "bracket"}
    digest = line.pop("sha256")
    assert digest == checksum(line) and len(digest) == 64
    r = Journal(path, "resume")
    assert r.problems == [] and r.notes == [] and json.dumps(r.entries) == json.dumps([entry])  # without v/run/sha256
    assert r.stamps == [{"rig": "r1", "fmu": "f1", "corrector": "bracket"}]
    r.close()
    with pytest.raises(ValueError, match=r"may not use the keys \['sha256'\]"):
        Journal(tmp_path / "k.jsonl").append({"kind": "x", "sha256": "mine"})


def test_valid_json_with_a_changed_digit_or_a_flipped_key_is_reported_by_line_and_dropped(tmp_path):
    path = tmp_path / "j.jsonl"
    j = Journal(path)
    for k in "abcdef":
        j.append({"kind": "eval", "key": k, "result": {"A1": 0.123456, "omega": 2.5}})
    j.close()
    lines = path.read_text().splitlines()
    lines[1] = lines[1].replace("0.123456", "0.123457")            # a digit inside a result
    lines[3] = flip_in_key(lines[3], "omega")                       # a byte inside a key: "oMega"
    lines[4] = lines[4].replace('"v": 2', '"v": 3')                 # a format this master does not know
    path.write_text("\n".join(lines) + "\n")
    for line in (lines[1], lines[3], lines[4]):
        json.loads(line)                                            # each still valid JSON
    r = Journal(path, "resume")
    assert set(r.evals) == {"a", "c", "f"}
    assert r.problems == [
        "j.jsonl line 2: checksum does not match (the line was changed after it was written); skipped, recomputed",
        "j.jsonl line 4: checksum does not match (the line was changed after it was written); skipped, recomputed",
        "j.jsonl line 5: checksum does not match (the line was changed after it was written); skipped, recomputed"]
    r.close()


def test_a_format_1_line_with_a_damaged_key_name_is_dropped_not_crashed_on(tmp_path):
    """Lines written before checksums are taken as legacy (with a note); a byte flipped inside a key of one
    gives a name its reader does not know, or a key twice: reported, never handed on."""
    from dataclasses import asdict

    point = asdict(pt(1.0, 0.5))
    good = {"kind": "sweep", "points": [point], "lost": [[1.0, 0.9]], "cost": {"evaluations": 1}, "failure": None}
    unknown = json.loads(flip_in_key(json.dumps(good), "omega"))
    twice = json.dumps(good).replace('"A0"', '"A1"')                 # '0' -> '1': one bit, a key twice
    path = tmp_path / "j.jsonl"
    path.write_text("\n".join([json.dumps(good), json.dumps(unknown), twice,
                               json.dumps({"kind": "eval", "key": "k", "result": {"A1": 1.0, "oMega": 2.0}})]) + "\n")
    r = Journal(path, "resume")
    assert json.dumps(r.entries) == json.dumps([good])
    assert r.problems == ["j.jsonl line 2: a 'sweep' point with unknown fields ['Omega']; skipped, recomputed",
                          "j.jsonl line 3: the key 'A1' twice in one object (a damaged key); skipped, recomputed",
                          "j.jsonl line 4: an 'eval' result with unknown fields ['oMega']; skipped, recomputed"]
    assert r.notes == ["j.jsonl: line 1 of format 1 (written before checksums) taken unverified: a changed digit "
                       "in them cannot be detected (--overwrite recomputes them)"]
    r.close()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7))
def test_any_bit_flipped_costs_at_most_its_line_and_is_never_trusted(tmp_path, where, bit):
    """One bit flipped anywhere in a line: the loaded journal holds every other entry unchanged, and the
    damaged line's entry either reads back equal (a flip that changes nothing, "1e5" -> "1E5") or is
    reported by its number; never another value, never an exception."""
    path = tmp_path / "j.jsonl"
    entries = [{"kind": "eval", "key": f"k{i}", "result": {"A1": 0.1 * i + 1e-7, "omega": 2.0 + i, "ok": True,
                                                             "series": [1.5e-3, -2.0], "note": "fine"}}
               for i in range(4)]
    j = Journal(path, "overwrite", stamp={"rig": "r", "fmu": "f", "corrector": "c"})
    for e in entries:
        j.append(e)
    j.close()
    data = bytearray(path.read_bytes())
    starts = [0] + [i + 1 for i, b in enumerate(data) if b == 0x0A][:-1]
    k = int(where * len(entries))
    end = data.index(0x0A, starts[k])
    i = starts[k] + int(where * len(entries) % 1 * (end - starts[k]))
    data[i] ^= 1 << bit
    path.write_bytes(bytes(data))
    r = Journal(path, "resume")
    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # noqa: E731 (nan-aware)
    others = [e for n, e in enumerate(entries) if n != k]
    kept = [e for e in r.entries if not same(e, entries[k])]
    assert len(kept) == len(others) and all(same(a, b) for a, b in zip(kept, others))
    if len(r.entries) == len(others):
        assert r.problems and all(f"line {k + 1}" in p or f"line {k + 2}" in p for p in r.problems), r.problems
    r.close()


# ---- a damaged journal of a real run: resume repairs it ------------------------------------------
def test_a_damaged_sweep_entry_is_recomputed_not_a_traceback(ref, tmp_path):
    """Bytes flipped inside a key of the sweep's entry (still valid JSON): the resume reports the line,
    recomputes the sweep and ends on the reference branch (was: a TypeError traceback on every resume,
    and the finished branch files overwritten with an empty branch)."""
    rig, out = ref
    path, lines = copy_of(out, tmp_path / "w")
    k = next(i for i, x in enumerate(lines) if '"kind": "sweep"' in x)
    lines[k] = flip_in_key(lines[k], "omega")
    path.write_text("\n".join(lines) + "\n")
    r = cli("trace", "--rig", rig, "--out", tmp_path / "w", "--resume")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert f"journal: journal.jsonl line {k + 1}: checksum does not match" in r.stderr
    assert branch_numbers(tmp_path / "w") == branch_numbers(out) and totals(tmp_path / "w") == totals(out)
    problems = json.loads((tmp_path / "w" / "branch.json").read_text())["meta"]["journal_problems"]
    assert [p.split(":")[0] for p in problems] == [f"journal.jsonl line {k + 1}"]


def test_a_changed_digit_in_a_result_is_recomputed_not_trusted(ref, tmp_path):
    rig, out = ref
    path, lines = copy_of(out, tmp_path / "w")
    evals = [i for i, x in enumerate(lines) if '"kind": "eval"' in x]
    k = evals[len(evals) // 2]
    entry = json.loads(lines[k])
    a1 = repr(entry["result"]["A1"])
    at = a1.index(".") + 2                                          # a digit that changes the value
    changed = a1[:at] + ("1" if a1[at] != "1" else "2") + a1[at + 1:]
    assert float(changed) != entry["result"]["A1"]
    assert f'"A1": {a1}' in lines[k]
    lines[k] = lines[k].replace(f'"A1": {a1}', f'"A1": {changed}', 1)
    path.write_text("\n".join(lines) + "\n")
    n0 = evals_in(path)
    said = []
    run_trace(RigConfig.from_toml(rig), RigConfig.from_toml(rig).fmu, tmp_path / "w", resume=True, progress=said.append)
    assert f"journal: journal.jsonl line {k + 1}: checksum does not match (the line was changed after it was " \
           "written); skipped, recomputed" in said
    assert evals_in(path) == n0 + 1                                # that one evaluation computed again
    assert branch_numbers(tmp_path / "w") == branch_numbers(out) and totals(tmp_path / "w") == totals(out)


def test_a_damaged_meta_line_is_rebuilt_when_the_entries_fingerprints_match(ref, tmp_path):
    """The first line damaged (a flipped key, or cut to garbage): the resume rebuilds the meta line from
    the rig file and FMU, which match every intact entry's fingerprint, recomputes nothing and says so;
    no "rig file problems", no advice to discard the journal (was: exit 2 advising --overwrite)."""
    rig, out = ref
    for name, damage in (("flipped", lambda x: flip_in_key(x, "rig_settings")), ("garbage", lambda x: x[:40])):
        path, lines = copy_of(out, tmp_path / name)
        lines[0] = damage(lines[0])
        path.write_text("\n".join(lines) + "\n")
        n0 = evals_in(path)
        r = cli("trace", "--rig", rig, "--out", tmp_path / name, "--resume")
        assert r.returncode == 0, r.stderr
        assert "rig file problems" not in r.stderr and "--overwrite" not in r.stderr
        assert "journal: journal.jsonl line 1: " in r.stderr
        assert (f"journal: no intact meta line; rebuilt from the rig file and FMU, which match the fingerprints of "
                f"its {n0 + 1} intact entries") in r.stderr
        assert evals_in(path) == n0
        assert branch_numbers(tmp_path / name) == branch_numbers(out) and totals(tmp_path / name) == totals(out)
        meta = [json.loads(x) for x in path.read_text().splitlines()[1:] if '"kind": "meta"' in x]
        assert len(meta) == 1 and meta[0]["rig"] == RigConfig.from_toml(rig).fingerprint()
        again = cli("trace", "--rig", rig, "--out", tmp_path / name, "--resume")  # the rebuilt line is used
        assert again.returncode == 0 and "rebuilt" not in again.stderr, again.stderr


def test_a_damaged_meta_line_with_other_settings_is_refused_naming_them(ref, tmp_path):
    rig, out = ref
    path, lines = copy_of(out, tmp_path / "w")
    lines[0] = lines[0][:40]
    path.write_text("\n".join(lines) + "\n")
    before = path.read_bytes()
    changed = tmp_path / "changed.toml"
    changed.write_text(Path(rig).read_text().replace("A1_step = 0.08", "A1_step = 0.07"))
    with pytest.raises(RigError) as e:
        run_trace(RigConfig.from_toml(changed), RigConfig.from_toml(rig).fmu, tmp_path / "w", resume=True,
                  progress=lambda m: None)
    assert e.value.problems[0].startswith(f"--resume into {tmp_path / 'w'}: the journal's meta line is damaged and "
                                          "its intact entries were made with other settings")
    was, now = RigConfig.from_toml(rig).fingerprint()[:16], RigConfig.from_toml(changed).fingerprint()[:16]
    assert e.value.problems[1:] == [f"rig settings (fingerprint): entries {was!r}, now {now!r}"]
    assert path.read_bytes() == before
    Journal(path, "resume").close()  # the refusal released the folder


def test_a_format_1_journal_is_resumed_as_legacy_with_a_note(ref, tmp_path):
    """A journal written before checksums (no v, run, sha256) is taken unverified, and the resume says so."""
    rig, out = ref
    path, lines = copy_of(out, tmp_path / "w")
    old = []
    for x in lines:
        e = json.loads(x)
        old.append(json.dumps({k: v for k, v in e.items() if k not in ("v", "run", "sha256")}))
    path.write_text("\n".join(old) + "\n")
    said = []
    run_trace(RigConfig.from_toml(rig), RigConfig.from_toml(rig).fmu, tmp_path / "w", resume=True, progress=said.append)
    assert (f"journal: journal.jsonl: {len(old)} lines (1-{len(old)}) of format 1 (written before checksums) taken "
            "unverified: a changed digit in them cannot be detected (--overwrite recomputes them)") in said
    assert branch_numbers(tmp_path / "w") == branch_numbers(out) and totals(tmp_path / "w") == totals(out)


def test_a_checksum_stripped_from_lines_of_a_checksummed_journal_is_damage_not_legacy(ref, tmp_path):
    """Lines of a finished run's journal (format 2) with v, run and sha256 deleted and their results
    changed: they are not format 1 (the journal's meta line is format 2), so each is reported by its
    number, dropped and recomputed, and the branch is the reference one (was: "20 lines of format 1 taken
    unverified", another branch, status ok with no journal problem)."""
    rig, out = ref
    path, lines = copy_of(out, tmp_path / "w")
    assert json.loads(lines[0])["kind"] == "meta" and json.loads(lines[0])["v"] == FORMAT
    evals = [i for i, x in enumerate(lines) if '"kind": "eval"' in x]
    assert len(evals) >= 12
    picked = evals[len(evals) // 2 - 5: len(evals) // 2 + 5]      # ten consecutive evaluations
    for k in picked:
        e = {key: v for key, v in json.loads(lines[k]).items() if key not in ("v", "run", "sha256")}
        e["result"]["A1"] *= 1.01
        lines[k] = json.dumps(e)
    path.write_text("\n".join(lines) + "\n")
    r = cli("trace", "--rig", rig, "--out", tmp_path / "w", "--resume")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert "taken unverified" not in r.stderr and "format 1" not in r.stderr, r.stderr
    for k in picked:
        assert f"journal: journal.jsonl line {k + 1}: no checksum" in r.stderr, r.stderr
    assert branch_numbers(tmp_path / "w") == branch_numbers(out) and totals(tmp_path / "w") == totals(out)
    problems = json.loads((tmp_path / "w" / "branch.json").read_text())["meta"]["journal_problems"]
    assert [p.split(":")[0] for p in problems] == [f"journal.jsonl line {k + 1}" for k in picked]


def test_only_the_format_1_lines_that_a_format_1_journal_began_with_are_legacy(tmp_path):
    """A journal begun in format 1 and continued by this master: its old lines (first) are legacy, with a
    note; a line without a checksum after a checksummed one, or anywhere in a journal whose meta line is
    checksummed, is damage."""
    old = [{"kind": "meta", "rig": "r"}, {"kind": "eval", "key": "a", "result": {"A1": 1.0}}]
    path = tmp_path / "j.jsonl"
    path.write_text("".join(json.dumps(e) + "\n" for e in old))
    j = Journal(path, "resume")
    j.append({"kind": "eval", "key": "b", "result": {"A1": 2.0}})
    j.close()
    with open(path, "a") as f:
        f.write(json.dumps({"kind": "eval", "key": "c", "result": {"A1": 3.0}}) + "\n")
    r = Journal(path, "resume")
    assert set(r.evals) == {"a", "b"}
    assert r.notes == ["j.jsonl: 2 lines (1-2) of format 1 (written before checksums) taken unverified: a changed "
                       "digit in them cannot be detected (--overwrite recomputes them)"]
    assert len(r.problems) == 1 and r.problems[0].startswith("j.jsonl line 4: no checksum") \
        and r.problems[0].endswith("skipped, recomputed")
    r.close()
    path2 = tmp_path / "k.jsonl"
    j = Journal(path2)
    j.append({"kind": "meta", "rig": "r"})
    j.close()
    with open(path2, "a") as f:
        f.write(json.dumps({"kind": "eval", "key": "a", "result": {"A1": 1.0}}) + "\n")
    r = Journal(path2, "resume")
    assert r.evals == {} and r.notes == [] and [p.split(":")[0] for p in r.problems] == ["k.jsonl line 2"]
    assert "its meta line is of format 2" in r.problems[0]
    r.close()


def test_entries_of_another_run_are_dropped_by_their_fingerprint(tmp_path):
    path = tmp_path / "j.jsonl"
    mine, theirs = {"rig": "a", "fmu": "b", "corrector": "c"}, {"rig": "x", "fmu": "b", "corrector": "c"}
    for stamp, key in ((mine, "k1"), (theirs, "k2"), (mine, "k3")):
        j = Journal(path, "resume", stamp=stamp)
        j.append({"kind": "eval", "key": key, "result": {}})
        j.close()
    j = Journal(path, "resume", stamp=mine)
    j.drop_foreign()
    assert set(j.evals) == {"k1", "k3"} and [e["key"] for e in j.entries] == ["k1", "k3"]
    assert j.problems == [f"j.jsonl line 2: made by another run (its fingerprint {theirs!r}, this run's {mine!r}); "
                          "skipped, recomputed"]
    j.close()


def test_a_line_joined_from_another_runs_journal_is_reported_and_not_used(ref, tmp_path):
    """An intact line (its checksum right) of another run with the same request key, joined to the
    journal (two runs' journals concatenated): the resume reports it by number and keeps this run's
    result; the branch is the reference one (without fingerprints, the later line's result was taken)."""
    rig, out = ref
    path, lines = copy_of(out, tmp_path / "w")
    sweep = next(i for i, x in enumerate(lines) if '"kind": "sweep"' in x)
    k = next(i for i, x in enumerate(lines) if '"kind": "eval"' in x and i > sweep)  # one the trace replays
    theirs = json.loads(lines[k])
    theirs.pop("sha256")
    theirs["run"] = {**theirs["run"], "rig": "0123456789abcdef"}    # made with other rig settings
    theirs["result"]["A1"] *= 1.5                                  # and so another result for the same key
    theirs["sha256"] = checksum(theirs)
    path.write_text("\n".join(lines + [json.dumps(theirs)]) + "\n")
    said = []
    cfg = RigConfig.from_toml(rig)
    run_trace(cfg, cfg.fmu, tmp_path / "w", resume=True, progress=said.append)
    mine = cfg.fingerprint()[:16]
    assert any(m.startswith(f"journal: journal.jsonl line {len(lines) + 1}: made by another run") and
               "0123456789abcdef" in m and mine in m and m.endswith("skipped, recomputed") for m in said), said
    assert branch_numbers(tmp_path / "w") == branch_numbers(out) and totals(tmp_path / "w") == totals(out)


def test_a_journal_in_a_read_only_folder_is_read_and_refuses_only_its_first_write(tmp_path, monkeypatch):
    """A folder whose files cannot be opened to write (a read-only mount; simulated, as the tests may run
    as root): the journal is read as usual and only a write is refused, by name (JournalNotWritable, an
    OSError with the cause and the file). The lock stays one run's: a read-only lock file is locked all
    the same; where none can be created, a reader proceeds and its first append is refused."""
    path = tmp_path / "j.jsonl"
    j = Journal(path)
    j.append({"kind": "eval", "key": "a", "result": {}})
    j.close()
    data = path.read_bytes()
    real = builtins.open

    def read_only(file, mode="r", *a, **k):
        if Path(str(file)).parent == tmp_path and any(c in mode for c in "aw+x"):
            raise OSError(errno.EROFS, "Read-only file system", str(file))
        return real(file, mode, *a, **k)

    monkeypatch.setattr(journal_module, "open", read_only, raising=False)
    first = Journal(path, "resume")
    assert set(first.evals) == {"a"} and first.problems == []
    with pytest.raises(JournalError, match="is in use by another run"):
        Journal(path, "resume")
    with pytest.raises(JournalNotWritable) as e:
        first.append({"kind": "eval", "key": "b", "result": {}})
    assert isinstance(e.value, OSError) and e.value.errno == errno.EROFS and e.value.filename == str(path)
    assert set(first.evals) == {"a"}  # what could not be written is not taken as written
    first.close()
    (tmp_path / ".lock").unlink()     # and now none can be created
    reader = Journal(path, "resume")
    assert set(reader.evals) == {"a"}
    with pytest.raises(JournalNotWritable, match="lock") as e:
        reader.append({"kind": "eval", "key": "b", "result": {}})
    assert e.value.filename == str(tmp_path / ".lock")
    reader.close()
    with pytest.raises(JournalNotWritable):
        Journal(path, "overwrite")  # discarding is a write: refused before anything is removed
    assert path.read_bytes() == data and sorted(p.name for p in tmp_path.iterdir()) == ["j.jsonl"]


# ---- refused runs, branch files -------------------------------------------------------------------
def test_a_run_refused_for_a_name_leaves_nothing_that_blocks_the_corrected_rerun(hopf_fmu, tmp_path):
    """A signal name the FMU does not have is refused when the rig is built (exit 2); the corrected rerun
    works with or without --resume (was: a meta-only journal, exit 4 on rerun and 2 on --resume)."""
    good = small_rig(tmp_path, hopf_fmu)
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace('angle = "x"', 'angle = "nope"', 1))
    out = tmp_path / "o"
    r = cli("trace", "--rig", bad, "--out", out)
    assert r.returncode == 2 and "'nope'" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (out / "journal.jsonl").exists()
    r = cli("trace", "--rig", bad, "--out", out, "--resume")
    assert r.returncode == 2 and not (out / "journal.jsonl").exists()
    r = cli("trace", "--rig", good, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr


def test_a_journal_of_nothing_but_a_meta_line_does_not_block_a_new_run(hopf_fmu, tmp_path):
    """A run that stopped after its meta line (killed, or an FMU refusal at its first call) finished no work:
    a new run, or a resume with other settings, starts anew and says so."""
    rig = small_rig(tmp_path, hopf_fmu)
    cfg = RigConfig.from_toml(rig)
    for resume in (False, True):
        out = tmp_path / f"o{resume}"
        out.mkdir()
        meta = {"kind": "meta", "rig": "another rig", "fmu": {"guid": "{x}", "sha256": "0" * 64}, "corrector": "seed"}
        (out / "journal.jsonl").write_text(json.dumps(meta) + "\n")
        said = []
        run_trace(cfg, hopf_fmu, out, resume=resume, progress=said.append)
        assert any("held only the meta line of a run" in m and "started anew" in m for m in said), said
        assert json.loads((out / "branch.json").read_text())["meta"]["status"] == "ok"
        first = json.loads((out / "journal.jsonl").read_text().splitlines()[0])
        assert first["kind"] == "meta" and first["rig"] == cfg.fingerprint()


def test_branch_files_in_a_folder_without_a_journal_are_not_overwritten_silently(ref, tmp_path):
    rig, out = ref
    work = tmp_path / "w"
    work.mkdir()
    for name in ("branch.csv", "branch.json"):
        shutil.copy(out / name, work / name)
    before = {p.name: p.read_bytes() for p in work.iterdir()}
    for resume in ([], ["--resume"]):
        r = cli("trace", "--rig", rig, "--out", work, *resume)
        assert r.returncode == 4, r.stderr
        assert (f"{work} holds the branch files of an earlier run (branch.csv, branch.json) but no journal: pass "
                "--overwrite to replace them, or use another --out folder") in r.stderr
        assert {p.name: p.read_bytes() for p in work.iterdir() if p.name != ".lock"} == before
    r = cli("trace", "--rig", rig, "--out", work, "--overwrite")
    assert r.returncode == 0 and branch_numbers(work) == branch_numbers(out)


def test_a_failed_run_never_empties_a_finished_branch(ref, tmp_path, monkeypatch):
    """A resume that fails (here: its trace raises) keeps the finished branch.csv/json and writes its own
    beside them, saying so; the next successful run replaces the files and removes the failed ones."""
    import cbc_master.run

    rig, out = ref
    work = tmp_path / "w"
    shutil.copytree(out, work)
    before = {name: (work / name).read_bytes() for name in ("branch.csv", "branch.json")}

    def broken_trace(*args, **kw):
        raise RuntimeError("corrector blew up")

    monkeypatch.setattr(cbc_master.run, "trace", broken_trace)
    said = []
    cfg = RigConfig.from_toml(rig)
    with pytest.raises(RuntimeError, match="corrector blew up"):
        run_trace(cfg, cfg.fmu, work, resume=True, progress=said.append)
    assert {name: (work / name).read_bytes() for name in before} == before
    failed = json.loads((work / "branch.failed.json").read_text())
    n_ok = len(json.loads(before["branch.json"])["points"])
    assert failed["meta"]["status"] == "failed" and 0 < len(failed["points"]) < n_ok
    assert (work / "branch.failed.csv").exists()
    assert said[-1] == (f"trace failed; what was finished is in "
                        f"{work / 'branch.failed.json'} and the journal (branch.json keeps the earlier, more complete "
                        f"branch (status ok, {n_ok} points); this failed run's {len(failed['points'])} points are in "
                        "branch.failed.json)")
    monkeypatch.undo()
    run_trace(cfg, cfg.fmu, work, resume=True, progress=lambda m: None)
    assert branch_numbers(work) == branch_numbers(out)
    assert not (work / "branch.failed.json").exists() and not (work / "branch.failed.csv").exists()


def test_a_failed_branch_replaces_only_a_failed_branch_with_no_more_points(tmp_path):
    from cbc_master.records import write_run_branch

    three, two = [pt(1.0, 0.5), pt(1.1, 0.6), pt(1.2, 0.7)], [pt(1.0, 0.5), pt(1.1, 0.6)]
    path, note = write_run_branch(two, tmp_path, {"status": "failed"})
    assert (path.name, note) == ("branch.json", "")
    path, note = write_run_branch(three, tmp_path, {"status": "failed"})    # more: replaces
    assert (path.name, note) == ("branch.json", "")
    path, note = write_run_branch(two, tmp_path, {"status": "failed"})      # fewer: beside
    assert path.name == "branch.failed.json" and note.startswith("branch.json keeps the earlier, more complete "
                                                                 "branch (status failed, 3 points)")
    assert len(json.loads((tmp_path / "branch.json").read_text())["points"]) == 3
    path, note = write_run_branch([], tmp_path, {"status": "ok"})           # a finished run: replaces
    assert (path.name, note) == ("branch.json", "") and not (tmp_path / "branch.failed.json").exists()
    (tmp_path / "branch.json").write_text("{damaged")
    path, note = write_run_branch(three, tmp_path, {"status": "failed"})    # cannot be judged: kept
    assert path.name == "branch.failed.json" and "which cannot be read" in note
    assert (tmp_path / "branch.json").read_text() == "{damaged"


# ---- costs: order-independent sums -----------------------------------------------------------------
def test_simulated_seconds_sum_to_the_same_bits_in_any_order():
    """With a pool, evaluations finish in any order; the account must not depend on it (was: a float sum,
    different in the last bits: serial and parallel runs disagreed at 1e-15)."""
    import math
    from fractions import Fraction

    from cbc_master.evaluation import EvalResult
    from cbc_master.service import Cost

    times = [0.1, 0.2, 0.3, 1e-3, 7.77, 1 / 3]
    results = [EvalResult.failed("x", sim_time=t, wall_time=0.0) for t in times]
    assert (0.1 + 0.2) + 0.3 != (0.3 + 0.2) + 0.1                   # a float sum depends on the order
    sums = set()
    for order in (results, results[::-1], results[2:] + results[:2]):
        c = Cost()
        for r in order:
            c.count(r)
        sums.add(c.sim_time)
    assert sums == {math.fsum(times)}                              # the exact sum, rounded once
    a, b = Cost(), Cost()
    for r in results:
        a.count(r)
    for r in results[:3]:
        b.count(r)
    d = a - b                                                      # a point's cost: a difference of accounts
    assert d.sim_time == float(sum(Fraction(t) for t in times[3:])) and d.evaluations == 3
    assert a.copy() - b == d


def test_the_services_account_of_anchors_is_order_independent(hopf_fmu, tmp_path):
    """The service counts a warm-start anchor's run once, the first time a request names it: in whichever
    order the requests' results arrive, the same simulated seconds."""
    from dataclasses import replace

    from cbc_master.evaluation import Anchor, EvalRequest, EvalResult
    from cbc_master.service import EvaluationService

    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    anchors = [Anchor(-0.5, 0.3 + 0.01 * i, 0.0, 2.0, 0.1 + 0.07 * i) for i in range(3)]
    reqs = [replace(EvalRequest(-0.5, 0.3, 0.0, 2.0), anchor=anchors[i % 3], A1=0.3 + 0.001 * i)
            for i in range(6)]
    res = [EvalResult.failed("x", sim_time=0.1 * (i + 1), wall_time=0.0) for i in range(6)]
    seen = set()
    for order in (range(6), reversed(range(6)), (3, 0, 5, 1, 4, 2)):
        s = EvaluationService(cfg, hopf_fmu)
        for i in order:
            s._count(reqs[i], res[i])
        seen.add(s.cost.sim_time)
        s.close()
    assert len(seen) == 1


def test_a_pool_reports_the_serial_runs_costs_to_the_bit(ref, tmp_path):
    """Two workers (the sweep beside the trace, evaluations finishing in any order) give the serial run's
    simulated seconds exactly, in total and point by point (was: equal only to 1e-15 relative, sometimes)."""
    rig, out = ref
    cfg = RigConfig.from_toml(rig)
    run_trace(cfg, cfg.fmu, tmp_path / "pool", workers=2, progress=lambda m: None)
    serial, pool = (json.loads((d / "branch.json").read_text()) for d in (out, tmp_path / "pool"))
    assert branch_numbers(tmp_path / "pool") == branch_numbers(out)
    assert pool["meta"]["sim_time"] == serial["meta"]["sim_time"] and totals(tmp_path / "pool") == totals(out)
    assert [p["sim_time"] for p in pool["points"]] == [p["sim_time"] for p in serial["points"]]
