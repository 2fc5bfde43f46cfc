"""Exception hierarchy shared by ``wildnav`` and ``tilegen``.

Every error a user can cause derives from :class:`WildnavError`; the CLIs turn it into one line on
stderr and a non-zero exit. Where it fits, errors also derive from a builtin (``ValueError``, ``OSError``).
"""

from __future__ import annotations


class WildnavError(Exception):
    """Base class of every error raised on purpose by wildnav or tilegen."""


class InvalidInputError(WildnavError, ValueError):
    """A user-supplied value (bbox, option, file content) is malformed."""


class MapFormatError(WildnavError, ValueError):
    """A map folder is missing, malformed or of an unsupported format version."""


class MapMismatchError(WildnavError):
    """An existing output folder holds a map built with different settings."""


class SourceError(WildnavError, OSError):
    """An imagery source (raster file, tile server) cannot be read."""


class CacheMismatchError(WildnavError):
    """A feature cache was made with another configuration, other weights or another tile."""


class CacheCorruptError(WildnavError, OSError):
    """A feature cache file is truncated or unreadable."""


class WeightsError(WildnavError, FileNotFoundError):
    """Model weights are missing or have the wrong layout."""


class ImageReadError(WildnavError, OSError):
    """A photo or tile image cannot be decoded."""


class CorruptImageError(ImageReadError):
    """A photo's file is an image, but its decoder reports damaged data (corrupt, truncated): its pixels cannot
    be trusted, so it is never localized (``no_fix:corrupt_image``)."""


class BundleError(WildnavError, ValueError):
    """A flight bundle is malformed, truncated or corrupted; ``member`` names the faulty member when one is known."""

    def __init__(self, message: str, member: str | None = None) -> None:
        super().__init__(message)
        self.member = member
