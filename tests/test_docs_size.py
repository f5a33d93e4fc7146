"""docs/benchmarks.md states the present (issue 30): at most 25 KB (history lives in git), and
every section that README.md or another page of docs/ names in it by title exists."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "docs" / "benchmarks.md"
MAX_BYTES = 25_000      # the 25 KB, read as the stricter decimal kilobytes
# `docs/benchmarks.md "Title"` or `docs/benchmarks.md, "Title"`; a `COMMIT:docs/benchmarks.md`
# names an old version in git, not this page, so a colon before the path excludes it
QUOTED_SECTION = re.compile(r"(?<![:\w/])(?:docs/)?benchmarks\.md`?,?\s+[\"']([^\"']+)[\"']")


def _headings() -> set[str]:
    return {m.group(1).strip() for m in re.finditer(r"^#+ (.+)$", BENCHMARKS.read_text(), re.M)}


def _quoted_sections() -> list[tuple[str, str]]:
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    found = []
    for page in pages:
        text = " ".join(page.read_text().split())      # a title may wrap across lines
        found += [(page.name, m.group(1)) for m in QUOTED_SECTION.finditer(text)]
    return found


def test_benchmarks_md_is_at_most_25_kb():
    assert BENCHMARKS.stat().st_size <= MAX_BYTES


def test_every_quoted_section_of_benchmarks_md_exists():
    quoted = _quoted_sections()
    assert quoted, "the pattern found no reference at all: it no longer matches how docs cite"
    headings = _headings()
    missing = [(page, title) for page, title in quoted
               if not any(h == title or h.startswith(title + " (") for h in headings)]
    assert not missing, missing


def test_the_pattern_skips_references_into_git():
    text = 'see `git show 5dd71a4:docs/benchmarks.md`, "Gone" and docs/benchmarks.md "Here"'
    assert [m.group(1) for m in QUOTED_SECTION.finditer(text)] == ["Here"]
