"""MkDocs hooks of the documentation site (mkdocs.yml ``hooks:``): nothing is copied into docs/.

* The front page is the repository's README.md itself (virtual file ``index.md`` backed by README.md).
* ``results/report.md`` and the figures ``results/*.png`` are added to the site under ``results/``.
* The API reference pages (``api/<package>.md``) are generated from ``extra.api`` in mkdocs.yml: one
  ``::: module`` block per module, rendered by mkdocstrings from the docstrings.
* reST roles in docstrings (``:func:`x` ``) are dropped, leaving the code span.
* Markdown links written for the repository (``../README.md`` from docs/, ``docs/model.md`` from the
  README, ``../results/report.md``) are rewritten to the pages of the site. A relative link to a file
  that is neither a page nor one of the added files is reported as a warning, which fails
  ``mkdocs build --strict`` (the repository-level check is tests/test_docs_references.py).
"""
from __future__ import annotations

import logging
import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File, Files

log = logging.getLogger("mkdocs.hooks.shimmy")
ROOT = Path(__file__).resolve().parent
#: repository files published in the site, at the same relative path
EXTRA = ["results/report.md", "results/bifurcation.png", "results/orbits.png", "results/noise_study.png",
         "results/chart.png"]
_LINK = re.compile(r"(!?\[[^\]\n]*\]\()(<?)([^)\s>]+)(>?)((?:\s+\"[^\"]*\")?\))")
_FENCE = re.compile(r"^(\s*)(```|~~~)")


def _api_page(title: str, modules: list[str]) -> str:
    lines = [f"# API: {title}", "",
             "Rendered from the docstrings (mkdocstrings). Private names (a leading underscore) are left out.", ""]
    for mod in modules:
        lines += [f"## `{mod}`", "", f"::: {mod}", "    options:", "      show_root_heading: false", ""]
    return "\n".join(lines)


def on_files(files: Files, config) -> Files:
    readme = files.get_file_from_path("index.md")
    if readme is not None:
        files.remove(readme)
    files.append(File.generated(config, "index.md", abs_src_path=str(ROOT / "README.md")))
    for rel in EXTRA:
        if (ROOT / rel).is_file():
            files.append(File.generated(config, rel, abs_src_path=str(ROOT / rel)))
        else:
            log.warning(f"{rel} is missing: run `cbc-master reproduce` first")
    for entry in config["extra"].get("api", []):
        page = f"api/{entry['name']}.md"
        files.append(File.generated(config, page, content=_api_page(entry["title"], entry["modules"])))
    return files


def _source_of(page) -> Path | None:
    src = page.file.abs_src_path
    return Path(src).resolve() if src else None


def on_page_markdown(markdown: str, page, config, files: Files) -> str:
    src = _source_of(page)
    if src is None:
        return markdown
    docs = Path(config["docs_dir"]).resolve()
    here = posixpath.dirname(page.file.src_uri)
    published = {(ROOT / rel).resolve(): rel for rel in EXTRA}
    published[(ROOT / "README.md").resolve()] = "index.md"

    def fix(m: re.Match) -> str:
        target = m.group(3)
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.\-]*:", target) or target.startswith(("#", "/")):
            return m.group(0)
        path, _, anchor = target.partition("#")
        if not path:
            return m.group(0)
        abs_target = (src.parent / path).resolve()
        if abs_target in published:
            uri = published[abs_target]
        elif docs in abs_target.parents and files.get_file_from_path(str(abs_target.relative_to(docs))) is not None:
            uri = abs_target.relative_to(docs).as_posix()
        else:
            log.warning(f"{page.file.src_uri}: link {target!r} points to {abs_target}, which is not part of the site")
            return m.group(0)
        new = posixpath.relpath(uri, here or ".") + (f"#{anchor}" if anchor else "")
        return f"{m.group(1)}{m.group(2)}{new}{m.group(4)}{m.group(5)}"

    out, fenced = [], None
    for line in markdown.splitlines(keepends=True):
        f = _FENCE.match(line)
        if f:
            fenced = None if fenced == f.group(2) else (fenced or f.group(2))
            out.append(line)
            continue
        out.append(line if fenced else _LINK.sub(fix, line))
    return "".join(out)



_RST_ROLE = re.compile(r":(?:py:)?(?:func|class|mod|meth|attr|data|obj|exc|const):(?=<code>)")


def on_page_content(html: str, page, config, files: Files) -> str:
    """Docstrings cite names with reST roles (:func:`x`); mkdocstrings renders Markdown: drop the role."""
    return _RST_ROLE.sub("", html)
