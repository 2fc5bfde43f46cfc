"""The ``tilegen`` typer app object (sub-commands register on it)."""

from wildnav.cli.common import make_app

app = make_app("tilegen", "Build offline, georeferenced map folders (tiles + feature caches) for wildnav.")
