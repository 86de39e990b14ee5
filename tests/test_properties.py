"""Property-based tests (hypothesis): the rig parser and the journal on arbitrary input."""
import copy
import json
import tomllib

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cbc_master.journal import Journal
from cbc_master.rig import RigConfig, RigError
from cbc_master.rig_file import RigFile

from conftest import ROOT

TYRE = tomllib.loads((ROOT / "fmu_src" / "tyre_caster.rig.toml").read_text())
SECTIONS = ["step", "control", "measure", "openloop", "continuation", "signals", "parameter", "start"]
#: every key each section has (the rig-file model's fields), whether the tyre's file sets it or not
KNOWN = {s: set(TYRE[s]) | set(getattr(RigFile.model_fields[s].annotation, "model_fields", {})) for s in SECTIONS}
junk = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                 st.text(max_size=8), st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=3),
                 st.dictionaries(st.text(max_size=4), st.integers(), max_size=2))


@settings(max_examples=300, deadline=None)
@given(field=st.sampled_from([(s, k) for s in SECTIONS for k in sorted(TYRE[s])]), value=junk)
# the draws that failed at random (issue 27): accepted in the full study, refused in its --quick variant, whose
# refusal did not say which file it is about
@example(field=("openloop", "start"), value=1)
@example(field=("continuation", "start"), value=2)
def test_any_value_is_accepted_or_refused_by_name_never_a_traceback(field, value):
    section, key = field
    doc = copy.deepcopy(TYRE)
    doc[section][key] = value
    try:
        cfg = RigConfig.from_dict(doc, "rig.toml")
    except RigError as e:  # named by file, and naming the field changed
        assert e.problems and all(p.startswith("rig.toml: ") for p in e.problems), e.problems
        assert any(key in p for p in e.problems), e.problems
        return
    # accepted: the value reads back as given (no silent coercion of types)
    got = getattr(cfg.file, section)
    got = got.get(key) if isinstance(got, dict) else getattr(got, key)
    if isinstance(value, bool) or isinstance(got, bool):
        assert type(got) is type(value)
    elif isinstance(value, (int, float)) and isinstance(got, (int, float)):
        assert float(got) == float(value)


@settings(max_examples=100, deadline=None)
@given(key=st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12), section=st.sampled_from(SECTIONS))
@example(key="plot", section="continuation")  # draws that are real keys the file leaves out (were: "not refused
@example(key="bisect", section="openloop")    # as unknown", a failure at random)
@example(key="stpe", section="step")          # and a real unknown one, next to a known one
def test_unknown_keys_are_always_refused(key, section):
    doc = copy.deepcopy(TYRE)
    if section == "start" or key in KNOWN[section]:
        return  # [start] is a free table of start values, checked against the FMU; a drawn name may be a real
        # (optional) key the tyre's file leaves out ("plot", "window"): not unknown, so not this test's case
    doc[section][key] = 1.0
    try:
        RigConfig.from_dict(doc, "rig.toml")
    except RigError as e:
        assert any(f"[{section}] {key}: unknown key" in p for p in e.problems)
    else:
        raise AssertionError(f"[{section}] {key} accepted")


entries = st.lists(st.fixed_dictionaries({"kind": st.just("eval"), "key": st.text(min_size=1, max_size=6),
                                          "result": st.dictionaries(st.text(max_size=3), st.floats(), max_size=3)}),
                   min_size=1, max_size=12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(items=entries, cut=st.floats(0.0, 1.0))
def test_a_journal_cut_anywhere_keeps_every_complete_line(tmp_path, items, cut):
    path = tmp_path / "j.jsonl"
    j = Journal(path, "overwrite")
    for e in items:
        j.append(e)
    j.close()
    data = path.read_bytes()
    n = int(cut * len(data))
    path.write_bytes(data[:n])
    complete = data[:n].count(b"\n")
    j = Journal(path, "resume")
    assert len(j.entries) == complete and j.problems == []
    assert [json.dumps(e) for e in j.entries] == [json.dumps(e) for e in items[:complete]]
    j.append({"kind": "note"})  # appends stay parseable after a cut
    j.close()
    j = Journal(path, "resume")
    assert len(j.entries) == complete + 1 and j.problems == []
    j.close()
