"""`make docs`: the MkDocs site builds with --strict (every link and anchor resolves in the built site too)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.docs.docskit import ROOT


def test_site_builds_strict(tmp_path: Path) -> None:
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs-material is not installed (pip install -e '.[docs]', or make docs)")
    site = tmp_path / "site"
    env = os.environ | {"NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(site)], capture_output=True, text=True, timeout=120, env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = (site / "benchmark-results" / "index.html").read_text(encoding="utf-8")
    assert 'id="scale"' in results  # bench/RESULTS.md published, its sections addressable
    scale = (site / "scale" / "index.html").read_text(encoding="utf-8")
    assert 'href="../benchmark-results/#scale"' in scale  # ../bench/RESULTS.md#scale rewritten by mkdocs_hooks.py
    assert "../bench/RESULTS.md" not in scale
    assert (site / "img" / "demo-track.png").is_file()

