"""The ``tilegen`` typer app object (sub-commands register on it)."""

from wildnav.clikit import make_app

app = make_app("tilegen", "Build offline, georeferenced map folders (tiles + feature caches) for wildnav.")
