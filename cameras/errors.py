"""Exceptions a user of the camera layer can cause.

Every error that bad input can trigger (a wrong shape, NaN where a number is needed, an
unreadable or unknown camera file) derives from :class:`CameraError`, itself a
:class:`ValueError`, so callers can catch the whole family at once. Messages say what was
wrong and what to do about it.
"""

from __future__ import annotations


class CameraError(ValueError):
    """Base class of every user-facing error raised by :mod:`cameras`."""


class ShapeError(CameraError):
    """An array argument has the wrong shape; the message gives the shape received and wanted."""


class CameraFileError(CameraError):
    """A camera file cannot be read: unknown format, missing key, or inconsistent values."""
