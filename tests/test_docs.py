"""The sections that the configs, the code and the documents cite by title exist."""

from __future__ import annotations

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = {"BENCHMARKS.md": ROOT / "BENCHMARKS.md", "docs/STUDIES.md": ROOT / "docs" / "STUDIES.md"}
# A citation: the document, then one or more quoted titles ("A", "B"), in prose or in a
# comment that may wrap across lines.
CITATION = re.compile(r"(BENCHMARKS\.md|docs/STUDIES\.md)`?,? \(?((?:\"[^\"]+\"(?:, )?)+)")
CITING = ["README.md", "BENCHMARKS.md", "docs/STUDIES.md", "configs/*.py", "dockjax/**/*.py",
          "bench/*.py"]


def _flat(path: pathlib.Path) -> str:
    """The file as one line: comment markers and line breaks gone, so wrapped citations join."""
    lines = (re.sub(r"^\s*#\s?", "", line).strip() for line in path.read_text().splitlines())
    return " ".join(lines)


def _headings(doc: str) -> list[str]:
    return [line[3:] for line in DOCS[doc].read_text().splitlines() if line.startswith("## ")]


def _citations() -> list[tuple[str, str, str]]:
    out = []
    for pattern in CITING:
        for path in sorted(ROOT.glob(pattern)):
            for doc, titles in CITATION.findall(_flat(path)):
                out += [(str(path.relative_to(ROOT)), doc, t) for t in re.findall(r"\"([^\"]+)\"", titles)]
    return out


def test_the_documents_are_cited_somewhere():
    # Guards the pattern itself: a citation style it no longer matches would pass vacuously.
    assert {doc for _, doc, _ in _citations()} == set(DOCS)


@pytest.mark.parametrize("where,doc,title", _citations())
def test_a_cited_section_exists(where, doc, title):
    headings = _headings(doc)
    assert any(h.startswith(title) for h in headings), (
        f"{where} cites {doc}, \"{title}\", which has no such section: {headings}")
