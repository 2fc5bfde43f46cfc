"""Every relative link in README.md and docs/*.md resolves: the file, and the #anchor in both GitHub and MkDocs."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

from tests.docs.docskit import DOCS, ROOT, github_slug, heading_ids, markdown_files, mkdocs_slug, read_links

README_MAX_LINES = 200
IMAGE_MAX_BYTES = 300_000
STUBS = ("bundle.md", "mavlink.md", "real-imagery.md")  # pages other branches write; they must exist and be in the nav


def _is_external(target: str) -> bool:
    return bool(re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I)) or target.startswith("//")


def _problems(md: Path, root: Path = ROOT) -> list[str]:
    problems = []
    for line, target in read_links(md):
        if _is_external(target):
            continue
        where = f"{md.relative_to(root)}:{line}: {target}"
        if target.startswith("/"):
            problems.append(f"{where}: absolute path (links must be relative)")
            continue
        path_part, _, anchor = target.partition("#")
        dest = (md.parent / unquote(path_part)).resolve() if path_part else md
        if not dest.exists():
            problems.append(f"{where}: no such file")
            continue
        if root not in dest.parents and dest != root:
            problems.append(f"{where}: leaves the repository")
            continue
        if anchor:
            if dest.suffix != ".md":
                problems.append(f"{where}: anchor into a non-markdown file")
                continue
            gh, mk = heading_ids(dest)
            if anchor not in gh or anchor not in mk:
                problems.append(f"{where}: no heading with id #{anchor} (GitHub: {anchor in gh}, "
                                f"MkDocs: {anchor in mk})")
    return problems


@pytest.mark.parametrize("md", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(md: Path) -> None:
    assert _problems(md) == []


def test_link_checker_catches_broken_links(tmp_path: Path) -> None:
    """The checker itself: a missing file, a missing anchor and an absolute path are each reported."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "index.md").write_text("# Home\n\n## Pages\n", encoding="utf-8")
    (tmp_path / "outside.md").write_text("# Outside\n", encoding="utf-8")
    page = tmp_path / "docs" / "probe.md"
    page.write_text("# Probe\n\n## A heading\n\n[ok](#a-heading) [ok](index.md#pages) [ok](../outside.md) "
                    "[bad](nope.md) [bad](index.md#no-such-heading) [bad](/etc/passwd) `[not a link](x.md)`\n"
                    "```sh\n[not a link either](y.md)\n```\n", encoding="utf-8")  # fmt: skip
    problems = _problems(page, root=tmp_path)
    assert len(problems) == 3, problems
    assert any("nope.md: no such file" in p for p in problems)
    assert any("#no-such-heading" in p for p in problems)
    assert any("absolute path" in p for p in problems)


def test_slugs_match_github_and_mkdocs() -> None:
    assert github_slug("4. Verification") == mkdocs_slug("4. Verification") == "4-verification"
    assert github_slug("results.csv") == mkdocs_slug("results.csv") == "resultscsv"
    assert github_slug("tilegen: building a map") == "tilegen-building-a-map"
    # where the two differ, a link must satisfy both: a heading with " - " has no common id
    assert github_slug("a - b") == "a---b" and mkdocs_slug("a - b") == "a-b"


def test_readme_is_a_front_door() -> None:
    """README: at most ~200 lines, the two commands, the three jobs, a picture of the demo's track."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= README_MAX_LINES
    for needed in ("make demo", "make test", "tilegen build", "tilegen pack", "tilegen push", "wildnav run",
                   "bench/RESULTS.md"):  # fmt: skip
        assert needed in text, needed
    images = [t for _, t in read_links(ROOT / "README.md") if t.endswith((".png", ".jpg", ".svg"))]
    assert images, "the README shows the demo's track"
    for img in images:
        size = (ROOT / img).stat().st_size
        assert size < IMAGE_MAX_BYTES, f"{img} is {size} bytes"


def test_every_page_is_in_the_nav() -> None:
    """mkdocs.yml lists every docs page (a page outside the nav is easy to miss), the placeholders included."""
    nav = (ROOT / "mkdocs.yml").read_text(encoding="utf-8").split("\nnav:", 1)[1]
    listed = set(re.findall(r"([\w./-]+\.md)\s*$", nav, re.M))
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert pages - listed == set()
    assert listed - pages <= {"benchmark-results.md"}  # generated from bench/RESULTS.md by mkdocs_hooks.py
    for stub in STUBS:
        assert (DOCS / stub).read_text(encoding="utf-8").startswith("# ")


def test_docs_copy_no_benchmark_numbers() -> None:
    """Measured numbers live in bench/RESULTS.md: no page restates a timing, speed-up or throughput."""
    timing = re.compile(r"\b\d+(?:\.\d+)?\s?(?:s|ms|CPU s)\s?(?:/|per)\s?(?:photo|tile|pair)\b"
                        r"|\b\d+(?:\.\d+)?x faster\b|\btakes \*{0,2}\d+(?:\.\d+)? ?(?:s|ms)\b")  # fmt: skip
    for md in markdown_files():
        for n, line in enumerate(md.read_text(encoding="utf-8").splitlines(), 1):
            assert not timing.search(line), f"{md.relative_to(ROOT)}:{n}: {line.strip()}"
