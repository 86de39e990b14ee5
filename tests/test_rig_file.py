"""The rig file format: every class of mistake is refused before anything runs, naming the key."""
import copy
import re
import tomllib
from pathlib import Path

import pytest
from fmpy.model_description import ScalarVariable

from cbc_master.fmu import PlantFMU
from cbc_master.rig import RigConfig, RigError, check_rig, settable_before_initialisation
from cbc_master.rig_file import (CORRECTOR_HELP, DEFAULT_CORRECTOR, build_folder, expand_placeholders,
                                 placeholders_markdown, reference_markdown)

from conftest import EXAMPLE, ROOT

TYRE = tomllib.loads((ROOT / "fmu_src" / "tyre_caster.rig.toml").read_text())


def refused(change, *words):
    doc = copy.deepcopy(TYRE)
    change(doc)
    with pytest.raises(RigError) as e:
        RigConfig.from_dict(doc, "rig.toml")
    msg = str(e.value)
    for w in words:
        assert w in msg, msg
    return msg


def test_unknown_keys_are_refused_with_did_you_mean():
    refused(lambda d: d["continuation"].update(corector="secant"), "[continuation] corector", "did you mean 'corrector'")
    refused(lambda d: d["continuation"].update(A1_stepp=0.1), "[continuation] A1_stepp", "did you mean 'A1_step'")
    refused(lambda d: d.update(contnuation={}), "[contnuation]", "did you mean 'continuation'")


@pytest.mark.parametrize("section, key, value", [("step", "dt", True), ("step", "dt", float("inf")),
                                                 ("control", "kp", float("nan")), ("measure", "window", "4"),
                                                 ("start", "psi0", "zero"), ("signals", "record", "full_sliding"),
                                                 ("step", "dt", -0.005), ("openloop", "window", 1)])
def test_wrong_types_and_values_name_the_key(section, key, value):
    refused(lambda d: d[section].update({key: value}), f"[{section}] {key}")


def test_cross_field_rules():
    refused(lambda d: d["openloop"].update(start=9.0), "[openloop]", "start=9.0")
    refused(lambda d: d["openloop"].update(up_to=9.0), "openloop.up_to=9.0 outside [parameter] range")
    refused(lambda d: d["continuation"].update(start=1.51), "continuation.start=1.51", "not a point of the open-loop sweep")
    refused(lambda d: d["parameter"].update(range=[4.0, 0.3]), "min < max")
    refused(lambda d: d["study"]["quick"]["continuation"].update(A1_stpe=1.0), "[study.quick]", "A1_stpe")
    refused(lambda d: d["kick"].update(pulse={"torque": 1.0, "duration": 0.1},
                                       drive={"amplitude": 0.5, "omega": 18.0, "duration": 1.0}), "not both")


def test_corrector_names_are_checked_and_the_default_is_unbiased():
    refused(lambda d: d["continuation"].update(corrector="sead"), "[continuation] corrector")
    doc = copy.deepcopy(TYRE)
    del doc["continuation"]["corrector"]
    assert RigConfig.from_dict(doc).continuation.corrector == DEFAULT_CORRECTOR == "bracket"
    assert DEFAULT_CORRECTOR not in ("seed",)  # the seed's one-harmonic target is biased on non-sinusoidal orbits


def test_cli_help_lists_every_corrector(capsys):
    from cbc_master.cli import main

    with pytest.raises(SystemExit):
        main(["trace", "--help"])
    text = re.sub(r"-\s+", "-", " ".join(capsys.readouterr().out.split()))  # argparse wraps at hyphens
    for name in CORRECTOR_HELP:
        assert f"{name}:" in text


def test_fingerprint_is_by_content_not_path(tmp_path):
    a = ROOT / "fmu_src" / "tyre_caster.rig.toml"
    b = tmp_path / "copy.toml"
    b.write_text(a.read_text().replace('"{build}/TyreCaster.fmu"', f'"{ROOT / "build" / "TyreCaster.fmu"}"'))
    assert RigConfig.from_toml(a).fingerprint() != ""
    doc = copy.deepcopy(TYRE)
    doc["continuation"]["A1_step"] = 0.031
    assert RigConfig.from_dict(doc).fingerprint() != RigConfig.from_dict(TYRE).fingerprint()
    assert RigConfig.from_dict(copy.deepcopy(TYRE), "x").fingerprint() == RigConfig.from_dict(TYRE, "y").fingerprint()


def test_docs_rig_file_is_in_step_with_the_models():
    text = (ROOT / "docs" / "rig-file.md").read_text()
    assert reference_markdown() in text, "regenerate docs/rig-file.md from cbc_master.rig_file.reference_markdown()"
    assert placeholders_markdown() in text, "regenerate the placeholder table from placeholders_markdown()"


# ---- paths and placeholders (docs/rig-file.md "Paths and placeholders") ----------------------------
def test_the_tyre_rig_builds_into_the_checkouts_build_folder():
    cfg = RigConfig.from_toml(ROOT / "fmu_src" / "tyre_caster.rig.toml")
    assert Path(cfg.fmu) == ROOT / "build" / "TyreCaster.fmu"
    assert build_folder(ROOT / "fmu_src") == ROOT / "build" == build_folder(ROOT)
    from cbc_master.study_common import resolve_argument

    cmd = [resolve_argument(cfg, a) for a in cfg.study.build_command]
    assert cmd[1:4] == ["-m", "shimmy_fmu", "build-fmu"] and Path(cmd[-1]) == ROOT / "build"
    inputs = {Path(resolve_argument(cfg, a)) for a in cfg.study.build_inputs}
    assert inputs == {ROOT / "fmu_src" / "tyre_caster", ROOT / "fmu_src"}  # the editable install's folders


def test_an_installed_rig_file_builds_into_a_per_user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SHIMMY_CBC_CACHE", str(tmp_path / "cache"))
    site = tmp_path / "venv" / "lib" / "python3.11" / "site-packages" / "shimmy_fmu"
    (tmp_path / "venv" / "pyproject.toml").parent.mkdir(parents=True)
    (tmp_path / "venv" / "pyproject.toml").write_text("")  # a venv inside a project stays 'installed'
    site.mkdir(parents=True)
    got = build_folder(site)
    assert got.parent == tmp_path / "cache" / "build" and len(got.name) == 16
    assert build_folder(site) == got != build_folder(site.parent / "other")  # one folder per rig folder
    rig = site / "tyre_caster.rig.toml"
    rig.write_text((ROOT / "fmu_src" / "tyre_caster.rig.toml").read_text())
    assert Path(RigConfig.from_toml(rig).fmu) == got / "TyreCaster.fmu"
    loose = tmp_path / "loose"  # a rig file outside any project: the cache too
    loose.mkdir()
    assert build_folder(loose).parent == tmp_path / "cache" / "build"


def test_placeholders_expand_and_unknown_ones_are_refused():
    import sys

    assert expand_placeholders("{python}") == sys.executable
    assert expand_placeholders("{package:tyre_caster}/x.py") == str(ROOT / "fmu_src" / "tyre_caster" / "x.py")
    with pytest.raises(RigError, match="no installed Python package"):
        expand_placeholders("{package:no_such_package_xyz}")
    refused(lambda d: d["fmu"].update(path="{biuld}/TyreCaster.fmu"), "[fmu] path", "unknown placeholder {biuld}")
    refused(lambda d: d["study"].update(build_command=["{python}", "{out}"]), "unknown placeholder {out}")
    refused(lambda d: d["study"].update(build_inputs=["{package}"]), "unknown placeholder {package}")


def test_reproduce_defaults_to_the_packaged_tyre_rig_file(tmp_path, monkeypatch):
    from cbc_master.cli import default_rig

    assert default_rig() == "fmu_src/tyre_caster.rig.toml"  # (the suite runs in the checkout)
    monkeypatch.chdir(tmp_path)
    assert Path(default_rig()) == ROOT / "fmu_src" / "tyre_caster.rig.toml"


def test_start_values_follow_the_fmi_table(hopf_fmu):
    """Outputs with initial="exact" may be start values; calculated outputs and constants may not."""
    v = PlantFMU(hopf_fmu).variables
    assert settable_before_initialisation(v["x"])       # output, initial exact (the example's states)
    assert settable_before_initialisation(v["u"])       # input
    assert settable_before_initialisation(v["mu"])      # tunable parameter (default initial exact)
    assert not settable_before_initialisation(ScalarVariable(name="y", causality="output", variability="continuous"))
    cfg = RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")  # start values x, v: outputs, initial exact
    assert set(cfg.start) == {"x", "v"}
    assert check_rig(cfg, PlantFMU(hopf_fmu)) == []


def test_kick_through_the_actuator_reaches_the_stable_cycle(hopf_fmu):
    """A plant with no settable initial conditions: a torque pulse on the input kicks it onto the cycle."""
    import hopf_reference
    from cbc_master.evaluation import EvalRequest
    from cbc_master.service import EvaluationService

    doc = tomllib.loads((EXAMPLE / "hopf_oscillator.rig.toml").read_text())
    doc["start"] = {}
    doc["on_orbit_start"] = {}
    doc["kick"] = {"pulse": {"torque": 60.0, "duration": 0.3}}
    cfg = RigConfig.from_dict(doc)
    service = EvaluationService(cfg, hopf_fmu)
    res = service.evaluate([EvalRequest(-0.5, 0.0, 0.0, 1.0, control=False, kick=True, gate=cfg.openloop.gate)])[0]
    doc["kick"] = {"drive": {"amplitude": 1.3, "omega": 6.0, "duration": 8.0}}
    service2 = EvaluationService(RigConfig.from_dict(doc), hopf_fmu)
    res2 = service2.evaluate([EvalRequest(-0.5, 0.0, 0.0, 1.0, control=False, kick=True,
                                          gate=cfg.openloop.gate)])[0]
    service.close()
    service2.close()
    stable = hopf_reference.cycles(-0.5)[1][0]
    assert res.settled and res.A1 == pytest.approx(stable, rel=0.01)
    assert res2.settled and res2.A1 == pytest.approx(stable, rel=0.01)
