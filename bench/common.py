"""Helpers shared by the benchmarks: table cells, the bench/RESULTS.md section writer, the machine's load."""

from __future__ import annotations

import os

WRONG_M = 50.0  # a fix farther than this from the truth is a wrong fix (every benchmark)


def pct(n: int, d: int) -> str:
    """``n / d`` as a whole percentage; ``-`` when ``d`` is 0."""
    return f"{100.0 * n / d:.0f}%" if d else "-"


def metres(v: float | None, digits: int = 1) -> str:
    """A distance cell; ``-`` for None."""
    return "-" if v is None else f"{v:.{digits}f}"


def load_note() -> str:
    """``load average X on N cores`` (the cores are shared: every recorded number says how busy they were)."""
    return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"


def record(name: str, body: str) -> None:
    """Replace the ``## name`` section of bench/RESULTS.md with ``body`` (works run as a module or a script)."""
    try:
        from bench.results_md import record_section
    except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
        from results_md import record_section

    record_section(name, body)
