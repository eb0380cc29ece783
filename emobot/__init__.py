"""emobot: an emotion-adaptive checkers-playing social robot (framework and shared domain).

The core never imports ``drivers`` or ``plugins``; they are reached through entry points.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("emobot")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
