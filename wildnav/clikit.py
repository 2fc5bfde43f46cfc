"""Shared CLI plumbing: logging set-up and turning WildnavError into one line + non-zero exit."""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer

from wildnav.errors import WildnavError

F = TypeVar("F", bound=Callable[..., Any])
EXIT_FAILURE = 1


class _StderrHandler(logging.StreamHandler):
    """Writes each record to ``sys.stderr`` as it is when the record is emitted, not the stream of set-up time (a
    command run in-process, e.g. by a test runner, must not leave the root logger bound to a closed stream)."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, _value: Any) -> None:
        pass


def setup_logging(verbose: int = 0, quiet: int = 0) -> None:
    """Log to stderr at WARNING, INFO with -v, DEBUG with -vv, ERROR with -q."""
    level = max(logging.DEBUG, logging.WARNING - 10 * verbose + 10 * quiet)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", handlers=[_StderrHandler()],
                        force=True)


def cli_errors(func: F) -> F:
    """Decorate a command: a WildnavError becomes ``error: <message>`` on stderr and exit code 1."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except WildnavError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(EXIT_FAILURE) from None
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def make_app(name: str, help_text: str) -> typer.Typer:
    """A typer app with counted -v/-q global options."""
    app = typer.Typer(
        name=name, help=help_text, no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False
    )

    @app.callback()
    def _main(
        verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv for debug)."),
        quiet: int = typer.Option(0, "--quiet", "-q", count=True, help="Less log output."),
    ) -> None:
        setup_logging(verbose, quiet)

    return app
