"""Citations of docs/official_behaviour.md name sections that exist (the numbers are stable)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "official_behaviour.md"
# "docs/official_behaviour.md §4.4", "... §6.1-6.2, §9.1", "... §4-§6", "... §1, §4.1".
_SECTION = r"§\d+(?:\.\d+)?(?:-§?\d+(?:\.\d+)?)?"  # §4, §4.4, §6.1-6.2, §4-§6
CITATION = re.compile(rf"official_behaviour\.md\s+((?:{_SECTION}(?:,\s*)?)+)")
NUMBER = re.compile(r"\d+(?:\.\d+)?")


def _cited_files():
    for pattern in ("*.py", "*.md"):
        for path in ROOT.rglob(pattern):
            rel = path.relative_to(ROOT)
            if rel.parts[0] in (".venv", "runs") or rel.parts[:2] == ("tests", "fixtures"):
                continue
            yield rel, path.read_text(encoding="utf-8")


def test_every_citation_names_a_section():
    sections = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", DOC.read_text(), re.M))
    assert {"1.5", "4.4", "9.2", "10"} <= sections  # the headings are what this test parses
    missing, cited = [], 0
    for rel, text in _cited_files():
        for m in CITATION.finditer(text):
            for number in NUMBER.findall(m.group(1)):
                cited += 1
                if number not in sections:
                    line = text[: m.start()].count("\n") + 1
                    missing.append(f"{rel}:{line}: §{number}")
    assert cited > 50, "no citations found: has the citation form changed?"
    assert not missing, "citations of sections that do not exist:\n" + "\n".join(missing)


def test_no_citations_of_the_external_spec():
    """The old 'REFERENCE x.y' citations pointed at a document outside the repository."""
    old = re.compile(r"REFERENCE(\.md)? ?§?\d")
    hits = [str(rel) for rel, text in _cited_files() if old.search(text)]
    assert not hits, f"cite docs/official_behaviour.md instead in: {hits}"
