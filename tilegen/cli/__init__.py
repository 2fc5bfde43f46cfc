"""The ``tilegen`` command line: each sub-command lives in its own module and registers on ``app``."""

from __future__ import annotations

from tilegen.cli.app import app

# Sub-command modules register themselves on import (one line each).
from tilegen.cli import build as _build  # noqa: F401  isort: skip
from tilegen.cli import inspect as _inspect  # noqa: F401  isort: skip
from tilegen.cli import index as _index  # noqa: F401  isort: skip
from tilegen.cli import features as _features  # noqa: F401  isort: skip
from tilegen.cli import bundle as _bundle  # noqa: F401  isort: skip
from tilegen.cli import refresh as _refresh  # noqa: F401  isort: skip


def main() -> None:
    """Console-script entry point."""
    app()


__all__ = ["app", "main"]
