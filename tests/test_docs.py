"""The repository documents itself: every relative link and cited section in the docs resolves, and no tracked file
points at a file outside the repository (docs/README.md indexes the docs; docs/sources.md holds outside facts)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)
FENCE = re.compile(r"^```.*?^```", re.M | re.S)
# A section cited by name right after a doc: `docs/stages.md, "Resume"` or `[stages.md](stages.md), "Resume"`.
CITED_SECTION = re.compile(r"(?:docs/([\w-]+\.md)`?|\]\(([\w./-]+\.md)\)),\s*\"([^\"]+)\"")
SOURCES_SECTION = re.compile(r"docs/sources\.md\s*§\s*(\d+)")
DOC_PATH = re.compile(r"\bdocs/([\w-]+\.md)\b")
# `benchmarks/RESULTS.md`, "Section": a section cited by its heading or a part of it (a trailing "..." allowed)
RESULTS_SECTION = re.compile(r"(?:benchmarks/)?RESULTS\.md`?\)?,\s*\"([^\"]+)\"")
# Repository paths in code spans of the docs (`stages/runner.py`, `tests/test_train.py::test_x`).
CODE_PATH = re.compile(r"`((?:vipra_jax|stages|evals|benchmarks|tests|docs|artifacts|\.ci)/[\w./-]+\.\w+)(?:::\w+)?`")
# Files that live outside the repository and must never be cited from it (built from parts, so this file does
# not match itself).
OUTSIDE = [
    re.compile(r"\.\./" + "shared"),
    re.compile(r"\b" + "DESIGN" + r"(\.md|\s*§)"),
    re.compile(r"\b" + "reference" + r"/[\w-]+\.md"),
    re.compile(r"\b" + "vipra_" + "paper"),
]


def _tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=30)
        paths = [ROOT / p for p in out.stdout.decode().split("\0") if p]
    except (OSError, subprocess.SubprocessError):  # not a git checkout: every file but the usual untracked ones
        skip = {".git", ".venv", "artifacts", ".xla_cache", ".pytest_cache", ".ruff_cache", "__pycache__"}
        paths = [p for p in ROOT.rglob("*") if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]
    texts = []
    for p in paths:
        if not p.is_file():
            continue
        data = p.read_bytes()
        if b"\0" in data:
            continue
        try:
            data.decode("utf-8")
        except UnicodeDecodeError:
            continue
        texts.append(p)
    return texts


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading).strip().lower()
    return re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", text))


def _headings(path: Path) -> list[str]:
    return [re.sub(r"`", "", h) for h in HEADING.findall(FENCE.sub("", path.read_text()))]


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for h in _headings(path):
        s = _slug(h)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def _section_names(path: Path) -> set[str]:
    """A section may be cited by its full heading or by the heading's part before a colon."""
    names = set()
    for h in _headings(path):
        names.add(h)
        names.add(h.split(":")[0].strip())
    return names


def broken_links(doc: Path) -> list[str]:
    """Relative links of `doc` whose file (or heading anchor) does not exist."""
    bad = []
    for target in LINK.findall(FENCE.sub("", doc.read_text())):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            bad.append(f"{doc.relative_to(ROOT)}: link to {target}: {path} does not exist")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{doc.relative_to(ROOT)}: link to {target}: no heading with anchor #{anchor} in {path}")
    return bad


def broken_citations(path: Path) -> list[str]:
    """`docs/X.md` citations naming a missing doc, a missing `docs/sources.md §N` or a missing section name."""
    text = path.read_text()
    where = path.relative_to(ROOT)
    bad = [
        f"{where}: cites docs/{name}, which does not exist"
        for name in DOC_PATH.findall(text)
        if not (ROOT / "docs" / name).exists()
    ]
    sources = _section_names(ROOT / "docs" / "sources.md")
    for n in SOURCES_SECTION.findall(text):
        if not any(s.startswith(f"§{n} ") for s in sources):
            bad.append(f"{where}: cites docs/sources.md §{n}, which has no such section")
    for docs_name, link, section in CITED_SECTION.findall(text):
        target = ROOT / "docs" / docs_name if docs_name else (path.parent / link).resolve()
        if target.exists() and section not in _section_names(target):
            bad.append(f'{where}: cites section "{section}" of {target.relative_to(ROOT)}, which has no such heading')
    return bad


def test_every_relative_link_in_the_readme_and_docs_resolves():
    assert len(DOC_FILES) >= 8, [p.name for p in DOC_FILES]  # README + the docs/ pages
    bad = [b for doc in DOC_FILES for b in broken_links(doc)]
    assert not bad, "\n".join(bad)


def test_every_repository_path_named_in_the_docs_exists():
    bad = []
    for doc in DOC_FILES:
        for rel in CODE_PATH.findall(FENCE.sub("", doc.read_text())):
            if "<" not in rel and "*" not in rel and not (ROOT / rel).exists():
                bad.append(f"{doc.relative_to(ROOT)}: names {rel}, which does not exist")
    assert not bad, "\n".join(bad)


def test_every_cited_doc_and_section_exists():
    here = Path(__file__).resolve()  # this file's checker tests hold broken citations on purpose
    bad = [b for p in _tracked_text_files() if p.resolve() != here for b in broken_citations(p)]
    assert not bad, "\n".join(bad)


def _plain(text: str) -> str:
    return re.sub(r"\s+", " ", text.replace("`", "")).strip().rstrip(".…").strip().lower()


def broken_results_citations(text: str, where: str, headings: list[str]) -> list[str]:
    """`benchmarks/RESULTS.md`, "X" citations in `text` whose X is in no heading of RESULTS.md."""
    return [
        f'{where}: cites benchmarks/RESULTS.md, "{c}", which is in no heading of it'
        for c in RESULTS_SECTION.findall(text)
        if not any(_plain(c) in h for h in headings)
    ]


def test_every_cited_results_section_exists():
    headings = [_plain(h) for h in _headings(ROOT / "benchmarks" / "RESULTS.md")]
    here = Path(__file__).resolve()
    cited = [c for p in _tracked_text_files() if p.resolve() != here for c in RESULTS_SECTION.findall(p.read_text())]
    assert len(cited) >= 10  # the pattern still finds the citations
    bad = [
        b
        for p in _tracked_text_files()
        if p.resolve() != here
        for b in broken_results_citations(p.read_text(), str(p.relative_to(ROOT)), headings)
    ]
    assert not bad, "\n".join(bad)


def test_the_results_citation_check_catches_a_wrong_heading():
    headings = [_plain(h) for h in _headings(ROOT / "benchmarks" / "RESULTS.md")]
    text = 'As `benchmarks/RESULTS.md`, "No such section anywhere" and RESULTS.md, "Policy latency and..." say.'
    assert broken_results_citations(text, "docs/x.md", headings) == [
        'docs/x.md: cites benchmarks/RESULTS.md, "No such section anywhere", which is in no heading of it'
    ]


def test_no_tracked_file_points_outside_the_repository():
    hits = []
    for p in _tracked_text_files():
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if any(rx.search(line) for rx in OUTSIDE):
                hits.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not hits, "references to files outside the repository:\n" + "\n".join(hits)


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("see [ok](design.md) and [web](https://mcap.dev)", []),
        ("see [gone](nowhere.md)", ["nowhere.md does not exist"]),
        ("see [part](stages.md#the-stages)", []),
        ("see [part](stages.md#no-such-part)", ["no heading with anchor #no-such-part"]),
        ("```\n[inside a fence](nowhere.md)\n```", []),
    ],
)
def test_the_link_checker_catches_what_it_should(tmp_path, monkeypatch, text, expect):
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "design.md").write_text("# Design\n")
    (docs / "stages.md").write_text("# Stages\n\n## The stages\n")
    (docs / "page.md").write_text(text + "\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    bad = broken_links(docs / "page.md")
    assert len(bad) == len(expect) and all(e in b for e, b in zip(expect, bad, strict=True)), bad


def test_the_citation_checker_catches_what_it_should(tmp_path, monkeypatch):
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "sources.md").write_text("# Sources\n\n## §1 Official LAQ\n")
    (docs / "stages.md").write_text("# Stages\n\n## Resume: the work directory\n")
    good = tmp_path / "good.py"
    good.write_text('# docs/sources.md §1; docs/stages.md, "Resume"; docs/stages.md, "Resume: the work directory"\n')
    bad = tmp_path / "bad.py"
    bad.write_text('# docs/sources.md §9; docs/gone.md; docs/stages.md, "Restart"\n')
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert broken_citations(good) == []
    found = broken_citations(bad)
    assert len(found) == 3, found
    assert "docs/gone.md" in found[0] and "§9" in found[1] and '"Restart"' in found[2]


def test_the_outside_reference_patterns_match_and_spare_ordinary_text():
    outside = ["../" + "shared/x", "DESIGN" + ".md", "DESIGN" + " §3", "reference" + "/anchors.md"]
    outside.append("vipra_" + "paper.tex")
    ordinary = ["docs/design.md", "the design", "a reference model", "referenced in docs/sources.md"]
    assert all(any(rx.search(s) for rx in OUTSIDE) for s in outside)
    assert not any(rx.search(s) for rx in OUTSIDE for s in ordinary)
