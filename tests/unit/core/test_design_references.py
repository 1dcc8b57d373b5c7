"""Every "DESIGN §N" the code, help texts and docs cite is a section of docs/design.md (issue 19)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
DESIGN = ROOT / "docs" / "design.md"
CITATION = re.compile(r"DESIGN(?:\.md)?\s?§\s?(\d+(?:\.\d+)?)")
HEADING = re.compile(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", re.MULTILINE)
SOURCES = ("services", "shared", "benchmarks", "docs", "tests", "README.md")


def _cited() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for top in SOURCES:
        base = ROOT / top
        paths = [base] if base.is_file() else [*base.rglob("*.py"), *base.rglob("*.md")]
        for path in paths:
            for section in CITATION.findall(path.read_text(encoding="utf-8")):
                out.setdefault(section, set()).add(str(path.relative_to(ROOT)))
    return out


def test_every_cited_section_exists() -> None:
    sections = set(HEADING.findall(DESIGN.read_text(encoding="utf-8")))
    assert {"1", "2", "2.1", "2.2", "2.3", "6", "10", "11"} <= sections
    cited = _cited()
    assert len(cited) >= 5   # the scan found the citations
    missing = {s: sorted(paths)[:3] for s, paths in cited.items() if s not in sections}
    assert not missing, f"cited sections that docs/design.md lacks: {missing}"
