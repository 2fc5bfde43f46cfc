"""The code blocks of README.md and docs/*.md: shell blocks run, usage blocks match --help, the rest parses.

Marker grammar and sandbox: docs/development.md ("Documentation") and docskit.py.
"""

from __future__ import annotations

import ast
import csv
import importlib
import json
import re
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.docs.blockrun import PageRun, runnable_pages
from tests.docs.docskit import (
    LANGS,
    ROOT,
    Block,
    markdown_files,
    read_blocks,
    synopsis_options,
)

COMMAND_WORDS = ("tilegen", "wildnav", "make", "pip", "python", ".venv/bin/")


def _id(p: Path) -> str:
    return str(p.relative_to(ROOT))


def _blocks(lang: str | None = None, kind: str | None = None) -> list[Block]:
    out = []
    for md in markdown_files():
        for b in read_blocks(md):
            if (lang is None or b.lang == lang) and (kind is None or (b.marker and b.marker.kind == kind)):
                out.append(b)
    return out


@pytest.mark.parametrize("md", markdown_files(), ids=_id)
def test_every_block_is_tagged_and_runnable_or_marked(md: Path) -> None:
    """A fence names its language; markers fit it; a command in a plain text block is either a synopsis or an error."""
    for b in read_blocks(md):
        assert b.lang in LANGS, f"{b.where}: fence language {b.lang!r}, expected one of {sorted(LANGS)}"
        kind = b.marker.kind if b.marker else None
        if kind == "repo":
            assert b.lang == "sh", f"{b.where}: 'offline: repo' is for sh blocks"
        if kind == "synopsis":
            assert b.lang == "text", f"{b.where}: a synopsis block is tagged text"
            continue
        if b.lang == "text" and kind != "skip":
            for line in b.text.splitlines():
                assert not line.startswith(COMMAND_WORDS), (
                    f"{b.where}: a command in a text block: tag it sh (it runs), or mark it "
                    f"'<!-- offline: synopsis -->' or '<!-- offline: skip (why) -->': {line}"
                )


def _click_options(prog: str, name: str) -> set[str]:
    import typer

    from tilegen.cli import app as tilegen_app
    from wildnav.cli import app as wildnav_app

    group = typer.main.get_command({"tilegen": tilegen_app, "wildnav": wildnav_app}[prog])
    command = group.commands.get(name)  # type: ignore[attr-defined]
    assert command is not None, f"{prog} has no command {name!r}"
    return {o for p in command.params for o in (*p.opts, *p.secondary_opts)}


@pytest.mark.parametrize("block", _blocks("text", "synopsis"), ids=lambda b: b.where)
def test_synopsis_options_exist(block: Block) -> None:
    """Every --option a usage block shows is an option of that command."""
    for command, options in synopsis_options(block).items():
        prog, name = command.split()
        unknown = options - _click_options(prog, name)
        assert not unknown, f"{block.where}: {command} has no option(s) {sorted(unknown)}"


def test_every_command_is_documented() -> None:
    """Each tilegen and wildnav command (and models sub-command) appears in the docs."""
    import typer

    from tilegen.cli import app as tilegen_app
    from wildnav.cli import app as wildnav_app

    text = "\n".join(md.read_text(encoding="utf-8") for md in markdown_files())
    for prog, app in (("tilegen", tilegen_app), ("wildnav", wildnav_app)):
        group = typer.main.get_command(app)
        for name, cmd in group.commands.items():  # type: ignore[attr-defined]
            names = [f"{prog} {name} {sub}" for sub in getattr(cmd, "commands", {})] or [f"{prog} {name}"]
            for full in names:
                assert full in text, f"`{full}` is in no docs page"


@pytest.mark.parametrize("block", _blocks("python"), ids=lambda b: b.where)
def test_python_blocks_compile_and_import(block: Block) -> None:
    """Python examples are valid Python and every name they import exists."""
    tree = ast.parse(block.text, filename=block.where)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            mod = importlib.import_module(node.module)
            for alias in node.names:
                assert hasattr(mod, alias.name), f"{block.where}: {node.module} has no {alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                importlib.import_module(alias.name)


@pytest.mark.parametrize("block", _blocks("json"), ids=lambda b: b.where)
def test_json_blocks_parse(block: Block, tmp_path: Path) -> None:
    """JSON examples parse; a provider-registry example is accepted by tilegen's own loader."""
    data = json.loads(block.text)
    if all(isinstance(v, dict) and "url" in v for v in data.values()):
        from tilegen.providers import load_providers

        path = tmp_path / "providers.json"
        path.write_text(block.text, encoding="utf-8")
        assert set(data) <= set(load_providers(path))


def _check_readme(sandbox: Path) -> None:
    """The README's jobs left a complete map with ALIKED caches and its index, and a results CSV."""
    manifest = json.loads((sandbox / "maps" / "field" / "map.json").read_text(encoding="utf-8"))
    assert manifest["complete"] and manifest["missing"] == []
    assert manifest["features"]["aliked"]["tiles_cached"] == len(manifest["tiles"]) >= 1
    assert (sandbox / "maps" / "field" / "features" / "aliked" / "index.faiss").is_file()
    rows = list(csv.DictReader((sandbox / "results.csv").open(encoding="utf-8")))
    photos = list(csv.DictReader((sandbox / "flight" / "truth.csv").open(encoding="utf-8")))
    assert len(rows) == len(photos) >= 1
    assert all(r["status"] == "fix" or r["status"].startswith("no_fix:") for r in rows)
    assert (sandbox / "track.geojson").is_file()


def _check_run(sandbox: Path) -> None:
    """results.csv has exactly the columns docs/run.md lists, in that order; the plots exist."""
    text = (ROOT / "docs" / "run.md").read_text(encoding="utf-8")
    documented = re.search(r"The columns, in this order:\s*`([^`]+)`", text)
    assert documented, "docs/run.md lists the results.csv columns"
    header = (sandbox / "results.csv").read_text(encoding="utf-8").splitlines()[0]
    assert header == documented.group(1)
    assert (sandbox / "plots" / "track.png").stat().st_size > 0


def _check_tilegen(sandbox: Path) -> None:
    """The glob example mosaicked both survey halves; the dry run wrote nothing; the preview is a PNG."""
    survey = json.loads((sandbox / "maps" / "survey" / "map.json").read_text(encoding="utf-8"))
    files = [f for s in survey["sources"] for f in s.get("files", [])]
    assert len(files) == 3 and survey["complete"]
    assert not (sandbox / "maps" / "plan" / "map.json").exists()
    assert (sandbox / "field.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


PAGE_CHECKS: dict[str, Callable[[Path], None]] = {
    "README.md": _check_readme,
    "docs/run.md": _check_run,
    "docs/tilegen.md": _check_tilegen,
}


@pytest.mark.slow
@pytest.mark.parametrize("md", runnable_pages(markdown_files()), ids=_id)
def test_shell_blocks_run(md: Path, page_runs: dict[Path, PageRun]) -> None:
    """Every sh block not marked skip runs, command by command, in order; each command exits 0."""
    run = page_runs[md]
    bad = run.failure
    assert bad is None, f"{bad.where}: `{bad.cmd}` exited {bad.returncode}:\n{bad.output[-3000:]}"
    assert run.ran
    check = PAGE_CHECKS.get(_id(md))
    if check:
        check(run.sandbox)
