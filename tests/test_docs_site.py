"""The documentation site builds with `mkdocs build --strict` (warnings are errors), from any folder.

Checks that the README is the front page, the results/ figures are shown, every docs/*.md page is
in the navigation and the API reference is rendered from the docstrings. ~3 s.
"""
import os
import subprocess
import sys

import pytest

from conftest import ROOT

pytest.importorskip("mkdocs", reason="mkdocs is not installed: pip install -e '.[docs]' (it is in the test extra)")
pytest.importorskip("mkdocstrings", reason="mkdocstrings is not installed: pip install -e '.[docs]'")
yaml = pytest.importorskip("yaml")


def _nav_pages(nav) -> list[str]:
    out = []
    for item in nav:
        for value in (item.values() if isinstance(item, dict) else [item]):
            out += _nav_pages(value) if isinstance(value, list) else [value]
    return out


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                        "-d", str(out)], cwd=out, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, f"mkdocs build --strict failed:\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    return out


def test_every_docs_page_is_in_the_nav():
    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    nav = set(_nav_pages(cfg["nav"]))
    docs = ROOT / "docs"
    pages = {p.relative_to(docs).as_posix() for p in docs.rglob("*.md")}
    assert not pages - nav, f"pages not in mkdocs.yml nav: {sorted(pages - nav)}"
    assert {"index.md", "results/report.md", "api/cbc_master.md"} <= nav


def test_site_has_the_readme_front_page_figures_and_api(site):
    index = (site / "index.html").read_text()
    assert "Quick start (fresh clone)" in index and "Layout and data flow" in index
    for png in ("bifurcation.png", "orbits.png"):
        assert (site / "results" / png).read_bytes()[:4] == b"\x89PNG"
        assert f'src="results/{png}"' in (site / "results.html").read_text()
    assert 'href="index.html"' in (site / "model.html").read_text()  # ../README.md -> the front page
    api = (site / "api" / "cbc_master.html").read_text()
    for name in ("cbc_master.rig_file.reference_markdown", "cbc_master.rig_file.expand_placeholders",
                 "cbc_master.study_common.ensure_fmu"):
        assert f'id="{name}"' in api, name
    assert 'id="tyre_caster.plant.TyreCasterPlant"' in (site / "api" / "tyre_caster.html").read_text()
    assert 'id="shimmy_fmu.builder.compile_shim"' in (site / "api" / "shimmy_fmu.html").read_text()
    assert ":class:<code>" not in (site / "api" / "tyre_caster.html").read_text()
