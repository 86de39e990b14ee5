"""The documentation's cross-references resolve.

1. Every "model.md N[.M]" cited in the code (fmu_src/, cbc_master/, tests/, benchmarks/, build_fmu.py)
   is a numbered section heading of docs/model.md, so a reader who follows a citation lands on the
   section the code means.
2. Every relative link in docs/**/*.md and README.md -- markdown links ``[x](path)`` and repository
   paths written as inline code (``docs/rig-file.md``) -- points to a file or folder of the repository.
3. No *.py / *.md / *.toml file outside results/ refers to the folder outside the repository that
   held the project's original specification (the repository must stand on its own).
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL_MD = ROOT / "docs" / "model.md"
THIS = Path(__file__).resolve()

#: folders never scanned: generated output, caches, VCS and tool folders
SKIP_DIRS = {"build", "dist", "site", "__pycache__", ".git", ".pytest_cache", ".mypy_cache", ".ruff_cache", ".venv",
             "venv", "node_modules"}

#: the external folder's name, assembled so that this file does not mention it itself
EXTERNAL = "shared" + "/"


def _files(top: Path, pattern: str) -> list[Path]:
    out = []
    for f in sorted(top.rglob(pattern)):
        rel = f.relative_to(ROOT).parts
        if any(p in SKIP_DIRS or p.endswith(".egg-info") or (p.startswith(".") and p not in (".", "..")) for p in
               rel[:-1]):
            continue
        if f.is_file():
            out.append(f)
    return out


# ---- 1. section citations ------------------------------------------------------------------------
_NUM = r"\d+(?:\.\d+)?"
#: "model.md 9.3", "model.md section 8", "model.md §9.5 step 2", "model.md 5-9", "model.md 9.3, 9.5"
_CITE = re.compile(rf"model\.md\s*(?:,\s*)?(?:sections?\s+|§\s*)?({_NUM}(?:\s*(?:[-–,]|and)\s*(?:§\s*)?{_NUM})*)")


def _expand(group: str) -> set[str]:
    """The section numbers a citation names; a range a-b names every section from a to b."""
    out: set[str] = set()
    for part in re.split(r"\s*(?:,|and)\s*", group.strip()):
        ends = [e.strip().lstrip("§").strip() for e in re.split(r"[-–]", part) if e.strip()]
        if not ends:
            continue
        if len(ends) == 2:
            lo, hi = ends
            if "." in lo and "." in hi and lo.split(".")[0] == hi.split(".")[0]:
                major = lo.split(".")[0]
                out.update(f"{major}.{i}" for i in range(int(lo.split(".")[1]), int(hi.split(".")[1]) + 1))
            elif "." not in lo and "." not in hi:
                out.update(str(i) for i in range(int(lo), int(hi) + 1))
            else:
                out.update((lo, hi))
        else:
            out.update(ends)
    return out


def cited_sections() -> dict[str, list[str]]:
    """Section number -> places (file:line) where the code cites it."""
    sources = [ROOT / "build_fmu.py"]
    for d in ("fmu_src", "cbc_master", "tests", "benchmarks"):
        sources += _files(ROOT / d, "*.py")
    cites: dict[str, list[str]] = {}
    for f in sources:
        if not f.is_file():
            continue
        for i, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            for m in _CITE.finditer(line):
                for num in _expand(m.group(1)):
                    cites.setdefault(num, []).append(f"{f.relative_to(ROOT)}:{i}")
    return cites


def heading_numbers(text: str) -> set[str]:
    """Numbers of headings like '## 5. Leading-point ODE' and '### 5.1 The equation'."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return {m.group(1) for m in re.finditer(r"^#{1,6}\s+(\d+(?:\.\d+)*)\.?\s", text, flags=re.M)}


def test_citation_parser_understands_the_forms_used():
    got = set()
    for s in ("(model.md 5.1)", "model.md section 8", "(model.md 5-9).", "model.md 9.2-9.4 (closed forms",
              "(model.md 9.3, 9.5 step 3)", "(model.md)", "model.md §9.6"):
        for m in _CITE.finditer(s):
            got |= _expand(m.group(1))
    assert got == {"5.1", "8", "5", "6", "7", "9", "9.2", "9.3", "9.4", "9.5", "9.6"}


def test_code_cites_only_existing_sections_of_docs_model_md():
    assert MODEL_MD.is_file(), "docs/model.md is missing"
    have = heading_numbers(MODEL_MD.read_text(encoding="utf-8"))
    cites = cited_sections()
    assert cites, "no model.md citations found: the parser or the search paths are broken"
    missing = {n: where for n, where in sorted(cites.items()) if n not in have}
    assert not missing, f"cited in the code but no such section heading in docs/model.md: {missing}"


# ---- 2. relative links in the documentation ---------------------------------------------------
_MD_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REF_LINK = re.compile(r"^\s{0,3}\[[^\]\n]+\]:\s*<?(\S+?)>?(?:\s+.*)?$", re.M)
_CODE_SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
_PATH_WORD = re.compile(r"^(?:\.{1,2}/)*[A-Za-z0-9_.\-]+(?:/[A-Za-z0-9_.\-]+)*/?$")


def _doc_files() -> list[Path]:
    return [ROOT / "README.md"] + _files(ROOT / "docs", "*.md")


def _top_level() -> set[str]:
    """Top-level entries of the repository a path written in the docs may start with."""
    return {p.name for p in ROOT.iterdir()
            if not p.name.startswith(".") and p.name not in SKIP_DIRS and not p.name.endswith(".egg-info")}


def _strip_fences(text: str) -> str:
    """Drop fenced code blocks: they hold commands and their outputs, not references."""
    return re.sub(r"^\s*(```|~~~).*?^\s*\1[^\n]*$", "", text, flags=re.S | re.M)


def references(doc: Path) -> list[tuple[str, str]]:
    """(kind, target) of every relative reference in a markdown file."""
    text = _strip_fences(doc.read_text(encoding="utf-8"))
    refs: list[tuple[str, str]] = []
    for rx in (_MD_LINK, _REF_LINK):
        for m in rx.finditer(text):
            target = m.group(1)
            if re.match(r"^[a-zA-Z][a-zA-Z0-9+.\-]*:", target) or target.startswith(("#", "/")):
                continue  # a URL, mailto:, an anchor in the same page, an absolute path
            target = target.split("#", 1)[0].split("?", 1)[0]
            if target:
                refs.append(("link", target))
    top = _top_level()
    for m in _CODE_SPAN.finditer(text):
        for word in m.group(1).split():
            word = word.rstrip(".,;:)")
            if "/" not in word or not _PATH_WORD.match(word):
                continue
            first = word.split("/", 1)[0]
            if first in (".", "..") or first in top:
                refs.append(("path", word))
    return refs


def _resolves(doc: Path, target: str) -> bool:
    for base in (doc.parent, ROOT):
        p = (base / target).resolve()
        if (p == ROOT or ROOT in p.parents) and p.exists():
            return True
    return False


def test_reference_scanner_finds_links_and_code_paths(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("See [a](docs/a.md#sec), `fmu_src/x.py`, `python benchmarks/b.py --n 3`, "
                   "[web](https://x.org), `binaries/linux64`, `--out /tmp/q`.\n```\n`tests/zz.py`\n```\n")
    refs = references(doc)
    assert ("link", "docs/a.md") in refs and ("path", "fmu_src/x.py") in refs
    assert ("path", "benchmarks/b.py") in refs
    assert not any("linux64" in t or "x.org" in t or "zz.py" in t or "/tmp" in t for _, t in refs)


def test_relative_links_in_the_docs_point_to_existing_files():
    broken = []
    n = 0
    for doc in _doc_files():
        for kind, target in references(doc):
            if EXTERNAL in target:
                continue  # the external specification folder: test 3's business
            n += 1
            if not _resolves(doc, target):
                broken.append(f"{doc.relative_to(ROOT)}: {kind} {target}")
    assert n > 0, "no references found: the scanner is broken"
    assert not broken, "references to files that do not exist:\n" + "\n".join(broken)


# ---- 3. no reference to the external specification folder ---------------------------------------
def test_no_file_outside_results_mentions_the_external_spec_folder():
    hits = []
    for pattern in ("*.py", "*.md", "*.toml"):
        for f in _files(ROOT, pattern):
            rel = f.relative_to(ROOT)
            if rel.parts[0] == "results" or f.resolve() == THIS:
                continue
            for i, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
                if EXTERNAL in line:
                    hits.append(f"{rel}:{i}: {line.strip()[:100]}")
    assert not hits, "mentions of the external folder:\n" + "\n".join(hits)


def test_the_command_line_reference_is_the_parsers():
    from cbc_master.cli import reference_markdown

    text = (ROOT / "docs" / "cli.md").read_text()
    assert reference_markdown() in text, "regenerate docs/cli.md from cbc_master.cli.reference_markdown()"
