"""wildnav: GNSS-free UAV localization from a downward camera against an offline map folder."""

from wildnav.errors import WildnavError

__version__ = "0.1.0"
PROJECT_URL = "https://github.com/wildnav/wildnav"

__all__ = ["PROJECT_URL", "WildnavError", "__version__"]
