"""Reading the project's markdown: fenced blocks with their ``<!-- offline: ... -->`` markers, links, heading ids.

The marker grammar (a comment on the line before a fence, see docs/development.md):

- ``<!-- offline: skip (why) -->``: the block is not run; the reason is required;
- ``<!-- offline: repo -->``: a ``sh`` block run in the repository root instead of the sandbox;
- ``<!-- offline: synopsis -->`` or ``<!-- offline: synopsis (wildnav run) -->``: a usage block whose
  ``--options`` must exist in the command named at the start of each line (or in the one given).
"""

from __future__ import annotations

import re
import unicodedata
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
LANGS = {"sh", "text", "json", "python"}
MARKER_KINDS = {"skip", "repo", "synopsis"}

_FENCE = re.compile(r"^(?P<indent> *)(?P<fence>`{3,}|~{3,})(?P<info>[^`]*)$")
_MARKER = re.compile(r"^\s*<!--\s*offline:\s*(?P<kind>[a-z]+)\s*(?:\((?P<arg>[^)]*)\))?\s*-->\s*$")
_ANY_MARKER = re.compile(r"<!--\s*offline\b")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_CODE_SPAN = re.compile(r"(`+)(.+?)\1")


@dataclass(frozen=True)
class Marker:
    """An ``<!-- offline: KIND (ARG) -->`` comment."""

    kind: str
    arg: str


@dataclass(frozen=True)
class Block:
    """A fenced code block: where it starts (1-based line of the opening fence), its language and text."""

    path: Path
    line: int
    lang: str
    text: str
    marker: Marker | None

    @property
    def where(self) -> str:
        shown = self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path
        return f"{shown}:{self.line}"


class MarkdownError(ValueError):
    """A malformed fence or marker, with its file and line."""


def markdown_files() -> list[Path]:
    """README.md and every page under docs/ (sorted), the files the docs tests cover."""
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def _split(path: Path) -> tuple[list[Block], list[tuple[int, str]]]:
    """(fenced blocks, prose lines with their 1-based numbers) of one markdown file."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks: list[Block] = []
    prose: list[tuple[int, str]] = []
    pending: tuple[int, Marker] | None = None
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            line = lines[i]
            mk = _MARKER.match(line)
            if mk:
                kind, arg = mk["kind"], (mk["arg"] or "").strip()
                if kind not in MARKER_KINDS:
                    raise MarkdownError(f"{path.name}:{i + 1}: unknown marker 'offline: {kind}'")
                if kind == "skip" and not arg:
                    raise MarkdownError(f"{path.name}:{i + 1}: 'offline: skip' needs a reason: (why)")
                pending = (i + 1, Marker(kind, arg))
            elif _ANY_MARKER.search(_CODE_SPAN.sub("", line)):
                raise MarkdownError(f"{path.name}:{i + 1}: malformed offline marker: {line.strip()}")
            elif line.strip():
                if pending:
                    raise MarkdownError(f"{path.name}:{pending[0]}: marker not followed by a fenced block")
                prose.append((i + 1, line))
            i += 1
            continue
        indent, fence, info = len(m["indent"]), m["fence"], m["info"].strip()
        start = i
        body: list[str] = []
        i += 1
        while i < len(lines):
            close = _FENCE.match(lines[i])
            closes = close and close["fence"][0] == fence[0] and len(close["fence"]) >= len(fence)
            if closes and not close["info"].strip():  # type: ignore[index]
                break
            body.append(lines[i][indent:] if lines[i][:indent].strip() == "" else lines[i])
            i += 1
        else:
            raise MarkdownError(f"{path.name}:{start + 1}: unclosed fenced block")
        blocks.append(Block(path, start + 1, info.split()[0] if info else "", "\n".join(body) + "\n",
                            pending[1] if pending else None))
        pending = None
        i += 1
    if pending:
        raise MarkdownError(f"{path.name}:{pending[0]}: marker not followed by a fenced block")
    return blocks, prose


def read_blocks(path: Path) -> list[Block]:
    """The fenced code blocks of ``path``, each with the marker on the line before it (or None)."""
    return _split(path)[0]


def read_links(path: Path) -> list[tuple[int, str]]:
    """``(line, target)`` of every inline link and image outside code (fenced blocks and code spans)."""
    out = []
    for n, line in _split(path)[1]:
        for m in _LINK.finditer(_CODE_SPAN.sub("", line)):
            out.append((n, m.group(1)))
    return out


def _heading_text(raw: str) -> str:
    """What a heading renders as, roughly: link text kept, code-span ticks and emphasis marks dropped."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", raw)
    text = text.replace("`", "")
    return re.sub(r"(\*\*|__|\*)", "", text).strip()


def github_slug(text: str) -> str:
    """GitHub's heading id: lower case, punctuation other than ``-`` and ``_`` dropped, spaces to ``-``."""
    return re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")


def mkdocs_slug(text: str) -> str:
    """Python-Markdown's ``toc`` default slugify (what MkDocs uses)."""
    value = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    value = re.sub(r"[^\w\s-]", "", value).strip().lower()
    return re.sub(r"[-\s]+", "-", value)


def heading_ids(path: Path) -> tuple[set[str], set[str]]:
    """(GitHub ids, MkDocs ids) of the headings of a markdown file, duplicates numbered as each does."""
    gh: dict[str, int] = {}
    mk: dict[str, int] = {}
    gh_ids: set[str] = set()
    mk_ids: set[str] = set()
    for _, line in _split(path)[1]:
        m = _HEADING.match(line)
        if not m:
            continue
        text = _heading_text(m.group(2))
        g, k = github_slug(text), mkdocs_slug(text)
        gh_ids.add(f"{g}-{gh[g]}" if g in gh else g)
        mk_ids.add(f"{k}_{mk[k]}" if k in mk else k)
        gh[g] = gh.get(g, 0) + 1
        mk[k] = mk.get(k, 0) + 1
    return gh_ids, mk_ids


def shell_commands(text: str) -> list[str]:
    """The commands of a ``sh`` block: continuation lines joined, comment-only and blank lines dropped."""
    cmds: list[str] = []
    cur = ""
    for line in text.splitlines():
        if not cur and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            cur += line.rstrip()[:-1].strip() + " "
            continue
        cmds.append((cur + line.strip()).strip())
        cur = ""
    if cur:
        cmds.append(cur.strip())
    return cmds


def synopsis_options(block: Block) -> dict[str, set[str]]:
    """``{"tilegen build": {"--bbox", ...}, ...}``: the options each command of a synopsis block names."""
    out: dict[str, set[str]] = {}
    fixed = block.marker.arg if block.marker and block.marker.arg else None
    current = fixed
    for line in block.text.splitlines():
        words = line.split()
        if not fixed and words and not line[0].isspace():
            if words[0] not in ("tilegen", "wildnav") or len(words) < 2:
                raise MarkdownError(f"{block.where}: a synopsis line must start with 'tilegen X' or 'wildnav X'")
            current = f"{words[0]} {words[1]}"
        if current is None:
            raise MarkdownError(f"{block.where}: synopsis without a command")
        out.setdefault(current, set()).update(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", line))
    return out
