"""docs/fmu.md cannot rot: its variable and attribute tables are what a fresh build declares."""
import re

from conftest import ROOT

from shimmy_fmu.reference import BEGIN, END, markdown, model_description, replace_in

PAGE = ROOT / "docs" / "fmu.md"


def test_generated_tables_match_the_model_description(tyre_fmu):
    text = PAGE.read_text(encoding="utf-8")
    assert markdown(tyre_fmu) in text + "\n", (
        "docs/fmu.md differs from the FMU: python -m shimmy_fmu.reference build/TyreCaster.fmu --write docs/fmu.md")
    assert text.count(BEGIN) == 1 and text.count(END) == 1
    assert replace_in(text, markdown(tyre_fmu)) == text


def test_every_variable_has_a_row_and_the_c_host_example_uses_its_value_references(tyre_fmu):
    md = model_description(tyre_fmu)
    vr = {v.get("name"): v.get("valueReference") for v in md.find("ModelVariables")}
    text = PAGE.read_text(encoding="utf-8")
    for name, ref in vr.items():
        assert f"| `{name}` | {ref} |" in text, name
    m = re.search(r"V = (\d+), M_ctrl = (\d+), Omega0 = (\d+), psi = (\d+), Omega = (\d+)", text)
    assert m and m.groups() == tuple(vr[n] for n in ("V", "M_ctrl", "Omega0", "psi", "Omega"))
    assert f"{' '.join(m.groups())} 40" in text  # the command line itself
