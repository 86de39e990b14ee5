"""Tests written against the mutmut survivors (issue 14): the rig file format (rig_file.py).

The contracts checked are those stated in the module's docstrings and docs/rig-file.md: where a
placeholder points, how a problem is reported (``source: [section] key=value: why``), which cross
rules hold, and what the --quick variant replaces.
"""
import copy
import hashlib
import importlib.util
import sys
import tomllib
from pathlib import Path

import pytest

from cbc_master.rig_file import (CORRECTOR_HELP, PLACEHOLDERS, RigError, RigFile, build_folder, cache_root,
                                 expand_placeholders, load_rig_file, package_folder, parse_rig)

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "hopf_oscillator" / "hopf_oscillator.rig.toml"
DOC = tomllib.loads(EXAMPLE.read_text())


def problems(change, source="r.toml") -> list[str]:
    d = copy.deepcopy(DOC)
    change(d)
    with pytest.raises(RigError) as e:
        parse_rig(d, source)
    assert str(e.value) == "rig file problems:\n  - " + "\n  - ".join(e.value.problems)
    return e.value.problems


# ---- cache and build folders -------------------------------------------------------------------
def test_the_cache_folder_follows_its_environment_variables_in_order(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("SHIMMY_CBC_CACHE", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert cache_root() == tmp_path / "home" / ".cache" / "shimmy-cbc"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "shimmy-cbc"
    monkeypatch.setenv("SHIMMY_CBC_CACHE", str(tmp_path / "own"))
    assert cache_root() == tmp_path / "own"
    monkeypatch.setenv("SHIMMY_CBC_CACHE", "")  # empty: not set
    assert cache_root() == tmp_path / "xdg" / "shimmy-cbc"


def test_the_build_folder_is_the_nearest_projects_else_a_cache_folder_by_hash(monkeypatch, tmp_path):
    monkeypatch.setenv("SHIMMY_CBC_CACHE", str(tmp_path / "cache"))
    proj = tmp_path / "proj"
    (proj / "a" / "b").mkdir(parents=True)
    (proj / "pyproject.toml").write_text("")
    assert build_folder(proj / "a" / "b") == proj / "build"
    assert build_folder(str(proj)) == proj / "build"
    (proj / "a" / "pyproject.toml").mkdir()  # a folder of that name is no project file
    assert build_folder(proj / "a" / "b") == proj / "build"
    (proj / "a" / "b" / "pyproject.toml").write_text("")
    assert build_folder(proj / "a" / "b") == proj / "a" / "b" / "build"  # the nearest
    for installed in ("site-packages", "dist-packages"):
        inst = proj / "lib" / installed / "pkg"
        inst.mkdir(parents=True)
        digest = hashlib.sha256(str(inst.resolve()).encode()).hexdigest()[:16]
        assert build_folder(inst) == tmp_path / "cache" / "build" / digest
    lone = Path("/") if not (Path("/") / "pyproject.toml").exists() else None
    if lone is not None:
        assert build_folder(lone) == tmp_path / "cache" / "build" / hashlib.sha256(b"/").hexdigest()[:16]
    monkeypatch.chdir(proj / "a")
    assert build_folder() == proj / "build" == build_folder(None)


# ---- placeholders ------------------------------------------------------------------------------
def test_placeholders_expand_to_the_interpreter_the_build_folder_and_a_package_folder(tmp_path):
    proj = tmp_path / "p"
    proj.mkdir()
    (proj / "pyproject.toml").write_text("")
    json_dir = Path(list(importlib.util.find_spec("json").submodule_search_locations)[0])
    assert package_folder("json") == json_dir
    got = expand_placeholders("{python} -m x {build}/a.fmu {package:json}/b", proj)
    assert got == f"{sys.executable} -m x {proj / 'build'}/a.fmu {json_dir}/b"
    assert expand_placeholders("no placeholder {} {1x}", proj) == "no placeholder {} {1x}"
    for bad in ("math", "no_such_package_xyz", "json.no_such_sub", ".rel"):  # a module is no package folder
        with pytest.raises(RigError, match=rf"\{{package:{bad}\}}: no installed Python package '{bad}'"):
            package_folder(bad)
    with pytest.raises(RigError, match=r"unknown placeholder \{nope\} \(known: \{python\}, \{build\}"):
        expand_placeholders("{nope}/x", proj)
    with pytest.raises(RigError, match=r"unknown placeholder \{package\}"):
        expand_placeholders("{package}", proj)


def test_a_path_with_an_unknown_placeholder_is_refused_when_the_file_is_read():
    known = ", ".join(PLACEHOLDERS)
    for bad in ("{biuld}/X.fmu", "{package}/X.fmu", "{python:3}/X.fmu", "{build:x}/X.fmu"):
        (p,) = problems(lambda d: d["fmu"].update(path=bad))
        token = bad.split("/")[0]
        assert p == f"r.toml: [fmu] path={bad!r}: unknown placeholder {token} (known: {known})"
    for ok in ("{build}/X.fmu", "{package:json}/X.fmu", "{python}", "plain/X.fmu"):
        d = copy.deepcopy(DOC)
        d["fmu"]["path"] = ok
        assert parse_rig(d).fmu.path == ok  # kept as written: expanded where it is used
    d = copy.deepcopy(DOC)
    d["study"] = {"critical_command": ["{python}", "{build}"], "build_inputs": ["{package:json}"]}
    assert parse_rig(d).study.critical_command == ["{python}", "{build}"]
    (p,) = problems(lambda d: d.update(study={"critical_command": ["{python}", "{out}"]}))
    assert p.startswith("r.toml: [study] critical_command=") and "unknown placeholder {out}" in p


# ---- reading and reporting ---------------------------------------------------------------------
def test_reading_a_rig_file_names_what_is_wrong_with_the_file(tmp_path):
    with pytest.raises(RigError) as e:
        load_rig_file(tmp_path / "none.toml")
    assert e.value.problems == [f"rig file {tmp_path / 'none.toml'} not found"]
    with pytest.raises(RigError) as e:
        load_rig_file(tmp_path)
    assert e.value.problems == [f"rig file {tmp_path} is a folder"]
    (tmp_path / "bad.toml").write_text("[step\ndt = 1")
    with pytest.raises(RigError) as e:
        load_rig_file(tmp_path / "bad.toml")
    (msg,) = e.value.problems
    assert msg.startswith(f"{tmp_path / 'bad.toml'}: not valid TOML: ")
    good = tmp_path / "good.toml"
    good.write_text(EXAMPLE.read_text())
    rig = load_rig_file(str(good))
    assert isinstance(rig, RigFile) and rig.signals.angle == "x" and rig.step.dt == 0.01
    (tmp_path / "wrong.toml").write_text(EXAMPLE.read_text().replace("dt = 0.01", "dt = -0.01"))
    with pytest.raises(RigError) as e:
        load_rig_file(tmp_path / "wrong.toml")
    assert e.value.problems == [f"{tmp_path / 'wrong.toml'}: [step] dt=-0.01: Input should be greater than 0"]
    with pytest.raises(RigError) as e:
        parse_rig([1, 2], "r.toml")
    assert e.value.problems == ["r.toml: not a table of sections"]


def test_each_problem_is_reported_at_once_by_section_and_key():
    got = problems(lambda d: (d["signals"].pop("input"), d["step"].update(dt=-0.01),
                              d["signals"].update(record=[1]), d["kick"].update(start={"x": "a"})))
    assert set(got) == {"r.toml: [signals] input: missing",
                        "r.toml: [step] dt=-0.01: Input should be greater than 0",
                        "r.toml: [signals] record.0=1: Input should be a valid string",
                        "r.toml: [kick] start.x='a': Input should be a valid number"}
    assert problems(lambda d: d.pop("continuation"), "src") == ["src: [continuation]: missing"]
    # a section's own rule: "[section]: why"; a rule across sections: "rig file: why"
    assert problems(lambda d: d["parameter"].update(range=[1.0, 0.0])) == \
        ["r.toml: [parameter]: range=[1.0, 0.0]: must be [min, max] with min < max"]
    assert problems(lambda d: d["continuation"].update(start=-0.52)) == \
        ["r.toml: rig file: continuation.start=-0.52 is not a point of the open-loop sweep "
         "(openloop.start + k*step within [down_to, up_to])"]


def test_unknown_keys_get_a_close_match_or_the_list_of_known_keys():
    assert problems(lambda d: d["measure"].update(windw=4)) == \
        ["r.toml: [measure] windw: unknown key (did you mean 'window'?)"]
    assert problems(lambda d: d.update(contnuation={})) == \
        ["r.toml: [contnuation]: unknown key (did you mean 'continuation'?)"]
    (p,) = problems(lambda d: d["kick"].update(pulse={"torque": 1.0, "duration": 0.1, "zzz": 1}))
    assert p == "r.toml: [kick] pulse.zzz: unknown key (known: torque, duration)"
    (p,) = problems(lambda d: d["continuation"].update(plot={"sacle": 2.0}))
    assert p == "r.toml: [continuation] plot.sacle: unknown key (did you mean 'scale'?)"
    assert "r.toml: [study] map.frnt: unknown key (did you mean 'front'?)" in problems(
        lambda d: d.update(study={"critical_command": [], "map": {"frnt": "a", "rear": "b", "split": "c",
                                                                     "full": "d", "half_length": 1.0}}))


# ---- the rules of the sections -----------------------------------------------------------------
def test_the_sweep_and_the_branch_start_must_fit_the_parameter_range():
    got = problems(lambda d: d["parameter"].update(range=[-1.0, 0.5]))
    assert got == ["r.toml: rig file: openloop.down_to=-1.4 outside [parameter] range [-1.0, 0.5]"]
    got = problems(lambda d: (d["parameter"].update(range=[-0.3, 0.5])))
    assert len(got) == 1 and all(w in got[0] for w in (
        "openloop.start=-0.5 outside [parameter] range [-0.3, 0.5]", "openloop.down_to=-1.4 outside",
        "continuation.start=-0.5 outside", "; "))
    got = problems(lambda d: d["parameter"].update(range=[-2.0, -0.3]))
    assert got == ["r.toml: rig file: openloop.up_to=-0.2 outside [parameter] range [-2.0, -0.3]"]
    # the branch start must lie on the sweep's grid (start + k step) and within it
    for ok in (-0.5, -0.45, -1.4 + 0.0, -0.2):
        d = copy.deepcopy(DOC)
        d["continuation"]["start"] = ok
        if abs(((ok + 0.5) / 0.05) - round((ok + 0.5) / 0.05)) < 1e-6:
            assert parse_rig(d).continuation.start == ok
    assert "not a point of the open-loop sweep" in problems(lambda d: d["continuation"].update(start=-0.15))[0]
    assert "not a point of the open-loop sweep" in problems(lambda d: d["continuation"].update(start=-1.45))[0]


def test_the_sweep_start_and_its_kicks_are_ordered():
    assert problems(lambda d: d["openloop"].update(start=-0.3, down_to=-0.2)) == \
        ["r.toml: [openloop]: start=-0.3 must lie in [down_to, up_to] = [-0.2, -0.2]"]
    assert problems(lambda d: d["openloop"].update(start=-0.1)) == \
        ["r.toml: [openloop]: start=-0.1 must lie in [down_to, up_to] = [-1.4, -0.2]"]
    d = copy.deepcopy(DOC)
    d["openloop"].update(start=-1.4)
    d["continuation"]["start"] = -1.4
    assert parse_rig(d).openloop.start == -1.4  # the ends are inside
    in_range = "must lie in [down_to, up_to] = [-1.4, -0.2] and differ from start=-0.5"
    assert problems(lambda d: d["openloop"].update(kicks=[-0.5])) == [f"r.toml: [openloop]: kicks=[-0.5] {in_range}"]
    assert problems(lambda d: d["openloop"].update(kicks=[-0.3, -0.1, -0.6, -1.5, -1.4])) == \
        [f"r.toml: [openloop]: kicks=[-0.1, -1.5] {in_range}"]
    d = copy.deepcopy(DOC)
    d["openloop"]["kicks"] = [-0.2, -0.45]
    ol = parse_rig(d).openloop
    assert ol.kicks == [-0.2, -0.45]
    assert ol.gate == (ol.window, ol.tol_amplitude, ol.tol_omega, ol.max_time) == (4, 1e-5, 1e-4, 80.0)


def test_amplitude_limits_kick_and_study_rules():
    assert problems(lambda d: d["continuation"].update(A1_max=0.01)) == \
        ["r.toml: [continuation]: A1_min=0.08 must be < A1_max=0.01"]
    assert problems(lambda d: d["continuation"].update(A1_max=0.08)) == \
        ["r.toml: [continuation]: A1_min=0.08 must be < A1_max=0.08"]
    d = copy.deepcopy(DOC)
    d["continuation"]["A1_max"] = 0.09
    assert parse_rig(d).continuation.A1_max == 0.09
    assert parse_rig(DOC).kick.given and parse_rig(DOC).continuation.A1_max is None
    d = copy.deepcopy(DOC)
    d["kick"] = {}
    assert not parse_rig(d).kick.given
    d["kick"] = {"pulse": {"torque": 1.0, "duration": 0.1}}
    assert parse_rig(d).kick.given
    d["kick"] = {"drive": {"amplitude": 0.5, "omega": 6.0, "duration": 1.0}}
    assert parse_rig(d).kick.given
    assert problems(lambda d: d["kick"].update(pulse={"torque": 1.0, "duration": 0.1},
                                               drive={"amplitude": 0.5, "omega": 6.0, "duration": 1.0})) == \
        ["r.toml: [kick]: give either pulse or drive, not both"]
    assert problems(lambda d: d.update(study={"separatrix_parameters": [0.1], "critical_command": []})) == \
        ["r.toml: [study]: separatrix_parameters given without separatrix_start"]
    got = problems(lambda d: d.update(study={"separatrix_parameters": [0.1, 0.9], "separatrix_start": "x",
                                             "critical_command": [], "orbits": [["a", -0.5, "stable"],
                                                                                ["b", -3.0, "unstable"]]}))
    assert got == ["r.toml: rig file: study.separatrix_parameters: 0.9 outside [parameter] range [-1.5, 0.5]; "
                   "study.orbits b: -3.0 outside [parameter] range [-1.5, 0.5]"]


def test_the_quick_variant_replaces_only_what_it_names_and_is_validated():
    d = copy.deepcopy(DOC)
    d["study"] = {"critical_command": [], "separatrix_parameters": [-0.5, -0.4], "separatrix_start": "x",
                  "separatrix_bisections": 8, "separatrix_time": 15.0,
                  "quick": {"separatrix_parameters": [-0.5], "separatrix_time": 5.0,
                            "openloop": {"step": 0.1}, "continuation": {"max_points": 3}}}
    rig = parse_rig(d)
    q = rig.with_quick()
    assert q.openloop.step == 0.1 and q.continuation.max_points == 3
    assert q.study.separatrix_parameters == [-0.5] and q.study.separatrix_time == 5.0
    assert q.study.separatrix_bisections == 8 and q.study.quick is None  # not named: kept
    assert q.openloop.down_to == rig.openloop.down_to and q.continuation.A1_step == rig.continuation.A1_step
    assert rig.openloop.step == 0.05 and rig.study.quick is not None  # the full study is untouched
    d["study"]["quick"]["separatrix_bisections"] = 2
    assert parse_rig(d).with_quick().study.separatrix_bisections == 2
    plain = parse_rig(DOC)
    assert plain.with_quick() is plain
    d2 = copy.deepcopy(DOC)
    d2["study"] = {"critical_command": []}
    assert parse_rig(d2).with_quick().study == parse_rig(d2).study
    # a quick variant that breaks a rule is refused when the file is read, under its own name
    d["study"]["quick"]["continuation"] = {"start": -0.52}
    with pytest.raises(RigError) as e:
        parse_rig(d, "r.toml")
    assert e.value.problems == ["r.toml: [study.quick] variant: rig file: continuation.start=-0.52 is not a point of the "
                                "open-loop sweep (openloop.start + k*step within [down_to, up_to])"]


def test_every_corrector_name_the_format_accepts_has_a_description_and_no_other():
    import typing

    from cbc_master.rig_file import Continuation

    accepted = set(typing.get_args(Continuation.model_fields["corrector"].annotation))
    assert accepted == set(CORRECTOR_HELP)
    for name in CORRECTOR_HELP:
        d = copy.deepcopy(DOC)
        d["continuation"]["corrector"] = name
        assert parse_rig(d).continuation.corrector == name


# ---- the rig file against an FMU's model description (rig.check_rig) -----------------------------
from types import SimpleNamespace  # noqa: E402

from fmpy.model_description import ScalarVariable  # noqa: E402

from cbc_master.rig import START_RULE, RigConfig, check_rig, effective_initial, settable_before_initialisation  # noqa: E402,E501


def var(name, causality, variability="continuous", type="Real", initial=None, min=None, max=None):
    return ScalarVariable(name=name, causality=causality, variability=variability, type=type, initial=initial,
                          min=min, max=max)


def plant(*extra, variable_step=True, **replace):
    vs = {v.name: v for v in [var("u", "input"), var("x", "output", initial="exact"),
                                var("v", "output", initial="exact"), var("mu", "parameter", "tunable", min="-2",
                                                                         max="1"),
                                var("E", "local"), *extra]}
    vs.update(replace)
    return SimpleNamespace(variables=vs, path=Path("/somewhere/Plant.fmu"),
                           capabilities=SimpleNamespace(can_handle_variable_step=variable_step))


def cfg(change=lambda d: None):
    d = copy.deepcopy(DOC)
    change(d)
    return RigConfig.from_dict(d)


def test_the_example_rig_fits_a_plant_with_its_signals():
    assert check_rig(cfg(), plant()) == []
    assert check_rig(cfg(lambda d: d["signals"].update(record=["E", "x"], plant_torque={"E": 1.0})), plant()) == []


def test_unknown_names_and_wrong_causalities_are_reported_by_role():
    got = check_rig(cfg(lambda d: d["signals"].update(input="uu", angle="xx", rate="mu", record=["zzz"])), plant())
    assert got == ["input 'uu': unknown variable in Plant.fmu (did you mean 'u'?)",
                   "angle 'xx': unknown variable in Plant.fmu (did you mean 'x'?)",
                   "rate 'mu': causality is 'parameter', expected output",
                   "record 'zzz': unknown variable in Plant.fmu"]
    got = check_rig(cfg(lambda d: d["signals"].update(input="x", parameter="u", record=["u"],
                                                       plant_torque={"mu": 1.0})), plant())
    assert got == ["input 'x': causality is 'output', expected input",
                   "record 'u': causality is 'input', expected local or output",
                   "plant_torque 'mu': causality is 'parameter', expected local or output",
                   "parameter 'u': causality is 'input', expected parameter"]


def test_signals_must_be_reals_and_the_parameter_tunable_or_fixed():
    p = plant(var("n", "output", type="Integer"), var("k", "parameter", "constant", type="Integer"),
              u=var("u", "input", type="Integer"))
    got = check_rig(cfg(lambda d: d["signals"].update(angle="n", plant_torque={"n": 1.0}, parameter="k")), p)
    assert got == ["input 'u': type Integer, expected Real", "angle 'n': type Integer, expected Real",
                   "plant_torque 'n': type Integer, expected Real",
                   "parameter 'k': variability is 'constant', expected tunable (set between steps) or fixed "
                   "(re-instantiated at each value)",
                   "parameter 'k': type Integer, expected Real"]
    p = plant(var("f", "parameter", "fixed", min="-2", max="1"))
    assert check_rig(cfg(lambda d: d["signals"].update(parameter="f")), p) == []
    p = plant(var("r", "output", type="Real"))
    assert check_rig(cfg(lambda d: d["signals"].update(rate="r")), p) == []


def test_the_parameter_range_and_start_values_must_lie_in_the_declared_ranges():
    got = check_rig(cfg(lambda d: d["parameter"].update(range=[-2.5, 1.5])), plant())
    assert got == ["[parameter] range 'mu'=-2.5: outside the FMU's declared range [-2.0, 1.0]",
                   "[parameter] range 'mu'=1.5: outside the FMU's declared range [-2.0, 1.0]"]
    assert check_rig(cfg(lambda d: d["parameter"].update(range=[-2.0, 1.0])), plant()) == []  # the ends are in
    p = plant(x=var("x", "output", initial="exact", min="-1"), v=var("v", "output", initial="exact", max="3"))
    got = check_rig(cfg(lambda d: (d["start"].update(x=-1.5, v=3.5), d["kick"]["start"].update(x=-1.0))), p)
    assert got == ["[start] 'x'=-1.5: outside the FMU's declared range [-1.0, inf]",
                   "[start] 'v'=3.5: outside the FMU's declared range [-inf, 3.0]"]


def test_start_values_follow_the_fmi_start_table_and_name_the_rule():
    p = plant(var("y", "output"), var("c", "local", "constant", initial="exact"), var("s", "output", type="String",
                                                                                      initial="exact"))
    got = check_rig(cfg(lambda d: (d["start"].update(y=0.0, nope=1.0), d["kick"]["start"].update(c=1.0, s=1.0))), p)
    assert got == [f"[start] 'y': causality 'output', variability 'continuous', initial 'calculated': {START_RULE}",
                   "[start] 'nope': unknown variable in Plant.fmu",
                   f"[kick] start 'c': causality 'local', variability 'constant', initial 'exact': {START_RULE}",
                   "[kick] start 's': type String cannot take a number"]
    got = check_rig(cfg(lambda d: d["on_orbit_start"].update(angle="y", rate="E")), p)
    assert got == [f"[on_orbit_start] angle 'y': causality 'output', variability 'continuous', initial "
                   f"'calculated': {START_RULE}",
                   f"[on_orbit_start] rate 'E': causality 'local', variability 'continuous', initial "
                   f"'calculated': {START_RULE}"]
    got = check_rig(cfg(lambda d: d["start"].update(mu=0.0)), plant())
    assert got == ["[start]/[kick] start: 'mu' is the bifurcation parameter; the master sets it"]
    got = check_rig(cfg(lambda d: d["kick"]["start"].update(mu=0.0)), plant())
    assert got == ["[start]/[kick] start: 'mu' is the bifurcation parameter; the master sets it"]


def test_a_rig_without_a_kick_a_bad_separatrix_start_or_fixed_steps_is_refused():
    assert check_rig(cfg(lambda d: d.update(kick={})), plant()) == \
        ["[kick]: give start values, a pulse or a drive (the open-loop sweep starts from a kick)"]
    got = check_rig(cfg(lambda d: d.update(study={"critical_command": [], "separatrix_start": "y"})),
                    plant(var("y", "output")))
    assert len(got) == 1 and got[0].startswith("[study] separatrix_start 'y': causality 'output'")
    assert check_rig(cfg(lambda d: d.update(study={"critical_command": [], "separatrix_start": "x"})), plant()) == []
    assert check_rig(cfg(), plant(variable_step=False)) == \
        ["FMU cannot handle variable communication steps (the master may shorten steps)"]


def test_the_effective_initial_is_the_standards_default_where_none_is_declared():
    cases = [(("parameter", "fixed"), "exact"), (("structuralParameter", "tunable"), "exact"),
             (("calculatedParameter", "fixed"), "calculated"), (("input", "continuous"), None),
             (("independent", "continuous"), None), (("output", "constant"), "exact"),
             (("local", "continuous"), "calculated"), (("output", "discrete"), "calculated")]
    for (causality, variability), want in cases:
        assert effective_initial(var("a", causality, variability)) == want, (causality, variability)
    assert effective_initial(var("a", "output", initial="approx")) == "approx"
    assert settable_before_initialisation(var("a", "input", "constant"))       # inputs always
    assert settable_before_initialisation(var("a", "local", "discrete", initial="approx"))
    assert not settable_before_initialisation(var("a", "output", "constant", initial="exact"))
    assert not settable_before_initialisation(var("a", "calculatedParameter", "fixed"))
    assert settable_before_initialisation(var("a", "parameter", "fixed"))


def test_the_rig_config_reads_its_fmu_path_relative_to_the_rig_file(tmp_path):
    (tmp_path / "pyproject.toml").write_text("")
    (tmp_path / "sub").mkdir()
    rig = tmp_path / "sub" / "r.toml"
    rig.write_text(EXAMPLE.read_text())
    c = RigConfig.from_toml(rig)
    assert c.fmu == str(tmp_path / "sub" / "HopfOscillator.fmu") and c.source == str(rig)
    rig.write_text(EXAMPLE.read_text().replace('path = "HopfOscillator.fmu"', 'path = "{build}/P.fmu"'))
    assert RigConfig.from_toml(rig).fmu == str(tmp_path / "build" / "P.fmu")
    rig.write_text(EXAMPLE.read_text().replace('path = "HopfOscillator.fmu"', 'path = "/abs/P.fmu"'))
    assert RigConfig.from_toml(rig).fmu == "/abs/P.fmu"
    rig.write_text(EXAMPLE.read_text().replace('path = "HopfOscillator.fmu"\n', ''))
    assert RigConfig.from_toml(rig).fmu is None
    d = RigConfig.from_dict(copy.deepcopy(DOC), "src")
    assert d.fmu == "HopfOscillator.fmu" and d.source == "src"  # no base: as written
    assert repr(d) == f"RigConfig('src', {d.fingerprint()[:12]})"
    assert (d.input, d.angle, d.rate, d.parameter, d.dt, d.kp, d.kd) == ("u", "x", "v", "mu", 0.01, 0.0, 2.0)
    assert d.parameter_range == (-1.5, 0.5) and d.start == {"x": 0.0, "v": 0.0} and d.record == []
    d.start["x"] = 5.0
    assert d.start["x"] == 0.0  # a copy
    q = RigConfig.from_toml(rig).with_quick()
    assert q.source == str(rig)


def test_the_reference_page_has_a_table_per_section_and_the_placeholder_table_its_header():
    from cbc_master.rig_file import placeholders_markdown, reference_markdown

    text = reference_markdown()
    assert text.startswith("<!-- generated by cbc_master.rig_file.reference_markdown(); edit the models, not "
                           "this table -->\n\n### [fmu]\n")
    heads = [line for line in text.splitlines() if line.startswith("### [")]
    assert heads[:5] == ["### [fmu]", "### [signals]", "### [step]", "### [control]", "### [parameter]"]
    assert heads[-1] == "### [start]" and "### [measure]" in heads and "### [continuation.plot]" in heads
    assert text.count("| key | type | unit | default | allowed | meaning |") == len(heads) - 1  # [start]: prose
    assert "The unstable branch by CBC, entered from the stable orbit at ``start``." in text  # a section's doc
    assert "| `dt` | float | s | required | > 0, <= 10.0 | communication step |" in text
    assert "| `window` | int | periods | `4` | >= 2, <= 100 | periods per averaging window |" in text
    assert text.rstrip().endswith(RigFile.model_fields["start"].description + ".")
    table = placeholders_markdown()
    assert table.startswith("| placeholder | stands for |\n|---|---|\n| `{python}` | ")
    assert table.count("\n") == 2 + len(PLACEHOLDERS)
