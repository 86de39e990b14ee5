"""The helpers every study shares (cbc_master/study_common.py): the report's study sections, and the
studies import them from there, never from each other."""
from __future__ import annotations

import ast
from pathlib import Path

from cbc_master.study_common import SECTIONS, replace_section, update_report, with_sections

ROOT = Path(__file__).resolve().parents[1]
NOISE, CHART = (s for s in SECTIONS)


def test_the_committed_report_is_its_own_fixed_point():
    """reproduce and noise-study rewrite results/report.md with with_sections: the committed text stays."""
    text = (ROOT / "results" / "report.md").read_text()
    assert NOISE.start in text and with_sections(text, ROOT / "results") == text


def test_sections_are_appended_in_order_and_replaced_in_place(tmp_path):
    report = "# report\n\ntext\n"
    assert with_sections(report, tmp_path) == report  # no section files: the report as it was
    (tmp_path / "chart.md").write_text("## Chart\n\nc1\n")
    one = with_sections(report, tmp_path)
    assert one == f"# report\n\ntext\n\n{CHART.start}\n## Chart\n\nc1\n{CHART.end}\n"
    (tmp_path / "noise_study.md").write_text("## Noise study\n\nn1\n")
    two = with_sections(one, tmp_path)  # the noise study comes first, even when it runs after the chart
    assert two == (f"# report\n\ntext\n\n{NOISE.start}\n## Noise study\n\nn1\n{NOISE.end}\n\n"
                   f"{CHART.start}\n## Chart\n\nc1\n{CHART.end}\n")
    (tmp_path / "noise_study.md").write_text("## Noise study\n\nn2\n")
    assert with_sections(two, tmp_path) == two.replace("n1", "n2")
    assert with_sections(with_sections(two, tmp_path), tmp_path) == with_sections(two, tmp_path)
    (tmp_path / "chart.md").unlink()
    assert with_sections(two, tmp_path) == two.replace("n1", "n2")  # a section without its file stays


def test_replace_section_keeps_the_rest_and_ends_the_body_with_a_newline():
    report = f"# r\n\n{NOISE.start}\nold\n{NOISE.end}\n\n{CHART.start}\n## Chart\n{CHART.end}\n"
    assert replace_section(report, "noise-study", "new\n") == report.replace("old", "new")
    assert replace_section("# r\n", "chart", "## Chart") == f"# r\n\n{CHART.start}\n## Chart\n{CHART.end}\n"


def test_update_report_rewrites_only_an_existing_report(tmp_path):
    (tmp_path / "noise_study.md").write_text("## Noise study\n")
    assert not update_report(tmp_path) and not (tmp_path / "report.md").exists()
    (tmp_path / "report.md").write_text("# report\n")
    assert update_report(tmp_path)
    assert (tmp_path / "report.md").read_text() == f"# report\n\n{NOISE.start}\n## Noise study\n{NOISE.end}\n"


def test_the_studies_import_the_shared_helpers_not_each_other():
    studies = {"study", "noise_study", "chart"}
    for name in ("study", "noise_study", "chart"):
        path = ROOT / "cbc_master" / f"{name}.py"
        tree = ast.parse(path.read_text())
        imported = {(n.module or "").split(".")[-1] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        imported |= {a.name.split(".")[-1] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not imported & (studies - {name}), f"{path.name} imports another study: {imported & studies}"
