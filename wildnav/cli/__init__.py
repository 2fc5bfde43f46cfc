"""The ``wildnav`` command line: each sub-command lives in its own module and registers on ``app``."""

from __future__ import annotations

from wildnav.cli.app import app

# Sub-command modules register themselves on import (one line each).
from wildnav.cli import version as _version  # noqa: F401  isort: skip
from wildnav.cli import simulate as _simulate  # noqa: F401  isort: skip
from wildnav.cli import demo as _demo  # noqa: F401  isort: skip
from wildnav.cli import forecast as _forecast  # noqa: F401  isort: skip
from wildnav.cli import run as _run  # noqa: F401  isort: skip
from wildnav.cli import models as _models  # noqa: F401  isort: skip
from wildnav.cli import mavlink_check as _mavlink_check  # noqa: F401  isort: skip
from wildnav.cli import plan as _plan  # noqa: F401  isort: skip


def main() -> None:
    """Console-script entry point."""
    app()


__all__ = ["app", "main"]
