"""The block reader and runner themselves: markers, fences, and a block that is neither runnable nor marked."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.docs.blockrun import PureCache, run_page
from tests.docs.docskit import MarkdownError, read_blocks, shell_commands, synopsis_options


def _page(tmp_path: Path, text: str) -> Path:
    page = tmp_path / "page.md"
    page.write_text(text, encoding="utf-8")
    return page


def test_markers_attach_to_the_next_block(tmp_path: Path) -> None:
    page = _page(tmp_path, "# T\n\n<!-- offline: skip (needs a tile server) -->\n```sh\ncurl x\n```\n\n"
                           "```sh\necho hi\n```\n\n- item\n\n  <!-- offline: synopsis (wildnav run) -->\n"
                           "  ```text\n  --track / --no-track   gate\n  ```\n")  # fmt: skip
    skip, plain, syn = read_blocks(page)
    assert (skip.marker.kind, skip.marker.arg, skip.line) == ("skip", "needs a tile server", 4)
    assert plain.marker is None and plain.text == "echo hi\n"
    assert syn.marker.kind == "synopsis" and synopsis_options(syn) == {"wildnav run": {"--track", "--no-track"}}


@pytest.mark.parametrize("text, message", [
    ("<!-- offline: skip -->\n```sh\nx\n```\n", "needs a reason"),
    ("<!-- offline: maybe (x) -->\n```sh\nx\n```\n", "unknown marker"),
    ("<!-- offline: skip (x) -->\n\ntext\n\n```sh\nx\n```\n", "not followed by a fenced block"),
    ("<!--offline skip-->\n```sh\nx\n```\n", "malformed"),
    ("```sh\nx\n", "unclosed"),
])  # fmt: skip
def test_bad_markers_are_errors(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(MarkdownError, match=message):
        read_blocks(_page(tmp_path, text))


def test_an_unmarked_block_that_cannot_run_fails(tmp_path: Path) -> None:
    """The rule the docs tests enforce: a block runs, or says why not; a failing unmarked command is a failure."""
    page = _page(tmp_path, "```sh\necho one > out.txt\nfalse   # cannot run here\necho never > never.txt\n```\n")
    run = run_page(page, tmp_path, dict(os.environ), PureCache())
    assert run.failure is not None and run.failure.cmd.startswith("false")
    assert (tmp_path / "out.txt").read_text() == "one\n" and not (tmp_path / "never.txt").exists()
    marked = _page(tmp_path, "<!-- offline: skip (needs a drone) -->\n```sh\nfalse\n```\n")
    assert run_page(marked, tmp_path, dict(os.environ), PureCache()).ran == []


def test_shell_commands_join_continuations_and_drop_comments() -> None:
    text = "# a comment\ntilegen build -s a.tif \\\n              -o maps/x   # trailing\n\nwildnav --help\n"
    assert shell_commands(text) == ["tilegen build -s a.tif -o maps/x   # trailing", "wildnav --help"]


