"""``python -m tilegen``: the tilegen command line."""

from tilegen.cli import main

main()
