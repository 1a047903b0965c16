"""Citations in the repository lead somewhere a reader of the repository can open.

Code and docs cite the paper, upstream files or pages in ``docs/``; every
``docs/<page>.md#anchor`` they cite must name a heading of that page, and nothing may cite the
private research notes or work items the project was built from.
"""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SEARCHED = ("gce", "tests", "tools", "docs", "recipes", "plugins")
SUFFIXES = {".py", ".md", ".yaml", ".yml", ".toml", ".json", ".sh", ".txt"}
CITATION = re.compile(r"(?:docs/)?([\w-]+\.md)#([\w-]+)")
# the private notes' names and work-item numbers, spelled in pieces so that this file passes the
# same grep (``grep -rniE "<notes>|issue [0-9]" gce tests tools docs recipes plugins``)
_NOTES = ("agpose-" + "spec", "ssr-" + "spec", "datasets-" + "and-eval", "env-" + "notes")
FORBIDDEN = re.compile("|".join((*_NOTES, "issue" + " [0-9]")), re.I)


def _files() -> list[Path]:
    files = [REPO / "README.md", REPO / "CONTRIBUTING.md", REPO / "CHANGELOG.md"]
    for top in SEARCHED:
        files += [p for p in (REPO / top).rglob("*") if p.is_file() and p.suffix in SUFFIXES]
    return [p for p in files if p.is_file()]


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors of a Markdown page: lower case, punctuation dropped."""
    anchors = set()
    for heading in re.findall(r"^#+\s+(.+?)\s*$", page.read_text(encoding="utf-8"), re.M):
        anchors.add(re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-"))
    return anchors


def test_no_citation_of_documents_outside_the_repository() -> None:
    hits = [
        f"{path.relative_to(REPO)}:{n}: {line.strip()}"
        for path in _files()
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if FORBIDDEN.search(line)
    ]
    assert not hits, "cite the paper, the upstream file or a docs/ page instead:\n" + "\n".join(
        hits
    )


def test_every_cited_docs_anchor_exists() -> None:
    pages: dict[str, set[str]] = {}
    broken = []
    for path in _files():
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for page, anchor in CITATION.findall(line):
                target = REPO / "docs" / page
                if not target.is_file():
                    continue  # another page (e.g. README.md#...) is not a docs/ citation
                if page not in pages:
                    pages[page] = _anchors(target)
                if anchor not in pages[page]:
                    broken.append(f"{path.relative_to(REPO)}:{n}: {page}#{anchor}")
    for page in (REPO / "docs").glob("*.md"):
        own = _anchors(page)
        for anchor in re.findall(r"\]\(#([\w-]+)\)", page.read_text(encoding="utf-8")):
            if anchor not in own:
                broken.append(f"{page.relative_to(REPO)}: #{anchor}")
    assert not broken, "these anchors name no heading:\n" + "\n".join(broken)
