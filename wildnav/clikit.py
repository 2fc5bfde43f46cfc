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


#: optional packages (pyproject.toml's extras) -> the extra that installs them
OPTIONAL_PACKAGES = {"torch": "full", "kornia": "full", "matplotlib": "full", "skimage": "full", "onnx": "onnx",
                     "onnxscript": "onnx", "onnxruntime": "flight", "pymavlink": "mavlink", "serial": "mavlink",
                     "dask": "cluster", "distributed": "cluster", "mkdocs": "docs"}


def missing_package_message(exc: ModuleNotFoundError) -> str | None:
    """The one-line error for an optional package that is not installed (None for any other missing module)."""
    top = (exc.name or "").split(".")[0]
    extra = OPTIONAL_PACKAGES.get(top)
    if extra is None:
        return None
    return f"this needs the Python package {top}, which is not installed: pip install 'wildnav[{extra}]'"


def cli_errors(func: F) -> F:
    """Decorate a command: a WildnavError becomes ``error: <message>`` on stderr and exit code 1; so does a missing
    optional package (naming the extra that installs it)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except WildnavError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(EXIT_FAILURE) from None
        except ModuleNotFoundError as exc:
            msg = missing_package_message(exc)
            if msg is None:
                raise
            typer.echo(f"error: {msg}", err=True)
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
