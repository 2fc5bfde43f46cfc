"""The ``tilegen`` command line: each sub-command lives in its own module and registers on ``app``."""

from __future__ import annotations

from tilegen.cli.app import app


def main() -> None:
    """Console-script entry point."""
    app()


__all__ = ["app", "main"]
