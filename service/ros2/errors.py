"""The errors of :mod:`service.ros2`: one base, translated at the boundary.

Third-party errors (rosbags, sqlite3, zstd, OpenCV) never leave this package
raw: they become one of these, with the file or message named.
"""

from __future__ import annotations

__all__ = ["BagError", "ConversionError", "Ros2Error"]


class Ros2Error(Exception):
    """Base of every error raised by :mod:`service.ros2`."""


class ConversionError(Ros2Error, ValueError):
    """A ROS message cannot be turned into a travmap message (bad layout, size or encoding).

    A ``ValueError`` too, so a pipeline that counts bad input (``except ValueError``)
    counts these without knowing about ROS.
    """


class BagError(Ros2Error):
    """A bag cannot be opened or read (missing, unknown format, truncated, corrupt)."""
