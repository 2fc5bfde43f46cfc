"""MkDocs hooks (mkdocs.yml ``hooks:``): the docs link into the repository with plain relative links.

``docs/*.md`` link to ``../bench/RESULTS.md#scale`` and the like, which work on GitHub and in an editor. In the
built site, ``bench/RESULTS.md`` is published as the page ``benchmark-results.md`` and every other link to a
repository file outside ``docs/`` points at that file in the repository (``repo_url``).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "bench" / "RESULTS.md"
RESULTS_PAGE = "benchmark-results.md"
_LINK = re.compile(r"\]\((\.\./[^)#\s]+)(#[^)\s]*)?\)")


def on_files(files: Files, config: Any) -> Files:
    """Add bench/RESULTS.md to the site as a generated page."""
    files.append(File.generated(config, RESULTS_PAGE, content=RESULTS.read_text(encoding="utf-8")))
    return files


def on_page_markdown(markdown: str, page: Any, config: Any, files: Files) -> str:
    """Rewrite links that leave docs/: RESULTS.md to its page, other repository files to ``repo_url``."""
    docs_dir = Path(config["docs_dir"]).resolve()
    page_dir = (docs_dir / page.file.src_uri).parent
    # the generated results page is written relative to bench/, where RESULTS.md lies
    source_dir = RESULTS.parent if page.file.src_uri == RESULTS_PAGE else page_dir
    repo_url = str(config.get("repo_url") or "").rstrip("/")

    def rewrite(m: re.Match[str]) -> str:
        target = (source_dir / m.group(1)).resolve()
        anchor = m.group(2) or ""
        if target == RESULTS:
            return f"]({Path(os.path.relpath(docs_dir / RESULTS_PAGE, page_dir)).as_posix()}{anchor})"
        if target.is_relative_to(docs_dir):
            return f"]({Path(os.path.relpath(target, page_dir)).as_posix()}{anchor})"
        if not target.is_relative_to(ROOT) or not repo_url:
            return m.group(0)
        kind = "tree" if target.is_dir() else "blob"
        return f"]({repo_url}/{kind}/main/{target.relative_to(ROOT).as_posix()}{anchor})"

    return _LINK.sub(rewrite, markdown)
