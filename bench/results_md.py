"""bench/RESULTS.md: one ``## <name>`` section per benchmark, each replaced in place by its own run."""

from __future__ import annotations

from pathlib import Path

from wildnav.atomic import write_text_atomic

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"


def record_section(name: str, body: str, path: Path = RESULTS) -> Path:
    """Replace the ``## name`` section of ``path`` with ``body`` (appended when missing), atomically."""
    head = f"## {name}"
    section = f"{head}\n\n{body.strip()}\n"
    old = path.read_text(encoding="utf-8") if path.is_file() else "# Benchmark results\n"
    start = old.find(f"\n{head}\n")
    if old.startswith(f"{head}\n"):
        start = 0
    elif start >= 0:
        start += 1
    if start >= 0:
        nxt = old.find("\n## ", start + len(head))
        new = old[:start] + section + ("\n" + old[nxt + 1 :] if nxt >= 0 else "")
    else:
        new = old.rstrip("\n") + "\n\n" + section
    write_text_atomic(path, new)
    return path
