"""tilegen: build offline, georeferenced map folders (tiles + feature caches) for wildnav."""

from wildnav import PROJECT_URL, __version__

USER_AGENT = f"tilegen/{__version__} (+{PROJECT_URL})"

__all__ = ["USER_AGENT", "__version__"]
