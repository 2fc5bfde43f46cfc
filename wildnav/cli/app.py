"""The ``wildnav`` typer app object (sub-commands register on it)."""

from wildnav.clikit import make_app

app = make_app("wildnav", "Locate a drone from its downward photos against an offline map folder, without GNSS.")
