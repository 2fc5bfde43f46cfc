"""``wildnav version``."""

import typer

from wildnav import __version__
from wildnav.cli.app import app


@app.command()
def version() -> None:
    """Print the wildnav version."""
    typer.echo(__version__)
